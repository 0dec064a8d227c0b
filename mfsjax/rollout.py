"""What the trainer and every method's exploration share: the run's state (`TrainCarry`), what
a rollout saw (`Trajectory`), the acting policy's parameters (`ExploreParams`), how a
trajectory goes into the replay buffer (`store_seed`), and the plain rollout of a policy that
method sac explores with and the evaluation runs.

The acting policy is any `policy(params, obs, env_state, key) -> action`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from mfsjax import sim
from mfsjax.env import EnvState, NavigationEnv
from mfsjax.sac import SAC, AgentState, ReplayBuffer, Transition, buffer_add

Array = Any
SEED_AXIS = "seed"  # the vmap axis of the trainer's seeds (named: a rollout's reset condition)


@struct.dataclass
class TrainCarry:
    """Everything one seed's run carries; vmapped runs add a leading (seeds,) axis."""

    agent: AgentState  # SAC parameters, targets, temperature, optimisers, update count
    buffer: ReplayBuffer  # (capacity, ...) per-vehicle transitions
    env_state: EnvState  # (E, ...) the environments
    obs: Array  # (E, n, obs_dim) their current observations
    key: Array  # (2,) uint32 the run's PRNG key
    env_steps: Array  # () int32 steps stored per environment (sac: every HF step taken)
    explore: Any = None  # methods mfs and expert: the MFS rollout's state (mfsjax.mfs.MFSState)



def carry_jit(fn: Callable, constrain: Callable | None = None) -> Callable:
    """fn(carry, ...) -> carry or (carry, ...), jitted with the carry donated and, with
    `constrain`, the carry out held to the trainer's sharding."""
    if constrain is None:
        return jax.jit(fn, donate_argnums=0)

    def run(carry, *args):
        out = fn(carry, *args)
        return (constrain(out[0]),) + tuple(out[1:]) if isinstance(out, tuple) else constrain(out)
    return jax.jit(run, donate_argnums=0)

class Trajectory(NamedTuple):
    """What a rollout of T steps in E environments saw (leading (T, E) axes): a cycle's
    transitions to store, or an evaluation's episodes."""

    transitions: Transition  # (T, E, n, ...) per-vehicle transitions, next_obs before a reset
    sim: sim.SimState  # (T, E, ...) the simulator state each step started from
    t: Array  # (T, E) the episode step each step started from
    crashed: Array  # (T, E, n) bool
    arrived: Array  # (T, E, n) bool
    shaping: Array  # (T, E, n) the progress part of the reward
    truncated: Array  # (T, E) bool: the episode ended at this step (the env was then reset)
    finite: Array  # () bool: every action was finite


class ExploreParams(NamedTuple):
    actor: Any  # actor parameters
    uniform: Array  # () bool: warm-up, act uniformly at random


def store_seed(carry: TrainCarry, trajectory: Trajectory) -> TrainCarry:
    """One seed's trajectory's per-vehicle transitions appended to its replay buffer; none of
    them when an action was not finite (trajectory.finite)."""
    rows = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[3:]), trajectory.transitions)
    return carry.replace(buffer=buffer_add(carry.buffer, rows, valid=trajectory.finite))


def explore_policy(sac: SAC) -> Callable:
    """The SAC acting policy: a tanh-Gaussian sample, or uniform actions during warm-up."""
    def policy(params: ExploreParams, obs, env_state, key):
        k_uniform, k_actor = jax.random.split(key)
        uniform = jax.random.uniform(k_uniform, obs.shape[:-1] + (2,), minval=-1.0, maxval=1.0)
        return jnp.where(params.uniform, uniform, sac.act(params.actor, obs, k_actor))
    return policy


def make_policy_rollout(env: NavigationEnv, policy: Callable, steps: int,
                        axis_name: str | None = None) -> Callable:
    """rollout(policy_params, env_state (E), obs (E, n, o), key) -> (env_state, obs), Trajectory.

    Environments whose episode is truncated are reset after storing the transition, whose
    next_obs stays the observation at the time limit (bootstrapped through, not terminal).
    The reset (scene sampling and its laser, most of a step's cost) is computed only on steps
    where some environment's episode ends, by a lax.cond outside the per-environment vmap.
    axis_name: the vmap axis the rollout is mapped over (the trainer's seeds), so that the
    condition is one for all of it: a condition that differs along a vmapped axis would make
    the cond a select that computes the reset on every step again.
    """
    def rollout(params, env_state: EnvState, obs, key):
        num_envs = obs.shape[0]

        def reset_ended(k_reset, truncated, next_state, next_obs):
            reset_obs, reset_state = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
            pick = lambda fresh, old: jnp.where(
                truncated.reshape(truncated.shape + (1,) * (old.ndim - 1)), fresh, old)
            return jax.tree.map(pick, reset_state, next_state), pick(reset_obs, next_obs)

        def body(carry, step_key):
            env_state, obs = carry
            k_act, k_step, k_reset = jax.random.split(step_key, 3)
            action = policy(params, obs, env_state, k_act)
            next_obs, next_state, reward, terminated, truncated, info = env.step_many(
                jax.random.split(k_step, num_envs), env_state, action)
            ended = jnp.any(truncated)
            if axis_name is not None:
                ended = jax.lax.psum(ended.astype(jnp.int32), axis_name) > 0
            carry = jax.lax.cond(ended, reset_ended, lambda k, tr, state, o: (state, o),
                                 k_reset, truncated, next_state, next_obs)
            record = Trajectory(
                transitions=Transition(obs=obs, action=action, reward=reward, next_obs=next_obs,
                                       terminated=terminated),
                sim=env_state.sim, t=env_state.t, crashed=info["crashed"],
                arrived=info["arrived"], shaping=info["shaping"], truncated=truncated,
                finite=jnp.all(jnp.isfinite(action)))
            return carry, record

        (env_state, obs), trajectory = jax.lax.scan(body, (env_state, obs),
                                                    jax.random.split(key, steps))
        return (env_state, obs), trajectory._replace(finite=jnp.all(trajectory.finite))
    return rollout
