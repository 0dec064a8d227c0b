"""Where a run's epochs go besides metrics.jsonl: TensorBoard or Weights & Biases (`logger=`).

`make_logger(kind, run_dir, config, name)` builds one `Logger` for one training run (one
method); `train(..., logger=...)` calls its `log(record, step)` after each epoch with the
epoch's metrics.jsonl record (`mfsjax.train.reporting.epoch_record`) and step = the epoch's
training cycles, and whoever made the logger closes it. What is logged is `scalars(record)`:
the record's numbers, nested dicts flattened (`samples_by_level/128x10`), and each per-seed
list as its mean over seeds, once: a list whose mean the record already holds (`score` beside
`score_mean`, `hf_samples_per_seed` beside `hf_samples`) is left out; strings (`level`) too.

The backends' packages are optional extras, imported only when such a logger is made, so
`import mfsjax` imports neither: `pip install 'mfsjax[tensorboard]'` (tensorboardX, which
writes event files without TensorFlow or torch) or `'mfsjax[wandb]'`.
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
from pathlib import Path

import numpy as np

from mfsjax.validation import ConfigError

KINDS = ("none", "tensorboard", "wandb")
PACKAGES = {"tensorboard": "tensorboardX", "wandb": "wandb"}  # kind -> the module it imports
HPARAM_METRICS = ("score_mean", "score_unshaped_mean")  # TensorBoard's hparams table columns


class LoggerUnavailable(ImportError):
    """A logger whose package is not installed; its message is one line naming the extra."""


class Logger:
    """Takes each epoch's record (`log`) and is closed once at the end (`close`); as a
    context manager it closes on leaving, marked failed where an exception left it."""

    def log(self, record: dict, step: int) -> None:
        """One epoch's metrics.jsonl record at step (its training cycles so far)."""

    def close(self, failed: bool = False) -> None:
        """Flush and release what the logger holds; failed: the run ended by an exception."""

    def __enter__(self) -> Logger:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(failed=exc_type is not None)


def check_kind(kind: str) -> None:
    """Refuse a kind that is not one of KINDS (ConfigError) or whose package is not installed
    (LoggerUnavailable), without importing it: the runner calls this before anything runs."""
    if kind not in KINDS:
        raise ConfigError("", "logger", kind, f"one of {KINDS}")
    if kind in PACKAGES and importlib.util.find_spec(PACKAGES[kind]) is None:
        raise LoggerUnavailable(_missing(kind))


def _missing(kind: str) -> str:
    return (f"logger={kind} needs the {PACKAGES[kind]} package: "
            f"pip install 'mfsjax[{kind}]'")


def _import(kind: str):
    try:
        return importlib.import_module(PACKAGES[kind])
    except ImportError:
        raise LoggerUnavailable(_missing(kind)) from None


def make_logger(kind: str, run_dir: Path, config: dict, name: str) -> Logger:
    """The `kind` logger of one training run named `name` (its method) in run_dir, with the
    run's resolved config as its hyperparameters: none logs nothing; tensorboard writes event
    files to run_dir/tensorboard/<name>; wandb starts a run in run_dir/wandb, named
    `<run dir name>-<name>` and grouped by run dir, its mode from WANDB_MODE (offline: no
    network; `wandb sync` uploads it later)."""
    check_kind(kind)
    if kind == "tensorboard":
        return TensorBoardLogger(Path(run_dir) / "tensorboard" / name, config)
    if kind == "wandb":
        return WandbLogger(Path(run_dir), config, name)
    return Logger()


def scalars(record: dict) -> dict[str, float]:
    """An epoch record's loggable scalars (the module docstring says which)."""
    flat = flatten(record)
    numbers = {key: float(v) for key, v in flat.items() if _is_number(v)}
    for key, value in flat.items():
        if not isinstance(value, list) or not value or not all(map(_is_number, value)):
            continue
        mean_key = "/".join(part.removesuffix("_per_seed") for part in key.split("/"))
        if mean_key not in numbers and f"{mean_key}_mean" not in numbers:
            numbers[mean_key] = float(np.mean(value))
    return numbers


def flatten(tree: dict, prefix: str = "") -> dict:
    """Nested dicts as one dict with `/`-joined keys; other values as they are."""
    flat = {}
    for key, value in tree.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, f"{path}/"))
        else:
            flat[path] = value
    return flat


def _is_number(value) -> bool:
    return (isinstance(value, (int, float, np.integer, np.floating))
            and not isinstance(value, bool) and math.isfinite(value))


def hparams(config: dict) -> dict:
    """The flattened config as TensorBoard's hparams take it: numbers, strings and bools
    as they are, anything else (lists, None) as its text."""
    return {key: value if isinstance(value, (bool, int, float, str)) else str(value)
            for key, value in flatten(config).items()}


class TensorBoardLogger(Logger):
    """Event files in logdir (tensorboardX). The writer opens at the first record with
    purge_step = its step, so that a resumed or overwritten run's TensorBoard drops the
    events an earlier run wrote from there on; the config goes with it as hparams and text."""

    def __init__(self, logdir: Path, config: dict):
        self._module = _import("tensorboard")
        self.logdir, self.config, self.writer = Path(logdir), config, None

    def log(self, record: dict, step: int) -> None:
        if self.writer is None:
            self._open(step)
        for key, value in scalars(record).items():
            self.writer.add_scalar(key, value, step)
        self.writer.flush()

    def _open(self, step: int) -> None:
        from tensorboardX.summary import hparams as hparams_summaries
        self.writer = self._module.SummaryWriter(logdir=str(self.logdir), purge_step=step)
        experiment, start, self._end = hparams_summaries(hparams(self.config),
                                                         dict.fromkeys(HPARAM_METRICS))
        for summary in (experiment, start):
            self.writer.file_writer.add_summary(summary, step)
        text = json.dumps(self.config, indent=2, default=str)
        self.writer.add_text("config", "".join(f"    {line}\n" for line in text.splitlines()),
                             step)  # indented: Markdown's code block

    def close(self, failed: bool = False) -> None:
        if self.writer is not None:
            if not failed:
                self.writer.file_writer.add_summary(self._end)
            self.writer.close()
            self.writer = None


class WandbLogger(Logger):
    """One W&B run (wandb.init in run_dir, config=the run's config); each record's scalars go
    to its history at step, and close() finishes it (exit code 1 where the run failed)."""

    def __init__(self, run_dir: Path, config: dict, name: str):
        wandb = _import("wandb")
        run_dir.mkdir(parents=True, exist_ok=True)
        self.run = wandb.init(dir=str(run_dir), name=f"{run_dir.name}-{name}",
                              group=run_dir.name, job_type=name, config=config,
                              mode=os.environ.get("WANDB_MODE"))

    def log(self, record: dict, step: int) -> None:
        self.run.log(scalars(record), step=step)

    def close(self, failed: bool = False) -> None:
        if self.run is not None:
            self.run.finish(exit_code=1 if failed else 0)
            self.run = None
