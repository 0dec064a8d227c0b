"""Faults a run directory meets: half-written files, a second run, a finished run's directory,
a killed run's lock, a changed configuration, signals."""

import errno
import os
import signal
import subprocess
import sys
import time

import pytest

from mfsjax import rundir
from mfsjax.rundir import RunDirError, RunLock, claim, differences, write_atomic
from mfsjax.stopping import Stopped, StopSignals


def test_a_failed_write_leaves_the_old_file_whole(tmp_path, monkeypatch):
    path = tmp_path / "results.json"
    write_atomic(path, "old")

    def full(*args):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(rundir.os, "fsync", full)
    with pytest.raises(OSError, match="No space left"):
        write_atomic(path, "new" * 1000)
    assert path.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]  # no temporary left


def test_a_directory_holding_a_run_is_refused_unless_resumed_or_overwritten(tmp_path):
    assert claim(tmp_path, resume=False, overwrite=False) == []  # empty: fine
    (tmp_path / "metrics.jsonl").write_text("{}\n")
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "actor.msgpack").write_bytes(b"x")
    (tmp_path / "config.yaml").write_text("kept")
    with pytest.raises(RunDirError) as error:
        claim(tmp_path, resume=False, overwrite=False)
    assert str(error.value) == (f"{tmp_path} holds a run (metrics.jsonl, checkpoints, "
                                f"actor.msgpack): resume=true continues it, overwrite=true "
                                f"starts over")
    assert claim(tmp_path, resume=True, overwrite=False) == []
    assert (tmp_path / "metrics.jsonl").exists()
    with pytest.raises(RunDirError, match="together are invalid"):
        claim(tmp_path, resume=True, overwrite=True)
    assert claim(tmp_path, resume=False, overwrite=True) == ["metrics.jsonl", "checkpoints",
                                                             "actor.msgpack"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["config.yaml"]


HOLD = "import sys, time; from mfsjax.rundir import RunLock\nwith RunLock(sys.argv[1]):\n" \
       "    print('locked', flush=True); time.sleep(60)"


def _holder(run_dir):
    process = subprocess.Popen([sys.executable, "-c", HOLD, str(run_dir)],
                               stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == "locked"
    return process


def test_a_second_live_run_is_refused_and_a_killed_runs_lock_taken_over(tmp_path):
    holder = _holder(tmp_path)
    try:
        with pytest.raises(RunDirError) as error:
            RunLock(tmp_path).__enter__()
        assert f"is in use by process {holder.pid}@" in str(error.value)
        assert "\n" not in str(error.value)
    finally:
        holder.kill()
        holder.wait()
    with RunLock(tmp_path) as lock:  # SIGKILL left the file; the kernel dropped the lock
        assert lock.taken_over.startswith(f"{holder.pid}@")
    with RunLock(tmp_path) as lock:  # a clean exit leaves nothing to take over
        assert lock.taken_over is None


def test_differences_name_each_field_with_both_values():
    saved = {"sim": {"n_laser": 8, "n_vehicles": 3}, "train": {"cycles": 6}}
    now = {"sim": {"n_laser": 32, "n_vehicles": 3}, "train": {"cycles": 6, "new": 1}}
    assert differences(saved, now) == ["sim.n_laser: 32 now, 8 in the run",
                                       "train.new: 1 now, (missing) in the run"]


def test_a_signal_before_the_first_epoch_stops_at_once_and_later_ones_wait():
    with StopSignals(cycle=4) as stop:
        with pytest.raises(Stopped) as stopped:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)  # the handler runs here
        assert str(stopped.value) == "stopped by SIGTERM at cycle 4; resume with resume=true"
        assert stopped.value.exit_code == 143
    with StopSignals() as stop:
        stop.armed = True
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(0.1)
        assert stop.requested == signal.SIGINT and Stopped(stop.requested, 0).exit_code == 130
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored
