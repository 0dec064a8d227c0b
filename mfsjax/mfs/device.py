"""The MFS rollout on the device: a seed's functions (`make_seed_rollout`: init, step, the
host's decisions applied by `resolve`, the cycle's episodes out by `finish`) and all seeds'
compiled together (`make_mfs`), a chunk being one `lax.while_loop` of steps."""

from __future__ import annotations

import functools
from collections import Counter
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mfsjax import sim
from mfsjax.env import EnvState, NavigationEnv
from mfsjax.mfs.config import MFSConfig
from mfsjax.mfs.state import Decisions, Episodes, MFSState
from mfsjax.mfs.stepping import RolloutSpec, can_step, pick_envs, report, step
from mfsjax.puzzle import PlanBuffer, PuzzleFlags, init_history, init_plans
from mfsjax.rollout import ExploreParams, TrainCarry, Trajectory, carry_jit
from mfsjax.sac import SAC, Transition, buffer_add

REACHED_AVERAGE = 0.9  # the weight of the past in MFSState.reached, per cycle


class SeedRollout(NamedTuple):
    """The MFS rollout of one seed. Its loop carries (steps, env_state, obs, key, state);
    last_episode = cycle + run_ahead is the furthest episode an environment may work on."""

    init: Callable  # carry -> MFSState
    can_step: Callable  # loop, cycle, last_episode -> () bool
    step: Callable  # loop, ExploreParams, cycle, last_episode, expert_params -> loop
    report: Callable  # loop, cycle, last_episode -> Report
    resolve: Callable  # carry, Decisions -> carry
    paused_puzzles: Callable  # carry, (D,) env index -> PuzzleFlags (D, ...)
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
                         target=jnp.zeros((E, n, 2)), obstacles=env_state.sim.obstacles)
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
                                      active=jnp.ones((E, n), bool), obstacles=puzzle.obstacles),
                     t=puzzle.t_start)
    carry = carry.replace(
        env_state=pick_envs(rewind, start, carry.env_state),
        obs=pick_envs(rewind, state.episodes.obs[row, puzzle.t_start, jnp.arange(E)], carry.obs))
    length = scatter(jnp.zeros((E, n), jnp.int32), decisions.plan_length)
    plans = PlanBuffer(action=scatter(state.plans.action, decisions.plan_action),
                       length=length, step=jnp.zeros_like(length), active=length > 0)
    window = rewind & cfg.search_once_per_window & (cfg.search_window == "crash")
    state = state.replace(
        history=state.history.replace(t=jnp.where(rewind, puzzle.t_start - 1,
                                                  state.history.t)),
        plans=pick_envs(rewind, plans, state.plans),
        history_valid_from=jnp.where(rewind, puzzle.t_start, state.history_valid_from),
        window_end=jnp.where(window, puzzle.t, state.window_end),
        paused=state.paused & ~decided)
    return carry.replace(explore=state)


def paused_puzzles(spec: RolloutSpec, carry: TrainCarry, index) -> PuzzleFlags:
    """The puzzles of the environments `index` (D,) (padding: E), for the host to fetch."""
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
    carry = carry.replace(env_state=pick_envs(retry, back, carry.env_state),
                          obs=pick_envs(retry, at_t(state.episodes.obs), carry.obs))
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


class MFS(NamedTuple):
    """The compiled, seed-vmapped MFS rollout of one configuration, and its host side."""

    seed: SeedRollout  # the per-seed functions (TrainCarry.explore comes from seed.init)
    init: Callable  # carry -> MFSState (S, ...)
    chunk: Callable  # carry, cycle, uniform, expert -> carry, Report (S, ...)
    resolve: Callable  # carry, Decisions (S, D, ...) -> carry
    paused_puzzles: Callable  # carry, (S, D) env index -> PuzzleFlags (S, D, ...)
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
