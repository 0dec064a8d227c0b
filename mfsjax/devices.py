"""Where batches of environments run: the local devices as a (seed, env) mesh, a batch's
leading environment axis split over them, and a CPU's cores started as that many JAX devices.

On a multi-core CPU, JAX has one device by default and XLA splits each kernel of a step over
the cores, joining them after every kernel; a simulator step is many small kernels, so the
joins cost more than the work at small widths. Started as one device per core, the
environments split over the devices run as independent programs, one per core, with the same
results (docs/simulator.md has the timings).
"""

from __future__ import annotations

import math
import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from mfsjax.validation import ConfigError, is_int


def use_cpu_cores(count: int | None = None) -> int:
    """Start JAX's CPU backend as `count` devices (None: one per core) -> the count. Call it
    right after `import jax`, before any JAX operation: the device count is fixed when the
    backend starts."""
    count = (os.cpu_count() or 1) if count is None else count
    if not is_int(count) or count < 1:
        raise ConfigError("", "cpu_devices", count, "an int >= 1")
    try:
        jax.config.update("jax_num_cpu_devices", count)
    except RuntimeError:
        if jax.local_device_count() == count:  # started so already
            return count
        raise RuntimeError(
            f"use_cpu_cores({count}) came after JAX started its backend with "
            f"{jax.local_device_count()} device(s): call it before any JAX operation") from None
    return count


def make_mesh(seeds: int, num_envs: int, devices=None) -> Mesh:
    """A (seed, env) mesh over the local devices: seeds take what divides them, envs the rest."""
    devices = list(jax.local_devices() if devices is None else devices)
    seed_devices = math.gcd(seeds, len(devices))
    env_devices = math.gcd(num_envs, len(devices) // seed_devices)
    grid = np.array(devices[:seed_devices * env_devices]).reshape(seed_devices, env_devices)
    return Mesh(grid, ("seed", "env"))


def env_sharding(num_envs: int, devices=None) -> NamedSharding:
    """Arrays with a leading axis of num_envs environments split over as many of the local
    devices as divide it."""
    return NamedSharding(make_mesh(1, num_envs, devices), PartitionSpec("env"))


def split_envs(batch, devices=None):
    """A batch (a pytree of arrays with a leading environment axis, e.g. a batched SimState)
    placed with its environments split over the local devices; a function jitted on it then
    runs on every device's part (results as on one device)."""
    num_envs = jax.tree.leaves(batch)[0].shape[0]
    return jax.device_put(batch, env_sharding(num_envs, devices))
