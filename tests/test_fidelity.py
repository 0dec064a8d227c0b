"""Fidelity schedules: which level trains each cycle, samples by level, the cost models, the
switch between levels, evaluation on the HF simulator, resume in mid-schedule, the presets."""

import json

import jax
import numpy as np
import pytest
from hydra import compose, initialize

from experiments.conf import FIDELITY_PRESETS, register, train_config
from mfsjax import fidelity, sim
from mfsjax.env import NavigationEnv
from mfsjax.fidelity import Level, level_costs, level_index, paper_seconds, parse_schedule
from mfsjax.mfs import MFSConfig
from mfsjax.sac import SACConfig
from mfsjax.savings import cost_models
from mfsjax.sim import SimConfig
from mfsjax.train import (
    EvalParams,
    RunSpec,
    TrainConfig,
    eval_policy,
    level_config,
    make_evaluate,
    make_trainers,
    train,
)
from mfsjax.validation import ConfigError
from tests import test_train
from tests.test_train import SAC_CFG, SIM

# 6 cycles of 2 per epoch: LF trains cycles 0-1 (epoch 1), 4 rays cycle 2, and the HF level
# cycles 3-5, so epoch 2 switches in its middle and epoch 2 starts with a switch
SCHEDULE = ((0, 1, 0.25), (4, 2, 0.5), (8, 2, 1.0))
TRAIN = test_train.TRAIN.replace(fidelity=SCHEDULE)  # test_train's shapes and protocol


def test_level_of_each_cycle():
    levels = parse_schedule(SCHEDULE, 6)
    assert [level_index(levels, 6, c) for c in range(6)] == [0, 0, 1, 2, 2, 2]
    assert fidelity.level_ends(levels, 6) == (2, 3, 6)  # 1.5 rounds half up to 2
    levels = parse_schedule([[8, 10, 0.5], [128, 10, 1]], 1000)
    assert [level_index(levels, 1000, c) for c in (0, 499, 500, 999)] == [0, 0, 1, 1]
    with pytest.raises(ValueError, match="past the run"):
        level_index(levels, 1000, 1000)


@pytest.mark.parametrize("schedule, message", [
    ([[32, 10, 0.5], [8, 10, 0.4]], "TrainConfig.fidelity[1].until=0.4 is invalid: allowed "
                                    "more than the previous level's (0.5)"),
    ([[32, 10, 0.5]], "TrainConfig.fidelity[0].until=0.5 is invalid: allowed 1 for the last"),
    ([[-8, 10, 1]], "TrainConfig.fidelity[0].rays=-8 is invalid: allowed an int >= 0"),
    ([[8, 0, 1]], "TrainConfig.fidelity[0].substeps=0 is invalid: allowed an int >= 1"),
    ([[8, 10, 1.5]], "TrainConfig.fidelity[0].until=1.5 is invalid: allowed a fraction"),
    ([[8, 10]], "TrainConfig.fidelity[0]=[8, 10] is invalid: allowed [rays, substeps, until]"),
    ([[8, 10, 0.01], [128, 10, 1]], "TrainConfig.fidelity[0].until=0.01 is invalid: allowed a "
                                    "fraction that leaves this level at least one"),
])
def test_bad_schedules_name_the_field(schedule, message):
    with pytest.raises(ConfigError) as error:
        TrainConfig(cycles=10, eval_every=10, fidelity=schedule)
    assert str(error.value).startswith(message), str(error.value)
    assert "\n" not in str(error.value)


def test_a_schedule_given_as_mappings():
    cfg = TrainConfig(fidelity=[{"rays": 32, "substeps": 10, "until": 1}])
    assert cfg.fidelity == (Level(32, 10, 1.0),) and hash(cfg)
    assert TrainConfig().schedule(SIM) == (Level(8, 2, 1.0),)  # no schedule: the HF level


def test_presets_compose_and_a_bad_schedule_is_refused():
    register()
    with initialize(version_base=None, config_path=None):
        for name, levels in FIDELITY_PRESETS.items():
            cfg = compose("run", overrides=[f"fidelity={name}", "experiment=train"])
            assert train_config(cfg).fidelity == parse_schedule(levels, 1000)
        cfg = compose("run", overrides=["fidelity=r8_r128", "train.fidelity=[[32,10,1]]",
                                        "experiment=train"])
        assert train_config(cfg).fidelity == (Level(32, 10, 1.0),)
        cfg = compose("run", overrides=["experiment=train", "train.fidelity=[[32,10,0.5]]"])
        with pytest.raises(ConfigError) as error:  # the runner prints it as its one line
            train_config(cfg)
    assert str(error.value).startswith("TrainConfig.fidelity[0].until=0.5 is invalid")


def test_cost_models_by_hand():
    assert paper_seconds(0) == 0.17 and paper_seconds(128) == 6.11
    assert paper_seconds(32) == pytest.approx(0.87 + (6.11 - 0.87) * 24 / 120)  # 1.918
    assert paper_seconds(4) == pytest.approx((0.17 + 0.87) / 2)
    assert paper_seconds(256) == pytest.approx(6.11 + (6.11 - 0.87) * 128 / 120)
    names = ["0x1", "8x10", "32x10", "128x10"]
    paper = level_costs("paper", names, "128x10")
    assert paper == pytest.approx({"0x1": 0.17 / 6.11, "8x10": 0.87 / 6.11,
                                   "32x10": 1.918 / 6.11, "128x10": 1.0})
    assert level_costs("samples", names, "128x10") == dict.fromkeys(names, 1.0)
    measured = {"0x1": 2.0, "8x10": 10.0, "32x10": 20.0, "128x10": 50.0}
    assert level_costs("measured", names, "128x10", measured) == pytest.approx(
        {"0x1": 0.04, "8x10": 0.2, "32x10": 0.4, "128x10": 1.0})
    with pytest.raises(ConfigError, match=r"none for \['32x10'\]"):
        level_costs("measured", names, "128x10", {"0x1": 1, "8x10": 1, "128x10": 1})
    # a level the measured table lacks drops that model from a run's savings, not its results
    assert cost_models(measured, ["24x10", "128x10"]) == ("paper", "samples")
    assert cost_models(measured, names) == ("paper", "measured", "samples")
    with pytest.raises(ConfigError, match="cost='cheap' is invalid"):
        level_costs("cheap", names, "128x10")
    # 1000 LF search steps, 500 at 8 rays and 200 at 128: 1000 * 0.17 / 6.11 + 500 * 0.87 /
    # 6.11 + 200 HF-sample equivalents
    samples = {"0x1": [[1000]], "8x10": [[500]], "128x10": [[200]]}
    assert fidelity.data_cost(samples, paper)[0, 0] == pytest.approx(
        (1000 * 0.17 + 500 * 0.87) / 6.11 + 200)
    assert fidelity.data_cost(samples, level_costs("samples", names, "128x10"))[0, 0] == 1700


@pytest.fixture(scope="module")
def trainers():
    return make_trainers(RunSpec(TRAIN, SIM, SAC_CFG))


@pytest.fixture(scope="module")
def reference(trainers, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("schedule")
    results, carry = train(RunSpec(TRAIN, SIM, SAC_CFG), run_dir=run_dir, progress=False,
                           trainer=trainers)
    return results, carry, run_dir


def test_one_trainer_per_level_sharing_what_has_no_level(trainers):
    assert [(t.env.cfg.n_laser, t.env.cfg.substeps) for t in trainers] == [(0, 1), (4, 2), (8, 2)]
    assert len({id(t.rollout_cycle) for t in trainers}) == 3
    assert len({id(t.evaluate) for t in trainers}) == len({id(t.update_k) for t in trainers}) == 1


@pytest.mark.slow
def test_samples_by_level_cycle_by_cycle(reference):
    results, _, run_dir = reference
    per_cycle = TRAIN.steps_per_cycle * TRAIN.num_envs  # 40 transitions a cycle per seed
    # epoch 1: LF cycles 0-1; epoch 2: LF is done, 4 rays cycle 2, HF cycle 3; epoch 3: HF
    assert results["samples_by_level"] == {
        "0x1": [[2 * per_cycle] * 2] * 3,
        "4x2": [[0, 0], [per_cycle] * 2, [per_cycle] * 2],
        "8x2": [[0, 0], [per_cycle] * 2, [3 * per_cycle] * 2]}
    assert results["stored_by_level"] == results["samples_by_level"]  # sac stores every step
    assert results["level_by_epoch"] == ["0x1", "8x2", "8x2"]
    assert results["hf_level"] == "8x2" and results["fidelity"] == [list(x) for x in SCHEDULE]
    lines = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert lines[1]["samples_by_level"] == {"0x1": 80, "4x2": 40, "8x2": 40}


@pytest.mark.slow
def test_evaluation_is_on_the_hf_simulator(reference, trainers):
    results, carry, _ = reference
    actor = jax.tree.map(lambda x: x[0], carry.agent.actor_params)
    scores = {}
    for cfg in (SIM, level_config(SIM, Level(0, 1, 1.0))):  # built apart from the trainer
        evaluate = jax.jit(make_evaluate(NavigationEnv(cfg), eval_policy(trainers[0].sac, cfg),
                                         TRAIN.eval_episodes))
        scores[cfg.n_laser] = float(np.mean(evaluate(EvalParams(actor, False)).score))
    np.testing.assert_allclose(results["scores"][-1][0], scores[8], rtol=1e-5)
    assert scores[0] != pytest.approx(scores[8], rel=1e-3)


@pytest.mark.slow
def test_switch_observes_at_the_new_level_and_empties_the_buffer_on_request(reference, trainers):
    _, carry, _ = reference
    size = np.asarray(carry.buffer.size)
    assert (size == 6 * 40 * SIM.n_vehicles).all()  # every transition of the run kept
    copy = lambda c: jax.tree.map(lambda x: x.copy(), c)  # switch donates its carry
    kept = trainers[1].switch(copy(carry), False)
    emptied = trainers[1].switch(copy(carry), True)
    np.testing.assert_array_equal(kept.buffer.size, size)
    np.testing.assert_array_equal(kept.buffer.data.reward, carry.buffer.data.reward)
    assert (np.asarray(emptied.buffer.size) == 0).all()
    assert (np.asarray(emptied.buffer.position) == 0).all()
    state = jax.tree.map(lambda x: np.asarray(x)[1, 0], carry.env_state.sim)  # seed 1, env 0
    expected = sim.observe(state, level_config(SIM, Level(4, 2, 1.0)), xp=np)  # NumPy twin
    np.testing.assert_allclose(np.asarray(kept.obs)[1, 0], expected, atol=1e-5)


@pytest.mark.slow
def test_resume_in_mid_schedule_is_exact(reference, trainers, tmp_path):
    results, carry, _ = reference
    for stop in (1, 2):  # before the epoch that starts with a switch, and after the one with one
        run_dir = tmp_path / f"stop{stop}"
        train(RunSpec(TRAIN, SIM, SAC_CFG), run_dir=run_dir, progress=False, trainer=trainers,
              stop_after=stop)
        resumed, resumed_carry = train(RunSpec(TRAIN, SIM, SAC_CFG), run_dir=run_dir, resume=True,
                                       progress=False, trainer=trainers)
        assert resumed["scores"] == results["scores"]
        assert resumed["samples_by_level"] == results["samples_by_level"]
        jax.tree.map(np.testing.assert_array_equal, resumed_carry.agent, carry.agent)


@pytest.mark.slow
def test_empty_buffer_at_switch_keeps_only_the_last_level(trainers, tmp_path):
    cfg = TRAIN.replace(empty_buffer_at_switch=True, cycles=4, fidelity=SCHEDULE)
    _, carry = train(RunSpec(cfg, SIM, SAC_CFG), progress=False, trainer=trainers)
    # 4 cycles: LF cycle 0, 4 rays cycle 1, HF cycles 2-3; only the HF level's are kept
    assert (np.asarray(carry.buffer.size) == 2 * 40 * SIM.n_vehicles).all()


@pytest.mark.slow
@pytest.mark.parametrize("num_envs", [1, 3])
def test_mfs_and_expert_follow_the_schedule_and_search_on_lf(num_envs, tmp_path):
    """mfs (every crash searched) and expert, seeds vmapped: training steps and stored
    transitions by level add up to the run's counts, the searches' LF steps sit under 0x1."""
    sim_cfg = SimConfig(n_vehicles=3, n_laser=8, substeps=2, max_steps=20)
    sac_cfg = SACConfig(hidden=(16,), batch_size=32, buffer_size=2000, warmup_steps=20)
    base = TrainConfig(method="mfs", seeds=2, cycles=4, eval_every=2, steps_per_cycle=20,
                       updates_per_cycle=4, eval_episodes=2, num_envs=num_envs,
                       checkpoint_every=0, fidelity=((4, 2, 0.5), (8, 2, 1.0)))
    mfs_cfg = MFSConfig(search_decay=0.0)
    results, _ = train(RunSpec(base, sim_cfg, sac_cfg, mfs_cfg), run_dir=tmp_path / "mfs",
                       progress=False)
    expert_cfg = mfs_cfg.replace(expert_path=results["actor"]["path"])
    expert, _ = train(RunSpec(base.replace(method="expert"), sim_cfg, sac_cfg, expert_cfg),
                      run_dir=tmp_path / "x", progress=False)
    for run in (results, expert):
        by_level = {k: np.asarray(v) for k, v in run["samples_by_level"].items()}
        stored = {k: np.asarray(v) for k, v in run["stored_by_level"].items()}
        assert set(stored) == {"4x2", "8x2"}
        np.testing.assert_array_equal(by_level["4x2"][0], by_level["4x2"][1])  # 4x2: epoch 1
        assert (stored["8x2"][0] == 0).all() and (stored["8x2"][1] > 0).all()
        assert (by_level["4x2"][-1] + by_level["8x2"][-1]).tolist() == run[
            "final_hf_samples_per_seed"]
        lf = by_level.get("0x1", np.zeros_like(by_level["8x2"]))[-1]
        assert lf.tolist() == run["final_lf_samples_per_seed"]
        assert (stored["4x2"][-1] + stored["8x2"][-1] == 4 * 20 * num_envs).all()
    assert sum(results["final_lf_samples_per_seed"]) > 0  # the searches ran
