"""The compiled pieces of one configuration (`make_trainer`; `make_trainers`, one per level of a
fidelity schedule): pure jitted functions of a `TrainCarry` (`rollout_cycle`, `store_cycle`,
`update_k`, `evaluate`) and the method's exploration pieces (`Method.build`), vmapped over the
seeds and sharded over the local devices."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mfsjax import fidelity, sim
from mfsjax.devices import make_mesh
from mfsjax.env import NavigationEnv
from mfsjax.rollout import (
    SEED_AXIS,
    ExploreParams,
    TrainCarry,
    Trajectory,
    carry_jit,
    explore_policy,
    make_policy_rollout,
    store_seed,
)
from mfsjax.sac import SAC, SACConfig, buffer_init, make_sac
from mfsjax.train.config import TrainConfig, level_config
from mfsjax.train.spec import RunSpec

Array = Any
EVAL_SEED = 7919  # the evaluation scenes: the same for every epoch, method and training seed


class EvalMetrics(NamedTuple):
    """Per evaluation episode (leading (episodes,) axis)."""

    score: Array  # summed reward over the episode and all vehicles
    score_unshaped: Array  # the same without the shaping term
    reaches: Array  # (episodes, n) arrivals of each vehicle
    crashes: Array  # (episodes, n) crashes of each vehicle


class CycleMetrics(NamedTuple):
    """Training-side numbers of one cycle, reduced on the device."""

    reward: Array  # () mean per environment step and vehicle
    reaches: Array  # () arrivals per vehicle per episode (episodes = T / max_steps)
    crashes: Array  # () crashes per vehicle per episode


class EvalParams(NamedTuple):
    actor: Any  # actor parameters
    naive: Array  # () bool: evaluate the naive policy instead (the reference for reaches)


def eval_policy(sac: SAC, sim_cfg: sim.SimConfig) -> Callable:
    """The trained policy alone (tanh of the Gaussian mean), or the naive policy (every vehicle
    straight at its target) when params.naive: one compiled evaluation serves both."""
    def policy(params: EvalParams, obs, env_state, key):
        return jnp.where(params.naive, sim.naive_policy(env_state.sim, sim_cfg),
                         sac.act_mean(params.actor, obs))
    return policy


def make_evaluate(env: NavigationEnv, policy: Callable, episodes: int,
                  axis_name: str | None = None) -> Callable:
    """evaluate(policy_params) -> EvalMetrics over the fixed evaluation scenes (EVAL_SEED);
    axis_name: the vmap axis it is mapped over (`make_policy_rollout`)."""
    steps = env.cfg.max_steps
    rollout = make_policy_rollout(env, policy, steps, axis_name)
    episode_keys = jax.random.split(jax.random.PRNGKey(EVAL_SEED), episodes + 1)

    def evaluate(params) -> EvalMetrics:
        obs, env_state = jax.vmap(env.reset)(episode_keys[1:])
        _, episodes = rollout(params, env_state, obs, episode_keys[0])
        reward = episodes.transitions.reward
        return EvalMetrics(score=jnp.sum(reward, axis=(0, 2)),
                           score_unshaped=jnp.sum(reward - episodes.shaping, axis=(0, 2)),
                           reaches=jnp.sum(episodes.arrived, axis=0),
                           crashes=jnp.sum(episodes.crashed, axis=0))
    return evaluate


class Trainer(NamedTuple):
    """The jitted, seed-vmapped, sharded pieces of one configuration at one training level
    (`make_trainers`: one per level of a fidelity schedule, evaluating on the HF simulator)."""

    sac: SAC
    env: NavigationEnv  # the training level's environment
    init: Callable  # keys (S, 2) -> TrainCarry
    rollout_cycle: Callable  # carry, uniform (bool) -> carry, Trajectory (S, T, E, ...)
    store_cycle: Callable  # carry, a cycle's Trajectory -> carry with it in the buffer
    update_k: Callable  # carry -> carry, UpdateMetrics (S, K)
    evaluate: Callable  # actor params (S, ...), naive (bool) -> EvalMetrics (S, episodes, ...)
    cycle_metrics: Callable  # Trajectory -> CycleMetrics (S,)
    shard: Callable  # carry -> the carry placed on the mesh
    mesh: Mesh
    spec: RunSpec  # the run it was made for
    exploration: Any = None  # the method's compiled pieces (`Method.build`; mfs: the MFS rollout)
    # carry, empty (bool) -> carry entering this level: observations made at its rays, and the
    # replay buffer emptied where empty
    switch: Callable | None = None


def carry_sharding(carry: TrainCarry, mesh: Mesh, explore=None) -> TrainCarry:
    """Seeds split over the mesh's seed axis; environments also over its env axis; explore:
    the shardings of carry.explore (`Method.state_sharding`)."""
    by_seed = NamedSharding(mesh, PartitionSpec("seed"))
    by_env = NamedSharding(mesh, PartitionSpec("seed", "env"))
    return TrainCarry(
        agent=jax.tree.map(lambda _: by_seed, carry.agent),
        buffer=jax.tree.map(lambda _: by_seed, carry.buffer),
        env_state=jax.tree.map(lambda _: by_env, carry.env_state),
        obs=by_env, key=by_seed, env_steps=by_seed,
        explore=explore)


def _init_seed(env: NavigationEnv, sac: SAC, sac_cfg: SACConfig, num_envs: int,
               init_explore: Callable, key) -> TrainCarry:
    """One seed's fresh carry: SAC's parameters, an empty buffer, E reset environments and
    the method's exploration state (init_explore(carry), None for none)."""
    key, k_agent, k_env = jax.random.split(key, 3)
    obs, env_state = jax.vmap(env.reset)(jax.random.split(k_env, num_envs))
    carry = TrainCarry(agent=sac.init(k_agent),
                       buffer=buffer_init(sac_cfg.buffer_size, env.obs_dim, env.action_dim),
                       env_state=env_state, obs=obs, key=key, env_steps=jnp.int32(0))
    explore = init_explore(carry)
    return carry if explore is None else carry.replace(explore=explore)


def _rollout_seed(rollout: Callable, steps: int, carry: TrainCarry, uniform):
    """One seed's cycle of `steps` steps under the SAC acting policy -> carry, Trajectory."""
    params = ExploreParams(actor=carry.agent.actor_params, uniform=uniform)
    key, k_roll = jax.random.split(carry.key)
    (env_state, obs), trajectory = rollout(params, carry.env_state, carry.obs, k_roll)
    carry = carry.replace(env_state=env_state, obs=obs, key=key,
                          env_steps=carry.env_steps + steps)
    return carry, trajectory


def _update_seed(sac: SAC, updates: int, carry: TrainCarry):
    """One seed's `updates` SAC updates -> carry, UpdateMetrics (K,)."""
    key, k_update = jax.random.split(carry.key)
    agent, metrics = sac.update_k(carry.agent, carry.buffer, k_update, updates)
    return carry.replace(agent=agent, key=key), metrics


def _cycle_metrics_seed(episodes: float, trajectory: Trajectory) -> CycleMetrics:
    """One seed's training-side numbers of a cycle of `episodes` vehicle episodes."""
    return CycleMetrics(reward=jnp.mean(trajectory.transitions.reward),
                        reaches=jnp.sum(trajectory.arrived) / episodes,
                        crashes=jnp.sum(trajectory.crashed) / episodes)


def _seeded(constrain: Callable, seed_axis: str | None, fn: Callable, carry_out: bool = True,
            in_axes=0) -> Callable:
    """fn of one seed, vmapped over the seeds as seed_axis (None: one seed, unbatched) and
    jitted; with carry_out its first argument and output are a TrainCarry, donated and
    constrained to the carry's sharding."""
    batched = (_one_seed(fn, in_axes) if seed_axis is None
               else jax.vmap(fn, in_axes=in_axes, axis_name=seed_axis))
    return carry_jit(batched, constrain) if carry_out else jax.jit(batched)


def _one_seed(fn: Callable, in_axes) -> Callable:
    """fn over a seed axis of size one, unbatched: the axis is taken off the arguments mapped
    by in_axes (0 or None, or a tuple of them) and put back on every output. On a CPU this
    makes the SAC updates up to 1.8x faster than a vmap over one seed."""
    def run(*args):
        axes = in_axes if isinstance(in_axes, tuple) else (in_axes,) * len(args)
        args = [arg if axis is None else jax.tree.map(lambda x: x[0], arg)
                for arg, axis in zip(args, axes)]
        return jax.tree.map(lambda x: x[None], fn(*args))
    return run


def make_trainers(spec: RunSpec, devices=None) -> tuple[Trainer, ...]:
    """One Trainer per level of the run's fidelity schedule (`TrainConfig.schedule`), a level
    that comes back sharing the earlier one's; the level-free pieces (init, store, updates,
    the evaluation on spec.sim) are the first level's, so each compiles once."""
    schedule = spec.train.schedule(spec.sim)
    made = {}
    for level in schedule:
        if level.name not in made:
            trainer = make_trainer(spec, devices, level)
            if made:
                first = next(iter(made.values()))
                trainer = trainer._replace(
                    sac=first.sac, init=first.init, store_cycle=first.store_cycle,
                    update_k=first.update_k, evaluate=first.evaluate,
                    cycle_metrics=first.cycle_metrics, shard=first.shard)
            made[level.name] = trainer
    return tuple(made[level.name] for level in schedule)


def make_trainer(spec: RunSpec, devices=None, level: fidelity.Level | None = None) -> Trainer:
    """The trainer that trains at `level` (None: spec.sim's own) and evaluates on spec.sim."""
    train_cfg, sim_cfg, method = spec.train, spec.sim, spec.method
    env = NavigationEnv(sim_cfg if level is None else level_config(sim_cfg, level))
    sac = make_sac(spec.sac, env.obs_dim, env.action_dim)
    seed_axis = SEED_AXIS if train_cfg.seeds > 1 else None  # one seed runs unbatched
    rollout = make_policy_rollout(env, explore_policy(sac), train_cfg.steps_per_cycle,
                                  seed_axis)
    evaluate_one = make_evaluate(NavigationEnv(sim_cfg), eval_policy(sac, sim_cfg),
                                 train_cfg.eval_episodes, seed_axis)
    mesh = make_mesh(train_cfg.seeds, train_cfg.num_envs, devices)
    num_envs, n = train_cfg.num_envs, sim_cfg.n_vehicles
    # the method's functions constrain their carry like the others (`sharding` is set below)
    exploration = method.build(spec, env, sac,
                               lambda carry: jax.lax.with_sharding_constraint(carry, sharding))
    init_explore = functools.partial(method.init_state, exploration)
    # traced once: the shapes give the sharding, and `init` below calls the same jitted function
    init_seeds = jax.jit(jax.vmap(functools.partial(_init_seed, env, sac, spec.sac, num_envs,
                                                    init_explore)))
    abstract = init_seeds.eval_shape(jax.ShapeDtypeStruct((train_cfg.seeds, 2), jnp.uint32))
    explore = (None if abstract.explore is None
               else method.state_sharding(exploration, abstract.explore, mesh))
    sharding = carry_sharding(abstract, mesh, explore)
    constrain = lambda carry: jax.lax.with_sharding_constraint(carry, sharding)
    seeded = functools.partial(_seeded, constrain, seed_axis)
    episodes = num_envs * n * train_cfg.steps_per_cycle / sim_cfg.max_steps
    return Trainer(
        sac=sac, env=env,
        init=jax.jit(lambda keys: constrain(init_seeds(keys))),
        rollout_cycle=seeded(functools.partial(_rollout_seed, rollout,
                                               train_cfg.steps_per_cycle), in_axes=(0, None)),
        # vmapped even over one seed: unbatched (`_one_seed`), XLA copied the whole buffer
        # instead of writing it in place (0.67 s against 0.10 s a store at E = 1024, one core)
        store_cycle=carry_jit(jax.vmap(store_seed), constrain),
        update_k=seeded(functools.partial(_update_seed, sac, train_cfg.updates_per_cycle)),
        evaluate=seeded(lambda actor, naive: evaluate_one(EvalParams(actor, naive)),
                        carry_out=False, in_axes=(0, None)),
        cycle_metrics=seeded(functools.partial(_cycle_metrics_seed, episodes),
                             carry_out=False),
        shard=lambda carry: jax.device_put(carry, sharding),
        mesh=mesh, spec=spec, exploration=exploration,
        switch=carry_jit(jax.vmap(functools.partial(_switch_seed, env), in_axes=(0, None)),
                         constrain))


def _switch_seed(env: NavigationEnv, carry: TrainCarry, empty) -> TrainCarry:
    """One seed's carry entering env's level: its observations made again at env's rays (the
    scenes carry over), and its replay buffer emptied where empty."""
    obs = jax.vmap(lambda state: sim.observe(state, env.cfg))(carry.env_state.sim)
    buffer = carry.buffer.replace(position=jnp.where(empty, 0, carry.buffer.position),
                                  size=jnp.where(empty, 0, carry.buffer.size))
    return carry.replace(obs=obs, buffer=buffer)


def seed_keys(train_cfg: TrainConfig):
    """(seeds, 2) the keys of seeds seed, seed + 1, ...: a run's seed s is the same whatever
    set it is trained in."""
    return jnp.stack([jax.random.PRNGKey(train_cfg.seed + i) for i in range(train_cfg.seeds)])
