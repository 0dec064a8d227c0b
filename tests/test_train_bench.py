"""benchmarks/train_bench.py: the VMAS VecEnv's row layout (skipped without torch/vmas/sbx) and
a tiny interleaved run of the contenders (slow)."""

import numpy as np
import pytest

from benchmarks import train_bench
from mfsjax.sim import SimConfig
from mfsjax.train import TrainConfig

TINY_SIM = SimConfig(n_vehicles=2, n_laser=8, max_steps=4)


def needs_vmas_sbx():
    missing = train_bench.vmas_sbx_available()
    if missing:
        pytest.skip(missing)


def test_vmas_vec_env_rows_and_time_limit():
    needs_vmas_sbx()
    env = train_bench.make_vmas_vec_env(3, TINY_SIM, max_steps=TINY_SIM.max_steps)
    assert env.num_envs == 3 * TINY_SIM.n_vehicles
    obs = env.reset()
    assert obs.shape == (6, 6 + TINY_SIM.n_laser) and obs.dtype == np.float32
    actions = np.zeros((6, 2), np.float32)
    for _ in range(TINY_SIM.max_steps - 1):
        obs, rewards, dones, infos = env.step(actions)
        assert rewards.shape == (6,) and not dones.any()
    last, _, dones, infos = env.step(actions)
    assert dones.all()  # every environment reaches the time limit together
    assert all(info["TimeLimit.truncated"] for info in infos)
    assert infos[0]["terminal_observation"].shape == obs.shape[1:]
    # the returned observations are the fresh episodes' (positions moved back to spawns)
    assert not np.allclose(last, np.stack([info["terminal_observation"] for info in infos]))


@pytest.mark.slow
def test_tiny_interleaved_run():
    vmas = train_bench.vmas_sbx_available() is None
    cases, rounds = train_bench.measure(
        [1, 2], rounds=2, cycles=1, warmup=1, sim_cfg=TINY_SIM,
        train_cfg=TrainConfig(steps_per_cycle=4, updates_per_cycle=2), vmas=vmas, quiet=True)
    assert [c["num_envs"] for c in cases] == [1, 2] and len(rounds) == 2
    for case in cases:
        for name in ("mfsjax", "mfsjax_loop"):  # the device epoch and the host loop
            assert case[f"{name}_cycles_per_s"] > 0 and len(case[f"{name}_cycles_s"]) == 2
        assert case["mfsjax_rollout_s_per_cycle"] is None  # an epoch is one call
        assert case["mfsjax_loop_rollout_s_per_cycle"] > 0
        assert (case["ratio"] is not None) == vmas == (case["loop_ratio"] is not None)
