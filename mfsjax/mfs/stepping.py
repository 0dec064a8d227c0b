"""One HF step of a seed's environments under the mixed policy (`step`): plans or the expert
over the policy, the step written into the episode buffers, crashes detected and, where the
window, the marks and the search gate let them, paused on for the host."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mfsjax.env import EnvState, NavigationEnv
from mfsjax.mfs.config import MFSConfig
from mfsjax.mfs.state import Array, Episodes, MFSState, Report
from mfsjax.puzzle import History, PuzzleFlags, detect, following, mixed_action, record
from mfsjax.puzzle.mixer import step_plans


def pick_envs(mask, new, old):
    """Per environment: new where mask (E,) else old, leaf by leaf (env axis first)."""
    return jax.tree.map(
        lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b), new, old)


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
    return (count + proceed, pick_envs(running, next_state, env_state),
            pick_envs(running, next_obs, obs), jnp.where(proceed, key, old_key), state)


def _start_episodes(spec: RolloutSpec, state: MFSState, env_state: EnvState, obs, may_start):
    """Put the environments `may_start` (E,) into their next episode, on its scene drawn
    ahead: its first observation in the episode buffer, no plans, a fresh history, window
    and marks. (Drawing scenes here would sample all E every step some episode starts.)"""
    T, E = spec.max_steps, spec.num_envs
    envs = jnp.arange(E)
    slot = (state.episode + 1) % spec.rows
    scene_state, scene_obs = jax.tree.map(lambda x: x[slot, envs], state.scenes)
    env_state = pick_envs(may_start, scene_state, env_state)
    obs = pick_envs(may_start, scene_obs, obs)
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
    history = pick_envs(running, record(state.history, env_state.sim, env_state.t == 0),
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
        plans=pick_envs(running, step_plans(plans, *handback), plans),
        paused=state.paused | search, puzzle=pick_envs(search, flags, state.puzzle),
        plans_before=pick_envs(search, (plans.step, plans.active), state.plans_before),
        hf_steps=state.hf_steps + jnp.sum(running, dtype=jnp.int32),
        gated_out=state.gated_out + jnp.sum(
            jnp.where(found.candidate & ~search, components, 0), dtype=jnp.int32),
        finite=state.finite & jnp.all(jnp.isfinite(action) | ~running[:, None, None]))


def report(spec: RolloutSpec, loop, cycle, last_episode) -> Report:
    count, env_state, _, _, state = loop
    done = _status(spec, state, env_state, cycle, last_episode)[2]
    return Report(paused=state.paused, complete=jnp.all(done), steps=count)
