"""The naive policy: each vehicle drives forward straight at its target."""

from __future__ import annotations

import jax.numpy as jnp

from mfsjax.sim import geodesic
from mfsjax.sim.arrays import arctan2, sincos
from mfsjax.sim.config import SimConfig
from mfsjax.sim.state import SimState


def target_in_vehicle_frame(state: SimState, xp=jnp):
    """(..., n, 2) each target relative to its vehicle, x ahead and y to the left."""
    return _in_vehicle_frame(state, state.target, xp)


def aim_in_vehicle_frame(state: SimState, cfg: SimConfig, xp=jnp):
    """(..., n, 2) where each vehicle aims, in its frame: its target, or with
    cfg.waypoint_lookahead > 0 the waypoint that far along the way around the walls."""
    if cfg.waypoint_lookahead == 0:
        return target_in_vehicle_frame(state, xp)
    aim = geodesic.aim_point(state.pose[..., :2], state.target, cfg, xp)
    return _in_vehicle_frame(state, aim, xp)


def _in_vehicle_frame(state: SimState, point, xp):
    delta = point - state.pose[..., :2]
    sin_t, cos_t = sincos(state.pose[..., 2], xp)
    return xp.stack([cos_t * delta[..., 0] + sin_t * delta[..., 1],
                     -sin_t * delta[..., 0] + cos_t * delta[..., 1]], axis=-1)


def naive_policy(state: SimState, cfg: SimConfig, xp=jnp):
    """(..., n, 2) full speed ahead, steering (saturated) at the target's bearing (or the
    waypoint's, with cfg.waypoint_lookahead > 0)."""
    local = aim_in_vehicle_frame(state, cfg, xp)
    steer = xp.clip(arctan2(local[..., 1], local[..., 0], xp) / cfg.max_steer, -1.0, 1.0)
    return xp.stack([xp.ones_like(steer), steer], axis=-1)
