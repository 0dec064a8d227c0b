"""Faults a run directory meets: half-written files, a second run, a finished run's directory,
a killed run's lock, a changed configuration, signals."""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import orbax.checkpoint as ocp
import pytest

from mfsjax import rundir
from mfsjax.rundir import RunDirError, RunLock, claim, differences, write_atomic
from mfsjax.stopping import Stopped, StopSignals
from mfsjax.train import RunSpec, make_trainer, train
from mfsjax.train.checkpoints import CheckpointError
from tests.test_train import SAC_CFG, SIM, TRAIN  # its shapes, protocol and compiled programs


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
    (tmp_path / "tensorboard" / "sac").mkdir(parents=True)
    (tmp_path / "actor.msgpack").write_bytes(b"x")
    (tmp_path / "config.yaml").write_text("kept")
    with pytest.raises(RunDirError) as error:
        claim(tmp_path, resume=False, overwrite=False)
    assert str(error.value) == (f"{tmp_path} holds a run (metrics.jsonl, checkpoints, "
                                f"tensorboard, actor.msgpack): resume=true continues it, "
                                f"overwrite=true starts over")
    assert claim(tmp_path, resume=True, overwrite=False) == []
    assert (tmp_path / "metrics.jsonl").exists()
    with pytest.raises(RunDirError, match="together are invalid"):
        claim(tmp_path, resume=True, overwrite=True)
    assert claim(tmp_path, resume=False, overwrite=True) == ["metrics.jsonl", "checkpoints",
                                                             "tensorboard", "actor.msgpack"]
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
    before = signal.getsignal(signal.SIGINT)  # SIG_IGN in a background job, not Python's own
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
    assert signal.getsignal(signal.SIGINT) is before  # restored




@pytest.fixture(scope="module")
def trainer():
    return make_trainer(RunSpec(TRAIN, SIM, SAC_CFG))


@pytest.fixture(scope="module")
def runs(trainer, tmp_path_factory):
    """The uninterrupted run's results, and a run directory stopped after epoch 2 of 3 (its
    checkpoints 1 and 2 kept)."""
    reference, _ = train(RunSpec(TRAIN, SIM, SAC_CFG), progress=False, trainer=trainer)
    stopped = tmp_path_factory.mktemp("stopped")
    train(RunSpec(TRAIN, SIM, SAC_CFG), run_dir=stopped, stop_after=2, progress=False,
          trainer=trainer)
    return reference, stopped


def _checkpoint_file(run_dir: Path, kind: str) -> Path:
    step = run_dir / "checkpoints" / "2"
    if kind == "data":  # the largest array chunk
        return max((step / "state/ocdbt.process_0/d").iterdir(), key=lambda p: p.stat().st_size)
    return step / {"meta": "meta/metadata", "manifest": "state/manifest.ocdbt",
                   "array metadata": "state/_METADATA"}[kind]


def _damage(path: Path, how: str) -> None:
    data = path.read_bytes()
    if how == "missing":
        path.unlink()
    elif how == "truncated":
        path.write_bytes(data[:len(data) // 3])
    else:  # flipped: 16 bytes in the middle
        mid = len(data) // 2
        path.write_bytes(data[:mid] + bytes(b ^ 0xFF for b in data[mid:mid + 16])
                         + data[mid + 16:])


@pytest.mark.parametrize("kind, how", [
    ("data", "flipped"), ("manifest", "truncated"),
    pytest.param("meta", "missing", marks=pytest.mark.slow),
    pytest.param("array metadata", "flipped", marks=pytest.mark.slow),
    pytest.param("data", "missing", marks=pytest.mark.slow),
    pytest.param("meta", "truncated", marks=pytest.mark.slow)])
def test_a_corrupt_newest_checkpoint_falls_back_to_the_previous(runs, trainer, tmp_path, kind,
                                                                how, capfd):
    reference, stopped = runs
    run_dir = tmp_path / "run"
    shutil.copytree(stopped, run_dir)
    _damage(_checkpoint_file(run_dir, kind), how)
    capfd.readouterr()
    results, _ = train(RunSpec(TRAIN, SIM, SAC_CFG), run_dir=run_dir, resume=True, progress=False,
                       trainer=trainer)
    err = capfd.readouterr().err
    assert results["scores"] == reference["scores"]  # epochs 2 and 3 run again, to the same end
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"checkpoint 2 in {run_dir / 'checkpoints'} cannot be restored (")
    assert lines[0].endswith("); removed it, resuming from checkpoint 1")
    epochs = [json.loads(line)["epoch"] for line in (run_dir / "metrics.jsonl").open()]
    assert epochs == [1, 2, 3]  # rewritten from the checkpoint's history: no epoch twice


def test_no_checkpoint_restores(runs, trainer, tmp_path, capfd):
    _, stopped = runs
    run_dir = tmp_path / "run"
    shutil.copytree(stopped, run_dir)
    for step in ("1", "2"):
        _damage(run_dir / "checkpoints" / step / "meta/metadata", "missing")
    with pytest.raises(CheckpointError) as error:
        train(RunSpec(TRAIN, SIM, SAC_CFG), run_dir=run_dir, resume=True, progress=False,
              trainer=trainer)
    assert str(error.value) == (f"no checkpoint in {run_dir / 'checkpoints'} can be restored, so "
                                f"resume=true has nothing to continue (overwrite=true starts over)")


def test_a_full_disk_leaves_the_previous_checkpoint(runs, trainer, tmp_path, monkeypatch):
    reference, _ = runs
    save = ocp.CheckpointManager.save

    def full_at_2(self, step, *args, **kwargs):
        if step == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return save(self, step, *args, **kwargs)
    monkeypatch.setattr(ocp.CheckpointManager, "save", full_at_2)
    with pytest.raises(CheckpointError) as error:
        train(RunSpec(TRAIN, SIM, SAC_CFG), run_dir=tmp_path, progress=False, trainer=trainer)
    assert str(error.value) == (f"checkpoint 2 could not be written to {tmp_path / 'checkpoints'}"
                                f": No space left on device, errno 28; the earlier checkpoints "
                                f"are as they were")
    monkeypatch.setattr(ocp.CheckpointManager, "save", save)
    results, _ = train(RunSpec(TRAIN, SIM, SAC_CFG), run_dir=tmp_path, resume=True, progress=False,
                       trainer=trainer)
    assert results["scores"] == reference["scores"]


def test_a_run_directory_is_not_overwritten_by_accident(runs, trainer, tmp_path, capfd):
    _, stopped = runs
    run_dir = tmp_path / "run"
    shutil.copytree(stopped, run_dir)
    with pytest.raises(RunDirError, match="holds a run .*resume=true continues it"):
        train(RunSpec(TRAIN, SIM, SAC_CFG), run_dir=run_dir, progress=False, trainer=trainer)
    with pytest.raises(RunDirError) as error:
        other = RunSpec(TRAIN.replace(updates_per_cycle=5), SIM, SAC_CFG)
        train(other, run_dir=run_dir, resume=True, progress=False, trainer=make_trainer(other))
    assert str(error.value).startswith(f"resume=true: the run in {run_dir} has other settings: "
                                       f"train.updates_per_cycle: 5 now, 4 in the run (")
    capfd.readouterr()
    results, _ = train(RunSpec(TRAIN.replace(cycles=2), SIM, SAC_CFG), run_dir=run_dir,
                       overwrite=True, progress=False, trainer=trainer)
    assert capfd.readouterr().err.startswith(
        "overwrite=true: removed metrics.jsonl, checkpoints, actor.msgpack")
    assert results["epochs"] == [1]
    assert np.asarray(json.loads((run_dir / "metrics.jsonl").read_text())["score"]).shape == (2,)


# the runner in a subprocess: 100 epochs of test_train's shapes, long enough to signal mid-run
RUNNER = [sys.executable, "-m", "experiments.run", "experiment=train", "seeds=2",
          "sim.n_vehicles=2", "sim.n_laser=8", "sim.substeps=2", "sim.max_steps=20",
          "agent.hidden=[32,32]", "agent.batch_size=32", "agent.buffer_size=1000",
          "agent.warmup_steps=20", "train.cycles=200", "train.eval_every=2",
          "train.steps_per_cycle=20", "train.updates_per_cycle=4", "train.eval_episodes=2",
          "train.num_envs=2", "train.checkpoint_every=25", "experiment.plot=false"]
ROOT = Path(__file__).resolve().parents[1]


def _run(run_dir: Path, *extra: str, signum=None, when=None) -> subprocess.CompletedProcess:
    """The runner into run_dir (its pid kept as .pid); with signum, sent once when(run_dir,
    stderr so far) holds."""
    log = run_dir.parent / f"{run_dir.name}.stderr"
    with open(log, "w") as err:
        process = subprocess.Popen([*RUNNER, f"hydra.run.dir={run_dir}", *extra], cwd=ROOT,
                                   stdout=subprocess.DEVNULL, stderr=err, text=True)
        if signum is not None:
            while process.poll() is None and not when(run_dir, log.read_text()):
                time.sleep(0.05)
            process.send_signal(signum)
        process.wait(timeout=600)
    done = subprocess.CompletedProcess(process.args, process.returncode, "", log.read_text())
    done.pid = process.pid
    return done


def _epochs(run_dir: Path) -> int:
    path = run_dir / "metrics.jsonl"
    return len(path.read_text().splitlines()) if path.exists() else 0


@pytest.mark.slow
def test_signals_stop_after_a_checkpoint_and_resume_to_the_uninterrupted_end(tmp_path):
    reference = _run(tmp_path / "reference")
    assert reference.returncode == 0, reference.stderr
    scores = json.loads((tmp_path / "reference/results.json").read_text())["scores"]
    for signum, code in ((signal.SIGTERM, 143), (signal.SIGINT, 130)):
        run_dir = tmp_path / signal.Signals(signum).name
        stopped = _run(run_dir, signum=signum, when=lambda d, err: _epochs(d) >= 3)
        last = stopped.stderr.strip().splitlines()[-1]
        assert stopped.returncode == code, stopped.stderr
        assert "Traceback" not in stopped.stderr, stopped.stderr
        epochs = _epochs(run_dir)
        assert 3 <= epochs < 100
        assert last == (f"stopped by {signal.Signals(signum).name} at cycle {2 * epochs}; "
                        f"resume with resume=true")
        resumed = _run(run_dir, "resume=true")
        assert resumed.returncode == 0, resumed.stderr
        assert json.loads((run_dir / "results.json").read_text())["scores"] == scores


@pytest.mark.slow
def test_a_killed_runs_directory_is_taken_over_with_a_note(tmp_path):
    run_dir = tmp_path / "run"
    killed = _run(run_dir, signum=signal.SIGKILL, when=lambda d, err: "0%|" in err)
    assert killed.returncode == -signal.SIGKILL
    holder = (run_dir / ".lock").read_text().strip()  # "pid@host", left by the killed run
    assert holder.split("@")[0] == str(killed.pid)
    again = _run(run_dir, "resume=true", "train.cycles=4")
    assert again.returncode == 0, again.stderr
    assert again.stderr.count(f"took over {run_dir / '.lock'} from process {holder}, which is "
                              f"gone") == 1, again.stderr


@pytest.mark.slow
def test_sigint_while_compiling_is_one_line(tmp_path):
    stopped = _run(tmp_path, signum=signal.SIGINT, when=lambda d, err: "0%|" in err)
    assert stopped.returncode == 130, stopped.stderr
    assert "Traceback" not in stopped.stderr, stopped.stderr
    assert stopped.stderr.strip().splitlines()[-1] == (
        "stopped by SIGINT at cycle 0; resume with resume=true")
    assert _epochs(tmp_path) == 0


def test_a_signal_inside_a_gc_callback_stops_after_it():
    """Raised inside the collector's callback, Stopped would be printed and dropped: the
    handler defers it to the first bytecode after the callback. In a process of its own, whose
    main thread the handlers need (pytest-xdist runs tests elsewhere)."""
    script = textwrap.dedent("""
        import gc, signal, sys, time
        from mfsjax.stopping import Stopped, StopSignals
        fired = []
        def callback(phase, info):
            if phase == "start" and not fired:
                fired.append(phase)
                signals._handle(signal.SIGINT, sys._getframe())
        with StopSignals() as signals:
            gc.callbacks.append(callback)
            try:
                gc.collect()
                time.sleep(5)
            except Stopped as stop:
                print(stop)
    """)
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert done.stdout.strip() == "stopped by SIGINT at cycle 0; resume with resume=true"
    assert "Exception ignored" not in done.stderr, done.stderr
