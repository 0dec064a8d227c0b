"""The runner's one-line errors: Hydra's override and type errors and the library's
ConfigError become `error: <field>=<value> is invalid: allowed ...` on stderr, exit status 2,
before Hydra's main (and so before anything compiles)."""

import subprocess
import sys
from pathlib import Path

import pytest

from experiments import run as runner
from mfsjax.validation import ConfigError

EXPERIMENTS = "compare, crash_puzzles, data_cost, demo, dfs_table, fidelity_cost, train"


@pytest.mark.parametrize("override, message", [
    ("agent.lr=abc", "agent.lr=abc is invalid: allowed a field of agent (hidden, layer_norm, "),
    ("sim.n_laser=1.5", "sim.n_laser=1.5 is invalid: allowed an int"),
    ("experiment=nope", f"experiment=nope is invalid: allowed one of {EXPERIMENTS}"),
])
def test_hydra_errors_are_one_line_and_exit_2(override, message, capsys, monkeypatch):
    monkeypatch.setattr(runner, "main", lambda: pytest.fail("Hydra's main ran"))
    with pytest.raises(SystemExit) as exit_:
        runner.run([override])
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {message}") and err.count("\n") == 1, err


def test_sweeps_are_checked_value_by_value():
    assert runner.override_error(["seed=0,1"], multirun=True) is None
    assert runner.override_error(["seed=0,x"], multirun=True) == (
        "seed=0,x is invalid: allowed an int")
    assert runner.override_error(["mfs.search.t_max=400", "hydra.run.dir=/tmp/a"]) is None


def test_config_errors_keep_their_message():
    error = ConfigError("TrainConfig", "num_envs", 0, "an int >= 1")
    assert isinstance(error, ValueError)
    assert str(error) == "TrainConfig.num_envs=0 is invalid: allowed an int >= 1"
    assert str(error.within("MFSConfig.search")).startswith("MFSConfig.search.num_envs=0 ")
    assert str(ConfigError("", "resume", True, "x", context=" here")) == (
        "resume=True is invalid here: allowed x")


@pytest.mark.parametrize("override, message", [
    ("sim.door_width=0.3", "SimConfig.door_width=0.3 is invalid: allowed > 2 vehicle_radius"),
    ("sim.n_vehicles=90", "SimConfig.n_vehicles=90 is invalid: allowed fewer vehicles"),
    ("sim.starts_path=nope.csv", "SimConfig.starts_path='nope.csv' is invalid: allowed an "
     "existing .npy, .csv or .txt file of 6 rows"),
])
def test_a_scene_that_cannot_work_is_one_line_and_exit_2(override, message, tmp_path):
    done = subprocess.run([sys.executable, "-m", "experiments.run", "experiment=demo",
                           "sim.scene=bottleneck", override, f"hydra.run.dir={tmp_path}"],
                          cwd=Path(__file__).parents[1], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2
    assert done.stderr.startswith(f"error: {message}") and done.stderr.count("\n") == 1
