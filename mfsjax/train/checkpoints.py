"""Checkpoints and resume: orbax checkpoints of the whole carry with the host's history
(`CheckpointStore`), the settings a resumed run must share, and the metrics.jsonl writers."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax

from mfsjax import sim
from mfsjax.rollout import TrainCarry
from mfsjax.sac import SACConfig
from mfsjax.tally import Tally
from mfsjax.train.config import TrainConfig
from mfsjax.train.trainer import Trainer, seed_keys
from mfsjax.validation import ConfigError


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
