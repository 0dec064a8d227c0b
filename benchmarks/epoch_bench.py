"""mfsjax's method sac, whole epochs: the host loop of cycles beside the device epoch.

    python -m benchmarks.epoch_bench                       # E = 1 and 64, 3 rounds
    python -m benchmarks.epoch_bench --before mfsjax_old   # also an older copy of the package

The paper preset's task (`SimConfig()`, `SACConfig()` with warmup_steps 0, so every cycle
acts with the actor and runs its 20 updates; 100 steps of E environments per cycle), one
seed. Contenders, interleaved round by round, each timed over one epoch of --cycles cycles
after a warm-up epoch that compiles:

- loop: `train`'s host loop of cycles built from the trainer's pieces (`rollout_cycle`, the
  non-finite-action check, `cycle_metrics`, `store_cycle`, `update_k`, the non-finite-update
  check: two host waits a cycle);
- epoch: the sac `Explorer.run_epoch` that `train` now runs (one compiled lax.scan over the
  epoch's cycles, flags read once per epoch);
- before (with --before PKG): the loop contender on PKG, an importable copy of an older
  mfsjax (every `mfsjax` in it renamed PKG), e.g. the commit before the device epoch.

The replay buffer holds at least one cycle's rows (100 E n). Prints cycles/s per contender
and E, with the 1-minute load average before and after each round, and writes them as JSON
(default benchmarks/results/epoch_bench_e1_e64.json, named for the E measured, and
epoch_bench_e1_e64_before.json with --before; its `cases` one {num_envs,
<contender>_cycles_per_s} each).
"""

from __future__ import annotations

import argparse
import importlib
import os
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.report import case_path, envs_part, write_report
from mfsjax.train import RunSpec


def bench_configs(pkg: str, num_envs: int, cycles: int):
    """pkg's (TrainConfig, SimConfig, SACConfig) of the benchmark: every cycle acts and
    updates, and the buffer holds a cycle."""
    train, sac, sim = (importlib.import_module(f"{pkg}.{name}") for name in ("train", "sac", "sim"))
    sim_cfg = sim.SimConfig()
    sac_cfg = sac.SACConfig(warmup_steps=0, buffer_size=max(
        100_000, 100 * num_envs * sim_cfg.n_vehicles))
    return train.TrainConfig(method="sac", num_envs=num_envs, eval_every=cycles), sim_cfg, sac_cfg


def loop_epoch(pkg: str, num_envs: int, cycles: int):
    """An epoch of `cycles` cycles of pkg's trainer pieces in train's host loop."""
    train = importlib.import_module(f"{pkg}.train")
    train_cfg, sim_cfg, sac_cfg = bench_configs(pkg, num_envs, cycles)
    trainer = train.make_trainer(RunSpec(train_cfg, sim_cfg, sac_cfg))
    state = {"carry": trainer.init(train.seed_keys(train_cfg)), "cycle": 0}
    acting = jnp.asarray(False)

    def epoch() -> None:
        carry = state["carry"]
        for _ in range(cycles):
            carry, chunk = trainer.rollout_cycle(carry, acting)
            train.raise_if_nonfinite_actions(chunk, state["cycle"])
            trainer.cycle_metrics(chunk)
            carry = trainer.store_cycle(carry, chunk)
            carry, metrics = trainer.update_k(carry)
            train.raise_if_nonfinite_updates(metrics, state["cycle"])
            state["cycle"] += 1
        state["carry"] = jax.block_until_ready(carry)
    return epoch


def device_epoch(num_envs: int, cycles: int):
    """An epoch of `cycles` cycles as `train` runs it for method sac (Explorer.run_epoch)."""
    from mfsjax import train
    from mfsjax.tally import Tally

    train_cfg, sim_cfg, sac_cfg = bench_configs("mfsjax", num_envs, cycles)
    trainer = train.make_trainer(RunSpec(train_cfg, sim_cfg, sac_cfg))
    explorer = trainer.spec.method.explorer(trainer, trainer.spec)
    state = {"carry": trainer.init(train.seed_keys(train_cfg)), "tally": Tally.zeros(1),
             "cycle": 0}

    def epoch() -> None:
        carry, state["tally"], outputs = explorer.run_epoch(state["carry"], state["tally"])
        train.raise_if_nonfinite_epoch(outputs, state["cycle"])
        jax.device_get(outputs)
        state["carry"], state["cycle"] = jax.block_until_ready(carry), state["cycle"] + cycles
    return epoch


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 64])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--cycles", type=int, default=10, help="cycles per epoch")
    parser.add_argument("--before", default=None, help="an older copy of mfsjax to import")
    parser.add_argument("--out", type=Path, default=None,
                        help="default benchmarks/results/epoch_bench_<E>[_before].json")
    args = parser.parse_args()
    if args.out is None:
        args.out = case_path("epoch_bench", [envs_part(args.envs),
                                             "before" if args.before else ""])
    makers = {"loop": lambda e: loop_epoch("mfsjax", e, args.cycles),
              "epoch": lambda e: device_epoch(e, args.cycles)}
    if args.before:
        makers = {"before": lambda e: loop_epoch(args.before, e, args.cycles), **makers}
    epochs, seconds, loads = {}, {}, [os.getloadavg()[0]]
    for e in args.envs:
        for name, make in makers.items():
            epochs[name, e] = make(e)
            epochs[name, e]()  # compiles
            seconds[name, e] = []
    print(f"jax {jax.__version__}, {os.cpu_count()} CPUs, {args.cycles} cycles per epoch")
    for r in range(args.rounds):
        load = os.getloadavg()[0]
        for e in args.envs:
            for name in makers:
                started = time.perf_counter()
                epochs[name, e]()
                seconds[name, e].append(time.perf_counter() - started)
        loads.append(os.getloadavg()[0])
        print(f"round {r + 1}: load {load:.1f} -> {loads[-1]:.1f}; " + ", ".join(
            f"{name} E={e} {args.cycles / seconds[name, e][-1]:.2f}" for e in args.envs
            for name in makers) + " cycles/s")
    rate = {key: args.cycles * len(times) / np.sum(times) for key, times in seconds.items()}
    print("| E | " + " | ".join(f"{name} cycles/s" for name in makers) + " |")
    print("| --- |" + " --- |" * len(makers))
    for e in args.envs:
        print(f"| {e} | " + " | ".join(f"{rate[name, e]:.2f}" for name in makers) + " |")
    write_report(args.out, {
        "command": "python -m benchmarks.epoch_bench " + " ".join(sys.argv[1:]),
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs",
        "jax": jax.__version__, "cycles_per_epoch": args.cycles, "before": args.before,
        "load_average": loads,
        "cases": [{"num_envs": e, **{f"{name}_cycles_per_s": rate[name, e] for name in makers},
                   **{f"{name}_round_cycles_per_s": [args.cycles / t for t in seconds[name, e]]
                      for name in makers}} for e in args.envs]})


if __name__ == "__main__":
    main()
