"""Whole training cycles of the full trainer: mfsjax's method sac beside VMAS + sbx's SAC.

    python -m benchmarks.train_bench            # E = 1 and 64, 3 rounds of 3 cycles (~2 min)
    python -m benchmarks.train_bench --quick    # 1 round of 2 cycles

Both train SAC on the paper preset's task size: 6 vehicles (agents), a 128-ray lidar of range
3 m, one row per vehicle with parameters shared across vehicles, the 128-128 MLP, batch 256, a
replay buffer of 10^5 rows, learning rate 3e-3, learned temperature starting at 0.2. One cycle
is the paper's (and `mfsjax.train.train`'s) cycle: 100 environment steps of each of the E
environments (100 * E * 6 transitions stored), then 20 SAC updates of batch 256.

- mfsjax: `make_trainer(TrainConfig(method="sac", num_envs=E))` on `SimConfig()` (the paper
  preset: 128 rays, 10 sub-steps), timed as `train` runs method sac: an epoch of --cycles
  cycles is one compiled call (`Explorer.run_epoch`: rollouts of the actor's own actions,
  storing, the updates, the metrics), its non-finite checks read once, blocked until ready.
  The evaluation that ends each of train's epochs is left out (sbx has none here).
- mfsjax loop: the same cycles as a host loop of the trainer's pieces, `rollout_cycle`, the
  non-finite-action check, `cycle_metrics`, `store_cycle`, `update_k`, the non-finite-update
  check, each cycle blocked until ready: slower than the epoch by a host wait per cycle, and
  timed in two parts (below).
- VMAS + sbx: VMAS's "navigation" scenario (n_agents 6, n_lidar_rays 128, lidar_range 3,
  agent_radius 0.2, spawning in the same 4 m square, max_steps 100 so episodes end at the
  time limit as ours do; torch on CPU, --vmas-threads threads) wrapped as an SB3 `VecEnv` with
  one row per agent (E environments x 6 agents = 6E rows; truncation at the time limit gives
  SB3's `terminal_observation` and `TimeLimit.truncated`), trained by sbx's `SAC("MlpPolicy")`
  with `train_freq=(100, "step")`, `gradient_steps=20`, `batch_size=256`,
  `learning_starts=0`, `net_arch=[128, 128]`, `layer_norm=True`. A cycle is the body of SB3's
  `OffPolicyAlgorithm.learn` loop, called directly so each cycle is timed alone:
  `collect_rollouts` (100 steps of the VecEnv, the actor's own actions, stored) then
  `train(gradient_steps=20, batch_size=256)`; so the work per cycle equals ours.

Differences that remain: VMAS's agents are holonomic discs with 2 physics sub-steps (ours:
kinematic bicycles with 10 crash/reach sub-steps and exact arcs), its observation has 134
entries (ours 130), and sbx puts LayerNorm in the critics only (ours also in the actor).

Compilation (and VMAS's first allocations) happen in --warmup cycles per contender before the
rounds (one epoch for the epoch). The rounds interleave the contenders (mfsjax E=1, mfsjax
loop E=1, VMAS+sbx E=1, mfsjax E=64, ...) so that other load on the machine hurts them alike;
cycles/s is the number of measured cycles over their summed seconds, ratio = mfsjax /
VMAS+sbx (loop_ratio: mfsjax loop / VMAS+sbx). The loops' cycles are also timed in two parts:
the rollout (for VMAS + sbx with its storing, which SB3 does per step) and the rest (for
mfsjax storing, the cycle's metrics and the updates). The load average is recorded before
and after every round. Prints a markdown table and writes JSON (default
benchmarks/results/train_bench_e1_e64.json, named for the E measured).
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.report import case_path, envs_part, git_commit, write_report
from mfsjax.sac import SACConfig
from mfsjax.sim import SimConfig
from mfsjax.tables import markdown_table
from mfsjax.tally import Tally
from mfsjax.train import (
    RunSpec,
    TrainConfig,
    make_trainer,
    raise_if_nonfinite_actions,
    raise_if_nonfinite_epoch,
    raise_if_nonfinite_updates,
    seed_keys,
)

ENV_COUNTS = (1, 64)
TARGET_RATIO = 10.0  # at E = 1
VERSIONS = ("jax", "jaxlib", "flax", "optax", "numpy", "torch", "vmas", "sbx-rl",
            "stable_baselines3", "gymnasium")


def ours_epoch(num_envs: int, sim_cfg: SimConfig, sac_cfg: SACConfig,
               train_cfg: TrainConfig, cycles: int) -> Callable[[dict], None]:
    """mfsjax's trainer at E environments as `train` runs method sac; the returned
    epoch(split) runs one device epoch of `cycles` cycles (acting and updating from the
    first: no warm-up) and blocks. split is left alone: an epoch is one call."""
    train_cfg = train_cfg.replace(method="sac", num_envs=num_envs, cycles=cycles,
                                  eval_every=cycles)
    sac_cfg = sac_cfg.replace(warmup_steps=0)
    trainer = make_trainer(RunSpec(train_cfg, sim_cfg, sac_cfg))
    explorer = trainer.spec.method.explorer(trainer, trainer.spec)
    state = {"carry": trainer.init(seed_keys(train_cfg)), "tally": Tally.zeros(1), "cycle": 0}

    def epoch(split: dict) -> None:
        carry, state["tally"], outputs = explorer.run_epoch(state["carry"], state["tally"])
        raise_if_nonfinite_epoch(jax.device_get(outputs), state["cycle"])
        state["carry"], state["cycle"] = jax.block_until_ready(carry), state["cycle"] + cycles
    epoch.cycles = cycles
    return epoch


def ours_cycle(num_envs: int, sim_cfg: SimConfig, sac_cfg: SACConfig,
               train_cfg: TrainConfig) -> Callable[[dict], None]:
    """mfsjax's trainer at E environments; the returned cycle(split) runs one training cycle
    (adding its rollout and rest seconds to split) and blocks."""
    train_cfg = train_cfg.replace(method="sac", num_envs=num_envs)
    trainer = make_trainer(RunSpec(train_cfg, sim_cfg, sac_cfg))
    state = {"carry": trainer.init(seed_keys(train_cfg)), "cycle": 0}
    acting = jnp.asarray(False)  # the actor's own actions (past the warm-up)

    def cycle(split: dict) -> None:
        started = time.perf_counter()
        carry, chunk = trainer.rollout_cycle(state["carry"], acting)
        raise_if_nonfinite_actions(chunk, state["cycle"])  # a host sync, as in train
        rolled = time.perf_counter()
        jax.block_until_ready(trainer.cycle_metrics(chunk))
        carry = trainer.store_cycle(carry, chunk)
        carry, metrics = trainer.update_k(carry)
        raise_if_nonfinite_updates(metrics, state["cycle"])
        jax.block_until_ready(carry)
        state["carry"], state["cycle"] = carry, state["cycle"] + 1
        split["rollout"] = split.get("rollout", 0.0) + rolled - started
        split["store_update"] = split.get("store_update", 0.0) + time.perf_counter() - rolled
    return cycle


def vmas_sbx_available() -> str | None:
    """None when VMAS, torch and sbx can run, else why not."""
    try:
        import sbx  # noqa: F401
        import stable_baselines3  # noqa: F401
        import torch  # noqa: F401
        import vmas  # noqa: F401
    except ImportError as error:
        return f"{error.name} not installed; pip install -e .[bench] (a CPU torch first)"
    return None


def make_vmas_vec_env(num_envs: int, sim_cfg: SimConfig, max_steps: int, seed: int = 0):
    """VMAS navigation at the simulator's sizes as an SB3 VecEnv of num_envs * n rows (row
    e * n + i is agent i of environment e)."""
    import gymnasium as gym
    import torch
    import vmas
    from stable_baselines3.common.vec_env import VecEnv

    n = sim_cfg.n_vehicles
    env = vmas.make_env("navigation", num_envs=num_envs, device="cpu", continuous_actions=True,
                        seed=seed, max_steps=max_steps, terminated_truncated=True,
                        n_agents=n, n_lidar_rays=sim_cfg.n_laser,
                        lidar_range=sim_cfg.laser_range, agent_radius=sim_cfg.vehicle_radius,
                        world_spawning_x=sim_cfg.arena_half_size,
                        world_spawning_y=sim_cfg.arena_half_size)
    return _vmas_vec_env(env, num_envs, n, VecEnv, gym, torch)


def _vmas_vec_env(env, num_envs: int, n: int, VecEnv, gym, torch):
    """The SB3 VecEnv over a VMAS environment of num_envs environments of n agents."""
    obs_dim = env.observation_space[0].shape[0]
    u_range = float(env.agents[0].u_range)

    class VmasVecEnv(VecEnv):
        render_mode = None

        def __init__(self):
            self.vmas = env
            self._actions = None
            super().__init__(num_envs * n, gym.spaces.Box(-np.inf, np.inf, (obs_dim,),
                                                          np.float32),
                             gym.spaces.Box(-1.0, 1.0, (2,), np.float32))

        @staticmethod
        def _rows(per_agent) -> np.ndarray:  # n tensors (E, ...) -> (E * n, ...)
            stacked = torch.stack(per_agent, dim=1)
            return stacked.reshape((num_envs * n,) + stacked.shape[2:]).numpy()

        def reset(self):
            self._reset_seeds()
            self._reset_options()
            return self._rows(env.reset())

        def step_async(self, actions: np.ndarray) -> None:
            self._actions = actions

        def step_wait(self):
            actions = torch.as_tensor(np.asarray(self._actions, np.float32) * u_range)
            actions = actions.reshape(num_envs, n, -1)
            with torch.no_grad():
                obs, rewards, terminated, truncated, _ = env.step(
                    [actions[:, i] for i in range(n)])
                done_envs = (terminated | truncated).numpy()
                rows = self._rows(obs)
                dones = np.repeat(done_envs, n)
                infos = [{} for _ in range(self.num_envs)]
                if done_envs.any():
                    cut = np.repeat((truncated & ~terminated).numpy(), n)
                    for row in np.flatnonzero(dones):
                        infos[row] = {"terminal_observation": rows[row],
                                      "TimeLimit.truncated": bool(cut[row])}
                    if done_envs.all():
                        fresh = env.reset()
                    else:
                        for index in np.flatnonzero(done_envs):
                            env.reset_at(int(index), return_observations=False)
                        fresh = env.get_from_scenario(get_observations=True, get_rewards=False,
                                                      get_infos=False, get_dones=False)[0]
                    rows = self._rows(fresh)
            return rows, self._rows(rewards).astype(np.float32), dones, infos

        def close(self) -> None:
            pass

        def get_attr(self, attr_name, indices=None):
            return [getattr(self, attr_name)] * len(self._get_indices(indices))

        def set_attr(self, attr_name, value, indices=None) -> None:
            setattr(self, attr_name, value)

        def env_method(self, method_name, *args, indices=None, **kwargs):
            raise NotImplementedError(method_name)

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * len(self._get_indices(indices))

    return VmasVecEnv()


def vmas_sbx_cycle(num_envs: int, sim_cfg: SimConfig, sac_cfg: SACConfig,
                   train_cfg: TrainConfig, threads: int = 1) -> Callable[[dict], None]:
    """sbx's SAC on the VMAS VecEnv; the returned cycle(split) runs one training cycle (the
    body of SB3's learn loop) and blocks."""
    import torch
    from sbx import SAC
    from stable_baselines3.common.utils import TrainFreq, TrainFrequencyUnit

    torch.set_num_threads(threads)
    vec_env = make_vmas_vec_env(num_envs, sim_cfg, sim_cfg.max_steps)
    steps, updates = train_cfg.steps_per_cycle, train_cfg.updates_per_cycle
    model = SAC("MlpPolicy", vec_env, learning_rate=sac_cfg.actor_lr,
                buffer_size=sac_cfg.buffer_size, learning_starts=0,
                batch_size=sac_cfg.batch_size, tau=sac_cfg.tau, gamma=sac_cfg.gamma,
                train_freq=(steps, "step"), gradient_steps=updates,
                ent_coef=f"auto_{sac_cfg.init_temperature}",
                target_entropy=sac_cfg.target_entropy,
                policy_kwargs=dict(net_arch=list(sac_cfg.hidden),
                                   layer_norm=sac_cfg.layer_norm), seed=0, verbose=0)
    _, callback = model._setup_learn(total_timesteps=10**12, callback=None)
    callback.on_training_start(locals(), globals())
    assert model.train_freq == TrainFreq(steps, TrainFrequencyUnit.STEP)

    def cycle(split: dict) -> None:
        started = time.perf_counter()
        model.collect_rollouts(model.env, callback=callback, train_freq=model.train_freq,
                               replay_buffer=model.replay_buffer,
                               action_noise=model.action_noise,
                               learning_starts=model.learning_starts, log_interval=None)
        rolled = time.perf_counter()
        model.train(gradient_steps=model.gradient_steps, batch_size=model.batch_size)
        jax.block_until_ready((model.policy.actor_state, model.policy.qf_state))
        split["rollout"] = split.get("rollout", 0.0) + rolled - started
        split["store_update"] = split.get("store_update", 0.0) + time.perf_counter() - rolled
    cycle.model = model
    return cycle


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def versions() -> dict:
    found = {"python": platform.python_version()}
    for name in VERSIONS:
        try:
            found[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            found[name] = None
    return found


def measure(env_counts, rounds: int, cycles: int, warmup: int, threads: int = 1,
            sim_cfg: SimConfig | None = None, train_cfg: TrainConfig | None = None,
            vmas: bool = True, quiet: bool = False) -> tuple[list[dict], list[dict]]:
    """-> (one case per E, one record per round with its load averages)."""
    sim_cfg = sim_cfg or SimConfig()
    train_cfg = train_cfg or TrainConfig()
    sac_cfg = SACConfig()
    contenders = {}  # (E, name) -> run(split), running run.cycles cycles (1 if unset)
    for num_envs in env_counts:
        contenders[num_envs, "mfsjax"] = ours_epoch(num_envs, sim_cfg, sac_cfg, train_cfg,
                                                    cycles)
        contenders[num_envs, "mfsjax_loop"] = ours_cycle(num_envs, sim_cfg, sac_cfg, train_cfg)
        if vmas:
            contenders[num_envs, "vmas_sbx"] = vmas_sbx_cycle(num_envs, sim_cfg, sac_cfg,
                                                              train_cfg, threads)
    compile_s = {}
    calls = lambda run, count: max(1, count // getattr(run, "cycles", 1))
    for key, run in contenders.items():
        started = time.perf_counter()
        for _ in range(calls(run, warmup)):
            run({})
        compile_s[key] = time.perf_counter() - started
        if not quiet:
            print(f"  warm-up E={key[0]} {key[1]}: {compile_s[key]:.1f} s", flush=True)
    seconds = {key: [] for key in contenders}
    splits = {key: {} for key in contenders}
    round_records = []
    for r in range(rounds):
        load_before = os.getloadavg()
        for key, run in contenders.items():
            per_call = getattr(run, "cycles", 1)
            for _ in range(calls(run, cycles)):
                started = time.perf_counter()
                run(splits[key])
                seconds[key] += [(time.perf_counter() - started) / per_call] * per_call
        round_records.append({"round": r, "load_before": load_before,
                              "load_after": os.getloadavg()})
        if not quiet:
            print(f"  round {r} (load {load_before[0]:.2f}): " + ", ".join(
                f"E={e} {name} {np.mean(seconds[e, name][-cycles:]):.3f} s/cycle"
                for e, name in contenders), flush=True)
    cases = []
    for num_envs in env_counts:
        case = {"num_envs": num_envs, "rows": num_envs * sim_cfg.n_vehicles}
        for name in ("mfsjax", "mfsjax_loop", "vmas_sbx"):
            times = seconds.get((num_envs, name))
            if times is None:
                case.update({f"{name}_cycles_per_s": None})
                continue
            total = float(np.sum(times))
            case.update({
                f"{name}_cycles_per_s": len(times) / total,
                f"{name}_median_cycle_s": float(np.median(times)),
                f"{name}_round_cycles_per_s": [
                    cycles / float(np.sum(times[i * cycles:(i + 1) * cycles]))
                    for i in range(rounds)],
                **{f"{name}_{part}_s_per_cycle": splits[num_envs, name][part] / len(times)
                   if splits[num_envs, name] else None for part in ("rollout", "store_update")},
                f"{name}_warmup_s": compile_s[num_envs, name],
                f"{name}_cycles_s": times})
        theirs = case["vmas_sbx_cycles_per_s"]
        case["ratio"] = case["mfsjax_cycles_per_s"] / theirs if theirs else None
        case["loop_ratio"] = case["mfsjax_loop_cycles_per_s"] / theirs if theirs else None
        case["round_ratios"] = [a / b for a, b in zip(
            case["mfsjax_round_cycles_per_s"], case.get("vmas_sbx_round_cycles_per_s", []))]
        cases.append(case)
    return cases, round_records


def table(cases: list[dict], load: float) -> str:
    """One line per E; rollout / update: seconds per cycle in the rollout (with storing, for
    VMAS + sbx) and in the rest (storing, metrics and the 20 updates, for mfsjax's loop)."""
    fmt = lambda v, spec: "-" if v is None else format(v, spec)
    split = lambda c, name: "-" if c.get(f"{name}_rollout_s_per_cycle") is None else (
        f"{c[f'{name}_rollout_s_per_cycle']:.3f} / {c[f'{name}_store_update_s_per_cycle']:.3f}")
    lines = [[str(c["num_envs"]), str(c["rows"]), fmt(c["mfsjax_cycles_per_s"], ".2f"),
              fmt(c["mfsjax_loop_cycles_per_s"], ".2f"), fmt(c["vmas_sbx_cycles_per_s"], ".3f"),
              fmt(c["ratio"], ".1f"), fmt(c["loop_ratio"], ".1f"),
              " - ".join(format(r, ".1f") for r in c["round_ratios"]) or "-",
              split(c, "mfsjax_loop"), split(c, "vmas_sbx"), f"{load:.1f}"] for c in cases]
    return markdown_table(["E", "rows", "mfsjax cycles/s", "mfsjax loop cycles/s",
                           "VMAS+sbx cycles/s", "ratio", "loop ratio", "per-round ratios",
                           "mfsjax loop rollout / update s", "VMAS+sbx rollout / update s",
                           "load avg"], lines)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, nargs="+", default=list(ENV_COUNTS))
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--cycles", type=int, default=3, help="per contender, case and round")
    parser.add_argument("--warmup", type=int, default=2, help="cycles before the rounds")
    parser.add_argument("--vmas-threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--quick", action="store_true", help="1 round of 2 cycles")
    parser.add_argument("--out", type=Path, default=None,
                        help="default benchmarks/results/train_bench_e1_e64.json (its E)")
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = case_path("train_bench", [
            envs_part(args.envs), "quick" if args.quick else "",
            f"vmas_threads{args.vmas_threads}" if args.vmas_threads != 1 else ""])
    if args.quick:
        args.rounds, args.cycles = 1, 2
    missing = vmas_sbx_available()
    if missing:
        print(f"VMAS + sbx left out: {missing}")
    load_start = os.getloadavg()
    cases, rounds = measure(args.envs, args.rounds, args.cycles, args.warmup,
                            args.vmas_threads, vmas=missing is None)
    load_end = os.getloadavg()
    mean_load = float(np.mean([r["load_before"][0] for r in rounds] + [load_end[0]]))
    print(f"\nWhole training cycles per second (paper preset: 6 vehicles, 128 rays, 100 steps x "
          f"E envs + 20 updates of batch 256; {args.rounds} rounds x {args.cycles} cycles; "
          f"load average {mean_load:.1f} over the rounds, 1-min)")
    print(table(cases, mean_load))
    print(f"target: ratio >= {TARGET_RATIO} at E = 1")
    report = {"meta": {"cpu": cpu_name(), "cpu_count": os.cpu_count(),
                       "platform": platform.platform(), "jax_backend": jax.default_backend(),
                       "load_average_start": load_start, "load_average_end": load_end,
                       "load_average_mean_1min": mean_load, "rounds": rounds,
                       "versions": versions(), "commit": git_commit(),
                       "vmas_threads": args.vmas_threads, "vmas_sbx_missing": missing,
                       "args": {k: str(v) for k, v in vars(args).items()}},
              "target_ratio_at_e1": TARGET_RATIO,
              "steps_per_cycle": TrainConfig().steps_per_cycle,
              "updates_per_cycle": TrainConfig().updates_per_cycle,
              "batch_size": SACConfig().batch_size, "cases": cases}
    write_report(args.out, report)
    return report


if __name__ == "__main__":
    main()
