"""Wall time per training cycle of the mfs method beside sac's, in the same process.

    python -m benchmarks.mfs_bench                     # E = 1 (the paper) and E = 1024, fresh
    python -m benchmarks.mfs_bench --actor <data_cost run>/sac/actor.msgpack  # and saved
    python -m benchmarks.mfs_bench --envs 1 --cycles 10
    python -m benchmarks.mfs_bench --quick             # E = 1, 3 cycles
    python -m benchmarks.mfs_bench --whole-run --cycles 100 20  # whole runs under the gate
    python -m benchmarks.mfs_bench --whole-run --cycles 100 20 --rounds 5  # each run 5 times
    PYTHONPATH=/tmp/bench python -m benchmarks.mfs_bench --before mfsjax_old  # and an older copy

The paper's settings: 6 vehicles, 128 rays, 10 sub-steps, cycles of 100 HF steps per
environment, 20 SAC updates of batch 256 on the 128-128 MLP; the search with t_multi 2, t_max
100. A cycle is what `mfsjax.train.train` runs: the rollout (for mfs: chunks, searches,
rewinds), storing the cycle's transitions, the updates. sac is timed as train runs it, its
device epoch (`Explorer.run_epoch`: `epoch_length` cycles in one compiled call, each cycle
timed as the epoch's mean), and beside it as its pieces called one by one (`sac_loop`: rollout,
store, updates, a host wait per cycle; what mfs's cycles were compared with before, slower by
up to 10% at E = 1 and by 9-44% at E = 1024 on the project's CPU). Both methods start from the
same fresh actor (its own sampled actions, not the warm-up's uniform ones, so crashes are those
of an untrained policy: the most puzzles), and with --actor also from a saved trained one (the
crash rate of a run well into training), and run their cycles alternately, so other load on the
machine hurts both alike. Reported: mean (the table's ratio) and median seconds per cycle, and
per mfs cycle the HF samples, puzzles found and solved, LF samples, lockstep device steps,
chunks, and where its time went. Prints a table and writes JSON (default
benchmarks/results/mfs_bench_<case>.json, named for the case by `case_name`, e.g.
mfs_bench_whole_run_100_e1024.json; its `cases` one {num_envs, actor, sac_s, mfs_s, ratio,
sac_loop_s, ratio_vs_loop} each). The mean is the measure at E > 1: an environment that runs
ahead does part of the next cycle's work, so single cycles take 1 or 2 episodes' steps. A cycle
is not the same data for the two methods: sac simulates 100 HF steps per environment, mfs more
(a rewind simulates the steps after t_start again, and the paper's data cost counts them), so
each row also gives the ratio per HF sample simulated (`ratio_per_hf_sample`). Every crash is
searched (search_decay 0, the gate's value at the start of training): the most search work per
cycle. With --whole-run, each E's cycles are instead one whole run of that many under
MFSConfig's search gate (p = exp(-search_decay * cycle / cycles), as `train` runs it), measured
from its first cycle on carries initialised again after the warm-up: what a training run with
the defaults costs per cycle on average. With --rounds R the measured cycles are taken R times
(R whole runs with --whole-run) and each ratio is the median of the R rounds' ratios of means,
so that the VM's slow spells, which last about as long as a contender's block of cycles, do
not decide it.
The host transfers are compiled for every batch size before the first cycle
(`mfs.compile_transfers`), so no measured cycle stops to compile one (a run pays that once).
With --before PKG (an importable copy of an older mfsjax, every `mfsjax` in it renamed PKG)
that copy's sac loop and mfs take their turns too, and each row adds their seconds per cycle
and the speed-ups.
"""

from __future__ import annotations

import argparse
import importlib
import os
import platform
import time
from collections import Counter
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.report import case_path, envs_part, git_commit, number_part, write_report
from mfsjax import mfs
from mfsjax.train import RunSpec, TrainConfig

TARGET_RATIOS = {1: 1.1, 1024: 1.2}  # mfs / sac per cycle at most, by E (others: 1.2)


def epoch_length(cycles: int, longest: int = TrainConfig.eval_every) -> int:
    """Cycles per call of sac's device epoch: the largest divisor of the measured cycles up to
    train's default epoch (`TrainConfig.eval_every`), so the epochs cover them exactly."""
    return max(k for k in range(1, min(cycles, longest) + 1) if cycles % k == 0)


def cycle_runners(num_envs: int, mfs_options: dict, actor: Path | None = None,
                  package: str = "mfsjax", prefix: str = "", run_cycles: int | None = None,
                  epoch_cycles: int | None = None):
    """-> {prefix + contender: (init, cycle, solver, cycles_per_call)} at the paper's settings
    with E environments and MFSConfig(**mfs_options); cycle(carry, c, timings) runs training
    cycles c, c + 1, ... (cycles_per_call of them) as `train` does and blocks. Contenders:
    "mfs" (`mfs.run_cycle`, storing, the updates); "sac_loop" (sac's pieces one call each:
    rollout, store, updates); and, with epoch_cycles, "sac": sac as `train` runs it, its
    device epoch (`Explorer.run_epoch`) of epoch_cycles cycles per call. actor: a saved actor
    (`mfsjax.train.train`'s actor.msgpack) all start from instead of a fresh one. package: the
    mfsjax to build them from (an older copy for --before; one from before
    `MFS.finish_stored` stores after its cycle instead). run_cycles: the run's length the
    search gate fades over (default TrainConfig's 1000)."""
    load = lambda name: importlib.import_module(f"{package}.{name}")
    pkg_mfs, pkg_train = load("mfs"), load("train")
    sim_cfg = load("sim").SimConfig()
    # no warm-up of uniform actions: every cycle acts with the actor and updates (the device
    # epoch derives both from the step count; the other contenders are told so)
    sac_cfg = load("sac").SACConfig(
        buffer_size=max(100_000, 100 * num_envs * sim_cfg.n_vehicles), warmup_steps=0)
    mfs_cfg = pkg_mfs.MFSConfig(**mfs_options)
    zeros = load("tally").Tally.zeros
    acting = jnp.asarray(False)  # the actor's own actions
    runners = {}
    for method in ("sac", "mfs"):
        # a run's length must be whole epochs; sac's epoch is its contender's call
        run = ({"cycles": run_cycles, "eval_every": epoch_length(run_cycles)} if run_cycles
               else {})
        if method == "sac" and epoch_cycles:  # the run's length changes nothing in its pieces
            run = {"eval_every": epoch_cycles, "cycles": run_cycles or epoch_cycles}
        train_cfg = pkg_train.TrainConfig(method=method, num_envs=num_envs, **run)
        trainer = pkg_train.make_trainer(RunSpec(train_cfg, sim_cfg, sac_cfg, mfs_cfg))
        solver = pkg_mfs.Solver(sim_cfg, mfs_cfg) if method == "mfs" else None
        stores = getattr(trainer.exploration, "finish_stored", None) is not None

        def cycle(carry, c, timings, trainer=trainer, solver=solver, stores=stores):
            tally = zeros(1)
            if trainer.exploration is None:
                carry, chunk = trainer.rollout_cycle(carry, acting)
            else:
                carry, chunk, tally = pkg_mfs.run_cycle(
                    trainer.exploration, solver, carry, c, acting, None, tally, timings,
                    **({"store": True} if stores else {}))
            if not stores:
                carry = trainer.store_cycle(carry, chunk)
            trainer.cycle_metrics(chunk)
            carry, _ = trainer.update_k(carry)
            jax.block_until_ready(carry)
            return carry, tally

        def init(trainer=trainer):
            carry = trainer.init(pkg_train.seed_keys(pkg_train.TrainConfig()))
            if actor is not None:
                one = jax.tree.map(lambda x: x[0], carry.agent.actor_params)
                params = jax.tree.map(lambda x: x[None],
                                      load("actors").load_expert(str(actor), one))
                # placed like the trainer's carry, or the first cycle compiles again for it
                carry = trainer.shard(carry.replace(
                    agent=carry.agent.replace(actor_params=params)))
            return carry if trainer.exploration is None else pkg_mfs.compile_transfers(
                trainer.exploration, carry)

        runners[prefix + ("sac_loop" if method == "sac" else method)] = (init, cycle, solver, 1)
        if method == "sac" and epoch_cycles:
            explorer = trainer.spec.method.explorer(trainer, trainer.spec)

            def epoch(carry, c, timings, explorer=explorer):
                carry, tally, outputs = explorer.run_epoch(carry, zeros(1))
                jax.device_get(outputs)
                return jax.block_until_ready(carry), tally

            runners[prefix + "sac"] = (init, epoch, None, epoch_cycles)
    return runners


def measure(num_envs: int, cycles: int, warmup: int, mfs_options: dict,
            quiet: bool, actor: Path | None = None, before: str | None = None,
            whole_run: bool = False, rounds: int = 1) -> dict:
    """Warm-up cycles, then `rounds` rounds of `cycles` measured ones, every contender in turn
    (sac's device epoch once per epoch_length(cycles) of them, each of its cycles timed as the
    epoch's mean). whole_run: each round's cycles are a whole run of that many (the gate fades
    over them as over a training run), from carries initialised again; else the rounds go on
    from each other. The ratios are the median over the rounds of each round's ratio of mean
    seconds per cycle: a slow spell of the machine that lands on one contender's block of
    cycles moves one round, not the median."""
    run_cycles = cycles if whole_run else None
    runners = cycle_runners(num_envs, mfs_options, actor, run_cycles=run_cycles,
                            epoch_cycles=epoch_length(cycles))
    if before:
        runners |= cycle_runners(num_envs, mfs_options, actor, before, "before_", run_cycles)
    carries = {name: runner[0]() for name, runner in runners.items()}
    seconds = {name: [] for name in runners}
    per_cycle = []
    for c in range(warmup):
        for name, (_, cycle, _, per_call) in runners.items():
            if c % per_call == 0:
                carries[name], _ = cycle(carries[name], c, Counter())
        if not quiet:
            print(f"  E={num_envs} cycle {c} (warm-up)", flush=True)
    for round_ in range(rounds):
        if whole_run:
            carries = {name: runner[0]() for name, runner in runners.items()}
        first = 0 if whole_run else warmup + round_ * cycles
        for c in range(first, first + cycles):
            for name, (_, cycle, _, per_call) in runners.items():
                if (c - first) % per_call:
                    continue  # within the epoch timed at its first cycle
                timings = Counter()
                started = time.perf_counter()
                carries[name], tally = cycle(carries[name], c, timings)
                seconds[name] += [(time.perf_counter() - started) / per_call] * per_call
                if name == "mfs":
                    per_cycle.append({
                        "round": round_, "seconds": seconds[name][-1],
                        "hf_samples": int(tally.hf_samples[0]),
                        "puzzles_found": int(tally.puzzles_found[0]),
                        "puzzles_solved": int(tally.puzzles_solved[0]),
                        "lf_samples": int(tally.lf_samples[0]),
                        "rewinds": int(tally.rewinds[0]),
                        **{k: float(v) for k, v in timings.items()}})
            if not quiet:
                print(f"  E={num_envs} round {round_} cycle {c}: "
                      + ", ".join(f"{m} {s[-1]:.3f} s" for m, s in seconds.items()), flush=True)
    for runner in runners.values():
        if runner[2]:
            runner[2].close()
    stats = {name: {"median_s": float(np.median(s)), "mean_s": float(np.mean(s)),
                    "cycles_s": s} for name, s in seconds.items()}
    mean = lambda key: float(np.mean([row.get(key, 0.0) for row in per_cycle]))
    ratio = lambda base, key="mean_s": stats["mfs"][key] / stats[base][key]
    by_round = lambda name: np.reshape(seconds[name], (rounds, cycles)).mean(axis=1)
    round_ratios = {base: (by_round("mfs") / by_round(base)).tolist()
                    for base in ("sac", "sac_loop")}
    return {
        "n_envs": num_envs, "actor": str(actor) if actor else "fresh", "whole_run": whole_run,
        "epoch_cycles": runners["sac"][3],
        **{f"{m}_{k}": v for m, d in stats.items() for k, v in d.items()},
        "rounds": rounds, "ratio_rounds": round_ratios["sac"],
        "ratio_vs_loop_rounds": round_ratios["sac_loop"],
        "ratio": float(np.median(round_ratios["sac"])),
        "ratio_median": ratio("sac", "median_s"), "ratio_mean": ratio("sac"),
        "ratio_vs_loop": float(np.median(round_ratios["sac_loop"])),
        "ratio_per_hf_sample": (stats["mfs"]["mean_s"] / mean("hf_samples"))
        / (stats["sac"]["mean_s"] / (TrainConfig().steps_per_cycle * num_envs)),  # sac's
        **({f"{m}_speedup": stats[f"before_{m}"]["mean_s"] / stats[m]["mean_s"]
            for m in ("sac_loop", "mfs")} if before else {}),
        "per_cycle": per_cycle,
        **{f"mfs_{key}_per_cycle": mean(key) for key in (
            "hf_samples", "puzzles_found", "puzzles_solved", "lf_samples", "rewinds", "steps",
            "chunks", "rollout", "search", "resolve")},
    }


def table(rows: list[dict]) -> str:
    head = (f"{'E':>5} {'actor':>7} {'sac s/cycle':>12} {'sac loop s':>11} {'mfs s/cycle':>12} "
            f"{'ratio':>6} {'vs loop':>7} {'per HF':>6} {'hf/cycle':>9} {'found':>7} "
            f"{'solved':>7} {'lf/cycle':>9} {'steps':>6} {'chunks':>6} {'roll s':>7} "
            f"{'search s':>8}")
    lines = [head]
    for r in rows:
        lines.append(
            f"{r['n_envs']:>5} {'fresh' if r['actor'] == 'fresh' else 'saved':>7} "
            f"{r['sac_mean_s']:>12.3f} {r['sac_loop_mean_s']:>11.3f} {r['mfs_mean_s']:>12.3f} "
            f"{r['ratio']:>6.2f} {r['ratio_vs_loop']:>7.2f} "
            f"{r['ratio_per_hf_sample']:>6.2f} {r['mfs_hf_samples_per_cycle']:>9.0f} "
            f"{r['mfs_puzzles_found_per_cycle']:>7.1f} {r['mfs_puzzles_solved_per_cycle']:>7.1f} "
            f"{r['mfs_lf_samples_per_cycle']:>9.0f} {r['mfs_steps_per_cycle']:>6.0f} "
            f"{r['mfs_chunks_per_cycle']:>6.1f} {r['mfs_rollout_per_cycle']:>7.3f} "
            f"{r['mfs_search_per_cycle']:>8.3f}"
            + (f"  before: sac loop {r['before_sac_loop_mean_s']:.3f} "
               f"({r['sac_loop_speedup']:.2f}x), mfs {r['before_mfs_mean_s']:.3f} "
               f"({r['mfs_speedup']:.2f}x)" if "sac_loop_speedup" in r else ""))
    lines.append(f"(means over the measured cycles; sac: its device epoch, as train runs it; "
                 f"ratio = mfs / sac per cycle (the median over the rounds of each round's "
                 f"ratio of means), target <= {TARGET_RATIOS} by E; vs loop: mfs / "
                 f"sac's pieces called one by one; per HF: the ratio per HF sample simulated; "
                 f"hf, found, solved, lf, steps, chunks, roll and search are means per mfs "
                 f"cycle)")
    return "\n".join(lines)


def case_name(args, search_decay_given: bool) -> list[str]:
    """The default report's name parts: whole_run_100_e1024 for a whole run of 100 cycles at
    E = 1024 (each E's cycles before it), e1_e1024 for cycles with every crash searched, then
    fresh without --actor, each mfs setting given away from its default, before with --before."""
    if args.whole_run:
        runs = [f"{args.cycles[min(i, len(args.cycles) - 1)]}_e{e}"
                for i, e in enumerate(args.envs)]
        parts = ["whole_run_" + "_".join(runs)]
    else:
        parts = [envs_part(args.envs)]
    defaults = mfs.MFSConfig()
    parts += ["quick" if args.quick else "", "fresh" if args.actor is None else "",
              f"search_decay{number_part(args.search_decay)}" if search_decay_given else "",
              *(f"{name}{getattr(args, name)}" for name in ("chunk_steps", "run_ahead")
                if getattr(args, name) != getattr(defaults, name)),
              "overlap_search" if args.overlap_search != defaults.overlap_search else "",
              "before" if args.before else ""]
    return parts


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 1024])
    parser.add_argument("--cycles", type=int, nargs="+", default=[20, 4],
                        help="measured cycles per entry of --envs (the last value repeats)")
    parser.add_argument("--warmup", type=int, default=1, help="cycles before measuring")
    parser.add_argument("--rounds", type=int, default=1,
                        help="rounds of --cycles measured cycles (whole runs with --whole-run)")
    parser.add_argument("--chunk-steps", type=int, default=mfs.MFSConfig.chunk_steps)
    parser.add_argument("--workers", type=int, default=mfs.MFSConfig.workers)
    parser.add_argument("--run-ahead", type=int, default=mfs.MFSConfig.run_ahead)
    parser.add_argument("--overlap-search", action=argparse.BooleanOptionalAction,
                        default=mfs.MFSConfig.overlap_search)
    parser.add_argument("--actor", type=Path, default=None,
                        help="a saved actor.msgpack: each E also starts both methods from it")
    parser.add_argument("--search-decay", type=float, default=None,
                        help="the search gate (default 0, every crash searched; with "
                             f"--whole-run MFSConfig's {mfs.MFSConfig.search_decay})")
    parser.add_argument("--whole-run", action="store_true",
                        help="each E's --cycles are one whole run under the search gate, "
                             "measured from its first cycle")
    parser.add_argument("--quick", action="store_true", help="E = 1, 3 cycles")
    parser.add_argument("--quiet", action="store_true")
    parser.add_argument("--before", default=None,
                        help="an older copy of mfsjax to import: its sac and mfs take turns too")
    parser.add_argument("--out", type=Path, default=None,
                        help="default benchmarks/results/mfs_bench_<case>.json (case_name)")
    args = parser.parse_args(argv)
    commit = git_commit()
    search_decay_given = args.search_decay is not None
    if args.quick:
        args.envs, args.cycles = [1], [10 if args.whole_run else 3]
    if args.out is None:
        args.out = case_path("mfs_bench", case_name(args, search_decay_given))
    if args.search_decay is None:
        args.search_decay = mfs.MFSConfig.search_decay if args.whole_run else 0.0
    mfs_options = dict(chunk_steps=args.chunk_steps, workers=args.workers,
                       run_ahead=args.run_ahead, overlap_search=args.overlap_search,
                       search_decay=args.search_decay)
    mfs_cfg = mfs.MFSConfig(**mfs_options)
    rows = []
    for i, num_envs in enumerate(args.envs):
        cycles = args.cycles[min(i, len(args.cycles) - 1)]
        for actor in (None, args.actor) if args.actor else (None,):
            rows.append(measure(num_envs, cycles, args.warmup, mfs_options, args.quiet, actor,
                                args.before, args.whole_run, args.rounds))
    print(table(rows))
    cases = [{"num_envs": r["n_envs"], "actor": "fresh" if r["actor"] == "fresh" else "saved",
              "sac_s": r["sac_mean_s"], "mfs_s": r["mfs_mean_s"], "ratio": r["ratio"],
              "rounds": r["rounds"], "ratio_rounds": r["ratio_rounds"],
              "sac_loop_s": r["sac_loop_mean_s"], "ratio_vs_loop": r["ratio_vs_loop"],
              "ratio_per_hf_sample": r["ratio_per_hf_sample"],
              "search_decay": args.search_decay,
              "whole_run_cycles": len(r["per_cycle"]) // r["rounds"] if r["whole_run"] else None,
              "target": TARGET_RATIOS.get(r["n_envs"], 1.2)} for r in rows]
    result = {"meta": {"commit": commit, "jax": jax.__version__,
                       "backend": jax.default_backend(),
                       "devices": [str(d) for d in jax.devices()], "cpu_count": os.cpu_count(),
                       "machine": platform.machine(), "load_average": os.getloadavg(),
                       "mfs_config": mfs_cfg.__dict__, "args": {k: str(v) for k, v in
                                                               vars(args).items()}},
              "cases": cases, "rows": rows}
    write_report(args.out, result)
    return result


if __name__ == "__main__":
    main()
