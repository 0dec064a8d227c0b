"""MFS-MARL's exploration (paper Algorithm 1): HF rollouts under the mixed policy,
puzzles detected, environments rewound to t_start, puzzles solved by the DFS on LF on the host,
plans installed, rollouts continued; and the `expert` method, where a saved trained policy
replaces the DFS for the dep vehicles.

The device rolls out in chunks of at most `MFSConfig.chunk_length` HF steps (one compiled
`lax.while_loop` stepping E environments of every seed). An environment whose crash starts a
search pauses there; between chunks the host fetches the pause flags (and, only when some are
set, the paused environments' puzzles), solves the puzzles (in a process pool when a chunk has
many), and one compiled `resolve` rewinds the environments whose search succeeded and installs
their plans; the others carry on from the crash, which stands. Nothing recompiles between
chunks.

Each environment writes its transitions into an episode buffer at its own episode step t, so a
rewind to t_start re-simulates and overwrites slots t_start.. : Algorithm 1's drop of the
transitions after t_start comes for free (`keep_crash_transitions` stores the dropped ones in
the replay buffer at the rewind instead). A cycle is one episode of every environment
(steps_per_cycle = max_steps) and stores exactly steps_per_cycle transitions per environment
when all have finished it. An environment done early runs ahead into its next episodes (up
to `run_ahead` of them; the buffer holds run_ahead + 1 episodes), so at large E a cycle lasts
about as long as the average environment needs rather than the slowest. The first scenes of
the run_ahead + 1 episodes an environment may start before the next cycle ends are drawn when
a cycle ends, so no step samples scenes. The rollout's state
(`MFSState`: episode buffers, history, plans) is the TrainCarry's `explore` field, so
checkpoints hold it and a resumed run continues exactly. `mfs_explorer` and `expert_explorer`
are the two methods' `Explorer`s for the training loop.

Counting: every HF step simulated is an HF sample (the ones a rewind discards included: they
cost simulator time too); every LF step a search spends, successful or not, is an LF sample.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import multiprocessing
import os
import time
from collections import Counter
from collections.abc import Callable, Mapping
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from jax.sharding import NamedSharding, PartitionSpec

from mfsjax import sim
from mfsjax.actors import load_expert
from mfsjax.env import EnvState, NavigationEnv
from mfsjax.puzzle import (
    T_H,
    History,
    PlanBuffer,
    PuzzleFlags,
    SearchConfig,
    detect,
    extract_puzzles,
    following,
    init_history,
    init_plans,
    mixed_action,
    record,
    solve_many,
)
from mfsjax.puzzle.mixer import step_plans
from mfsjax.rollout import ExploreParams, Explorer, TrainCarry, Trajectory, carry_jit
from mfsjax.sac import SAC, Transition, buffer_add
from mfsjax.tally import Tally
from mfsjax.validation import ConfigError, checker, is_int

Array = Any
SEARCH_WINDOWS = ("crash", "start")
SEARCH_FADES = ("cycle", "reaches")
FAILED_SEARCH = ("stand", "retry")
LF_NEIGHBOURS = ("absent", "frozen")


_check = checker("MFSConfig")


# the search that solved the most real crash puzzles at t_max 100 (experiment crash_puzzles)
MFS_SEARCH = SearchConfig(drop_undo=True, prune_visited=True)


@dataclass(frozen=True)
class MFSConfig:
    """Settings of the methods `mfs` and `expert` (method `sac` ignores them).

    search: the DFS's settings; by default the paper's t_multi 2, t_max 100 and Figure 5's six
    actions with drop_undo and prune_visited, which solved 98-99% of real crash puzzles
    against 76-80% for the paper's plain search (SearchConfig()); n_actions=3 and drop_undo
    are the authors' code. Its horizon, the longest plan in MDP steps, must be an int here
    (plans have a fixed buffer).
    search_once_per_window: after a rewind for a crash at episode step t, crashes at steps
    <= t of that episode start no search (as the authors' code). Without it an environment
    whose plan crashes again the same way is searched again from the same restored state,
    gets the same plan and can be rewound forever (seen with 3 vehicles, all in the
    puzzle), so a cycle need not end. workers: processes solving
    the puzzles of one chunk when it has at least parallel_min of them (-1: one per CPU, but
    one fewer with overlap_search, whose rollout keeps a CPU busy; 0 or 1, the default: in
    this process, since a batch's vectorised search pays per round, not per puzzle, and
    halving the batch over two processes made it slower).
    search_decay: the search gate of the authors' code; a crash the window allows starts a
    search with probability exp(-search_decay * cycle / cycles), else it stands as an
    ordinary crash (0: every crash is searched). search_fade: what the gate fades over;
    "cycle", training's progress in cycles as above; "reaches", the policy's measured
    progress, p = exp(-search_decay * reached), reached being the share of vehicles that
    reached their target in the stored episodes (a moving average over about 10 cycles),
    so the search stays while the policy still fails to arrive. search_window: which crashes
    a window covers: "crash", those up to the rewound crash's step; "start", those at steps t with
    t - t_h - 1 <= the last search's t_start (-1 at an episode's start), as the authors'
    code. failed_search: "stand", the crash of a failed search stands; "retry", it is dropped,
    every vehicle goes back one step and draws a fresh action, and the crashed vehicles are
    marked: the next crash of a marked vehicle stands. lf_neighbours: "absent", the search
    sees the dep vehicles only; "frozen", the other vehicles too, fixed at their t_start
    positions. open_loop_plans: a dep vehicle follows its plan for the plan's whole length
    (the authors' code) instead of handing back to the policy when it arrives or crashes.
    overlap_search: let the next chunk run while the host searches; it pays where the rollout
    runs on an accelerator, but on a CPU-only machine the search takes the cores the rollout
    needs, so it is off by default (docs/performance.md has the timings).
    expert_path: an actor saved by a previous run (its run directory's actor.msgpack), required
    by method=expert; its dep vehicles then follow the expert's mean action for
    expert_horizon steps after the rewind, or until they arrive or crash (100: the longest
    plan a DFS with the default t_max can return).
    """

    chunk_steps: int = 0  # HF steps between the points where a chunk may end; 0: see chunk_length
    t_h: int = T_H  # back steps: t_start = t - t_h
    keep_crash_transitions: bool = False  # store the transitions a rewind drops
    search_once_per_window: bool = True
    run_ahead: int = 1  # episodes an environment may work ahead of the cycle's (0: it waits)
    search_decay: float = 11.513  # p = 0.1 at 20% of training, 1e-5 at the end
    search_fade: str = "cycle"
    search_window: str = "crash"
    failed_search: str = "stand"
    lf_neighbours: str = "absent"
    open_loop_plans: bool = False
    search: SearchConfig = MFS_SEARCH  # a mapping of its fields is converted
    overlap_search: bool = False  # decide a chunk's puzzles while the next chunk runs
    workers: int = 0
    parallel_min: int = 16
    expert_path: str = ""
    expert_horizon: int = 100

    def __post_init__(self) -> None:
        for name, low in (("chunk_steps", 0), ("t_h", 0), ("run_ahead", 0), ("workers", -1),
                          ("parallel_min", 1), ("expert_horizon", 1)):
            value = getattr(self, name)
            _check(is_int(value) and value >= low, name, value, f"an int >= {low}")
        for name, allowed in (("search_fade", SEARCH_FADES), ("search_window", SEARCH_WINDOWS),
                              ("failed_search", FAILED_SEARCH), ("lf_neighbours", LF_NEIGHBOURS)):
            value = getattr(self, name)
            _check(value in allowed, name, value, f"one of {allowed}")
        _check(isinstance(self.search_decay, (int, float)) and not isinstance(
            self.search_decay, bool) and 0 <= self.search_decay < math.inf, "search_decay",
            self.search_decay, "a finite number >= 0")
        for name in ("keep_crash_transitions", "search_once_per_window", "overlap_search",
                     "open_loop_plans"):
            _check(isinstance(getattr(self, name), bool), name, getattr(self, name),
                     "True or False")
        _check(isinstance(self.expert_path, str), "expert_path", self.expert_path,
                 "a file path (str)")
        if isinstance(self.search, Mapping):  # from Hydra or a checkpoint's record
            try:
                object.__setattr__(self, "search", SearchConfig(**self.search))
            except ConfigError as error:
                raise error.within("MFSConfig.search") from None
        _check(isinstance(self.search, SearchConfig), "search", self.search,
               "a SearchConfig or a mapping of its fields")
        _check(is_int(self.search.horizon), "search.horizon", self.search.horizon,
               "an int >= 1 (a plan's buffer is that long)")

    def chunk_length(self, num_envs: int, max_steps: int) -> int:
        """The steps between the points where a chunk may end: chunk_steps, or by default a
        whole episode for one environment (its pause ends a chunk anyway) and 5 steps for more
        (a paused environment idles until the next such point and, with overlap_search,
        through the next chunk). A chunk ends at such a point only if some environment is
        paused there, so a stretch without searches is one chunk."""
        return self.chunk_steps or (max_steps if num_envs == 1 else 5)

    def plan_horizon(self, max_steps: int) -> int:
        """The longest plan kept: a plan spends t_multi LF steps per t_multi MDP steps, so it
        is at most t_max steps long, and at most the search horizon and the episode."""
        return min(self.search.t_max, self.search.horizon, max_steps)

    def replace(self, **changes) -> MFSConfig:
        return dataclasses.replace(self, **changes)


def check_mfs(method: str, mfs_cfg: MFSConfig, steps_per_cycle: int, max_steps: int,
              buffer_size: int, num_envs: int, n_vehicles: int) -> None:
    """Settings of an mfs or expert run that are valid alone but not together."""
    if not isinstance(mfs_cfg, MFSConfig):
        raise ConfigError("", "mfs_cfg", mfs_cfg, "an MFSConfig")
    rows = (mfs_cfg.t_h + 1) * num_envs * n_vehicles
    if mfs_cfg.keep_crash_transitions and buffer_size < rows:
        raise ConfigError("SACConfig", "buffer_size", buffer_size,
                          f">= the rows one rewind stores at most ((t_h + 1) * num_envs * "
                          f"n_vehicles = {rows})", context=" with keep_crash_transitions")
    if steps_per_cycle != max_steps:
        raise ConfigError("TrainConfig", "steps_per_cycle", steps_per_cycle,
                          f"sim.max_steps ({max_steps}), a cycle is one episode of each "
                          f"environment", context=f" for method={method!r}")
    if method == "expert" and not Path(mfs_cfg.expert_path).is_file():
        raise ConfigError("MFSConfig", "expert_path", mfs_cfg.expert_path,
                          "the path of an actor saved by a previous run (its run directory's "
                          "actor.msgpack), which method='expert' needs")


@struct.dataclass
class Episodes:
    """K = run_ahead + 1 episodes of each environment: episode k writes row k % K, its step t
    at slot t."""

    obs: Array  # (K, T + 1, E, n, obs_dim) the observation on arriving at step t
    action: Array  # (K, T, E, n, 2)
    reward: Array  # (K, T, E, n)
    shaping: Array  # (K, T, E, n) the progress part of the reward
    crashed: Array  # (K, T, E, n) bool
    arrived: Array  # (K, T, E, n) bool
    from_plan: Array  # (K, T, E, n) bool: the action was the expert's (plan or policy)
    sim: sim.SimState  # (K, T, E, n, ...) the state step t started from


@struct.dataclass
class MFSState:
    """What the MFS rollout of one seed carries between chunks and cycles (the TrainCarry's
    `explore`)."""

    episodes: Episodes
    history: History  # (E, T_H + 1, ...) the last T_H + 1 states of each environment
    plans: PlanBuffer  # (E, H, n, 2) each environment's plans
    episode: Array  # (E,) int32 episodes finished since the run began: the one it works on
    history_valid_from: Array  # (E,) int32 the last rewind's t_start: earlier history slots
    #   hold the abandoned branch
    window_end: Array  # (E,) int32 crashes at steps <= this start no search (-1: none)
    marked: Array  # (E, n) bool: a failed search's vehicles, whose next crash stands (retry)
    paused: Array  # (E,) bool waiting for the host on a puzzle
    puzzle: PuzzleFlags  # (E, ...) the crash each paused environment waits on
    plans_before: tuple  # ((E, n) step, (E, n) active) of the plans before the paused step
    hf_steps: Array  # () int32 HF steps simulated since the last finish, rewound ones included
    gated_out: Array  # () int32 crash components the gate let stand since the last finish
    scenes: tuple  # ((K, E, ...) EnvState, (K, E, n, o) obs) the first scene of each
    #   environment's episodes e with e % K = k, drawn ahead once a cycle
    reached: Array  # () float32 moving average of the share of vehicles that reached their
    #   target in a stored episode (search_fade="reaches")
    finite: Array  # () bool every action so far was finite


def explore_sharding(state: MFSState, mesh) -> MFSState:
    """The MFSState's (S, ...) shardings on a (seed, env) mesh: each environment's rows with its
    environment (the env axis of the episode buffers is their fourth, of the scenes their
    third), the counters by seed."""
    on = lambda *axes: NamedSharding(mesh, PartitionSpec("seed", *axes))
    by_env = {field.name: jax.tree.map(lambda _: on("env"), getattr(state, field.name))
              for field in dataclasses.fields(state)}
    return state.replace(**{
        **by_env, "episodes": jax.tree.map(lambda _: on(None, None, "env"), state.episodes),
        "scenes": jax.tree.map(lambda _: on(None, "env"), state.scenes),
        "hf_steps": on(), "gated_out": on(), "reached": on(), "finite": on()})


class Decisions(NamedTuple):
    """The host's answer for the paused environments of one seed, one row per decided
    environment (K rows, a power of two; padding rows have index E and are dropped)."""

    index: Array  # (K,) int32: the decided environments
    rewind: Array  # (K,) bool: go back to the puzzle's t_start and follow the new plans
    plan_action: Array  # (K, H, n, 2) the plans' actions (mfs; unused by expert)
    plan_length: Array  # (K, n) int32 steps of each vehicle's plan, 0 for no plan


def rows_bucket(count: int, num_envs: int) -> int:
    """The rows a transfer of `count` environments' data pads to: the next power of two (at
    most E), so the transfers compile for at most log2(E) + 1 sizes."""
    return min(num_envs, 1 << max(0, count - 1).bit_length())


class Report(NamedTuple):
    paused: Array  # (E,) bool
    complete: Array  # () bool: every environment finished the cycle's episode
    steps: Array  # () int32 steps the chunk took (in lockstep over the environments)


def _pick(mask, new, old):
    """Per environment: new where mask (E,) else old, leaf by leaf (env axis first)."""
    return jax.tree.map(
        lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b), new, old)


REACHED_AVERAGE = 0.9  # the weight of the past in MFSState.reached, per cycle


def search_probability(search_decay: float, progress):
    """The search gate's probability at a training progress in [0, 1] (a share of the cycles,
    or of vehicles reaching their targets): exp(-search_decay * progress)."""
    return jnp.exp(-search_decay * jnp.asarray(progress, jnp.float32))


def search_gate(key, probability, num_envs: int):
    """(E,) bool: which environments may start a search this step (a uniform draw each)."""
    return jax.random.uniform(key, (num_envs,)) < probability


class RolloutSpec(NamedTuple):
    """What the per-seed MFS rollout functions share, fixed for one configuration.

    policy(params, obs, env_state, key) -> action is the trained policy's exploration;
    expert_act(expert_params, obs) -> action makes it the expert method (None: plans from the
    search). traces counts how often each function is traced (a recompile guard). cycles: the
    run's training cycles, which the search gate fades over.
    """

    env: NavigationEnv
    policy: Callable
    mfs_cfg: MFSConfig
    num_envs: int  # E
    expert_act: Callable | None
    traces: Counter
    cycles: int

    @property
    def max_steps(self) -> int:  # T: a cycle is one episode
        return self.env.cfg.max_steps

    @property
    def rows(self) -> int:  # K: episodes each environment's buffer holds
        return self.mfs_cfg.run_ahead + 1

    @property
    def window_by_start(self) -> bool:
        return self.mfs_cfg.search_once_per_window and self.mfs_cfg.search_window == "start"

    @property
    def window_open(self) -> int:  # window_end at an episode's start
        return self.mfs_cfg.t_h if self.window_by_start else -1


class SeedRollout(NamedTuple):
    """The MFS rollout of one seed. Its loop carries (steps, env_state, obs, key, state);
    last_episode = cycle + run_ahead is the furthest episode an environment may work on."""

    init: Callable  # carry -> MFSState
    can_step: Callable  # loop, cycle, last_episode -> () bool
    step: Callable  # loop, ExploreParams, cycle, last_episode, expert_params -> loop
    report: Callable  # loop, cycle, last_episode -> Report
    resolve: Callable  # carry, Decisions -> carry
    paused_puzzles: Callable  # carry, (K,) env index -> PuzzleFlags (K, ...)
    finish: Callable  # carry, cycle -> carry, Trajectory, counts


def make_seed_rollout(env: NavigationEnv, policy: Callable, mfs_cfg: MFSConfig, num_envs: int,
                      expert_act: Callable | None = None, traces: Counter | None = None,
                      cycles: int = 1) -> SeedRollout:
    """The per-seed device functions of the MFS rollout (the arguments: `RolloutSpec`)."""
    spec = RolloutSpec(env, policy, mfs_cfg, num_envs, expert_act,
                       Counter() if traces is None else traces, cycles)
    bind = lambda fn: functools.partial(fn, spec)
    return SeedRollout(init=bind(init_state), can_step=bind(can_step),
                       step=bind(step), report=bind(report), resolve=bind(resolve),
                       paused_puzzles=bind(paused_puzzles), finish=bind(finish))


def init_state(spec: RolloutSpec, carry: TrainCarry) -> MFSState:
    """The state for carry's environments, in episode 0 (an environment at the time limit
    counts as in episode -1, so that its first step resets it into episode 0)."""
    spec.traces["init"] += 1
    T, E, K, n = spec.max_steps, spec.num_envs, spec.rows, spec.env.cfg.n_vehicles
    env_state, obs = carry.env_state, carry.obs
    zeros = lambda *shape, dtype=jnp.float32: jnp.zeros((K,) + shape, dtype)
    episodes = Episodes(
        obs=zeros(T + 1, *obs.shape).at[0, 0].set(obs), action=zeros(T, E, n, 2),
        reward=zeros(T, E, n), shaping=zeros(T, E, n), crashed=zeros(T, E, n, dtype=bool),
        arrived=zeros(T, E, n, dtype=bool), from_plan=zeros(T, E, n, dtype=bool),
        sim=jax.tree.map(lambda x: jnp.zeros((K, T) + x.shape, x.dtype), env_state.sim))
    none = jnp.full((E,), -1, jnp.int32)
    no_plan_step = jnp.zeros((E, n), jnp.int32), jnp.zeros((E, n), bool)
    puzzle = PuzzleFlags(found=jnp.zeros(E, bool), component=jnp.full((E, n), -1, jnp.int32),
                         t_start=none, t=none, pose=jnp.zeros((E, n, 3)),
                         target=jnp.zeros((E, n, 2)))
    return MFSState(
        episodes=episodes, history=init_history(env_state.sim, spec.mfs_cfg.t_h),
        plans=init_plans(n, spec.mfs_cfg.plan_horizon(T), (E,)),
        episode=jnp.where(env_state.t >= T, -1, 0).astype(jnp.int32),
        history_valid_from=jnp.zeros(E, jnp.int32),
        window_end=jnp.full((E,), spec.window_open, jnp.int32),
        marked=jnp.zeros((E, n), bool), paused=jnp.zeros(E, bool), puzzle=puzzle,
        plans_before=no_plan_step, hf_steps=jnp.int32(0), gated_out=jnp.int32(0),
        scenes=_draw_scenes(spec, jax.random.fold_in(carry.key, 1)), reached=jnp.float32(0),
        finite=jnp.bool_(True))


def _draw_scenes(spec: RolloutSpec, key) -> tuple:
    """K random first scenes for each of the E environments: (EnvState, obs) (K, E, ...)."""
    keys = jax.random.split(key, (spec.rows, spec.num_envs))
    obs, env_state = jax.vmap(jax.vmap(spec.env.reset))(keys)
    return env_state, obs


def _status(spec: RolloutSpec, state: MFSState, env_state: EnvState, cycle, last_episode):
    """(E,) bool each: may start its next episode, is running one, has finished the cycle's."""
    at_end = env_state.t >= spec.max_steps
    may_start = at_end & ~state.paused & (state.episode + 1 <= last_episode)
    running = ~at_end & ~state.paused & (state.episode <= last_episode)
    done = (state.episode > cycle) | ((state.episode == cycle) & at_end & ~state.paused)
    return may_start, running, done


def can_step(spec: RolloutSpec, loop, cycle, last_episode):
    """() bool: the seed can go on: its cycle is not complete and some environment can step
    (where a chunk ends is `_run_chunk`'s rule)."""
    _, env_state, _, _, state = loop
    may_start, running, done = _status(spec, state, env_state, cycle, last_episode)
    return ~jnp.all(done) & jnp.any(may_start | running)


def step(spec: RolloutSpec, loop, params, cycle, last_episode, expert_params):
    """One HF step of every environment that may take one (the others stay frozen); a
    no-op once can_step is False, so that seeds stepped together stop on their own."""
    proceed = can_step(spec, loop, cycle, last_episode)
    count, env_state, obs, old_key, state = loop
    key, k_act, k_step = jax.random.split(old_key, 3)
    may_start = _status(spec, state, env_state, cycle, last_episode)[0] & proceed
    env_state, obs, state = _start_episodes(spec, state, env_state, obs, may_start)
    running = (~state.paused & (env_state.t < spec.max_steps) & (state.episode <= last_episode)
               & proceed)
    t = env_state.t
    action, from_plan, history, (next_obs, next_state, reward, info) = _act(
        spec, state, env_state, obs, params, expert_params, k_act, k_step, running)
    found = _detect_searches(spec, state, history, info, t, running, k_step, cycle)
    episodes = _write_episode(spec, state.episodes, state.episode % spec.rows, t, running,
                              next_obs, action, reward, info, from_plan, env_state.sim)
    state = _pause_and_count(spec, state, episodes, history, found, running, action, info)
    return (count + proceed, _pick(running, next_state, env_state),
            _pick(running, next_obs, obs), jnp.where(proceed, key, old_key), state)


def _start_episodes(spec: RolloutSpec, state: MFSState, env_state: EnvState, obs, may_start):
    """Put the environments `may_start` (E,) into their next episode, on its scene drawn
    ahead: its first observation in the episode buffer, no plans, a fresh history, window
    and marks. (Drawing scenes here would sample all E every step some episode starts.)"""
    T, E = spec.max_steps, spec.num_envs
    envs = jnp.arange(E)
    slot = (state.episode + 1) % spec.rows
    scene_state, scene_obs = jax.tree.map(lambda x: x[slot, envs], state.scenes)
    env_state = _pick(may_start, scene_state, env_state)
    obs = _pick(may_start, scene_obs, obs)
    episode = state.episode + may_start
    ep = state.episodes
    ep = ep.replace(obs=ep.obs.at[episode % spec.rows, jnp.where(may_start, 0, T + 1),
                                  envs].set(obs, mode="drop"))
    state = state.replace(
        episodes=ep, episode=episode,
        plans=state.plans.replace(active=state.plans.active & ~may_start[:, None]),
        history_valid_from=jnp.where(may_start, 0, state.history_valid_from),
        window_end=jnp.where(may_start, spec.window_open, state.window_end),
        marked=state.marked & ~may_start[:, None])
    return env_state, obs, state


def _act(spec: RolloutSpec, state: MFSState, env_state: EnvState, obs, params, expert_params,
         k_act, k_step, running):
    """The mixed action (plans, or the expert, over the policy) and the HF step it takes ->
    action, from_plan, the history with this step's state, env.step's outputs."""
    if spec.expert_act is None:
        action, from_plan = mixed_action(state.plans, spec.policy(params, obs, env_state, k_act))
    else:
        policy_action = spec.policy(params, obs, env_state, k_act)
        from_plan = following(state.plans)
        action = jnp.where(from_plan[..., None], spec.expert_act(expert_params, obs),
                           policy_action)
    history = _pick(running, record(state.history, env_state.sim, env_state.t == 0),
                    state.history)
    next_obs, next_state, reward, _, _, info = spec.env.step_many(
        jax.random.split(k_step, spec.num_envs), env_state, action)
    return action, from_plan, history, (next_obs, next_state, reward, info)


class _Found(NamedTuple):
    flags: PuzzleFlags  # (E, ...) the step's crash components
    crashed: Array  # (E, n) bool: crashes of the running environments
    candidate: Array  # (E,) bool: a crash the window and the marks let start a search
    search: Array  # (E,) bool: the candidates the search gate lets through: they pause


def _detect_searches(spec: RolloutSpec, state: MFSState, history: History, info, t, running,
                     k_step, cycle) -> _Found:
    """The step's puzzles, and which of them start a search."""
    cfg = spec.mfs_cfg
    flags = detect(history, info["crashed"], info["pose"], spec.env.cfg,
                   state.history_valid_from)
    crashed = info["crashed"] & running[:, None]
    candidate = flags.found & (t > state.window_end) & ~jnp.any(crashed & state.marked, axis=-1)
    candidate = candidate & running
    search = candidate
    if cfg.search_decay > 0:
        progress = (state.reached if cfg.search_fade == "reaches"
                    else jnp.asarray(cycle, jnp.float32) / spec.cycles)
        search = candidate & search_gate(jax.random.fold_in(k_step, 1),
                                         search_probability(cfg.search_decay, progress),
                                         spec.num_envs)
    return _Found(flags, crashed, candidate, search)


def _write_episode(spec: RolloutSpec, ep: Episodes, row, t, running, next_obs, action, reward,
                   info, from_plan, sim_state) -> Episodes:
    """The running environments' step t written into episode row `row` (E,) of the buffer."""
    T, envs = spec.max_steps, jnp.arange(spec.num_envs)
    slot = jnp.where(running, t, T)  # T and T + 1 are out of range: dropped
    put = lambda buffer, value: buffer.at[row, slot, envs].set(value, mode="drop")
    return ep.replace(
        obs=ep.obs.at[row, jnp.where(running, t + 1, T + 1), envs].set(next_obs, mode="drop"),
        action=put(ep.action, action), reward=put(ep.reward, reward),
        shaping=put(ep.shaping, info["shaping"]), crashed=put(ep.crashed, info["crashed"]),
        arrived=put(ep.arrived, info["arrived"]), from_plan=put(ep.from_plan, from_plan),
        sim=jax.tree.map(put, ep.sim, sim_state))


def _pause_and_count(spec: RolloutSpec, state: MFSState, episodes: Episodes, history: History,
                     found: _Found, running, action, info) -> MFSState:
    """The state after the step: plans moved on, the searching environments paused on their
    puzzle, the window and marks updated, the counts and the finiteness check."""
    cfg, n = spec.mfs_cfg, spec.env.cfg.n_vehicles
    flags, search, plans = found.flags, found.search, state.plans
    components = jnp.sum(flags.component == jnp.arange(n), axis=-1, dtype=jnp.int32)
    window_end = state.window_end
    if spec.window_by_start:
        window_end = jnp.where(search, flags.t_start + cfg.t_h + 1, window_end)
    handback = (jnp.zeros_like(info["arrived"]),) if cfg.open_loop_plans else (
        info["arrived"], info["crashed"])
    return state.replace(
        episodes=episodes, history=history, window_end=window_end,
        marked=state.marked & ~found.crashed,
        plans=_pick(running, step_plans(plans, *handback), plans),
        paused=state.paused | search, puzzle=_pick(search, flags, state.puzzle),
        plans_before=_pick(search, (plans.step, plans.active), state.plans_before),
        hf_steps=state.hf_steps + jnp.sum(running, dtype=jnp.int32),
        gated_out=state.gated_out + jnp.sum(
            jnp.where(found.candidate & ~search, components, 0), dtype=jnp.int32),
        finite=state.finite & jnp.all(jnp.isfinite(action) | ~running[:, None, None]))


def report(spec: RolloutSpec, loop, cycle, last_episode) -> Report:
    count, env_state, _, _, state = loop
    done = _status(spec, state, env_state, cycle, last_episode)[2]
    return Report(paused=state.paused, complete=jnp.all(done), steps=count)


def resolve(spec: RolloutSpec, carry: TrainCarry, decisions: Decisions) -> TrainCarry:
    """Rewind where decided so (restore S_t_start, reset the plans); with retry, take the
    failed searches' environments back to the crashing step's start; unpause the decided."""
    spec.traces[f"resolve/{decisions.index.shape[0]}"] += 1
    cfg, E, n = spec.mfs_cfg, spec.num_envs, spec.env.cfg.n_vehicles
    state = carry.explore
    scatter = lambda full, rows: full.at[decisions.index].set(rows, mode="drop")
    decided = scatter(jnp.zeros(E, bool), True) & state.paused
    rewind = scatter(jnp.zeros(E, bool), decisions.rewind) & decided
    puzzle = state.puzzle
    row = state.episode % spec.rows
    if cfg.failed_search == "retry":
        carry, state = _retry(carry, decided & ~rewind)
    if cfg.keep_crash_transitions:
        carry = carry.replace(buffer=_keep_dropped(carry.buffer, state, rewind, cfg.t_h))
    start = EnvState(sim=sim.SimState(pose=puzzle.pose, target=puzzle.target,
                                      active=jnp.ones((E, n), bool)), t=puzzle.t_start)
    carry = carry.replace(
        env_state=_pick(rewind, start, carry.env_state),
        obs=_pick(rewind, state.episodes.obs[row, puzzle.t_start, jnp.arange(E)], carry.obs))
    length = scatter(jnp.zeros((E, n), jnp.int32), decisions.plan_length)
    plans = PlanBuffer(action=scatter(state.plans.action, decisions.plan_action),
                       length=length, step=jnp.zeros_like(length), active=length > 0)
    window = rewind & cfg.search_once_per_window & (cfg.search_window == "crash")
    state = state.replace(
        history=state.history.replace(t=jnp.where(rewind, puzzle.t_start - 1,
                                                  state.history.t)),
        plans=_pick(rewind, plans, state.plans),
        history_valid_from=jnp.where(rewind, puzzle.t_start, state.history_valid_from),
        window_end=jnp.where(window, puzzle.t, state.window_end),
        paused=state.paused & ~decided)
    return carry.replace(explore=state)


def paused_puzzles(spec: RolloutSpec, carry: TrainCarry, index) -> PuzzleFlags:
    """The puzzles of the environments `index` (K,) (padding: E), for the host to fetch."""
    spec.traces[f"paused_puzzles/{index.shape[0]}"] += 1
    return jax.tree.map(lambda x: jnp.take(x, index, axis=0, mode="clip"), carry.explore.puzzle)


def finish(spec: RolloutSpec, carry: TrainCarry, cycle):
    """-> carry, the cycle's episode of every environment as a Trajectory (T, E, ...) to
    store, and (HF steps simulated since the last finish, planned transitions in the
    episode, crash components the gate let stand)."""
    spec.traces["finish"] += 1
    T, E = spec.max_steps, spec.num_envs
    state = carry.explore
    ep = jax.tree.map(lambda x: x[cycle % spec.rows], state.episodes)
    t = jnp.broadcast_to(jnp.arange(T, dtype=jnp.int32)[:, None], (T, E))
    transitions = Transition(obs=ep.obs[:T], action=ep.action, reward=ep.reward,
                             next_obs=ep.obs[1:], terminated=jnp.zeros_like(ep.crashed))
    trajectory = Trajectory(transitions=transitions, sim=ep.sim, t=t, crashed=ep.crashed,
                            arrived=ep.arrived, shaping=ep.shaping, truncated=t == T - 1,
                            finite=state.finite)
    counts = (state.hf_steps, jnp.sum(ep.from_plan, dtype=jnp.int32), state.gated_out)
    reached = jnp.mean(jnp.any(ep.arrived, axis=0))  # vehicles that arrived at least once
    # every environment has started its episodes up to `cycle`, and the ones after it (at
    # most K of them before the next finish) take these
    state = state.replace(hf_steps=jnp.int32(0), gated_out=jnp.int32(0),
                          scenes=_draw_scenes(spec, jax.random.fold_in(carry.key, 1)),
                          reached=REACHED_AVERAGE * state.reached
                          + (1 - REACHED_AVERAGE) * reached)
    return carry.replace(env_steps=carry.env_steps + T, explore=state), trajectory, counts


def _retry(carry: TrainCarry, retry) -> tuple[TrainCarry, MFSState]:
    """The environments `retry` (E,) back at the state their crashing step started from, to
    draw that step again: its transition is overwritten, the plans are as before it, and the
    crashed vehicles are marked."""
    state = carry.explore
    puzzle, envs = state.puzzle, jnp.arange(retry.shape[0])
    row = state.episode % state.episodes.action.shape[0]
    at_t = lambda x: x[row, puzzle.t, envs]
    back = EnvState(sim=jax.tree.map(at_t, state.episodes.sim), t=puzzle.t)
    step, active = state.plans_before
    per_vehicle = retry[:, None]
    plans = state.plans.replace(step=jnp.where(per_vehicle, step, state.plans.step),
                                active=jnp.where(per_vehicle, active, state.plans.active))
    state = state.replace(
        history=state.history.replace(t=jnp.where(retry, puzzle.t - 1, state.history.t)),
        plans=plans, marked=state.marked | (per_vehicle & (puzzle.component >= 0)))
    carry = carry.replace(env_state=_pick(retry, back, carry.env_state),
                          obs=_pick(retry, at_t(state.episodes.obs), carry.obs))
    return carry, state


def _keep_dropped(buffer, state: MFSState, rewind, t_h: int):
    """Store the transitions t_start..t of each rewound environment (the ones the re-simulation
    will overwrite) in the replay buffer."""
    ep, puzzle = state.episodes, state.puzzle
    E = rewind.shape[0]
    envs = jnp.arange(E)
    row = state.episode % ep.action.shape[0]
    slot = puzzle.t_start[None, :] + jnp.arange(t_h + 1)[:, None]  # (t_h + 1, E)
    valid = rewind[None, :] & (slot <= puzzle.t[None, :])
    slot = jnp.minimum(slot, ep.action.shape[1] - 1)
    at = lambda x, s: x[row[None, :], s, envs[None, :]]
    rows = Transition(obs=at(ep.obs, slot), action=at(ep.action, slot),
                      reward=at(ep.reward, slot), next_obs=at(ep.obs, slot + 1),
                      terminated=jnp.zeros_like(at(ep.crashed, slot)))
    n = rows.reward.shape[-1]
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[3:]), rows)
    return buffer_add(buffer, flat, valid=jnp.repeat(valid.reshape(-1), n))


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
        tasks = [(p.pose, p.target, p.others if self.frozen else None) for p in puzzles]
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


class MFS(NamedTuple):
    """The compiled, seed-vmapped MFS rollout of one configuration, and its host side."""

    seed: SeedRollout  # the per-seed functions (TrainCarry.explore comes from seed.init)
    init: Callable  # carry -> MFSState (S, ...)
    chunk: Callable  # carry, cycle, uniform, expert -> carry, Report (S, ...)
    resolve: Callable  # carry, Decisions (S, K, ...) -> carry
    paused_puzzles: Callable  # carry, (S, K) env index -> PuzzleFlags (S, K, ...)
    finish: Callable  # carry, cycle -> carry, Trajectory (S, T, E, ...), counts
    finish_stored: Callable | None  # finish with the store in it (`Explorer.stores`)
    mfs_cfg: MFSConfig
    expert: bool
    horizon: int  # plan horizon H
    num_envs: int  # E
    # traces per function and transfer size (each should be 1). Not chex.assert_max_traces: its
    # counter is global and keyed by the call stack and source where the function is wrapped, so
    # every MFS built in one process (one per configuration: tests, benchmarks, sweeps) would share
    # one count per function and a second MFS's first, legitimate trace raises (checked: two jitted
    # closures from one factory); it cannot wrap the functools.partial objects used here
    # (inspect.getsource fails); and it only raises, where tests read these counts per MFS.
    traces: Counter


def make_mfs(env: NavigationEnv, policy: Callable, mfs_cfg: MFSConfig, num_envs: int,
             sac: SAC | None = None, expert: bool = False, cycles: int = 1,
             constrain: Callable | None = None, store: Callable | None = None) -> MFS:
    """Jit and vmap over seeds the functions of `make_seed_rollout` (expert: act with
    sac.act_mean of the expert's parameters instead of plans; cycles: the run's, for the
    search gate; constrain: the trainer's carry -> carry sharding constraint, applied to
    every carry out; store: one seed's carry, Trajectory -> carry with it in the buffer, for
    `finish_stored`).

    A chunk's while loop runs outside the vmap over seeds, each seed's step masking itself
    once it is done: a vmapped while loop would select between the old and the new carry every
    step, copying the episode buffers (4x slower at E = 1024).
    """
    traces = Counter()
    seed = make_seed_rollout(env, policy, mfs_cfg, num_envs, sac.act_mean if expert else None,
                             traces, cycles)
    chunk = functools.partial(_run_chunk, seed, mfs_cfg.run_ahead,
                              mfs_cfg.chunk_length(num_envs, env.cfg.max_steps), traces)
    return MFS(
        seed=seed, init=jax.jit(jax.vmap(seed.init)),
        chunk=carry_jit(chunk, constrain),
        resolve=carry_jit(jax.vmap(seed.resolve), constrain),
        paused_puzzles=jax.jit(jax.vmap(seed.paused_puzzles)),
        finish=carry_jit(jax.vmap(seed.finish, in_axes=(0, None)), constrain),
        finish_stored=None if store is None else carry_jit(
            jax.vmap(functools.partial(_finish_stored, seed.finish, store), in_axes=(0, None)),
            constrain),
        mfs_cfg=mfs_cfg, expert=expert, horizon=mfs_cfg.plan_horizon(env.cfg.max_steps),
        num_envs=num_envs, traces=traces)


def _finish_stored(finish: Callable, store: Callable, carry: TrainCarry, cycle):
    """`finish` and `store` of one seed in one call: the episode buffers go straight into the
    replay buffer, not first out into a Trajectory (at E = 1024 the observations alone are
    0.3 GB). -> carry, the Trajectory without obs, next_obs and sim, counts."""
    carry, trajectory, counts = finish(carry, cycle)
    carry = store(carry, trajectory)
    transitions = trajectory.transitions._replace(obs=None, next_obs=None)
    return carry, trajectory._replace(transitions=transitions, sim=None), counts


def _run_chunk(seed: SeedRollout, run_ahead: int, chunk_length: int, traces: Counter,
               carry: TrainCarry, cycle, uniform, expert_params):
    """Steps of every seed until, at a multiple of chunk_length steps, some environment is
    paused (the host then decides its puzzle), or until no seed can go on; a seed stops on
    its own when its cycle is complete or nothing of it can step. Running on past a point
    where nothing is paused is what ending the chunk there and starting the next would do,
    without the host's round trip. -> carry, Report (S, ...)"""
    traces["chunk"] += 1
    last_episode = cycle + run_ahead
    params = ExploreParams(actor=carry.agent.actor_params, uniform=uniform)
    seeds = lambda fn, *axes: jax.vmap(fn, in_axes=(0,) + axes)

    def goes_on(loop):
        steps, seed_loop = loop
        at_point = (steps > 0) & (steps % chunk_length == 0)
        can_step = seeds(seed.can_step, None, None)(seed_loop, cycle, last_episode)
        return jnp.any(can_step) & ~(at_point & jnp.any(seed_loop[-1].paused))

    def step(loop):
        steps, seed_loop = loop
        return steps + 1, seeds(seed.step, ExploreParams(0, None), None, None, None)(
            seed_loop, params, cycle, last_episode, expert_params)

    loop = (jnp.zeros(carry.key.shape[0], jnp.int32), carry.env_state, carry.obs, carry.key,
            carry.explore)
    _, loop = jax.lax.while_loop(goes_on, step, (jnp.int32(0), loop))
    _, env_state, obs, key, state = loop
    return (carry.replace(env_state=env_state, obs=obs, key=key, explore=state),
            seeds(seed.report, None, None)(loop, cycle, last_episode))


def decide(mfs: MFS, solver: Solver | None, index: np.ndarray, puzzle: PuzzleFlags,
           expert_horizon: int) -> tuple[Decisions, dict]:
    """Host side: the puzzles of the paused environments `index` (S, K) (padding: E), solved
    (mfs) or handed to the expert, as Decisions (S, K, ...) and the chunk's counts per seed."""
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
    """Decisions (S, K, ...) for the environments `index` (S, K) of n vehicles that rewind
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
    """The rows of the environments `paused` (S, E) -> their index (S, K) (padding: E) and
    their puzzles (S, K, ...) on the host; K is `rows_bucket` of the most paused in a seed."""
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
    pending = None  # (index (S, K) of paused environments, their puzzles) not decided yet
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
    """(S, E) bool: the environments of `fetch_paused`'s index (S, K)."""
    mask = np.zeros((index.shape[0], mfs.num_envs + 1), bool)
    mask[np.arange(index.shape[0])[:, None], index] = True
    return mask[:, :-1]


def _decide_and_resolve(mfs: MFS, solver: Solver | None, carry: TrainCarry, pending,
                        tally: Tally, last_lf: np.ndarray, timings: Counter):
    """Decide the pending puzzles (`fetch_paused`'s index (S, K) and PuzzleFlags) and dispatch
    the rewinds -> carry, tally; last_lf (S,) takes each seed's last search's LF steps."""
    started = time.perf_counter()
    decisions, counts, last = decide(mfs, solver, *pending, mfs.mfs_cfg.expert_horizon)
    last_lf[last["searched"]] = last["lf_steps"][last["searched"]]
    timings["search"] += time.perf_counter() - started
    started = time.perf_counter()
    carry = mfs.resolve(carry, decisions)
    timings["resolve"] += time.perf_counter() - started
    return carry, tally.add(**counts)


def mfs_explorer(mfs: MFS, solver: Solver) -> Explorer:
    """Method mfs: every cycle is `run_cycle` with the solver's searches; close() ends the
    solver's pool."""
    stores = mfs.finish_stored is not None

    def run(carry, cycle, uniform, tally):
        return run_cycle(mfs, solver, carry, cycle, uniform, None, tally, store=stores)
    return Explorer(init=lambda: None, run_cycle=run, close=solver.close, stores=stores)


def expert_explorer(mfs: MFS, expert_path: str, template: Callable) -> Explorer:
    """Method expert: init() loads the actor at expert_path (checked against template(), this
    run's actor), and every cycle is `run_cycle` with its mean action for the dep vehicles."""
    expert = {}

    def init():
        expert["params"] = load_expert(expert_path, template())

    stores = mfs.finish_stored is not None

    def run(carry, cycle, uniform, tally):
        return run_cycle(mfs, None, carry, cycle, uniform, expert["params"], tally,
                         store=stores)
    return Explorer(init=init, run_cycle=run, close=lambda: None, stores=stores)
