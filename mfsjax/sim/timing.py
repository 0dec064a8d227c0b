"""Timing the simulator: naive-policy rollouts at each fidelity, median wall times, the paper
preset's episode cost per fidelity (paper Fig. 9) and the cost of one environment step that
the data cost n_HF C_H + n_LF C_L uses. benchmarks/sim_bench.py and the `fidelity_cost`
experiment time with these.
"""

from __future__ import annotations

import functools
import math
import statistics
import time
from collections.abc import Callable, Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mfsjax import sim
from mfsjax.fidelity import PAPER_SECONDS

HF_SUBSTEPS = 10
PAPER_EPISODE_SECONDS = {**PAPER_SECONDS, 32: None}  # paper Fig. 9, the cost model's figures


class Fidelity(NamedTuple):
    n_laser: int
    substeps: int

    @property
    def label(self) -> str:
        return f"{self.n_laser} rays x{self.substeps}" + (" (LF)" if self.is_lf else "")

    @property
    def is_lf(self) -> bool:
        return self.n_laser == 0 and self.substeps == 1


LF = Fidelity(0, 1)


def fidelities(lasers, substeps: int = HF_SUBSTEPS) -> list[Fidelity]:
    """Every laser level at `substeps` (by default HF's), then the LF setting (no rays, one
    sub-step)."""
    return [Fidelity(k, substeps) for k in lasers] + [LF]


def initial_states(cfg: sim.SimConfig, n_envs: int, seed: int = 0) -> sim.SimState:
    """(n_envs, ...) random training scenes, the same at every fidelity (so one compile)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), n_envs)
    return _batched_reset(keys, cfg.replace(n_laser=0, substeps=1))


_batched_reset = jax.jit(jax.vmap(sim.reset, in_axes=(0, None)), static_argnums=1)


def make_naive_rollout(cfg: sim.SimConfig, steps: int) -> Callable[[sim.SimState], tuple]:
    """A jitted rollout of `steps` naive-policy steps from batched states (E, n, ...).

    The observation is carried from step to step, as a policy loop carries it to its next
    action, so it is built in full every step; returns the last observations and the summed
    rewards. (Reducing each observation to a checksum instead lets XLA fuse the laser block's
    gather into the reduction and recompute the rays per slot, which is much slower.)
    """
    def one_env(state):
        def body(carry, _):
            state, _, total = carry
            state, info = sim.step(state, sim.naive_policy(state, cfg), cfg)
            return (state, sim.observe(state, cfg), total + jnp.sum(info.reward)), None
        start = (state, sim.observe(state, cfg), jnp.float32(0))
        (_, obs, total), _ = jax.lax.scan(body, start, None, length=steps)
        return obs, total
    return jax.jit(jax.vmap(one_env))


MIN_SAMPLE_SECONDS = 0.1  # a timing sample repeats a fast call until it lasts this long


def median_seconds(run: Callable[[], object], repeats: int) -> float:
    """Median wall time of one call of run() over `repeats` samples, after a warm-up call.

    Calls much shorter than MIN_SAMPLE_SECONDS are repeated within each sample (as timeit's
    autorange does), so that timer and dispatch jitter do not dominate.
    """
    return interleaved_median_seconds([run], repeats)[0]


def interleaved_median_seconds(runs: Sequence[Callable[[], object]], repeats: int
                               ) -> list[float]:
    """median_seconds of each run, their samples taken in turn so that a shared machine's
    drift in speed slows them alike."""
    for run in runs:
        run()  # the warm-up: under jax it compiles
    first = [_seconds(run, 1) for run in runs]
    calls = [max(1, int(MIN_SAMPLE_SECONDS / max(t, 1e-9))) for t in first]
    times = [[t] if c == 1 else [] for t, c in zip(first, calls)]
    for _ in range(repeats):
        for run, c, samples in zip(runs, calls, times):
            if len(samples) < repeats:
                samples.append(_seconds(run, c))
    return [statistics.median(samples) for samples in times]


def _seconds(run: Callable[[], object], calls: int) -> float:
    start = time.perf_counter()
    for _ in range(calls):
        run()
    return (time.perf_counter() - start) / calls


def numpy_episode(state: sim.SimState, cfg: sim.SimConfig, steps: int) -> float:
    """One environment for `steps` steps of the NumPy twin; its summed reward and observation."""
    total = 0.0
    for _ in range(steps):
        state, info = sim.np_step(state, sim.np_naive_policy(state, cfg), cfg)
        total += float(np.sum(info.reward)) + float(np.sum(sim.np_observe(state, cfg)))
    return total


def unbatch(states: sim.SimState, keep_axis: bool = False) -> list[sim.SimState]:
    """The environments of a batched state one by one (each (1, n, ...) with keep_axis)."""
    index = (lambda i: slice(i, i + 1)) if keep_axis else (lambda i: i)
    return [jax.tree.map(lambda x, i=i: x[index(i)], states)
            for i in range(states.active.shape[0])]


def episode_costs(lasers, episodes: int, repeats: int, numpy_episodes: int | None,
                  base: sim.SimConfig = sim.SimConfig()) -> list[dict]:
    """Seconds for `episodes` naive episodes of `base` (default the paper preset; its scene,
    vehicles and range) at E=1 (paper Fig. 9: 6.11 s at 128 rays), per fidelity of
    `fidelities(lasers)`: JAX's median of
    `repeats`, the fidelities' samples taken in turn (`interleaved_median_seconds`), and the
    NumPy twin's loop over numpy_episodes of them scaled to `episodes` (None: not timed).
    Episodes start from prepared scenes: resets are not timed."""
    levels = [base.replace(n_laser=f.n_laser, substeps=f.substeps) for f in fidelities(lasers)]
    starts = initial_states(base, episodes, seed=2)
    scenes = unbatch(starts, keep_axis=True)
    passes = [functools.partial(_episodes, make_naive_rollout(cfg, cfg.max_steps), scenes)
              for cfg in levels]
    seconds = interleaved_median_seconds(passes, repeats)
    out = []
    for fidelity, cfg, jax_s in zip(fidelities(lasers), levels, seconds):
        numpy_s, timed = None, None
        if numpy_episodes is not None:
            timed = min(episodes, numpy_episodes)
            host = unbatch(sim.to_numpy(starts))[:timed]
            start = time.perf_counter()
            for state in host:
                numpy_episode(state, cfg, cfg.max_steps)
            numpy_s = (time.perf_counter() - start) * episodes / timed
        out.append({"n_laser": fidelity.n_laser, "substeps": fidelity.substeps,
                    "n_vehicles": cfg.n_vehicles, "episode_steps": cfg.max_steps,
                    "episodes": episodes, "jax_seconds": jax_s, "numpy_seconds": numpy_s,
                    "numpy_episodes_timed": timed,
                    "paper_seconds": None if fidelity.is_lf else PAPER_EPISODE_SECONDS.get(
                        fidelity.n_laser)})
    return out


def _episodes(rollout: Callable, scenes: list) -> None:
    for scene in scenes:
        jax.block_until_ready(rollout(scene))


def us_per_step(cfg: sim.SimConfig, steps: int = 100, repeats: int = 5) -> float:
    """Wall time per step of one environment under the naive policy (warm, best of repeats)."""
    @jax.jit
    def episode(state):
        def body(state, _):
            state, _ = sim.step(state, sim.naive_policy(state, cfg), cfg)
            return state, sim.observe(state, cfg)
        return jax.lax.scan(body, state, None, length=steps)[1]
    state = sim.reset(jax.random.PRNGKey(0), cfg)
    jax.block_until_ready(episode(state))
    best = math.inf
    for _ in range(repeats):
        started = time.perf_counter()
        jax.block_until_ready(episode(state))
        best = min(best, time.perf_counter() - started)
    return 1e6 * best / steps
