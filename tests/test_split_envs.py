"""mfsjax.devices: a CPU started as several JAX devices, environments split over them.

JAX fixes its device count when the backend starts, so the 4-device checks run in one
subprocess (this file run as a script) that starts with `use_cpu_cores(4)` and prints what
it saw as JSON; this process keeps its single device for the error checks.
"""

import json
import subprocess
import sys
from pathlib import Path

import jax
import pytest

from mfsjax.devices import env_sharding, split_envs, use_cpu_cores
from mfsjax.validation import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def four_devices() -> dict:
    """In a fresh process: 4 CPU devices, how batches split over them, and a naive rollout of
    split environments against the same rollout on one device."""
    import numpy as np

    from mfsjax import sim
    from mfsjax.sim.timing import initial_states, make_naive_rollout
    started = use_cpu_cores(4)
    cfg = sim.SimConfig(n_vehicles=3, n_laser=8, substeps=2)
    rollout = make_naive_rollout(cfg, 6)
    states = initial_states(cfg, 8)
    split = split_envs(states)
    on_one = rollout(jax.device_put(states, jax.local_devices()[0]))
    on_four = rollout(split)
    return {"started": started, "devices": jax.local_device_count(),
            "split": {e: env_sharding(e).mesh.size for e in (1, 2, 6, 8, 12)},
            "shard_rows": sorted({s.data.shape[0] for s in split.pose.addressable_shards}),
            "outputs_on": len(on_four[0].sharding.device_set),
            "same": all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(on_one),
                                                             jax.tree.leaves(on_four))),
            "again": use_cpu_cores(4)}


@pytest.fixture(scope="module")
def seen():
    done = subprocess.run([sys.executable, str(Path(__file__))], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-4000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_environments_split_over_as_many_devices_as_divide_them(seen):
    assert seen["started"] == seen["devices"] == 4
    assert seen["split"] == {"1": 1, "2": 2, "6": 2, "8": 4, "12": 4}
    assert seen["shard_rows"] == [2]  # 8 environments, 2 a device


def test_a_rollout_of_split_environments_is_the_one_device_rollout_bit_for_bit(seen):
    assert seen["outputs_on"] == 4 and seen["same"]


def test_asking_again_for_the_started_count_is_no_error(seen):
    assert seen["again"] == 4


def test_a_count_below_one_names_the_setting():
    with pytest.raises(ConfigError, match=r"cpu_devices=0 is invalid: allowed an int >= 1"):
        use_cpu_cores(0)


def test_cores_asked_for_after_the_backend_started_say_when_to_ask():
    jax.numpy.zeros(1).block_until_ready()  # the backend has started
    with pytest.raises(RuntimeError, match=r"before any JAX operation"):
        use_cpu_cores(jax.local_device_count() + 1)
    assert use_cpu_cores(jax.local_device_count()) == jax.local_device_count()


if __name__ == "__main__":
    print(json.dumps(four_devices()))
