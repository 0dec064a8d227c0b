"""Sharding over several devices: an mfs run with its seeds and environments over 4 devices
against the same run on 1, and runs resumed on another number of devices than they started on.

JAX fixes the number of CPU devices when it initialises, so the runs happen in one subprocess
started with XLA_FLAGS=--xla_force_host_platform_device_count=4 (this process keeps its single
device); `make_trainer(devices=...)` picks 1 or 4 of them there. The subprocess saves every
run's results and final carry, which the tests compare. Slow: four trainers compile in it.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mfsjax.train import RunSpec

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
COUNTS = ("hf_samples", "lf_samples", "puzzles_found", "puzzles_solved", "rewinds",
          "plan_transitions", "final_hf_samples_per_seed", "final_lf_samples_per_seed")


def configs():
    from mfsjax.mfs import MFSConfig
    from mfsjax.sac import SACConfig
    from mfsjax.sim import SimConfig
    from mfsjax.train import TrainConfig
    sim_cfg = SimConfig(n_vehicles=3, n_laser=8, substeps=2, max_steps=20)
    sac_cfg = SACConfig(hidden=(16,), batch_size=32, buffer_size=2000, warmup_steps=20)
    # 1 seed x 4 environments: on 4 devices a (seed 1, env 4) mesh
    mfs_train = TrainConfig(method="mfs", seeds=1, cycles=4, eval_every=2, steps_per_cycle=20,
                            updates_per_cycle=4, eval_episodes=2, num_envs=4,
                            checkpoint_every=0)
    mfs_cfg = MFSConfig(search_decay=0.0, workers=0)  # every crash searched, in-process
    # 2 seeds x 2 environments: on 4 devices a (seed 2, env 2) mesh
    sac_train = TrainConfig(seeds=2, cycles=4, eval_every=2, steps_per_cycle=20,
                            updates_per_cycle=4, eval_episodes=2, num_envs=2,
                            checkpoint_every=1)
    return sim_cfg, sac_cfg, mfs_train, mfs_cfg, sac_train


def worker(out: Path) -> None:
    """In the 4-device subprocess: the runs, each saved as out/<name>.json and .npz."""
    import jax

    from mfsjax.train import make_trainer, train
    assert jax.device_count() == 4, jax.devices()
    sim_cfg, sac_cfg, mfs_train, mfs_cfg, sac_train = configs()
    meshes = {"1": jax.devices()[:1], "4": jax.devices()}

    def save(name, results, carry):
        (out / f"{name}.json").write_text(json.dumps(results))
        leaves = jax.tree.leaves(jax.device_get(carry))
        np.savez(out / f"{name}.npz", *leaves)

    for label, devices in meshes.items():
        for updates in (0, mfs_train.updates_per_cycle):
            cfg = mfs_train.replace(updates_per_cycle=updates)
            trainer = make_trainer(RunSpec(cfg, sim_cfg, sac_cfg, mfs_cfg), devices=devices)
            results, carry = train(RunSpec(cfg, sim_cfg, sac_cfg, mfs_cfg), progress=False,
                                   trainer=trainer)
            results["explore_shards"] = [(x.shape, x.sharding.shard_shape(x.shape)) for x in (
                carry.explore.paused, carry.explore.episodes.obs, carry.explore.hf_steps)]
            save(f"mfs_{updates}_{label}", results, carry)
    sac = {label: make_trainer(RunSpec(sac_train, sim_cfg, sac_cfg), devices=devices)
           for label, devices in meshes.items()}
    for label in meshes:
        save(f"sac_{label}",
             *train(RunSpec(sac_train, sim_cfg, sac_cfg), progress=False, trainer=sac[label]))
    for first, then in (("4", "1"), ("1", "4"), ("4", "4")):  # half on one, the rest on another
        run_dir = out / f"run_{first}_{then}"
        save(f"sac_{first}_half",
             *train(RunSpec(sac_train, sim_cfg, sac_cfg), run_dir=run_dir, stop_after=1,
                    progress=False, trainer=sac[first]))
        # resumed with nothing left to train: the restored carry itself
        save(f"sac_{first}_restored_on_{then}",
             *train(RunSpec(sac_train, sim_cfg, sac_cfg), run_dir=run_dir, resume=True,
                    stop_after=1, progress=False, trainer=sac[then]))
        save(f"sac_{first}_then_{then}",
             *train(RunSpec(sac_train, sim_cfg, sac_cfg), run_dir=run_dir, resume=True,
                    progress=False, trainer=sac[then]))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = tmp_path_factory.mktemp("devices")
    # XLA's default code generation: with the session's fast-compile flags the one-device and
    # sharded rollouts round differently
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4",
           "JAX_PLATFORMS": "cpu"}
    done = subprocess.run([sys.executable, str(Path(__file__)), str(out)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=1200)
    assert done.returncode == 0, done.stderr[-4000:]

    def load(name):
        with np.load(out / f"{name}.npz") as leaves:
            return (json.loads((out / f"{name}.json").read_text()),
                    [leaves[f"arr_{i}"] for i in range(len(leaves.files))])
    return load


def assert_same_carry(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def assert_close_carry(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, rtol=1e-4, atol=1e-4)


def test_mfs_rollout_sharded_over_four_devices_is_the_one_device_rollout(runs):
    """Without updates (the same parameters throughout), the mfs run over 4 devices, its 4
    environments one per device, is the 1-device run bit for bit: rollouts, puzzles, rewinds,
    plans, buffer, evaluation."""
    one, carry_one = runs("mfs_0_1")
    four, carry_four = runs("mfs_0_4")
    assert one["mesh"] == {"seed": 1, "env": 1} and four["mesh"] == {"seed": 1, "env": 4}
    # the MFS state is split over the environments like the environments themselves: one
    # environment per device (the episode buffers' env axis is their fourth)
    (paused, paused_shard), (episodes, episodes_shard), (count, count_shard) = four[
        "explore_shards"]
    assert paused == [1, 4] and paused_shard == [1, 1] and count_shard == count == [1]
    assert episodes_shard == episodes[:3] + [1] + episodes[4:] and episodes[3] == 4
    assert one["final_puzzles_solved_per_seed"][0] > 0  # the runs have rewinds to agree on
    for key in COUNTS + ("scores", "scores_unshaped", "naive"):
        assert four[key] == one[key], key
    assert_same_carry(carry_four, carry_one)


def test_mfs_training_sharded_over_four_devices_agrees_with_one_device(runs):
    """With updates: the same counts (every HF and LF step, puzzle, rewind and plan), the
    parameters and scores to float rounding: the SAC update compiled for a mesh rounds
    differently from the 1-device one (it differs in the last bits from the first update on)."""
    one, carry_one = runs("mfs_4_1")
    four, carry_four = runs("mfs_4_4")
    assert four["mesh"] == {"seed": 1, "env": 4}
    assert one["final_puzzles_solved_per_seed"][0] > 0
    for key in COUNTS:
        assert four[key] == one[key], key
    np.testing.assert_allclose(four["scores"], one["scores"], rtol=1e-4, atol=1e-4)
    assert_close_carry(carry_four, carry_one)


def test_a_checkpoint_restores_exactly_on_another_number_of_devices(runs):
    """Resuming on another mesh is allowed: the checkpoint holds the whole carry and orbax
    lays it out as the new trainer shards it, bit for bit (docs/training.md)."""
    for first, then in (("4", "1"), ("1", "4"), ("4", "4")):
        half, carry_half = runs(f"sac_{first}_half")
        restored, carry_restored = runs(f"sac_{first}_restored_on_{then}")
        assert restored["mesh"] == runs(f"sac_{then}")[0]["mesh"]
        assert restored["scores"] == half["scores"]
        assert_same_carry(carry_restored, carry_half)


def test_resuming_on_another_number_of_devices_continues_as_that_mesh_would(runs):
    """On the same mesh the resumed run is the uninterrupted one bit for bit; on another one it
    continues on the new mesh, whose SAC updates round differently: the same samples, the
    parameters and scores to float rounding."""
    whole = {label: runs(f"sac_{label}") for label in ("1", "4")}
    assert whole["4"][0]["mesh"] == {"seed": 2, "env": 2}
    same, carry_same = runs("sac_4_then_4")
    assert same["scores"] == whole["4"][0]["scores"]
    assert_same_carry(carry_same, whole["4"][1])
    for name in ("sac_4_then_1", "sac_1_then_4"):
        resumed, carry_resumed = runs(name)
        for label in ("1", "4"):
            assert resumed["hf_samples"] == whole[label][0]["hf_samples"], name
            np.testing.assert_allclose(resumed["scores"], whole[label][0]["scores"],
                                       rtol=1e-4, atol=1e-4)
            assert_close_carry(carry_resumed, whole[label][1])


if __name__ == "__main__":
    worker(Path(sys.argv[1]))
