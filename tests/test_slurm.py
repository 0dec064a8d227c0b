"""The Slurm sweep of docs/training.md, run here by submitit's local executor
(`hydra/launcher=submitit_local`, from the `slurm` extra): a sweep's jobs finish with their
results, and a job preempted by SIGTERM stops after a checkpoint and resumes with resume=true
to the end an uninterrupted job reaches.

What a job receives under submitit (1.5.4, hydra-submitit-launcher 1.2.0, read from their
source): each job is a controller process (its pid is the local job id, the name of
<sweep dir>/.submitit/<id>) that runs the task (`python -m submitit.core._submit`) in a
subprocess and forwards SIGTERM to it; Slurm sends SIGTERM to a job's tasks itself when it
preempts it. The task starts with submitit's handlers: SIGTERM and SIGCONT only logged
("Bypassing signal"), USR2 (Slurm's notice before the time limit, `signal_delay_s`) its
checkpoint-and-requeue. The runner's StopSignals replaces the SIGTERM handler while it runs the
experiment, so SIGTERM reaches our handler: the job finishes its epoch, checkpoints, prints
`stopped by SIGTERM ...` and exits 143 (a SystemExit, which Hydra's run_job and submitit let
through, so the job leaves no result and the sweep's command fails with submitit's
UncompletedJobError, naming the job's stderr). The test signals the controller, as
`scancel --signal=TERM` would the job, and checks that the task's last line is our stop line
and that submitit never bypassed the signal. Submitit's own `job.cancel()` is not used: it
sends SIGINT to the controller, which passes SIGINT on and SIGKILLs the task a second later,
before its epoch ends. USR2 stays submitit's (not tested here).

The jobs share a persistent compilation cache in the test's directory, so only the first
sweep compiles.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("hydra_plugins.hydra_submitit_launcher")

from tests.test_train import OVERRIDES, ROOT  # noqa: E402  (after the skip)

# test_train's shapes and protocol for 50 epochs (long enough to signal one mid-run), seed=0,2
# of seeds=2 each: seeds 0-1 and 2-3
JOB = [o for o in OVERRIDES if not o.startswith(("train.cycles=", "train.checkpoint_every="))]
JOB += ["train.cycles=100", "train.checkpoint_every=10", "experiment.plot=false"]
EPOCHS = 50


def _sweep(sweep_dir: Path, seeds: str, *extra: str) -> subprocess.Popen:
    """The documented sweep with the local executor, into sweep_dir (its output in
    <sweep_dir>.out); in its own process group, which its jobs' processes join."""
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(sweep_dir.parent / "jax-cache"),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}
    with open(f"{sweep_dir}.out", "w") as out:
        return subprocess.Popen(
            [sys.executable, "-m", "experiments.run", "-m", "experiment=train",
             "hydra/launcher=submitit_local", f"hydra.sweep.dir={sweep_dir}", f"seed={seeds}",
             *JOB, *extra], cwd=ROOT, env=env, stdout=out, stderr=subprocess.STDOUT,
            start_new_session=True)


def _finish(sweep: subprocess.Popen, sweep_dir: Path) -> tuple[int, str]:
    try:
        sweep.wait(timeout=900)
    finally:
        if sweep.poll() is None:  # its jobs' processes too (submitit's controller outlives it)
            os.killpg(sweep.pid, signal.SIGKILL)
            sweep.wait()
    return sweep.returncode, Path(f"{sweep_dir}.out").read_text()


def _epochs(job_dir: Path) -> list[int]:
    path = job_dir / "metrics.jsonl"
    lines = path.read_text().splitlines() if path.exists() else []
    return [json.loads(line)["epoch"] for line in lines]


def _scores(job_dir: Path) -> list:
    return json.loads((job_dir / "results.json").read_text())["scores"]


@pytest.mark.slow
def test_a_submitit_sweep_and_a_preempted_job_resumed_to_the_uninterrupted_end(tmp_path):
    sweep_dir = tmp_path / "sweep"
    code, out = _finish(_sweep(sweep_dir, "0,2"), sweep_dir)
    assert code == 0, out
    for job, seeds in (("0", [0, 1]), ("1", [2, 3])):
        assert json.loads((sweep_dir / job / "results.json").read_text())["seeds"] == seeds
        assert _epochs(sweep_dir / job) == list(range(1, EPOCHS + 1))

    preempted = tmp_path / "preempted"  # seed=2 alone: job 0 of this sweep
    job_dir = preempted / "0"
    sweep = _sweep(preempted, "2")
    try:
        while sweep.poll() is None and len(_epochs(job_dir)) < 2:
            time.sleep(0.05)
        (job_id,) = [p.name for p in (preempted / ".submitit").iterdir() if p.name.isdigit()]
        os.kill(int(job_id), signal.SIGTERM)  # the controller, which forwards it to the task
    finally:
        code, out = _finish(sweep, preempted)
    assert code == 1 and "has not produced any output" in out, out  # no result: exit 143
    logs = preempted / ".submitit" / job_id
    err = (logs / f"{job_id}_0_log.err").read_text()
    epochs = len(_epochs(job_dir))
    assert 2 <= epochs < EPOCHS
    assert err.strip().splitlines()[-1] == (f"stopped by SIGTERM at cycle {2 * epochs}; resume "
                                            f"with resume=true"), err
    assert "Traceback" not in err and "Bypassing signal" not in err, err
    assert max(int(p.name) for p in (job_dir / "checkpoints").iterdir()) == epochs
    assert not (job_dir / "results.json").exists()

    code, out = _finish(_sweep(preempted, "2", "resume=true"), preempted)
    assert code == 0, out
    assert _epochs(job_dir) == list(range(1, EPOCHS + 1))  # no epoch twice
    assert _scores(job_dir) == _scores(sweep_dir / "1")
