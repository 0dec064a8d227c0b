"""The compiled pieces of one configuration (`make_trainer`; `make_trainers`, one per level of a
fidelity schedule): pure jitted functions of a `TrainCarry` (`rollout_chunk`, `store_chunk`,
`update_k`, `evaluate`), vmapped over the seeds and sharded over the local devices."""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mfsjax import fidelity, mfs, sim
from mfsjax.devices import make_mesh
from mfsjax.env import NavigationEnv
from mfsjax.mfs import MFS, MFSConfig
from mfsjax.rollout import (
    SEED_AXIS,
    ExploreParams,
    TrainCarry,
    Trajectory,
    carry_jit,
    explore_policy,
    make_policy_rollout,
)
from mfsjax.sac import SAC, SACConfig, buffer_add, buffer_init, make_sac
from mfsjax.train.config import TrainConfig, check_compatible, level_config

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
    rollout_chunk: Callable  # carry, uniform (bool) -> carry, Trajectory (S, T, E, ...): a cycle
    store_chunk: Callable  # carry, Trajectory -> carry with its transitions in the buffer
    update_k: Callable  # carry -> carry, UpdateMetrics (S, K)
    evaluate: Callable  # actor params (S, ...), naive (bool) -> EvalMetrics (S, episodes, ...)
    cycle_metrics: Callable  # Trajectory -> CycleMetrics (S,)
    shard: Callable  # carry -> the carry placed on the mesh
    mesh: Mesh
    mfs: MFS | None = None  # the MFS rollout (methods mfs and expert), else None
    # carry, empty (bool) -> carry entering this level: observations made at its rays, and the
    # replay buffer emptied where empty
    switch: Callable | None = None


def carry_sharding(carry: TrainCarry, mesh: Mesh) -> TrainCarry:
    """Seeds split over the mesh's seed axis; environments also over its env axis."""
    by_seed = NamedSharding(mesh, PartitionSpec("seed"))
    by_env = NamedSharding(mesh, PartitionSpec("seed", "env"))
    return TrainCarry(
        agent=jax.tree.map(lambda _: by_seed, carry.agent),
        buffer=jax.tree.map(lambda _: by_seed, carry.buffer),
        env_state=jax.tree.map(lambda _: by_env, carry.env_state),
        obs=by_env, key=by_seed, env_steps=by_seed,
        explore=None if carry.explore is None else mfs.explore_sharding(carry.explore, mesh))


def _init_seed(env: NavigationEnv, sac: SAC, sac_cfg: SACConfig, num_envs: int,
               mfs_rollout: MFS | None, key) -> TrainCarry:
    """One seed's fresh carry: SAC's parameters, an empty buffer, E reset environments and,
    for mfs and expert, the MFS rollout's state."""
    key, k_agent, k_env = jax.random.split(key, 3)
    obs, env_state = jax.vmap(env.reset)(jax.random.split(k_env, num_envs))
    carry = TrainCarry(agent=sac.init(k_agent),
                       buffer=buffer_init(sac_cfg.buffer_size, env.obs_dim, env.action_dim),
                       env_state=env_state, obs=obs, key=key, env_steps=jnp.int32(0))
    return carry.replace(explore=mfs_rollout.seed.init(carry)) if mfs_rollout else carry


def _rollout_seed(rollout: Callable, steps: int, carry: TrainCarry, uniform):
    """One seed's cycle of `steps` steps under the SAC acting policy -> carry, Trajectory."""
    params = ExploreParams(actor=carry.agent.actor_params, uniform=uniform)
    key, k_roll = jax.random.split(carry.key)
    (env_state, obs), trajectory = rollout(params, carry.env_state, carry.obs, k_roll)
    carry = carry.replace(env_state=env_state, obs=obs, key=key,
                          env_steps=carry.env_steps + steps)
    return carry, trajectory


def _store_seed(carry: TrainCarry, trajectory: Trajectory) -> TrainCarry:
    """One seed's trajectory's per-vehicle transitions appended to its replay buffer; none of
    them when an action was not finite (trajectory.finite)."""
    rows = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[3:]), trajectory.transitions)
    return carry.replace(buffer=buffer_add(carry.buffer, rows, valid=trajectory.finite))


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


def make_trainers(train_cfg: TrainConfig, sim_cfg: sim.SimConfig, sac_cfg: SACConfig,
                  devices=None, mfs_cfg=None) -> tuple[Trainer, ...]:
    """One Trainer per level of the run's fidelity schedule (`TrainConfig.schedule`), a level
    that comes back sharing the earlier one's; the level-free pieces (init, store, updates,
    the evaluation on sim_cfg) are the first level's, so each compiles once."""
    schedule = train_cfg.schedule(sim_cfg)
    made = {}
    for level in schedule:
        if level.name not in made:
            trainer = make_trainer(train_cfg, sim_cfg, sac_cfg, devices, mfs_cfg, level)
            if made:
                first = next(iter(made.values()))
                trainer = trainer._replace(
                    sac=first.sac, init=first.init, store_chunk=first.store_chunk,
                    update_k=first.update_k, evaluate=first.evaluate,
                    cycle_metrics=first.cycle_metrics, shard=first.shard)
            made[level.name] = trainer
    return tuple(made[level.name] for level in schedule)


def make_trainer(train_cfg: TrainConfig, sim_cfg: sim.SimConfig, sac_cfg: SACConfig,
                 devices=None, mfs_cfg=None, level: fidelity.Level | None = None) -> Trainer:
    """The trainer that trains at `level` (None: sim_cfg's own) and evaluates on sim_cfg;
    mfs_cfg: the MFSConfig of methods mfs and expert (None: the default one)."""
    check_compatible(train_cfg, sim_cfg, sac_cfg, mfs_cfg)
    mfs_cfg = MFSConfig() if mfs_cfg is None else mfs_cfg
    env = NavigationEnv(sim_cfg if level is None else level_config(sim_cfg, level))
    sac = make_sac(sac_cfg, env.obs_dim, env.action_dim)
    seed_axis = SEED_AXIS if train_cfg.seeds > 1 else None  # one seed runs unbatched
    rollout = make_policy_rollout(env, explore_policy(sac), train_cfg.steps_per_cycle,
                                  seed_axis)
    evaluate_one = make_evaluate(NavigationEnv(sim_cfg), eval_policy(sac, sim_cfg),
                                 train_cfg.eval_episodes, seed_axis)
    mesh = make_mesh(train_cfg.seeds, train_cfg.num_envs, devices)
    num_envs, n = train_cfg.num_envs, sim_cfg.n_vehicles
    # the MFS functions constrain their carry like the others (`sharding` is set below)
    mfs_rollout = _make_mfs(train_cfg, env, sac, mfs_cfg,
                            lambda carry: jax.lax.with_sharding_constraint(carry, sharding))
    # traced once: the shapes give the sharding, and `init` below calls the same jitted function
    init_seeds = jax.jit(jax.vmap(functools.partial(_init_seed, env, sac, sac_cfg, num_envs,
                                                    mfs_rollout)))
    abstract = init_seeds.eval_shape(jax.ShapeDtypeStruct((train_cfg.seeds, 2), jnp.uint32))
    sharding = carry_sharding(abstract, mesh)
    constrain = lambda carry: jax.lax.with_sharding_constraint(carry, sharding)
    seeded = functools.partial(_seeded, constrain, seed_axis)
    episodes = num_envs * n * train_cfg.steps_per_cycle / sim_cfg.max_steps
    return Trainer(
        sac=sac, env=env,
        init=jax.jit(lambda keys: constrain(init_seeds(keys))),
        rollout_chunk=seeded(functools.partial(_rollout_seed, rollout,
                                               train_cfg.steps_per_cycle), in_axes=(0, None)),
        # vmapped even over one seed: unbatched (`_one_seed`), XLA copied the whole buffer
        # instead of writing it in place (0.67 s against 0.10 s a store at E = 1024, one core)
        store_chunk=carry_jit(jax.vmap(_store_seed), constrain),
        update_k=seeded(functools.partial(_update_seed, sac, train_cfg.updates_per_cycle)),
        evaluate=seeded(lambda actor, naive: evaluate_one(EvalParams(actor, naive)),
                        carry_out=False, in_axes=(0, None)),
        cycle_metrics=seeded(functools.partial(_cycle_metrics_seed, episodes),
                             carry_out=False),
        shard=lambda carry: jax.device_put(carry, sharding),
        mesh=mesh, mfs=mfs_rollout,
        switch=carry_jit(jax.vmap(functools.partial(_switch_seed, env), in_axes=(0, None)),
                         constrain))


def _switch_seed(env: NavigationEnv, carry: TrainCarry, empty) -> TrainCarry:
    """One seed's carry entering env's level: its observations made again at env's rays (the
    scenes carry over), and its replay buffer emptied where empty."""
    obs = jax.vmap(lambda state: sim.observe(state, env.cfg))(carry.env_state.sim)
    buffer = carry.buffer.replace(position=jnp.where(empty, 0, carry.buffer.position),
                                  size=jnp.where(empty, 0, carry.buffer.size))
    return carry.replace(obs=obs, buffer=buffer)


def _make_mfs(train_cfg: TrainConfig, env: NavigationEnv, sac: SAC, mfs_cfg: MFSConfig,
              constrain: Callable) -> MFS | None:
    """The compiled MFS rollout of methods mfs and expert; None for sac."""
    if train_cfg.method == "sac":
        return None
    return mfs.make_mfs(env, explore_policy(sac), mfs_cfg, train_cfg.num_envs, sac,
                        expert=train_cfg.method == "expert", cycles=train_cfg.cycles,
                        constrain=constrain, store=_store_seed)


def seed_keys(train_cfg: TrainConfig):
    """(seeds, 2) the keys of seeds seed, seed + 1, ...: a run's seed s is the same whatever
    set it is trained in."""
    return jnp.stack([jax.random.PRNGKey(train_cfg.seed + i) for i in range(train_cfg.seeds)])
