"""The naive policy: each vehicle drives forward straight at its target."""

from __future__ import annotations

import jax.numpy as jnp

from mfsjax.sim.arrays import arctan2, sincos
from mfsjax.sim.config import SimConfig
from mfsjax.sim.state import SimState


def target_in_vehicle_frame(state: SimState, xp=jnp):
    """(..., n, 2) each target relative to its vehicle, x ahead and y to the left."""
    delta = state.target - state.pose[..., :2]
    sin_t, cos_t = sincos(state.pose[..., 2], xp)
    return xp.stack([cos_t * delta[..., 0] + sin_t * delta[..., 1],
                     -sin_t * delta[..., 0] + cos_t * delta[..., 1]], axis=-1)


def naive_policy(state: SimState, cfg: SimConfig, xp=jnp):
    """(..., n, 2) full speed ahead, steering (saturated) at the target's bearing."""
    local = target_in_vehicle_frame(state, xp)
    steer = xp.clip(arctan2(local[..., 1], local[..., 0], xp) / cfg.max_steer, -1.0, 1.0)
    return xp.stack([xp.ones_like(steer), steer], axis=-1)
