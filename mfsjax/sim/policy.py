"""The naive policy: each vehicle drives forward straight at its target."""

from __future__ import annotations

import jax.numpy as jnp

from mfsjax.sim.config import SimConfig
from mfsjax.sim.state import SimState


def naive_policy(state: SimState, cfg: SimConfig, xp=jnp):
    """(..., n, 2) full speed ahead, steering (saturated) at the target's bearing."""
    delta = state.target - state.pose[..., :2]
    bearing = xp.arctan2(delta[..., 1], delta[..., 0]) - state.pose[..., 2]
    bearing = xp.arctan2(xp.sin(bearing), xp.cos(bearing))
    steer = xp.clip(bearing / cfg.max_steer, -1.0, 1.0)
    return xp.stack([xp.ones_like(steer), steer], axis=-1)
