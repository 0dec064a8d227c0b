"""The host side of the MFS rollout: a cycle's chunks run until every environment has finished
its episode (`run_cycle`), the paused environments' puzzles fetched (`fetch_paused`), solved by
the `Solver`'s DFS on LF (or handed to the expert) and answered (`decide`)."""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np

from mfsjax import sim
from mfsjax.mfs.config import MFSConfig
from mfsjax.mfs.device import MFS
from mfsjax.mfs.state import Decisions, rows_bucket
from mfsjax.puzzle import PuzzleFlags, extract_puzzles, solve_many
from mfsjax.rollout import TrainCarry
from mfsjax.tally import Tally


def _solve_batch(task):
    puzzles, lf_cfg, search = task
    return solve_many(puzzles, lf_cfg, **dataclasses.asdict(search))


class Solver:
    """Solves a chunk's puzzles as one lockstep batch (`solve_many`): in this process, or
    split over a process pool when the chunk has at least parallel_min of them."""

    def __init__(self, sim_cfg: sim.SimConfig, mfs_cfg: MFSConfig):
        self.lf = sim_cfg.lf()
        self.search = mfs_cfg.search
        self.frozen = mfs_cfg.lf_neighbours == "frozen"
        spare = (os.cpu_count() or 1) - mfs_cfg.overlap_search  # the overlapped rollout keeps one
        self.workers = spare if mfs_cfg.workers < 0 else mfs_cfg.workers
        self.parallel_min = mfs_cfg.parallel_min
        self._pool = None

    def solve(self, puzzles) -> list:
        tasks = [(p.pose, p.target, p.others if self.frozen else None, p.walls)
                 for p in puzzles]
        if self.workers < 2 or len(tasks) < self.parallel_min:
            return _solve_batch((tasks, self.lf, self.search))
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self.workers,
                                             mp_context=multiprocessing.get_context("spawn"))
        size = math.ceil(len(tasks) / self.workers)
        parts = [(tasks[i:i + size], self.lf, self.search) for i in range(0, len(tasks), size)]
        return [plan for plans in self._pool.map(_solve_batch, parts) for plan in plans]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None


def decide(mfs: MFS, solver: Solver | None, index: np.ndarray, puzzle: PuzzleFlags,
           expert_horizon: int) -> tuple[Decisions, dict, dict]:
    """Host side: the puzzles of the paused environments `index` (S, D) (padding: E), solved
    (mfs) or handed to the expert, as Decisions (S, D, ...), the chunk's counts per seed and
    what its last search did per seed ("searched", "lf_steps")."""
    seeds = index.shape[0]
    decided = index < mfs.num_envs
    decisions = no_decisions(mfs, index, puzzle.component.shape[-1])
    rewind, action, length = decisions.rewind, decisions.plan_action, decisions.plan_length
    found, solved, lf, last_lf = (np.zeros(seeds, np.int64) for _ in range(4))
    puzzles = [(s, p) for s in range(seeds) for p in extract_puzzles(
        jax.tree.map(lambda x: x[s], puzzle)._replace(found=decided[s]))]  # p.env: a row
    for s, _ in puzzles:
        found[s] += 1
    if mfs.expert:
        for s, p in puzzles:
            rewind[s, p.env] = True
            length[s, p.env, list(p.dep)] = expert_horizon
    else:
        for (s, p), plan in zip(puzzles, solver.solve([p for _, p in puzzles])):
            lf[s] += plan.lf_steps
            last_lf[s] = plan.lf_steps
            if plan.success:
                solved[s] += 1
                rewind[s, p.env] = True
                steps = plan.actions[:mfs.horizon]
                action[s, p.env, :len(steps)][:, list(p.dep)] = steps
                length[s, p.env, list(p.dep)] = len(steps)
    # a rewind resets all of the environment's plans: its failed components keep none
    length[~rewind] = 0
    retries = decided & ~rewind if mfs.mfs_cfg.failed_search == "retry" else np.zeros_like(
        decided)
    counts = {"puzzles_found": found, "puzzles_solved": solved, "lf_samples": lf,
              "rewinds": rewind.sum(axis=1), "retries": retries.sum(axis=1)}
    last = {"searched": found > 0, "lf_steps": last_lf}
    return decisions, counts, last


def no_decisions(mfs: MFS, index: np.ndarray, n: int) -> Decisions:
    """Decisions (S, D, ...) for the environments `index` (S, D) of n vehicles that rewind
    nothing and install no plan (host arrays, for `decide` to fill)."""
    seeds, rows = index.shape
    return Decisions(index=index, rewind=np.zeros((seeds, rows), bool),
                     plan_action=np.zeros((seeds, rows, mfs.horizon, n, 2), np.float32),
                     plan_length=np.zeros((seeds, rows, n), np.int32))


def compile_transfers(mfs: MFS, carry: TrainCarry) -> TrainCarry:
    """Compile `paused_puzzles` and `resolve` for every `rows_bucket` size with padding rows
    only, which change nothing, so that no later cycle stops to compile them (a benchmark's
    steady state from its first cycle). -> the carry (resolve donates it)."""
    seeds, n = carry.key.shape[0], carry.env_state.sim.active.shape[-1]
    for rows in sorted({rows_bucket(count, mfs.num_envs) for count in range(1, mfs.num_envs + 1)}):
        index = np.full((seeds, rows), mfs.num_envs, np.int32)
        jax.block_until_ready(mfs.paused_puzzles(carry, index))
        carry = mfs.resolve(carry, no_decisions(mfs, index, n))
    return carry


def fetch_paused(mfs: MFS, carry: TrainCarry, paused: np.ndarray):
    """The rows of the environments `paused` (S, E) -> their index (S, D) (padding: E) and
    their puzzles (S, D, ...) on the host; D is `rows_bucket` of the most paused in a seed."""
    rows = rows_bucket(int(paused.sum(axis=1).max()), mfs.num_envs)
    index = np.full((paused.shape[0], rows), mfs.num_envs, np.int32)
    for s, envs in enumerate(paused):
        where = np.flatnonzero(envs)
        index[s, :len(where)] = where
    return index, jax.device_get(mfs.paused_puzzles(carry, index))


def run_cycle(mfs: MFS, solver: Solver | None, carry: TrainCarry, cycle: int, uniform,
              expert_params, tally: Tally, timings: Counter | None = None,
              store: bool = False):
    """Cycle `cycle` (counted from carry.explore's init): chunks until every environment has
    finished that episode, the host deciding each chunk's puzzles. -> carry, Trajectory
    (S, T, E, ...), tally. With store, the cycle's transitions are stored as it ends
    (`MFS.finish_stored`, `Explorer.stores`).

    With overlap_search the puzzles of a chunk are decided while the next chunk runs on the
    device (its paused environments wait that chunk out), else before it starts.
    timings, when given, accumulates seconds spent waiting for chunks ("rollout"), deciding
    ("search") and dispatching rewinds ("resolve"), and counts "chunks" and lockstep "steps"
    (of the first seed).
    """
    cycle_arg = jnp.int32(cycle)
    timings = Counter() if timings is None else timings
    pending = None  # (index (S, D) of paused environments, their puzzles) not decided yet
    last_lf = np.zeros(carry.key.shape[0], np.int64)  # the cycle's last search, per seed
    while True:
        carry, report = mfs.chunk(carry, cycle_arg, uniform, expert_params)
        decided = np.zeros(1, bool)
        if pending is not None:  # the chunk is running meanwhile
            carry, tally = _decide_and_resolve(mfs, solver, carry, pending, tally, last_lf,
                                               timings)
            decided, pending = pending_mask(mfs, pending[0]), None
        started = time.perf_counter()
        paused, complete, steps = jax.device_get(report)
        timings["rollout"] += time.perf_counter() - started
        timings["chunks"] += 1
        timings["steps"] += int(steps[0])
        new = paused & ~decided  # the chunk ended before the rewinds just queued
        if new.any():
            pending = fetch_paused(mfs, carry, new)
            if not mfs.mfs_cfg.overlap_search or complete.all():
                carry, tally = _decide_and_resolve(mfs, solver, carry, pending, tally,
                                                   last_lf, timings)
                pending = None
        if complete.all():
            break
    carry, trajectory, counts = (mfs.finish_stored if store else mfs.finish)(carry, cycle_arg)
    hf, planned, gated_out = jax.device_get(counts)
    return carry, trajectory, tally.add(hf_samples=hf, plan_transitions=planned,
                                        puzzles_gated_out=gated_out,
                                        lf_samples_as_authors=last_lf)


def pending_mask(mfs: MFS, index: np.ndarray) -> np.ndarray:
    """(S, E) bool: the environments of `fetch_paused`'s index (S, D)."""
    mask = np.zeros((index.shape[0], mfs.num_envs + 1), bool)
    mask[np.arange(index.shape[0])[:, None], index] = True
    return mask[:, :-1]


def _decide_and_resolve(mfs: MFS, solver: Solver | None, carry: TrainCarry, pending,
                        tally: Tally, last_lf: np.ndarray, timings: Counter):
    """Decide the pending puzzles (`fetch_paused`'s index (S, D) and PuzzleFlags) and dispatch
    the rewinds -> carry, tally; last_lf (S,) takes each seed's last search's LF steps."""
    started = time.perf_counter()
    decisions, counts, last = decide(mfs, solver, *pending, mfs.mfs_cfg.expert_horizon)
    last_lf[last["searched"]] = last["lf_steps"][last["searched"]]
    timings["search"] += time.perf_counter() - started
    started = time.perf_counter()
    carry = mfs.resolve(carry, decisions)
    timings["resolve"] += time.perf_counter() - started
    return carry, tally.add(**counts)
