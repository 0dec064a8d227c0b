"""The training loop of the paper's protocol for the methods sac, mfs and expert.

A cycle rolls out `steps_per_cycle` HF transitions in each of E environments, stores every
vehicle's transition in the replay buffer and runs `updates_per_cycle` SAC updates; an epoch is
`eval_every` cycles followed by an evaluation of the trained policy alone (its mean action) on a
fixed set of scenes. A whole set of seeds trains in one process: every device function is
vmapped over a leading seed axis, and seeds and environments are sharded over the local devices.

The pieces are pure jitted functions of a `TrainCarry` (`rollout_chunk`, `store_chunk`,
`update_k`, `evaluate`) and `train` is the thin host loop between them (evaluation, metrics,
checkpoints, progress). How a cycle explores is the method's `Explorer` (`mfsjax.rollout`,
built from the trainer by `EXPLORERS`): sac's rolls out with `rollout_chunk`, mfs's and
expert's run the chunked MFS rollout of `mfsjax.mfs`; the rest is shared.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mfsjax import fidelity, mfs, sim
from mfsjax.actors import save_actors
from mfsjax.devices import make_mesh
from mfsjax.env import NavigationEnv
from mfsjax.mfs import MFS, MFSConfig
from mfsjax.rollout import (
    SEED_AXIS,
    EpochOutputs,
    ExploreParams,
    Explorer,
    TrainCarry,
    Trajectory,
    carry_jit,
    explore_policy,
    make_policy_rollout,
    sac_explorer,
)
from mfsjax.sac import SAC, SACConfig, UpdateMetrics, buffer_add, buffer_init, make_sac
from mfsjax.tally import LevelCounts, Tally, cost_record, level_history, sample_costs
from mfsjax.validation import ConfigError, checker, is_int, is_real

Array = Any
METHODS = ("sac", "mfs", "expert")
EVAL_SEED = 7919  # the evaluation scenes: the same for every epoch, method and training seed
COUNTS = ("hf_samples", "lf_samples", "lf_samples_as_authors", "puzzles_found",
          "puzzles_gated_out", "puzzles_solved", "rewinds", "retries", "plan_transitions",
          "data_cost_us", "data_cost_hf_ratio36", "lf_cost_share",
          "lf_cost_share_ratio36")  # per epoch in results.json (cumulative, mean over seeds)


_check = checker("TrainConfig")


@dataclass(frozen=True)
class TrainConfig:
    """The protocol (paper V.D: 1000 cycles of 100 HF transitions and 20 updates, evaluated
    every 10 cycles) and how a run is laid out: seeds, environments, checkpoints."""

    method: str = "sac"  # one of METHODS; mfs and expert take their settings from MFSConfig
    seed: int = 0  # the seeds trained together are seed, seed + 1, ..., seed + seeds - 1
    seeds: int = 1
    cycles: int = 1000
    steps_per_cycle: int = 100  # HF steps per environment per cycle
    updates_per_cycle: int = 20
    eval_every: int = 10  # cycles per epoch; cycles must be a multiple of it
    eval_episodes: int = 10  # evaluation scenes, each one episode of max_steps
    num_envs: int = 1  # E environments rolled out together
    checkpoint_every: int = 10  # epochs between checkpoints (0: none); the last is always saved
    keep_checkpoints: int = 1  # the latest is all resume needs; the buffer is ~105 MB a seed
    c_hf_us: float = 0.0  # C_H, microseconds per HF step for the data cost (0: measured)
    c_lf_us: float = 0.0  # C_L, microseconds per LF step (0: measured)
    # the levels training runs at, (rays, substeps, until) each (`mfsjax.fidelity`); empty:
    # the sim config's own level throughout. Evaluation is always on the sim config.
    fidelity: tuple = ()
    empty_buffer_at_switch: bool = False  # a level switch starts from an empty replay buffer

    def __post_init__(self) -> None:
        _check(self.method in METHODS, "method", self.method, f"one of {METHODS}")
        positive = ("seeds", "cycles", "steps_per_cycle", "eval_every", "eval_episodes",
                    "num_envs", "keep_checkpoints")
        for name in positive + ("seed", "updates_per_cycle", "checkpoint_every"):
            value = getattr(self, name)
            _check(is_int(value), name, value, "an int")
        for name in positive:
            _check(getattr(self, name) >= 1, name, getattr(self, name), "an int >= 1")
        for name in ("seed", "updates_per_cycle", "checkpoint_every"):
            _check(getattr(self, name) >= 0, name, getattr(self, name), "an int >= 0")
        _check(self.cycles % self.eval_every == 0, "cycles", self.cycles,
               f"a multiple of eval_every ({self.eval_every})")
        for name in ("c_hf_us", "c_lf_us"):
            value = getattr(self, name)
            _check(is_real(value) and value >= 0, name, value,
                   "a finite number >= 0 (0: measured at start-up)")
        _check(isinstance(self.empty_buffer_at_switch, bool), "empty_buffer_at_switch",
               self.empty_buffer_at_switch, "True or False")
        object.__setattr__(self, "fidelity", fidelity.parse_schedule(self.fidelity, self.cycles))

    @property
    def epochs(self) -> int:
        return self.cycles // self.eval_every

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def schedule(self, sim_cfg: sim.SimConfig) -> tuple[fidelity.Level, ...]:
        """The levels this run trains at, the HF simulator sim_cfg's alone without fidelity."""
        return fidelity.schedule_of(self.fidelity, sim_cfg.n_laser, sim_cfg.substeps)


def level_config(sim_cfg: sim.SimConfig, level: fidelity.Level) -> sim.SimConfig:
    """The simulator a level trains on: sim_cfg at the level's rays and sub-steps."""
    return sim_cfg.replace(n_laser=level.rays, substeps=level.substeps)


def check_compatible(train_cfg: TrainConfig, sim_cfg: sim.SimConfig, sac_cfg: SACConfig,
                     mfs_cfg=None):
    """Settings that are valid alone but not together (mfs_cfg: an MFSConfig, for mfs and
    expert; None is the default one)."""
    rows = train_cfg.steps_per_cycle * train_cfg.num_envs * sim_cfg.n_vehicles
    if sac_cfg.buffer_size < rows:
        raise ConfigError("SACConfig", "buffer_size", sac_cfg.buffer_size,
                          f">= the rows one cycle stores (steps_per_cycle * num_envs * "
                          f"n_vehicles = {rows})")
    if train_cfg.method != "sac":
        mfs.check_mfs(train_cfg.method, mfs_cfg or MFSConfig(), train_cfg.steps_per_cycle,
                      sim_cfg.max_steps, sac_cfg.buffer_size, train_cfg.num_envs,
                      sim_cfg.n_vehicles)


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


def _sac_explorer(trainer: Trainer, train_cfg: TrainConfig, sim_cfg: sim.SimConfig,
                  mfs_cfg: MFSConfig, sac_cfg: SACConfig) -> Explorer:
    epoch = _device_epoch(trainer.rollout_chunk, trainer.store_chunk, trainer.update_k,
                          trainer.cycle_metrics, train_cfg.eval_every,
                          train_cfg.steps_per_cycle, sac_cfg.warmup_steps,
                          train_cfg.updates_per_cycle > 0)
    return sac_explorer(trainer.rollout_chunk, train_cfg.steps_per_cycle * train_cfg.num_envs,
                        epoch, train_cfg.eval_every)


@functools.lru_cache(maxsize=16)
def _device_epoch(rollout_chunk: Callable, store_chunk: Callable, update_k: Callable,
                  cycle_metrics: Callable, cycles: int, steps: int, warmup_steps: int,
                  updates: bool) -> Callable:
    """epoch(carry) -> carry, EpochOutputs: `cycles` cycles of method sac (rollout, store,
    updates once the warm-up is done) as one compiled lax.scan, the warm-up's random actions
    and the update gate derived from the carry's step count, a cycle with a non-finite action
    not stored (`_store_seed`) and a non-finite update not applied (`SAC.update`); the host
    reads the flags once per epoch (`raise_if_nonfinite_epoch`). Cached on the trainer's
    pieces, so that the runs of one trainer share the compiled epoch."""
    def cycle(carry: TrainCarry, _):
        env_steps = carry.env_steps[0]  # the same for every seed: cycle * steps
        carry, trajectory = rollout_chunk(carry, env_steps < warmup_steps)
        metrics = cycle_metrics(trajectory)
        carry = store_chunk(carry, trajectory)
        warm = env_steps + steps >= warmup_steps
        update_metrics = None
        if updates:
            skipped = jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype),
                                   jax.eval_shape(update_k, carry)[1])
            skipped = skipped._replace(finite=jnp.ones_like(skipped.finite))
            carry, update_metrics = jax.lax.cond(warm, update_k, lambda c: (c, skipped), carry)
        return carry, EpochOutputs(finite=trajectory.finite, cycle_metrics=metrics, warm=warm,
                                   update_metrics=update_metrics)

    def epoch(carry: TrainCarry):
        return jax.lax.scan(cycle, carry, None, length=cycles)
    return jax.jit(epoch, donate_argnums=0)


def _mfs_explorer(trainer: Trainer, train_cfg: TrainConfig, sim_cfg: sim.SimConfig,
                  mfs_cfg: MFSConfig, sac_cfg: SACConfig) -> Explorer:
    return mfs.mfs_explorer(trainer.mfs, mfs.Solver(sim_cfg, mfs_cfg))


def _expert_explorer(trainer: Trainer, train_cfg: TrainConfig, sim_cfg: sim.SimConfig,
                     mfs_cfg: MFSConfig, sac_cfg: SACConfig) -> Explorer:
    template = lambda: trainer.sac.networks.actor_init(jax.random.PRNGKey(0))
    return mfs.expert_explorer(trainer.mfs, mfs_cfg.expert_path, template)


# method -> (trainer, train_cfg, sim_cfg, mfs_cfg, sac_cfg) -> its Explorer for one train() call
EXPLORERS = {"sac": _sac_explorer, "mfs": _mfs_explorer, "expert": _expert_explorer}


def seed_keys(train_cfg: TrainConfig):
    """(seeds, 2) the keys of seeds seed, seed + 1, ...: a run's seed s is the same whatever
    set it is trained in."""
    return jnp.stack([jax.random.PRNGKey(train_cfg.seed + i) for i in range(train_cfg.seeds)])


def raise_if_nonfinite_epoch(outputs: EpochOutputs, first_cycle: int) -> None:
    """A device epoch's first non-finite action or update (cycle by cycle, actions first, as
    the host loop checks them), reported as `raise_if_nonfinite_actions` and
    `raise_if_nonfinite_updates` do; outputs: the epoch's, fetched to the host once."""
    flags = (outputs.finite,) + (() if outputs.update_metrics is None
                                 else (outputs.update_metrics.finite,))
    if all(np.asarray(flag).all() for flag in flags):
        return
    for i in range(np.asarray(outputs.finite).shape[0]):
        _raise_if_nonfinite_actions(outputs.finite[i], first_cycle + i)
        if outputs.update_metrics is not None and bool(outputs.warm[i]):
            raise_if_nonfinite_updates(jax.tree.map(lambda x: x[i], outputs.update_metrics),
                                       first_cycle + i)


def raise_if_nonfinite_actions(trajectory: Trajectory, cycle: int) -> None:
    """Stop before a rollout with a non-finite action is stored."""
    _raise_if_nonfinite_actions(trajectory.finite, cycle)


def _raise_if_nonfinite_actions(finite, cycle: int) -> None:
    finite = np.asarray(finite)  # (S,)
    if not finite.all():
        raise FloatingPointError(
            f"non-finite action in the rollout of cycle {cycle} (seed index "
            f"{int(np.argmin(finite))}); its transitions were not stored")


def raise_if_nonfinite_updates(metrics: UpdateMetrics, cycle: int) -> None:
    """Report the first update whose losses or gradients were not finite (it was not applied)."""
    finite = np.asarray(metrics.finite)  # (S, K)
    if not finite.all():
        seed, k = map(int, np.argwhere(~finite)[0])
        values = {name: float(np.asarray(getattr(metrics, name))[seed, k])
                  for name in ("critic_loss", "actor_loss", "temperature_loss")}
        raise FloatingPointError(
            f"non-finite loss or gradient at update step {int(metrics.update[seed, k])} "
            f"(cycle {cycle}, seed index {seed}): {values}; that update was not applied")


def reward_settings(sim_cfg: sim.SimConfig) -> dict:
    return {"r_reach": sim_cfg.r_reach, "r_crash": sim_cfg.r_crash,
            "progress_coef": sim_cfg.progress_coef}


def _epoch_record(epoch, carry, train_cfg, eval_metrics, cycle_metrics, update_metrics,
                  wall_time, counts: dict) -> dict:
    """One metrics.jsonl line; counts: the cumulative samples, puzzles and data cost."""
    score = np.asarray(eval_metrics.score).mean(axis=1)  # (S,)
    unshaped = np.asarray(eval_metrics.score_unshaped).mean(axis=1)
    reaches = np.asarray(eval_metrics.reaches).mean(axis=(1, 2))  # per vehicle per episode
    crashes = np.asarray(eval_metrics.crashes).mean(axis=(1, 2))
    env_steps = int(np.asarray(carry.env_steps)[0])
    mean_of = lambda records, name: float(np.mean([np.asarray(getattr(r, name))
                                                   for r in records]))
    return {
        "epoch": epoch, "cycles": epoch * train_cfg.eval_every,
        "stored_samples": env_steps * train_cfg.num_envs, **counts,
        "score_mean": float(score.mean()), "score_std": float(score.std()),
        "score": score.tolist(), "score_unshaped": unshaped.tolist(),
        "score_unshaped_mean": float(unshaped.mean()),
        "reaches_per_episode": reaches.tolist(), "crashes_per_episode": crashes.tolist(),
        "train_reward": mean_of(cycle_metrics, "reward"),
        "train_reaches_per_episode": mean_of(cycle_metrics, "reaches"),
        "train_crashes_per_episode": mean_of(cycle_metrics, "crashes"),
        **({name: mean_of(update_metrics, name) for name in
            ("critic_loss", "actor_loss", "temperature_loss", "temperature", "entropy", "q")}
           if update_metrics else {}),
        "updates": int(np.asarray(carry.agent.updates)[0]),
        "wall_time_s": wall_time,
    }


class Levels(NamedTuple):
    """A run's fidelity schedule, each level with its trainer and explorer (host side)."""

    schedule: tuple[fidelity.Level, ...]
    trainers: tuple[Trainer, ...]
    explorers: tuple[Explorer, ...]
    cycles: int  # the run's
    lf: str  # the level the searches' LF steps count under

    def at(self, cycle: int) -> int:
        """The schedule index of the level training cycle `cycle`."""
        return fidelity.level_index(self.schedule, self.cycles, cycle)

    def close(self) -> None:
        for explorer in self.explorers:
            explorer.close()


def make_levels(trainers: tuple[Trainer, ...], train_cfg: TrainConfig, sim_cfg: sim.SimConfig,
                mfs_cfg: MFSConfig, sac_cfg: SACConfig) -> Levels:
    """The run's Levels: one explorer per distinct trainer, initialised."""
    made = {}
    for trainer in trainers:
        if id(trainer) not in made:
            made[id(trainer)] = EXPLORERS[train_cfg.method](trainer, train_cfg, sim_cfg, mfs_cfg,
                                                            sac_cfg)
            made[id(trainer)].init()
    lf = sim_cfg.lf()
    return Levels(schedule=train_cfg.schedule(sim_cfg), trainers=trainers,
                  explorers=tuple(made[id(t)] for t in trainers), cycles=train_cfg.cycles,
                  lf=fidelity.level_name(lf.n_laser, lf.substeps))


def train(train_cfg: TrainConfig, sim_cfg: sim.SimConfig, sac_cfg: SACConfig,
          run_dir: Path | None = None, resume: bool = False, stop_after: int | None = None,
          progress: bool = True, trainer: Trainer | tuple[Trainer, ...] | None = None,
          mfs_cfg: MFSConfig | None = None) -> tuple[dict, TrainCarry]:
    """Train `train_cfg.seeds` seeds together; returns (results dict, final TrainCarry).

    With run_dir: metrics.jsonl (one line per epoch), orbax checkpoints in checkpoints/, and
    each seed's final actor in actor_seed<seed>.msgpack, the best seed's (by final score) also
    in actor.msgpack, the file method=expert loads as its expert. resume continues from the
    latest checkpoint there to exactly the uninterrupted result; stop_after ends this call
    after that many epochs in total (a checkpoint is saved), as a job with a time limit would.
    trainer: `make_trainers`' (one Trainer for a run with one level), None: made here.
    mfs_cfg: the `mfsjax.mfs.MFSConfig` of methods mfs and expert (None: the default one).
    """
    mfs_cfg = MFSConfig() if mfs_cfg is None else mfs_cfg
    check_compatible(train_cfg, sim_cfg, sac_cfg, mfs_cfg)
    if resume and run_dir is None:
        raise ConfigError("", "resume", resume, "with a run directory to resume from")
    started = time.perf_counter()
    trainers = _trainers(trainer, train_cfg, sim_cfg, sac_cfg, mfs_cfg)
    levels = make_levels(trainers, train_cfg, sim_cfg, mfs_cfg, sac_cfg)
    trainer = trainers[0]  # its init and evaluation serve every level
    costs = sample_costs(sim_cfg, train_cfg.c_hf_us, train_cfg.c_lf_us)
    store = CheckpointStore(run_dir, train_cfg.keep_checkpoints) if run_dir else None
    meta = {"config": _config_record(train_cfg, sim_cfg, sac_cfg, mfs_cfg)}
    carry, history, start_epoch, tally = _restore_or_init(trainer, train_cfg, store, meta,
                                                          resume)
    by_level = LevelCounts.from_record(history[-1]) if history else LevelCounts.zeros()
    wall_before = history[-1]["wall_time_s"] if history else 0.0
    clock = lambda: wall_before + time.perf_counter() - started
    if run_dir:
        _write_metrics(run_dir / "metrics.jsonl", history)
    naive = jax.tree.map(lambda x: x[0], trainer.evaluate(carry.agent.actor_params, True))
    last_epoch = train_cfg.epochs if stop_after is None else min(stop_after, train_cfg.epochs)
    bar = _progress_bar(progress, train_cfg, start_epoch)
    eval_metrics = None
    try:
        for epoch in range(start_epoch + 1, last_epoch + 1):
            carry, tally, by_level, eval_metrics, record = _run_epoch(
                levels, train_cfg, sac_cfg, carry, epoch, tally, by_level, costs, clock, bar)
            history.append(record)
            _report_epoch(bar, record, run_dir)
            if store and _checkpoint_due(train_cfg, epoch, last_epoch):
                store.save(epoch, carry, {**meta, "epoch": epoch, "history": history})
    finally:
        bar.close()
        levels.close()
        if store:
            store.close()
    if eval_metrics is None:  # resumed at the end: evaluate the restored policy again
        eval_metrics = trainer.evaluate(carry.agent.actor_params, False)
    return _summary(train_cfg, sim_cfg, trainer, history, eval_metrics, naive, costs, carry,
                    run_dir), carry


def _trainers(trainer, train_cfg: TrainConfig, sim_cfg: sim.SimConfig, sac_cfg: SACConfig,
              mfs_cfg: MFSConfig) -> tuple[Trainer, ...]:
    """The trainers passed in (one per level of the schedule; a lone Trainer for a run of
    one level), checked, or made."""
    if trainer is None:
        return make_trainers(train_cfg, sim_cfg, sac_cfg, mfs_cfg=mfs_cfg)
    trainers = (trainer,) if isinstance(trainer, Trainer) else tuple(trainer)
    schedule = train_cfg.schedule(sim_cfg)
    if len(trainers) != len(schedule):
        raise ValueError(f"{len(trainers)} trainers for a schedule of {len(schedule)} levels "
                         f"({[level.name for level in schedule]}): pass make_trainers' output")
    for t, level in zip(trainers, schedule):
        _check_trainer(t, mfs_cfg)
        if (t.env.cfg.n_laser, t.env.cfg.substeps) != (level.rays, level.substeps):
            raise ValueError(f"a trainer at {t.env.cfg.n_laser} rays and {t.env.cfg.substeps} "
                             f"sub-steps for the schedule's level {level.name}")
    return trainers


def _check_trainer(trainer: Trainer, mfs_cfg: MFSConfig) -> None:
    """A trainer passed in must have been made with this run's MFS settings."""
    if trainer.mfs is not None and trainer.mfs.mfs_cfg != mfs_cfg:
        raise ValueError(f"mfs_cfg={mfs_cfg} differs from the trainer's {trainer.mfs.mfs_cfg}")


def _restore_or_init(trainer: Trainer, train_cfg: TrainConfig, store, meta: dict,
                     resume: bool) -> tuple[TrainCarry, list[dict], int, Tally]:
    """A fresh carry, or with resume the latest checkpoint's, refused when it was made with
    other settings -> carry, history (the epochs' records), epochs done, tally."""
    carry = trainer.init(seed_keys(train_cfg))
    if not (resume and store.latest() is not None):
        return carry, [], 0, Tally.zeros(train_cfg.seeds)
    carry, saved = store.restore(carry)
    if _resume_settings(saved["config"]) != _resume_settings(meta["config"]):
        raise ConfigError("", "resume", True, f"where the run directory's run has this "
                          f"configuration; the run in {store.run_dir} was made with another "
                          f"configuration: {saved['config']} (this one: {meta['config']})")
    history = saved["history"]
    tally = Tally.from_record(history[-1]) if history else Tally.zeros(train_cfg.seeds)
    return carry, history, saved["epoch"], tally


def _enter(levels: Levels, train_cfg: TrainConfig, carry: TrainCarry, cycle: int):
    """The carry for cycle `cycle`: switched to its level (`Trainer.switch`) where the
    previous cycle trained at another -> carry, that level's index."""
    index = levels.at(cycle)
    if cycle > 0 and levels.schedule[levels.at(cycle - 1)].name != levels.schedule[index].name:
        carry = levels.trainers[index].switch(carry, jnp.asarray(train_cfg.empty_buffer_at_switch))
    return carry, index


def _stored(carry: TrainCarry, train_cfg: TrainConfig) -> np.ndarray:
    """(S,) transitions stored per seed so far (each environment step of every vehicle)."""
    return np.asarray(carry.env_steps, np.int64) * train_cfg.num_envs


def _count(by_level: LevelCounts, levels: Levels, index: int, before: Tally, after: Tally,
           stored_before: np.ndarray, stored_after: np.ndarray) -> LevelCounts:
    """by_level with what ran between two tallies at schedule level `index` added: its
    training steps and stored transitions, and the searches' LF steps under the LF level."""
    name = levels.schedule[index].name
    by_level = by_level.add(name, samples=after.hf_samples - before.hf_samples,
                            stored=stored_after - stored_before)
    return by_level.add(levels.lf, samples=after.lf_samples - before.lf_samples)


def _run_epoch(levels: Levels, train_cfg: TrainConfig, sac_cfg: SACConfig, carry: TrainCarry,
               epoch: int, tally: Tally, by_level: LevelCounts, costs: dict, clock: Callable,
               bar):
    """Epoch `epoch` (counted from 1): its eval_every cycles, each at its level of the
    schedule, then the evaluation on the HF simulator -> carry, tally, by_level, EvalMetrics,
    the epoch's metrics.jsonl record (clock() -> its wall time)."""
    first_cycle = (epoch - 1) * train_cfg.eval_every
    cycles = range(first_cycle, first_cycle + train_cfg.eval_every)
    indices = {levels.at(cycle) for cycle in cycles}
    explorer = levels.explorers[min(indices)]
    if len(indices) == 1 and explorer.run_epoch is not None:  # on the device, one host wait
        carry, index = _enter(levels, train_cfg, carry, first_cycle)
        before, stored_before = tally, _stored(carry, train_cfg)
        carry, tally, outputs = explorer.run_epoch(carry, tally)
        host = jax.device_get(outputs)
        raise_if_nonfinite_epoch(host, first_cycle)
        by_level = _count(by_level, levels, index, before, tally, stored_before,
                          _stored(carry, train_cfg))
        done = range(train_cfg.eval_every)
        cycle_records = [jax.tree.map(lambda x: x[i], host.cycle_metrics) for i in done]
        update_records = [] if host.update_metrics is None else [
            jax.tree.map(lambda x: x[i], host.update_metrics) for i in done if host.warm[i]]
        bar.update(train_cfg.eval_every)
    else:
        cycle_records, update_records = [], []
        for cycle in cycles:
            carry, index = _enter(levels, train_cfg, carry, cycle)
            before, stored_before = tally, _stored(carry, train_cfg)
            carry, tally, cycle_metrics, update_metrics = _run_cycle(
                levels.trainers[index], levels.explorers[index], train_cfg, sac_cfg, carry,
                cycle, tally)
            by_level = _count(by_level, levels, index, before, tally, stored_before,
                              _stored(carry, train_cfg))
            cycle_records.append(cycle_metrics)
            if update_metrics is not None:
                update_records.append(update_metrics)
            bar.update(1)
    eval_metrics = levels.trainers[0].evaluate(carry.agent.actor_params, False)
    level = levels.schedule[levels.at(cycles[-1])].name
    record = _epoch_record(epoch, carry, train_cfg, eval_metrics, cycle_records,
                           update_records, clock(), {**cost_record(tally, costs),
                                                     "level": level, **by_level.record()})
    return carry, tally, by_level, eval_metrics, record


def _run_cycle(trainer: Trainer, explorer: Explorer, train_cfg: TrainConfig,
               sac_cfg: SACConfig, carry: TrainCarry, cycle: int, tally: Tally):
    """Training cycle `cycle`: the method explores, the trajectory is checked and stored, and
    once the warm-up is done the SAC updates run -> carry, tally, CycleMetrics, UpdateMetrics
    (None without updates)."""
    first_step = cycle * train_cfg.steps_per_cycle
    uniform = jnp.asarray(first_step < sac_cfg.warmup_steps)
    carry, trajectory, tally = explorer.run_cycle(carry, cycle, uniform, tally)
    raise_if_nonfinite_actions(trajectory, cycle)
    cycle_metrics = trainer.cycle_metrics(trajectory)
    if not explorer.stores:
        carry = trainer.store_chunk(carry, trajectory)
    update_metrics = None
    warm = first_step + train_cfg.steps_per_cycle >= sac_cfg.warmup_steps
    if warm and train_cfg.updates_per_cycle > 0:
        carry, update_metrics = trainer.update_k(carry)
        raise_if_nonfinite_updates(update_metrics, cycle)
    return carry, tally, cycle_metrics, update_metrics


def _report_epoch(bar, record: dict, run_dir: Path | None) -> None:
    """The epoch's score (and, where a search ran, the puzzles solved) on the progress bar,
    its record appended to metrics.jsonl."""
    bar.set_postfix(score=f"{record['score_mean']:.1f}", **(
        {"solved": f"{record['puzzles_solved']}/{record['puzzles_found']}"}
        if record["lf_samples"] else {}))
    if run_dir:
        _append_metrics(run_dir / "metrics.jsonl", record)


def _checkpoint_due(train_cfg: TrainConfig, epoch: int, last_epoch: int) -> bool:
    """Every checkpoint_every epochs, and at this call's last epoch."""
    return epoch == last_epoch or bool(train_cfg.checkpoint_every
                                       and epoch % train_cfg.checkpoint_every == 0)


def _summary(train_cfg: TrainConfig, sim_cfg: sim.SimConfig, trainer: Trainer,
             history: list[dict], final: EvalMetrics, naive: EvalMetrics, costs: dict,
             carry: TrainCarry, run_dir: Path | None) -> dict:
    """results.json's content; with run_dir the final actors are saved there too."""
    summary = {**results(train_cfg, sim_cfg, history, final, naive), "costs": costs,
               "mesh": dict(trainer.mesh.shape)}
    if run_dir:
        score = np.asarray(final.score).mean(axis=1)  # (S,)
        summary["actor"] = save_actors(run_dir, train_cfg.seed, carry.agent.actor_params, score)
    return summary


def results(train_cfg: TrainConfig, sim_cfg: sim.SimConfig, history: list[dict],
            final: EvalMetrics, naive: EvalMetrics) -> dict:
    """The run's summary (results.json): scores (epochs x seeds), samples, final evaluation."""
    score = np.asarray(final.score).mean(axis=1)  # (S,)
    per_vehicle = lambda x: np.asarray(x).mean(axis=(0, 1))  # (n,) over seeds and episodes
    return {
        "method": train_cfg.method,
        "seeds": list(range(train_cfg.seed, train_cfg.seed + train_cfg.seeds)),
        "epochs": [h["epoch"] for h in history],
        "final_score": float(score.mean()),
        "final_score_std": float(score.std()),
        "final_score_unshaped": float(np.asarray(final.score_unshaped).mean()),
        "scores": [h["score"] for h in history],
        "scores_unshaped": [h["score_unshaped"] for h in history],
        **{name: [h[name] for h in history] for name in COUNTS},
        **{f"final_{name}_per_seed": history[-1][f"{name}_per_seed"] if history else []
           for name in ("hf_samples", "lf_samples", "lf_samples_as_authors", "puzzles_found",
                        "puzzles_gated_out", "puzzles_solved")},
        "reaches_per_episode": float(per_vehicle(final.reaches).mean()),
        "crashes_per_episode": float(per_vehicle(final.crashes).mean()),
        "reaches_per_episode_by_vehicle": per_vehicle(final.reaches).tolist(),
        "crashes_per_episode_by_vehicle": per_vehicle(final.crashes).tolist(),
        "naive": {"score": float(np.mean(naive.score)),
                  "score_unshaped": float(np.mean(naive.score_unshaped)),
                  "reaches_per_episode": float(np.mean(naive.reaches)),
                  "crashes_per_episode": float(np.mean(naive.crashes))},
        "eval_episodes": train_cfg.eval_episodes,
        "wall_time_s": history[-1]["wall_time_s"] if history else 0.0,
        "wall_time_by_epoch": [h["wall_time_s"] for h in history],
        "reward": reward_settings(sim_cfg),
        "fidelity": [list(level) for level in train_cfg.schedule(sim_cfg)],
        "hf_level": fidelity.level_name(sim_cfg.n_laser, sim_cfg.substeps),
        "level_by_epoch": [h.get("level") for h in history],
        "samples_by_level": level_history(history, "samples_by_level_per_seed"),
        "stored_by_level": level_history(history, "stored_by_level_per_seed"),
    }


def _config_record(train_cfg: TrainConfig, sim_cfg: sim.SimConfig, sac_cfg: SACConfig,
                   mfs_cfg) -> dict:
    record = {"train": dataclasses.asdict(train_cfg), "sim": dataclasses.asdict(sim_cfg),
              "agent": dataclasses.asdict(sac_cfg)}
    if train_cfg.method != "sac":
        record["mfs"] = dataclasses.asdict(mfs_cfg)
    return json.loads(json.dumps(record))  # as it reads back from a checkpoint


def _resume_settings(config: dict) -> dict:
    """The settings a resumed run must share (how long and how often to save may change, but
    not the cycles with a search gate, which fades over them)."""
    mfs_cfg = config.get("mfs", {})
    gated = mfs_cfg.get("search_decay", 0) > 0 and mfs_cfg.get("search_fade", "cycle") == "cycle"
    scheduled = bool(config["train"].get("fidelity"))  # its levels end at fractions of cycles
    free = ("checkpoint_every", "keep_checkpoints") + (() if gated or scheduled else ("cycles",))
    train = {k: v for k, v in config["train"].items() if k not in free}
    speed = ("workers", "parallel_min")  # how the searches run, not what they find
    mfs = {k: v for k, v in mfs_cfg.items() if k not in speed}
    return {**config, "train": train, **({"mfs": mfs} if "mfs" in config else {})}


class CheckpointStore:
    """Orbax checkpoints of the whole TrainCarry (parameters, optimisers, replay buffer, RNG,
    counters) with the host's history as JSON, one per saved epoch."""

    def __init__(self, run_dir: Path, keep: int):
        import orbax.checkpoint as ocp
        self._ocp = ocp
        self.run_dir = Path(run_dir)
        self._manager = ocp.CheckpointManager(
            Path(run_dir, "checkpoints").absolute(),
            options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True))

    def latest(self) -> int | None:
        return self._manager.latest_step()

    def save(self, epoch: int, carry: TrainCarry, meta: dict) -> None:
        args = self._ocp.args
        self._manager.save(epoch, args=args.Composite(state=args.StandardSave(carry),
                                                      meta=args.JsonSave(meta)))

    def restore(self, like: TrainCarry) -> tuple[TrainCarry, dict]:
        """The latest checkpoint, laid out (shapes, dtypes, shardings) like `like`."""
        args = self._ocp.args
        abstract = jax.tree.map(self._ocp.utils.to_shape_dtype_struct, like)
        out = self._manager.restore(self.latest(), args=args.Composite(
            state=args.StandardRestore(abstract), meta=args.JsonRestore()))
        return out.state, out.meta

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()


def _write_metrics(path: Path, history: list[dict]) -> None:
    path.write_text("".join(json.dumps(record) + "\n" for record in history))


def _append_metrics(path: Path, record: dict) -> None:
    with path.open("a") as f:
        f.write(json.dumps(record) + "\n")


def _progress_bar(enabled: bool, train_cfg: TrainConfig, start_epoch: int):
    from tqdm.auto import tqdm
    return tqdm(total=train_cfg.cycles, initial=start_epoch * train_cfg.eval_every,
                unit="cycle", desc=f"{train_cfg.method} x{train_cfg.seeds}", disable=not enabled,
                dynamic_ncols=True)


def plot_scores(runs: list[dict], path: Path, title: str = "") -> None:
    """Score per epoch (mean and std over seeds), with and without shaping, one line per run
    (results dicts); the naive policy's evaluation score is drawn dashed for reference."""
    from matplotlib.figure import Figure  # not pyplot: a notebook's backend stays as it is

    fig = Figure(figsize=(10, 3.8), layout="constrained")
    axes = fig.subplots(1, 2)
    for ax, key, label in ((axes[0], "scores", "score"),
                           (axes[1], "scores_unshaped", "score without shaping")):
        for run in runs:
            scores = np.asarray(run[key], dtype=float)  # (epochs, seeds)
            mean, std = scores.mean(axis=1), scores.std(axis=1)
            line, = ax.plot(run["epochs"], mean, label=f"{run['method']} ({scores.shape[1]} "
                            f"seed{'s' if scores.shape[1] > 1 else ''})")
            ax.fill_between(run["epochs"], mean - std, mean + std, alpha=0.2,
                            color=line.get_color())
        naive = runs[0]["naive"]["score" if key == "scores" else "score_unshaped"]
        ax.axhline(naive, color="gray", linestyle="--", label="naive policy")
        ax.set_xlabel("epoch")
        ax.set_ylabel(f"evaluation {label}")
        ax.grid(alpha=0.3)
    axes[0].legend()
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=120)
