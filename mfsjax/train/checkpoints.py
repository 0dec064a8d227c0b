"""Checkpoints and resume: orbax checkpoints of the whole carry with the host's history
(`CheckpointStore`), the settings a resumed run must share, and the metrics.jsonl writers."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

from mfsjax.rollout import TrainCarry
from mfsjax.rundir import RunDirError, differences, write_atomic
from mfsjax.sac import AgentState
from mfsjax.tally import Tally
from mfsjax.train.spec import RunSpec
from mfsjax.train.trainer import Trainer, seed_keys
from mfsjax.validation import ConfigError


class CheckpointError(RunDirError):
    """No checkpoint could be restored, or one could not be written; one line."""


def restore_or_init(trainer: Trainer, spec: RunSpec, store, meta: dict,
                    resume: bool) -> tuple[TrainCarry, list[dict], int, Tally]:
    """A fresh carry (its agent `TrainConfig.init_agent`'s where that is set), or with resume
    the newest checkpoint that restores, refused when it was made with other settings
    (`RunSpec.resume_view`) -> carry, history (the epochs' records), epochs done, tally. meta
    gains "init_agent", what the agent was loaded from (`load_agent`), where it was."""
    seeds = spec.train.seeds
    carry = trainer.init(seed_keys(spec.train))
    if not (resume and store.latest() is not None):
        if spec.train.init_agent:
            agent, meta["init_agent"] = load_agent(spec.train.init_agent, carry.agent)
            carry = trainer.shard(carry.replace(agent=agent))
        return carry, [], 0, Tally.zeros(seeds)
    carry, saved = store.restore(carry)
    if "init_agent" in saved:
        meta["init_agent"] = saved["init_agent"]
    changed = differences(spec.resume_view(saved["config"]), spec.resume_view(meta["config"]))
    if changed:
        raise RunDirError(f"resume=true: the run in {store.run_dir} has other settings: "
                          f"{'; '.join(changed)} (train.checkpoint_every, keep_checkpoints and, "
                          f"without a search gate or fidelity schedule, cycles may change)")
    history = saved["history"]
    tally = Tally.from_record(history[-1]) if history else Tally.zeros(seeds)
    return carry, history, saved["epoch"], tally


def load_agent(run_dir: str, like: AgentState) -> tuple[AgentState, dict]:
    """The SAC agent (parameters, targets, temperature, optimisers, update count) of the
    newest checkpoint in run_dir, laid out like `like` (S seeds): the run's S seeds, or one
    given to every seed. Its environments, buffer and method state are not read, so it may
    come from a run with other vehicles or another scene, as long as the networks match.
    Returns the agent and a record of it: run_dir, its epoch and its HF samples per seed."""
    import orbax.checkpoint as ocp
    fail = lambda why: ConfigError("TrainConfig", "init_agent", run_dir,
                                   f"a run directory whose newest checkpoint holds an agent "
                                   f"like this run's ({why})")
    if not Path(run_dir, "checkpoints").is_dir():
        raise fail("it has no checkpoints/ folder")
    manager = ocp.CheckpointManager(Path(run_dir, "checkpoints").absolute(),
                                    options=ocp.CheckpointManagerOptions(create=False))
    try:
        step = manager.latest_step()
        if step is None:
            raise fail("it holds no checkpoint")
        with _held_stderr():
            out = manager.restore(step, args=ocp.args.Composite(
                state=ocp.args.StandardRestore(), meta=ocp.args.JsonRestore()))
    except ConfigError:
        raise
    except Exception as error:  # noqa: BLE001 - any unreadable file means the same
        raise fail(_reason(error)) from None
    finally:
        manager.close()
    seeds = np.shape(like.log_alpha)[0]
    leaves = []
    for path, mine in jax.tree_util.tree_leaves_with_path(like):
        name = jax.tree_util.keystr(path)
        theirs = _saved_leaf(out.state["agent"], path)
        if theirs is None:
            raise fail(f"no {name} there")
        theirs = np.asarray(theirs)
        if theirs.shape[:1] == (1,) and seeds > 1:
            theirs = np.repeat(theirs, seeds, axis=0)
        if theirs.shape != np.shape(mine) or theirs.dtype != np.dtype(mine.dtype):
            raise fail(f"{name} is {theirs.dtype}{list(theirs.shape)} there, "
                       f"{np.dtype(mine.dtype)}{list(np.shape(mine))} here; the same networks "
                       f"and observations, for {seeds} seeds or 1")
        leaves.append(theirs)
    agent = jax.tree.unflatten(jax.tree.structure(like), leaves)
    history = out.meta.get("history") or [{}]
    return agent, {"run_dir": str(run_dir), "epoch": out.meta.get("epoch"),
                   "hf_samples_per_seed": history[-1].get("hf_samples_per_seed")}


def _saved_leaf(saved, path):
    """The leaf at `path` (a key path of the carry's tree) in a checkpoint restored without a
    target, where dataclasses and named tuples read back as dicts and tuples as lists; None
    where it has none."""
    for key in path:
        name = next(getattr(key, attr) for attr in ("key", "name", "idx") if hasattr(key, attr))
        if isinstance(saved, list | tuple) and isinstance(name, int) and name < len(saved):
            saved = saved[name]
        elif isinstance(saved, dict) and str(name) in saved:
            saved = saved[str(name)]
        else:
            return None
    return saved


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
        """Checkpoint `epoch` (orbax writes it aside and renames it when whole, so a failed
        write leaves the previous checkpoints as they were); a failed write raises a one-line
        CheckpointError."""
        args = self._ocp.args
        meta = {**meta, "digest": carry_digest(carry)}
        try:
            self._manager.save(epoch, args=args.Composite(state=args.StandardSave(carry),
                                                          meta=args.JsonSave(meta)))
            self._manager.wait_until_finished()
        except OSError as error:
            raise CheckpointError(f"checkpoint {epoch} could not be written to "
                                  f"{self._manager.directory}: {_reason(error)}; the earlier "
                                  f"checkpoints are as they were") from None

    def restore(self, like: TrainCarry) -> tuple[TrainCarry, dict]:
        """The newest checkpoint that restores, laid out (shapes, dtypes, shardings) like
        `like`: one that does not is reported in one line and removed (its epochs are run
        again, to the same result); none restoring raises a one-line CheckpointError."""
        args = self._ocp.args
        abstract = jax.tree.map(self._ocp.utils.to_shape_dtype_struct, like)
        steps = sorted(self._manager.all_steps(), reverse=True)
        for i, step in enumerate(steps):
            try:
                with _held_stderr():
                    out = self._manager.restore(step, args=args.Composite(
                        state=args.StandardRestore(abstract), meta=args.JsonRestore()))
                if out.meta.get("digest") != carry_digest(out.state):
                    raise ValueError("its arrays differ from the digest saved with them")
                return out.state, out.meta
            except Exception as error:  # noqa: BLE001 - any unreadable file means the same
                _quiet_closed_loop()
                older = f"resuming from checkpoint {steps[i + 1]}" if i + 1 < len(steps) else (
                    "no older checkpoint")
                print(f"checkpoint {step} in {self._manager.directory} cannot be restored "
                      f"({_reason(error)}); removed it, {older}", file=sys.stderr, flush=True)
                self._manager.delete(step)
        raise CheckpointError(f"no checkpoint in {self._manager.directory} can be restored, so "
                              f"resume=true has nothing to continue (overwrite=true starts over)")

    def close(self) -> None:
        self._manager.wait_until_finished()
        self._manager.close()


def carry_digest(carry: TrainCarry) -> str:
    """sha256 of every array of the carry: a checkpoint whose bytes changed restores to
    another digest, which the readers of its files do not always notice."""
    digest = hashlib.sha256()
    for leaf in jax.tree.leaves(jax.device_get(carry)):
        digest.update(np.ascontiguousarray(leaf).tobytes())
    return digest.hexdigest()


@contextlib.contextmanager
def _held_stderr():
    """File descriptor 2 sent to a scratch file while orbax reads a checkpoint: on a damaged
    one tensorstore's callbacks print tracebacks ("Event loop is closed") into a closed event
    loop that say nothing the one-line reason does not; what the read raises still raises."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile() as scratch:
        os.dup2(scratch.fileno(), 2)
        try:
            yield
        finally:
            time.sleep(0.05)  # the callbacks of a failed read finish on their own threads
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


def _quiet_closed_loop() -> None:
    """Drop the "Event loop is closed" errors that a failed read's late callbacks raise where
    nothing can catch them (sys.unraisablehook); every other one still reaches the old hook."""
    previous = sys.unraisablehook
    if getattr(previous, "quiet_closed_loop", False):
        return

    def hook(unraisable):
        if not (isinstance(unraisable.exc_value, RuntimeError)
                and str(unraisable.exc_value) == "Event loop is closed"):
            previous(unraisable)
    hook.quiet_closed_loop = True
    sys.unraisablehook = hook


def _reason(error: Exception) -> str:
    """An exception in a few words: its type and the start of its message's first line."""
    if isinstance(error, OSError) and error.strerror:
        return f"{error.strerror}, errno {error.errno}"
    text = str(error).strip().splitlines()
    first = text[0] if text else ""
    return type(error).__name__ + (f": {first[:70]}{'...' if len(first) > 70 else ''}"
                                   if first else "")


def write_metrics(path: Path, history: list[dict]) -> None:
    """metrics.jsonl rewritten whole from the history: never an epoch twice, never half."""
    write_atomic(path, "".join(json.dumps(record) + "\n" for record in history))
