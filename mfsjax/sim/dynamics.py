"""Kinematic-bicycle motion, crash and reach events: one step of the simulator.

Every function takes the array module `xp` (jax.numpy by default, numpy for the host twin), so
the device simulator and the one the depth-first search calls on the host are the same code.
"""

from __future__ import annotations

import jax.numpy as jnp

from mfsjax.sim.config import SimConfig
from mfsjax.sim.state import SimState, StepInfo


def controls(action, cfg: SimConfig, xp=jnp):
    """Speed v and yaw rate omega of each vehicle from actions in [-1, 1]^2 (clipped)."""
    action = xp.clip(action, -1.0, 1.0)
    v = action[..., 0] * cfg.v_max
    omega = v * xp.tan(action[..., 1] * cfg.max_steer) / cfg.wheelbase
    return v, omega


def arc(pose, v, omega, duration: float, xp=jnp):
    """Exact motion along the circular arc of constant (v, omega) for `duration` seconds.

    The chord of the arc has length v*h*sinc(dtheta/2) at heading theta + dtheta/2, which is
    exact and stays finite as omega -> 0 (a straight line).
    """
    theta = pose[..., 2]
    dtheta = omega * duration
    chord = v * duration * xp.sinc(dtheta / (2 * xp.pi))
    mid = theta + dtheta / 2
    new_theta = xp.arctan2(xp.sin(theta + dtheta), xp.cos(theta + dtheta))
    return xp.stack([pose[..., 0] + chord * xp.cos(mid), pose[..., 1] + chord * xp.sin(mid),
                     new_theta], axis=-1)


def pairwise_sq_dist(points, xp=jnp):
    """(..., n, n) squared distances between the points (..., n, 2)."""
    diff = points[..., :, None, :] - points[..., None, :, :]
    return xp.sum(diff * diff, axis=-1)


def collisions(pose, active, cfg: SimConfig, xp=jnp):
    """(..., n) bool: active vehicles whose disc overlaps another active one (or a wall)."""
    n = active.shape[-1]
    others = active[..., None, :] & ~xp.eye(n, dtype=bool)
    close = pairwise_sq_dist(pose[..., :2], xp) < (2 * cfg.vehicle_radius) ** 2
    hit = active & xp.any(close & others, axis=-1)
    if cfg.walls:
        limit = cfg.arena_half_size - cfg.vehicle_radius
        hit = hit | (active & xp.any(xp.abs(pose[..., :2]) > limit, axis=-1))
    return hit


def target_distance(pose, target, xp=jnp):
    delta = target - pose[..., :2]
    return xp.sqrt(xp.sum(delta * delta, axis=-1))


def step(state: SimState, action, cfg: SimConfig, xp=jnp) -> tuple[SimState, StepInfo]:
    """Advance one step of cfg.dt in cfg.substeps exact arcs, checking events after each.

    action: (..., n, 2) [a_vel, a_phi]. A vehicle that crashes or arrives becomes inactive at
    that sub-step: it stops, stops colliding and is invisible to lasers. A crash takes
    precedence over an arrival in the same sub-step. Inactive vehicles ignore their actions.
    """
    v, omega = controls(action, cfg, xp)
    h = cfg.dt / cfg.substeps
    pose, active = state.pose, state.active
    start_distance = target_distance(pose, state.target, xp)
    crashed = xp.zeros_like(active)
    arrived = xp.zeros_like(active)
    for _ in range(cfg.substeps):
        pose = xp.where(active[..., None], arc(pose, v, omega, h, xp), pose)
        crash_now = collisions(pose, active, cfg, xp)
        reach_now = active & ~crash_now & (
            target_distance(pose, state.target, xp) < cfg.reach_radius)
        crashed = crashed | crash_now
        arrived = arrived | reach_now
        active = active & ~crash_now & ~reach_now
    moved = state.active
    shaping = xp.where(
        moved, cfg.progress_coef * (start_distance - target_distance(pose, state.target, xp)), 0.0)
    reward = shaping + cfg.r_reach * arrived + cfg.r_crash * crashed
    info = StepInfo(reward=reward, shaping=shaping, crashed=crashed, arrived=arrived,
                    active=active)
    return state.replace(pose=pose, active=active), info
