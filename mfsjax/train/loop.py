"""The training loop: `train` is the thin host loop between the trainer's pieces (evaluation,
metrics, checkpoints, progress), epoch by epoch and cycle by cycle at each cycle's fidelity
level.

How a cycle explores is the method's `Explorer` (`mfsjax.rollout`, built from the trainer by
`EXPLORERS`): sac's rolls out with `rollout_chunk`, mfs's and expert's run the chunked MFS
rollout of `mfsjax.mfs`; the rest is shared.
"""

from __future__ import annotations

import functools
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mfsjax import fidelity, mfs, sim
from mfsjax.loggers import Logger
from mfsjax.mfs import MFSConfig
from mfsjax.rollout import EpochOutputs, Explorer, TrainCarry, Trajectory, sac_explorer
from mfsjax.rundir import RunLock, claim
from mfsjax.sac import SACConfig, UpdateMetrics
from mfsjax.stopping import Stopped, StopSignals
from mfsjax.tally import LevelCounts, Tally, cost_record, sample_costs
from mfsjax.train.checkpoints import (
    CheckpointStore,
    _config_record,
    _restore_or_init,
    _write_metrics,
)
from mfsjax.train.config import TrainConfig, check_compatible
from mfsjax.train.reporting import _epoch_record, _summary
from mfsjax.train.trainer import Trainer, make_trainers
from mfsjax.validation import ConfigError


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
          mfs_cfg: MFSConfig | None = None, overwrite: bool = False,
          logger: Logger | None = None) -> tuple[dict, TrainCarry]:
    """Train `train_cfg.seeds` seeds together; returns (results dict, final TrainCarry).

    With run_dir: metrics.jsonl (one line per epoch), orbax checkpoints in checkpoints/, and
    each seed's final actor in actor_seed<seed>.msgpack, the best seed's (by final score) also
    in actor.msgpack, the file method=expert loads as its expert. resume continues from the
    newest checkpoint that restores there to exactly the uninterrupted result; a directory
    that holds a run is refused unless resume or overwrite (start over), and one live run
    holds it at a time (`mfsjax.rundir`). stop_after ends this call after that many epochs in
    total (a checkpoint is saved), as a job with a time limit would; SIGTERM or SIGINT ends it
    after the epoch in progress, checkpointed, by raising `mfsjax.stopping.Stopped`.
    trainer: `make_trainers`' (one Trainer for a run with one level), None: made here.
    mfs_cfg: the `mfsjax.mfs.MFSConfig` of methods mfs and expert (None: the default one).
    logger: a `mfsjax.loggers.Logger` handed each epoch's record after metrics.jsonl, at step
    = the epoch's cycles (None: none); the caller closes it.
    """
    mfs_cfg = MFSConfig() if mfs_cfg is None else mfs_cfg
    check_compatible(train_cfg, sim_cfg, sac_cfg, mfs_cfg)
    if resume and run_dir is None:
        raise ConfigError("", "resume", resume, "with a run directory to resume from")
    if run_dir is None:
        return _train(train_cfg, sim_cfg, sac_cfg, None, False, stop_after, progress, trainer,
                      mfs_cfg, logger)
    with RunLock(run_dir) as lock:
        if lock.taken_over:
            print(f"took over {lock.path} from process {lock.taken_over}, which is gone",
                  file=sys.stderr)
        removed = claim(run_dir, resume, overwrite)
        if removed:
            print(f"overwrite=true: removed {', '.join(removed)} from {run_dir}", file=sys.stderr)
        return _train(train_cfg, sim_cfg, sac_cfg, Path(run_dir), resume, stop_after, progress,
                      trainer, mfs_cfg, logger)


def _train(train_cfg: TrainConfig, sim_cfg: sim.SimConfig, sac_cfg: SACConfig,
           run_dir: Path | None, resume: bool, stop_after: int | None, progress: bool, trainer,
           mfs_cfg: MFSConfig, logger: Logger | None = None) -> tuple[dict, TrainCarry]:
    """`train` once its run directory is claimed."""
    started = time.perf_counter()
    trainers = _trainers(trainer, train_cfg, sim_cfg, sac_cfg, mfs_cfg)
    levels = make_levels(trainers, train_cfg, sim_cfg, mfs_cfg, sac_cfg)
    trainer = trainers[0]  # its init and evaluation serve every level
    costs = sample_costs(sim_cfg, train_cfg.c_hf_us, train_cfg.c_lf_us)
    store = CheckpointStore(run_dir, train_cfg.keep_checkpoints) if run_dir else None
    meta = {"config": _config_record(train_cfg, sim_cfg, sac_cfg, mfs_cfg)}
    try:
        with StopSignals() as stop:
            carry, history, start_epoch, tally = _restore_or_init(trainer, train_cfg, store,
                                                                  meta, resume)
            stop.cycle = start_epoch * train_cfg.eval_every
            by_level = LevelCounts.from_record(history[-1]) if history else LevelCounts.zeros()
            wall_before = history[-1]["wall_time_s"] if history else 0.0
            clock = lambda: wall_before + time.perf_counter() - started
            if run_dir:
                _write_metrics(run_dir / "metrics.jsonl", history)
            naive = jax.tree.map(lambda x: x[0],
                                 trainer.evaluate(carry.agent.actor_params, True))
            last_epoch = train_cfg.epochs if stop_after is None else min(stop_after,
                                                                         train_cfg.epochs)
            bar = _progress_bar(progress, train_cfg, start_epoch)
            eval_metrics = None
            try:
                for epoch in range(start_epoch + 1, last_epoch + 1):
                    carry, tally, by_level, eval_metrics, record = _run_epoch(
                        levels, train_cfg, sac_cfg, carry, epoch, tally, by_level, costs, clock,
                        bar)
                    history.append(record)
                    _report_epoch(bar, history, run_dir)
                    if logger is not None:
                        logger.log(record, record["cycles"])
                    stop.cycle, stop.armed = epoch * train_cfg.eval_every, True
                    due = _checkpoint_due(train_cfg, epoch, last_epoch) or stop.requested
                    if store and due:
                        store.save(epoch, carry, {**meta, "epoch": epoch, "history": history})
                    if stop.requested:
                        raise Stopped(stop.requested, stop.cycle)
            finally:
                bar.close()
    finally:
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


def _report_epoch(bar, history: list[dict], run_dir: Path | None) -> None:
    """The last epoch's score (and, where a search ran, the puzzles solved) on the progress
    bar, metrics.jsonl rewritten with it."""
    record = history[-1]
    bar.set_postfix(score=f"{record['score_mean']:.1f}", **(
        {"solved": f"{record['puzzles_solved']}/{record['puzzles_found']}"}
        if record["lf_samples"] else {}))
    if run_dir:
        _write_metrics(run_dir / "metrics.jsonl", history)


def _checkpoint_due(train_cfg: TrainConfig, epoch: int, last_epoch: int) -> bool:
    """Every checkpoint_every epochs, and at this call's last epoch."""
    return epoch == last_epoch or bool(train_cfg.checkpoint_every
                                       and epoch % train_cfg.checkpoint_every == 0)


def _progress_bar(enabled: bool, train_cfg: TrainConfig, start_epoch: int):
    """tqdm's notebook widget where ipywidgets can draw it (tqdm.auto warns and falls back to
    text without it), the text bar elsewhere."""
    import importlib.util

    if importlib.util.find_spec("ipywidgets") is not None:
        from tqdm.auto import tqdm
    else:
        from tqdm import tqdm
    return tqdm(total=train_cfg.cycles, initial=start_epoch * train_cfg.eval_every,
                unit="cycle", desc=f"{train_cfg.method} x{train_cfg.seeds}", disable=not enabled,
                dynamic_ncols=True)
