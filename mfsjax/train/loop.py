"""The training loop: `train` is the thin host loop between the trainer's pieces (evaluation,
metrics, checkpoints, progress), epoch by epoch and cycle by cycle at each cycle's fidelity
level.

How a cycle explores is the method's `Explorer` (`mfsjax.methods`: the registered method of
`TrainConfig.method` builds it from the trainer); the rest is shared.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mfsjax import fidelity
from mfsjax.loggers import Logger
from mfsjax.methods import EpochOutputs, Explorer
from mfsjax.rollout import TrainCarry, Trajectory
from mfsjax.rundir import hold
from mfsjax.sac import UpdateMetrics
from mfsjax.stopping import Stopped, StopSignals
from mfsjax.tally import LevelCounts, Tally, cost_record, sample_costs
from mfsjax.train.checkpoints import CheckpointStore, restore_or_init, write_metrics
from mfsjax.train.config import TrainConfig
from mfsjax.train.reporting import epoch_record, summary
from mfsjax.train.spec import RunSpec
from mfsjax.train.trainer import Trainer, make_trainers
from mfsjax.validation import ConfigError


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


def make_levels(trainers: tuple[Trainer, ...], spec: RunSpec) -> Levels:
    """The run's Levels: one explorer per distinct trainer (`Method.explorer`), initialised."""
    made = {}
    for trainer in trainers:
        if id(trainer) not in made:
            made[id(trainer)] = spec.method.explorer(trainer, spec)
            made[id(trainer)].init()
    lf = spec.sim.lf()
    return Levels(schedule=spec.train.schedule(spec.sim), trainers=trainers,
                  explorers=tuple(made[id(t)] for t in trainers), cycles=spec.train.cycles,
                  lf=fidelity.level_name(lf.n_laser, lf.substeps))


def train(spec: RunSpec, run_dir: Path | None = None, resume: bool = False,
          stop_after: int | None = None, progress: bool = True,
          trainer: Trainer | tuple[Trainer, ...] | None = None, overwrite: bool = False,
          logger: Logger | None = None) -> tuple[dict, TrainCarry]:
    """Train the run `spec` (its `spec.train.seeds` seeds together); returns (results dict,
    final TrainCarry).

    With run_dir: metrics.jsonl (one line per epoch), orbax checkpoints in checkpoints/, and
    each seed's final actor in actor_seed<seed>.msgpack, the best seed's (by final score) also
    in actor.msgpack, the file method=expert loads as its expert. resume continues from the
    newest checkpoint that restores there to exactly the uninterrupted result; the directory
    is held as `mfsjax.rundir.hold` holds it (one live run, no silent overwrite: resume or
    overwrite). stop_after ends this call after that many epochs in total (a checkpoint is
    saved), as a job with a time limit would; SIGTERM or SIGINT ends it after the epoch in
    progress, checkpointed, by raising `mfsjax.stopping.Stopped`.
    trainer: `make_trainers(spec)`' (one Trainer for a run with one level), None: made here.
    logger: a `mfsjax.loggers.Logger` handed each epoch's record after metrics.jsonl, at step
    = the epoch's cycles (None: none); the caller closes it.
    """
    if resume and run_dir is None:
        raise ConfigError("", "resume", resume, "with a run directory to resume from")
    run_dir = None if run_dir is None else Path(run_dir)
    with StopSignals() if run_dir is None else hold(run_dir, resume, overwrite) as stop:
        return _train(spec, run_dir, resume, stop_after, progress, trainer, logger, stop)


def _train(spec: RunSpec, run_dir: Path | None, resume: bool, stop_after: int | None,
           progress: bool, trainer, logger: Logger | None,
           stop: StopSignals) -> tuple[dict, TrainCarry]:
    """`train` once its run directory is held (stop: its signals)."""
    started = time.perf_counter()
    train_cfg = spec.train
    trainers = _trainers(trainer, spec)
    levels = make_levels(trainers, spec)
    trainer = trainers[0]  # its init and evaluation serve every level
    costs = sample_costs(spec.sim, train_cfg.c_hf_us, train_cfg.c_lf_us)
    store = CheckpointStore(run_dir, train_cfg.keep_checkpoints) if run_dir else None
    meta = {"config": spec.record()}
    try:
        carry, history, start_epoch, tally = restore_or_init(trainer, spec, store, meta, resume)
        stop.cycle = start_epoch * train_cfg.eval_every
        by_level = LevelCounts.from_record(history[-1]) if history else LevelCounts.zeros()
        wall_before = history[-1]["wall_time_s"] if history else 0.0
        clock = lambda: wall_before + time.perf_counter() - started
        if run_dir:
            write_metrics(run_dir / "metrics.jsonl", history)
        naive = jax.tree.map(lambda x: x[0], trainer.evaluate(carry.agent.actor_params, True))
        last_epoch = train_cfg.epochs if stop_after is None else min(stop_after,
                                                                     train_cfg.epochs)
        bar = _progress_bar(progress, train_cfg, start_epoch)
        eval_metrics = None
        try:
            for epoch in range(start_epoch + 1, last_epoch + 1):
                carry, tally, by_level, eval_metrics, record = _run_epoch(
                    levels, spec, carry, epoch, tally, by_level, costs, clock, bar)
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
    results = summary(spec, trainer, history, eval_metrics, naive, costs, carry, run_dir)
    if "init_agent" in meta:
        results["init_agent"] = meta["init_agent"]
    return results, carry


def _trainers(trainer, spec: RunSpec) -> tuple[Trainer, ...]:
    """The trainers passed in (one per level of the schedule; a lone Trainer for a run of
    one level), checked, or made."""
    if trainer is None:
        return make_trainers(spec)
    trainers = (trainer,) if isinstance(trainer, Trainer) else tuple(trainer)
    schedule = spec.train.schedule(spec.sim)
    if len(trainers) != len(schedule):
        raise ValueError(f"{len(trainers)} trainers for a schedule of {len(schedule)} levels "
                         f"({[level.name for level in schedule]}): pass make_trainers' output")
    for t, level in zip(trainers, schedule):
        if t.spec.train.method != spec.train.method or t.spec.settings() != spec.settings():
            raise ValueError(f"a trainer made for method {t.spec.train.method!r} with "
                             f"{t.spec.settings()}, for a run of {spec.train.method!r} with "
                             f"{spec.settings()}")
        if (t.env.cfg.n_laser, t.env.cfg.substeps) != (level.rays, level.substeps):
            raise ValueError(f"a trainer at {t.env.cfg.n_laser} rays and {t.env.cfg.substeps} "
                             f"sub-steps for the schedule's level {level.name}")
    return trainers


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


def _run_epoch(levels: Levels, spec: RunSpec, carry: TrainCarry, epoch: int, tally: Tally,
               by_level: LevelCounts, costs: dict, clock: Callable, bar):
    """Epoch `epoch` (counted from 1): its eval_every cycles, each at its level of the
    schedule, then the evaluation on the HF simulator -> carry, tally, by_level, EvalMetrics,
    the epoch's metrics.jsonl record (clock() -> its wall time)."""
    train_cfg = spec.train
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
                levels.trainers[index], levels.explorers[index], spec, carry, cycle, tally)
            by_level = _count(by_level, levels, index, before, tally, stored_before,
                              _stored(carry, train_cfg))
            cycle_records.append(cycle_metrics)
            if update_metrics is not None:
                update_records.append(update_metrics)
            bar.update(1)
    eval_metrics = levels.trainers[0].evaluate(carry.agent.actor_params, False)
    level = levels.schedule[levels.at(cycles[-1])].name
    record = epoch_record(epoch, carry, train_cfg, eval_metrics, cycle_records,
                           update_records, clock(), {**cost_record(tally, costs),
                                                     "level": level, **by_level.record()})
    return carry, tally, by_level, eval_metrics, record


def _run_cycle(trainer: Trainer, explorer: Explorer, spec: RunSpec, carry: TrainCarry,
               cycle: int, tally: Tally):
    """Training cycle `cycle`: the method explores, the trajectory is checked and stored, and
    once the warm-up is done the SAC updates run -> carry, tally, CycleMetrics, UpdateMetrics
    (None without updates)."""
    train_cfg = spec.train
    first_step = cycle * train_cfg.steps_per_cycle
    uniform = jnp.asarray(first_step < spec.sac.warmup_steps)
    carry, trajectory, tally = explorer.run_cycle(carry, cycle, uniform, tally)
    raise_if_nonfinite_actions(trajectory, cycle)
    cycle_metrics = trainer.cycle_metrics(trajectory)
    if not explorer.stores:
        carry = trainer.store_cycle(carry, trajectory)
    update_metrics = None
    warm = first_step + train_cfg.steps_per_cycle >= spec.sac.warmup_steps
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
        write_metrics(run_dir / "metrics.jsonl", history)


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
