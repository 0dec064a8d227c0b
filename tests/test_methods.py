"""Methods as registered objects: a method of the test's own (uniform-random exploration with
SAC's updates) trains, checkpoints and resumes through `mfsjax.train` as sac does, the runner
trains it once a module of `imports` registers it, and the registry refuses what it cannot
tell apart."""

import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfsjax import methods
from mfsjax.methods import Method
from mfsjax.methods.sac import sac_explorer
from mfsjax.train import RunSpec, TrainConfig, make_trainer, train
from tests.test_train import SAC_CFG, SIM, TRAIN


class Uniform(Method):
    """Every action uniform at random, warm-up or not; SAC learns from it off-policy."""

    name = "uniform"

    def explorer(self, trainer, spec):
        always = jnp.asarray(True)
        return sac_explorer(lambda carry, uniform: trainer.rollout_cycle(carry, always),
                            spec.train.steps_per_cycle * spec.train.num_envs)


@pytest.fixture(scope="module")
def uniform():
    methods.register(Uniform())
    spec = RunSpec(TRAIN.replace(method="uniform"), SIM, SAC_CFG)
    yield spec, make_trainer(spec)
    methods.unregister("uniform")


def test_a_registered_method_trains_checkpoints_and_resumes_exactly(uniform, tmp_path):
    spec, trainer = uniform
    whole, carry = train(spec, progress=False, trainer=trainer)
    assert whole["method"] == "uniform" and len(whole["scores"]) == TRAIN.epochs
    assert int(np.asarray(carry.agent.updates)[0]) > 0  # SAC's updates ran on its data
    actions = np.asarray(carry.buffer.data.action[:, : int(carry.buffer.size[0])])
    # uniform on [-1, 1]^2: mean |a| is 1/2, where a tanh-Gaussian policy's would drift
    assert abs(np.abs(actions).mean() - 0.5) < 0.02
    train(spec, run_dir=tmp_path, stop_after=1, progress=False, trainer=trainer)
    assert (tmp_path / "checkpoints").is_dir()
    resumed, carry_resumed = train(spec, run_dir=tmp_path, resume=True, progress=False,
                                   trainer=trainer)
    assert resumed["scores"] == whole["scores"]
    jax.tree.map(np.testing.assert_array_equal, carry_resumed, carry)


def test_the_registry_refuses_a_taken_name_and_an_unknown_method(uniform):
    with pytest.raises(ValueError, match="a method named 'sac' is registered already"):
        methods.register(type("Other", (Method,), {"name": "sac"})())
    assert methods.names()[:3] == ("sac", "mfs", "expert") and "uniform" in methods.names()
    with pytest.raises(ValueError, match=r"TrainConfig.method='ppo' is invalid: allowed one of "
                                         r"\('sac', 'mfs', 'expert', 'uniform'\)"):
        TrainConfig(method="ppo")


def _runner(*overrides, tmp_path):
    return subprocess.run([sys.executable, "-m", "experiments.run", *overrides,
                           f"hydra.run.dir={tmp_path}"], cwd=Path(__file__).parents[1],
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("imports, message", [
    ("[]", "TrainConfig.method='uniform' is invalid: allowed one of ('sac', 'mfs', 'expert')"),
    ("[tests.uniform_plugin]", "TrainConfig.cycles=3 is invalid: allowed a multiple of "
                               "eval_every (2)"),  # the method passed: the next field fails
    ("[tests.nope]", "imports=['tests.nope'] is invalid: allowed modules Python can import "
                     "from here ('tests.nope' is not one)"),
])
def test_the_runner_knows_the_methods_its_imports_register(imports, message, tmp_path):
    done = _runner("experiment=train", f"imports={imports}", "method=uniform",
                   "train.cycles=3", "train.eval_every=2", tmp_path=tmp_path)
    assert done.returncode == 2
    assert done.stderr.startswith(f"error: {message}") and done.stderr.count("\n") == 1, (
        done.stderr)


@pytest.mark.slow
def test_the_runner_trains_a_method_a_users_module_registers(tmp_path):
    done = _runner("experiment=train", "imports=[tests.uniform_plugin]", "method=uniform",
                   "sim=small", "seeds=1", "train.cycles=2", "train.eval_every=1",
                   "train.eval_episodes=1", "train.steps_per_cycle=10", "experiment.plot=false",
                   tmp_path=tmp_path)
    assert done.returncode == 0, done.stderr
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["method"] == "uniform" and len(results["scores"]) == 2
