"""The trainer: learning, determinism, resume, sharding, non-finite guard, the Hydra runner."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hydra import compose, initialize
from hydra.errors import ConfigCompositionException

from experiments import train as experiments_train
from experiments.conf import register
from mfsjax.methods import EpochOutputs
from mfsjax.rundir import RunDirError
from mfsjax.sac import SACConfig, UpdateMetrics
from mfsjax.sim import SimConfig
from mfsjax.train import (
    RunSpec,
    TrainConfig,
    make_trainer,
    raise_if_nonfinite_epoch,
    seed_keys,
    train,
)
from mfsjax.train.checkpoints import restore_or_init
from mfsjax.validation import ConfigError
from tests import golden

ROOT = Path(__file__).resolve().parents[1]
SIM = SimConfig(n_vehicles=2, n_laser=8, substeps=2, max_steps=20)
SAC_CFG = SACConfig(hidden=(32, 32), batch_size=32, buffer_size=1000, warmup_steps=20)
TRAIN = TrainConfig(seeds=2, cycles=6, eval_every=2, steps_per_cycle=20, updates_per_cycle=4,
                    eval_episodes=2, num_envs=2, checkpoint_every=1)
OVERRIDES = [  # TRAIN, SIM and SAC_CFG as runner overrides
    "seeds=2", "sim.n_vehicles=2", "sim.n_laser=8", "sim.substeps=2", "sim.max_steps=20",
    "agent.hidden=[32,32]", "agent.batch_size=32", "agent.buffer_size=1000",
    "agent.warmup_steps=20", "train.cycles=6", "train.eval_every=2", "train.steps_per_cycle=20",
    "train.updates_per_cycle=4",
    "train.eval_episodes=2", "train.num_envs=2", "train.checkpoint_every=1"]
# the session's XLA_FLAGS (conftest) kept: the reference run in this process compiles with them
FOUR_DEVICES = {**os.environ, "XLA_FLAGS": os.environ.get("XLA_FLAGS", "")
                + " --xla_force_host_platform_device_count=4",
                "JAX_PLATFORMS": "cpu"}


@pytest.fixture(scope="module")
def trainer():
    return make_trainer(RunSpec(TRAIN, SIM, SAC_CFG))


@pytest.fixture(scope="module")
def reference(trainer, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("reference")
    results, carry = train(RunSpec(TRAIN, SIM, SAC_CFG), run_dir=run_dir, progress=False,
                           trainer=trainer)
    return results, carry, run_dir


def same_tree(a, b):
    jax.tree.map(np.testing.assert_array_equal, a, b)


def test_outputs_shapes_and_counts(reference):
    results, carry, run_dir = reference
    assert np.asarray(results["scores"]).shape == (TRAIN.epochs, TRAIN.seeds) == (3, 2)
    assert results["hf_samples"] == [80, 160, 240]  # 2 cycles x 20 steps x 2 envs per epoch
    assert results["lf_samples"] == [0, 0, 0] and results["method"] == "sac"
    assert results["reward"] == {"r_reach": 10.0, "r_crash": -10.0, "progress_coef": 1.0}
    assert len(results["reaches_per_episode_by_vehicle"]) == SIM.n_vehicles
    lines = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [line["epoch"] for line in lines] == [1, 2, 3]
    for key in ("hf_samples", "lf_samples", "score_mean", "score_std", "score",
                "reaches_per_episode", "crashes_per_episode", "critic_loss", "actor_loss",
                "temperature", "wall_time_s"):
        assert key in lines[-1]
    # every cycle updates (warm-up is the first cycle's 20 steps), 4 updates each
    assert int(carry.agent.updates[0]) == TRAIN.cycles * TRAIN.updates_per_cycle
    assert int(carry.buffer.size[0]) == TRAIN.cycles * 20 * 2 * SIM.n_vehicles
    assert sorted(p.name for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit()) == \
        ["2", "3"]  # keep_checkpoints=2: the previous one for a corrupt newest


def ks_uniform(x) -> float:
    """The Kolmogorov-Smirnov statistic of samples x against the uniform law on [-1, 1]."""
    x = np.sort(np.asarray(x, float).ravel())
    cdf, n = (x + 1) / 2, len(x)
    return float(max((np.arange(1, n + 1) / n - cdf).max(), (cdf - np.arange(n) / n).max()))


def test_warm_up_acts_uniformly_on_the_action_square(trainer, reference):
    """The first cycle (warmup_steps = steps_per_cycle) stores uniform actions on [-1, 1]^2:
    each coordinate passes a KS test at the 0.1% level and its moments sit within 4 standard
    errors of the uniform's (mean 0, E[a^2] = 1/3), the coordinates uncorrelated; the stored
    rows are the warm-up rollout from the run's first carry."""
    _, carry, _ = reference
    rows = TRAIN.steps_per_cycle * TRAIN.num_envs * SIM.n_vehicles  # the first cycle's
    warm = np.asarray(carry.buffer.data.action)[:, :rows]  # (S, rows, 2)
    n = warm.shape[0] * warm.shape[1]
    assert np.abs(warm).max() <= 1
    for k in range(2):
        a = warm[..., k].ravel()
        assert ks_uniform(a) < 1.949 / np.sqrt(n), k  # Kolmogorov's 0.1% critical value
        assert abs(a.mean()) < 4 * np.sqrt(1 / 3 / n)
        assert abs((a ** 2).mean() - 1 / 3) < 4 * np.sqrt((1 / 5 - 1 / 9) / n)
    corr = np.corrcoef(warm[..., 0].ravel(), warm[..., 1].ravel())[0, 1]
    assert abs(corr) < 4 / np.sqrt(n)
    assert ks_uniform(0.5 * warm) > 1.949 / np.sqrt(n)  # the test tells a narrower law apart
    first, chunk = trainer.rollout_cycle(trainer.init(seed_keys(TRAIN)), jnp.asarray(True))
    np.testing.assert_array_equal(
        np.asarray(chunk.transitions.action).reshape(warm.shape), warm)


def test_warm_up_actions_ignore_the_actor(trainer):
    """Two different actors, the same carry otherwise: identical actions during warm-up,
    different ones after it."""
    other = trainer.init(seed_keys(TRAIN.replace(seed=9))).agent.actor_params
    with_other = lambda carry: carry.replace(agent=carry.agent.replace(  # a copy: donated
        actor_params=jax.tree.map(jnp.copy, other)))
    assert not all(jax.tree.leaves(jax.tree.map(
        np.array_equal, other, trainer.init(seed_keys(TRAIN)).agent.actor_params)))
    actions = {}
    for uniform in (True, False):
        for name, carry in (("own", trainer.init(seed_keys(TRAIN))),
                            ("other", with_other(trainer.init(seed_keys(TRAIN))))):
            _, chunk = trainer.rollout_cycle(carry, jnp.asarray(uniform))
            actions[uniform, name] = np.asarray(chunk.transitions.action)
    np.testing.assert_array_equal(actions[True, "own"], actions[True, "other"])
    assert not np.allclose(actions[False, "own"], actions[False, "other"])


def test_the_same_seed_gives_the_same_run(trainer, reference):
    results, carry, _ = reference
    again, carry_again = train(RunSpec(TRAIN, SIM, SAC_CFG), progress=False, trainer=trainer)
    assert again["scores"] == results["scores"]
    same_tree(carry_again, carry)
    other, _ = train(RunSpec(TRAIN.replace(seed=5), SIM, SAC_CFG), progress=False, trainer=trainer)
    assert other["scores"] != results["scores"]
    assert other["naive"] == results["naive"]  # the evaluation scenes ignore the training seed


def test_resume_ends_exactly_where_the_uninterrupted_run_ends(trainer, reference, tmp_path):
    results, carry, run_dir = reference
    train(RunSpec(TRAIN, SIM, SAC_CFG), run_dir=tmp_path, stop_after=2, progress=False,
          trainer=trainer)
    assert len((tmp_path / "metrics.jsonl").read_text().splitlines()) == 2
    resumed, carry_resumed = train(RunSpec(TRAIN, SIM, SAC_CFG), run_dir=tmp_path, resume=True,
                                   progress=False, trainer=trainer)
    assert resumed["scores"] == results["scores"]
    same_tree(carry_resumed, carry)
    strip = lambda path: [{k: v for k, v in json.loads(line).items() if k != "wall_time_s"}
                          for line in path.read_text().splitlines()]
    assert strip(tmp_path / "metrics.jsonl") == strip(run_dir / "metrics.jsonl")


def test_resume_refuses_another_configuration(trainer, reference):
    _, _, run_dir = reference
    with pytest.raises(RunDirError, match="has other settings: train.seed: 1 now, 0 in the run"):
        train(RunSpec(TRAIN.replace(seed=1), SIM, SAC_CFG), run_dir=run_dir, resume=True,
              progress=False, trainer=trainer)


def use_host_loop(monkeypatch):
    """Method sac without its run_epoch: train runs the host loop (one call per piece and
    cycle, as mfs and expert do) of the trainer's pieces."""
    from mfsjax import methods
    from mfsjax.methods.sac import sac_explorer
    monkeypatch.setattr(methods.get("sac"), "explorer", lambda trainer, spec: sac_explorer(
        trainer.rollout_cycle, spec.train.steps_per_cycle * spec.train.num_envs))


# the device epoch compiles anew for every trainer whose pieces are replaced (about 10 s each):
# the fast tier runs the host loop, and test_a_device_epochs_flags_are_reported_as_the_host_
# loop_reports_them checks the device epoch's report of its flags
LOOPS = ["host", pytest.param("device", marks=pytest.mark.slow)]


@pytest.mark.parametrize("loop", LOOPS)
def test_nonfinite_loss_stops_the_run_with_its_update_step(trainer, loop, monkeypatch):
    if loop == "host":
        use_host_loop(monkeypatch)

    def store_nan(carry, chunk):
        transitions = chunk.transitions._replace(reward=chunk.transitions.reward * jnp.nan)
        return trainer.store_cycle(carry, chunk._replace(transitions=transitions))
    with pytest.raises(FloatingPointError, match=r"update step 0 \(cycle 0, seed index 0\)"):
        train(RunSpec(TRAIN, SIM, SAC_CFG), progress=False,
              trainer=trainer._replace(store_cycle=store_nan))


@pytest.mark.parametrize("loop", LOOPS)
def test_nonfinite_action_is_not_stored_and_stops_the_run_with_its_cycle(trainer, loop,
                                                                          monkeypatch):
    """Seed index 1's actions in cycle 1 made NaN (in the device epoch: inside it): the run
    stops (at the epoch's end) naming that cycle and seed; a rollout flagged non-finite is not
    stored."""
    if loop == "host":
        use_host_loop(monkeypatch)

    def rollout_nan(carry, uniform):
        bad = (carry.env_steps == TRAIN.steps_per_cycle) & (jnp.arange(TRAIN.seeds) == 1)
        carry, chunk = trainer.rollout_cycle(carry, uniform)
        action = jnp.where(bad[:, None, None, None, None], jnp.nan, chunk.transitions.action)
        return carry, chunk._replace(transitions=chunk.transitions._replace(action=action),
                                     finite=chunk.finite & ~bad)
    with pytest.raises(FloatingPointError, match=r"non-finite action in the rollout of cycle 1 "
                       r"\(seed index 1\); its transitions were not stored"):
        train(RunSpec(TRAIN, SIM, SAC_CFG), progress=False,
              trainer=trainer._replace(rollout_cycle=rollout_nan))
    carry, chunk = trainer.rollout_cycle(trainer.init(seed_keys(TRAIN)), jnp.asarray(True))
    stored = trainer.store_cycle(carry, chunk._replace(finite=jnp.array([True, False])))
    rows = TRAIN.steps_per_cycle * TRAIN.num_envs * SIM.n_vehicles
    assert np.asarray(stored.buffer.size).tolist() == [rows, 0]
    assert np.asarray(stored.buffer.position).tolist() == [rows, 0]


def epoch_outputs(finite, update_finite=None, warm=None):
    """Host EpochOutputs of C cycles and S seeds: action flags finite (C, S), update flags
    update_finite (C, S, K) (None: no updates), warm (C,); update i of a cycle is step i."""
    finite = np.asarray(finite)
    if update_finite is None:
        return EpochOutputs(finite=finite, cycle_metrics=None, warm=np.ones(len(finite), bool),
                            update_metrics=None)
    update_finite = np.asarray(update_finite)
    zeros = np.zeros(update_finite.shape, np.float32)
    steps = np.broadcast_to(np.arange(update_finite.shape[-1]), update_finite.shape)
    metrics = UpdateMetrics(critic_loss=np.where(update_finite, zeros, np.nan),
                            actor_loss=zeros, temperature_loss=zeros, temperature=zeros,
                            entropy=zeros, q=zeros, finite=update_finite, update=steps)
    return EpochOutputs(finite=finite, cycle_metrics=None, warm=np.asarray(warm),
                        update_metrics=metrics)


def test_a_device_epochs_flags_are_reported_as_the_host_loop_reports_them():
    """raise_if_nonfinite_epoch: cycle by cycle, a cycle's actions before its updates, cycles
    counted from first_cycle, update flags of cycles without updates (not warm) ignored."""
    ok = np.ones((3, 2), bool)
    raise_if_nonfinite_epoch(epoch_outputs(ok), 0)
    raise_if_nonfinite_epoch(epoch_outputs(ok, np.ones((3, 2, 4), bool), [True] * 3), 0)
    actions = ok.copy()
    actions[2, 1] = False
    with pytest.raises(FloatingPointError, match=r"non-finite action in the rollout of cycle 8 "
                       r"\(seed index 1\); its transitions were not stored"):
        raise_if_nonfinite_epoch(epoch_outputs(actions), 6)
    updates = np.ones((3, 2, 4), bool)
    updates[0, 0, 1] = False  # not warm: skipped, its flags mean nothing
    updates[1, 1, 3] = False
    with pytest.raises(FloatingPointError, match=r"update step 3 \(cycle 7, seed index 1\)"):
        raise_if_nonfinite_epoch(epoch_outputs(ok, updates, [False, True, True]), 6)
    with pytest.raises(FloatingPointError, match=r"update step 3 \(cycle 7, seed index 1\)"):
        raise_if_nonfinite_epoch(epoch_outputs(actions, updates, [False, True, True]), 6)
    actions[1, 0] = False  # the same cycle as the update: its actions come first
    with pytest.raises(FloatingPointError, match=r"rollout of cycle 7 \(seed index 0\)"):
        raise_if_nonfinite_epoch(epoch_outputs(actions, updates, [False, True, True]), 6)


def test_the_device_epoch_equals_the_host_loop_of_cycles(trainer, reference, monkeypatch):
    """Method sac without its run_epoch (the host loop mfs and expert use, one call per piece
    and cycle) trains to the same bits as the device epoch."""
    use_host_loop(monkeypatch)
    results, carry, _ = reference
    looped, carry_looped = train(RunSpec(TRAIN, SIM, SAC_CFG), progress=False, trainer=trainer)
    assert looped["scores"] == results["scores"]
    same_tree(carry_looped, carry)


@pytest.mark.slow
def test_sac_learns_to_drive_one_vehicle_to_its_targets():
    """Laser off, one vehicle: the mean policy reaches at least 0.8x the naive policy's targets
    per episode after 3000 updates (the full 128-slot observation, its laser block all 0)."""
    sim_cfg = SimConfig(n_vehicles=1, n_laser=0)
    train_cfg = TrainConfig(cycles=60, num_envs=4, updates_per_cycle=50, eval_episodes=8,
                            checkpoint_every=0)
    results, _ = train(RunSpec(train_cfg, sim_cfg, SACConfig()), progress=False)
    naive = results["naive"]["reaches_per_episode"]
    assert naive > 3
    assert results["reaches_per_episode"] >= 0.8 * naive, results["scores"]


def run_experiment(*overrides, env=None, timeout=300):
    return subprocess.run([sys.executable, "-m", "experiments.run", "experiment=train",
                           *overrides], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.slow
def test_runner_sharded_over_seeds_and_environments_equals_one_device(reference, tmp_path):
    """The Hydra runner end to end on four devices (2 seeds x 2 environments) gives the
    in-process single-device run, up to float rounding (sharded sums change their order)."""
    out = run_experiment(*OVERRIDES, f"hydra.run.dir={tmp_path}", env=FOUR_DEVICES)
    assert out.returncode == 0, out.stderr[-3000:]
    for name in ("config.yaml", "metrics.jsonl", "results.json", "scores.png"):
        assert (tmp_path / name).is_file(), name
    assert (tmp_path / "checkpoints").is_dir()
    results = json.loads((tmp_path / "results.json").read_text())
    expected = reference[0]
    assert expected["mesh"] == {"seed": 1, "env": 1}
    assert results["mesh"] == {"seed": 2, "env": 2}
    np.testing.assert_allclose(results["scores"], expected["scores"], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(results["scores_unshaped"], expected["scores_unshaped"])
    assert results["hf_samples"] == expected["hf_samples"]
    assert "final score" in out.stdout


BAD_OVERRIDES = [
    ("method=ppo", "TrainConfig.method='ppo' is invalid: allowed one of ('sac', 'mfs', 'expert')"),
    ("train.num_envs=0", "TrainConfig.num_envs=0 is invalid: allowed an int >= 1"),
    ("train.cycles=many", "train.cycles"),
]


def compose_run(*overrides):
    register()
    with initialize(version_base=None, config_path=None):
        return compose(config_name="run", overrides=["experiment=train", *overrides])


@pytest.mark.parametrize("override, message", BAD_OVERRIDES)
def test_bad_overrides_fail_at_once_naming_field_value_and_allowed(override, message, tmp_path):
    """The runner's configuration in this process: composing or validating it fails before
    anything compiles (the runner prints the message and exits 2: the slow test below)."""
    with pytest.raises((ValueError, ConfigCompositionException)) as error:
        experiments_train.run(compose_run(override), tmp_path)
    assert message in str(error.value)
    assert not any(tmp_path.iterdir())


@pytest.mark.slow
@pytest.mark.parametrize("override, message", BAD_OVERRIDES)
def test_runner_exits_on_bad_overrides_naming_field_value_and_allowed(override, message,
                                                                       tmp_path):
    out = run_experiment(override, f"hydra.run.dir={tmp_path}", timeout=120)
    assert out.returncode != 0
    assert message in out.stderr, out.stderr[-2000:]
    assert not (tmp_path / "results.json").exists()


def test_golden_run(reference):
    golden.check("sac", reference[0])


def test_train_hands_eachepoch_record_to_its_logger(trainer, tmp_path):
    """One call per epoch, after its metrics.jsonl line, with that line's record and step =
    its cycles (`mfsjax.loggers`)."""
    calls = []
    logger = type("Fake", (), {"log": lambda self, record, step: calls.append((record, step)),
                               "close": lambda self, failed=False: None})()
    train(RunSpec(TRAIN, SIM, SAC_CFG), run_dir=tmp_path, progress=False, trainer=trainer,
          logger=logger)
    lines = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [step for _, step in calls] == [2, 4, 6]
    assert [record for record, _ in calls] == lines


def test_init_agent_starts_a_run_with_other_vehicles_from_a_runs_agent(reference, tmp_path):
    results, carry, run_dir = reference
    more = SIM.replace(n_vehicles=3)  # the observations per vehicle do not depend on n
    spec = RunSpec(TRAIN.replace(init_agent=str(run_dir)), more, SAC_CFG)
    meta = {}
    loaded, *_ = restore_or_init(make_trainer(spec), spec, None, meta, resume=False)
    same_tree(loaded.agent, carry.agent)
    assert np.asarray(loaded.env_state.sim.pose).shape[2] == 3  # its own environments
    assert meta["init_agent"] == {"run_dir": str(run_dir), "epoch": TRAIN.epochs,
                                  "hf_samples_per_seed": results["final_hf_samples_per_seed"]}
    one = RunSpec(TRAIN.replace(init_agent=str(run_dir), seeds=1), more, SAC_CFG)
    with pytest.raises(ConfigError, match=r"TrainConfig.init_agent='.*' is invalid: allowed a "
                                          r"run directory whose newest checkpoint holds an "
                                          r"agent like this run's \(.*\[2, 2\] there, "
                                          r"float32\[1, 2\] here; the same networks and "
                                          r"observations, for 1 "
                                          r"seeds or 1\)"):
        restore_or_init(make_trainer(one), one, None, {}, resume=False)
    nope = RunSpec(TRAIN.replace(init_agent=str(tmp_path)), more, SAC_CFG)
    with pytest.raises(ConfigError, match=r"TrainConfig.init_agent='.*' is invalid: allowed a "
                                          r"run directory .* \(it has no checkpoints/ folder\)"):
        restore_or_init(make_trainer(nope), nope, None, {}, resume=False)
