"""The loggers (`mfsjax.loggers`): what each backend wrote, read back from its own files
(TensorBoard's event file, an offline W&B run's .wandb log), that train() hands each epoch's
record to its logger, and the runner's one-line error for a bad `logger=`."""

import json
import os
import struct
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from mfsjax.loggers import LoggerUnavailable, check_kind, make_logger, scalars
from mfsjax.tally import LevelCounts, Tally, cost_record
from mfsjax.train.config import TrainConfig
from mfsjax.train.reporting import epoch_record
from mfsjax.validation import ConfigError

ROOT = Path(__file__).resolve().parents[1]
CONFIG = {"method": "sac", "seeds": 2, "train": {"cycles": 6, "fidelity": []},
          "sim": {"n_laser": 8}, "mfs": {"expert_path": None}}
COSTS = {"c_hf_us": 2.0, "c_lf_us": 0.5}


def stand_in_record(epoch: int, score: float) -> dict:
    """A metrics.jsonl record as `epoch_record` makes it for 2 seeds (no training: the
    metrics are stand-ins), the seeds' scores score -+ 1."""
    cfg = TrainConfig(seeds=2, cycles=6, eval_every=2, steps_per_cycle=20, num_envs=2)
    per_episode = np.array([[score - 1, score - 1], [score + 1, score + 1]])  # (S, episodes)
    vehicles = np.full((2, 2, 3), 0.5)  # (S, episodes, vehicles)
    eval_metrics = SimpleNamespace(score=per_episode, score_unshaped=per_episode - 2,
                                   reaches=vehicles, crashes=vehicles / 2)
    cycle = SimpleNamespace(reward=1.5, reaches=0.25, crashes=0.125)
    update = SimpleNamespace(critic_loss=0.5, actor_loss=-1.0, temperature_loss=0.1,
                             temperature=0.2, entropy=-2.0, q=3.0)
    hf = np.full(2, 80 * epoch)
    carry = SimpleNamespace(env_steps=hf // 2, agent=SimpleNamespace(updates=np.full(2, epoch)))
    tally = Tally.zeros(2)._replace(hf_samples=hf, lf_samples=np.array([0, 10 * epoch]))
    levels = LevelCounts.zeros().add("8x2", samples=hf, stored=hf)
    counts = {**cost_record(tally, COSTS), "level": "8x2", **levels.record()}
    return epoch_record(epoch, carry, cfg, eval_metrics, [cycle], [update], 1.0 * epoch, counts)


RECORDS = [stand_in_record(1, 2.0), stand_in_record(2, 5.0)]


def test_scalars_flatten_and_log_each_per_seed_list_once():
    got = scalars(RECORDS[1])
    assert got["score_mean"] == 5.0 and got["critic_loss"] == 0.5 and got["cycles"] == 4
    assert got["samples_by_level/8x2"] == 160 and got["stored_by_level/8x2"] == 160
    assert got["lf_samples"] == 10.0 and got["reaches_per_episode"] == 0.5
    for key in ("score", "score_unshaped", "hf_samples_per_seed", "level",
                "samples_by_level_per_seed/8x2", "stored_by_level_per_seed/8x2"):
        assert key not in got, key
    assert all(isinstance(v, float) for v in got.values())


def test_bad_kind_and_missing_package_are_one_line(monkeypatch):
    with pytest.raises(ConfigError) as error:
        check_kind("nope")
    assert str(error.value) == ("logger='nope' is invalid: allowed one of "
                                "('none', 'tensorboard', 'wandb')")
    monkeypatch.setattr("importlib.util.find_spec", lambda name: None)
    with pytest.raises(LoggerUnavailable, match=r"^logger=wandb needs the wandb package: "
                                                r"pip install 'mfsjax\[wandb\]'$"):
        check_kind("wandb")


def test_importing_mfsjax_imports_no_backend():
    code = ("import sys, mfsjax, mfsjax.train, mfsjax.loggers, experiments.conf; "
            "print(sorted(m for m in ('tensorboardX', 'wandb') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert out.stdout.strip() == "[]", out.stderr[-2000:]


def tfrecords(path: Path):
    """The records of a TFRecord file (length, its CRC, data, its CRC; CRCs not checked)."""
    data, at = path.read_bytes(), 0
    while at < len(data):
        (length,) = struct.unpack("<Q", data[at:at + 8])
        yield data[at + 12:at + 12 + length]
        at += 12 + length + 4


def test_tensorboard_writes_the_scalars_at_their_cycles(tmp_path):
    pytest.importorskip("tensorboardX")
    from tensorboardX.proto.event_pb2 import Event

    with make_logger("tensorboard", tmp_path, CONFIG, "sac") as logger:
        for record in RECORDS:
            logger.log(record, record["cycles"])
    files = list((tmp_path / "tensorboard" / "sac").glob("events.out.tfevents.*"))
    assert len(files) == 1
    scalars_at, tags = {}, set()
    for raw in tfrecords(files[0]):
        event = Event.FromString(raw)
        for value in event.summary.value:
            tags.add(value.tag)
            if value.HasField("simple_value"):
                scalars_at.setdefault(value.tag, []).append((event.step, value.simple_value))
    assert scalars_at["score_mean"] == [(2, 2.0), (4, 5.0)]
    assert scalars_at["samples_by_level/8x2"] == [(2, 80.0), (4, 160.0)]
    assert scalars_at["reaches_per_episode"] == [(2, 0.5), (4, 0.5)]
    assert {"_hparams_/experiment", "_hparams_/session_start_info",
            "_hparams_/session_end_info"} <= tags
    assert any(tag.startswith("config") for tag in tags)


def wandb_records(path: Path):
    """The protobuf Records of a .wandb file: a 7-byte header, then LevelDB log blocks of
    32 KiB (each chunk: CRC, length, type FULL/FIRST/MIDDLE/LAST, data; CRCs not checked)."""
    from wandb.proto.wandb_internal_pb2 import Record

    data, block = path.read_bytes(), 32768
    assert data[:4] == b":W&B", data[:7]
    at, pending = 7, b""
    while at + 7 <= len(data):
        if block - at % block < 7:  # a block's trailer: too short for a chunk header
            at += block - at % block
            continue
        length, kind = struct.unpack("<HB", data[at + 4:at + 7])
        chunk, at = data[at + 7:at + 7 + length], at + 7 + length
        if kind == 0:  # zero padding
            continue
        pending = chunk if kind in (1, 2) else pending + chunk
        if kind in (1, 4):
            yield Record.FromString(pending)


def test_wandb_offline_run_holds_the_history_and_config(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    for name, value in {"WANDB_MODE": "offline", "WANDB_SILENT": "true",
                        "WANDB_DISABLE_GIT": "true", "WANDB_CONFIG_DIR": str(tmp_path / "cfg"),
                        "WANDB_CACHE_DIR": str(tmp_path / "cache")}.items():
        monkeypatch.setenv(name, value)
    run_dir = tmp_path / "run"
    with make_logger("wandb", run_dir, CONFIG, "sac") as logger:
        for record in RECORDS:
            logger.log(record, record["cycles"])
    files = list((run_dir / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(files) == 1, list((run_dir / "wandb").rglob("*"))
    history, config, run = {}, {}, None
    for record in wandb_records(files[0]):
        kind = record.WhichOneof("record_type")
        if kind == "history":
            values = {item.key or "/".join(item.nested_key): json.loads(item.value_json)
                      for item in record.history.item}
            history[record.history.step.num] = values
        elif kind == "run":
            run = record.run
            config.update({item.key: json.loads(item.value_json)
                           for item in record.run.config.update})
    assert sorted(history) == [2, 4]
    assert history[4]["score_mean"] == 5.0 and history[2]["samples_by_level/8x2"] == 80
    assert history[4]["reaches_per_episode"] == 0.5 and "score" not in history[4]
    assert run.display_name == "run-sac" and run.run_group == "run"
    assert config["train"] == {"cycles": 6, "fidelity": []} and config["method"] == "sac"


def test_runner_refuses_an_unknown_logger_in_one_line(tmp_path):
    out = subprocess.run([sys.executable, "-m", "experiments.run", "experiment=train",
                          "logger=nope", f"hydra.run.dir={tmp_path}"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert out.returncode == 2
    assert out.stderr == ("error: logger='nope' is invalid: allowed one of "
                          "('none', 'tensorboard', 'wandb')\n"), out.stderr[-2000:]
    assert not (tmp_path / "config.yaml").exists()
