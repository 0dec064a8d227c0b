"""Kinematic-bicycle motion, crash and reach events: one step of the simulator.

Every function takes the array module `xp` (jax.numpy by default, numpy for the host twin), so
the device simulator and the one the depth-first search calls on the host are the same code.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from mfsjax.sim import geodesic
from mfsjax.sim.arrays import materialise, sincos
from mfsjax.sim.config import SimConfig
from mfsjax.sim.obstacles import touches
from mfsjax.sim.state import SimState, StepInfo


def controls(action, cfg: SimConfig, xp=jnp):
    """Speed v and yaw rate omega of each vehicle from actions in [-1, 1]^2 (clipped)."""
    action = xp.clip(action, -1.0, 1.0)
    v = action[..., 0] * cfg.v_max
    sin_phi, cos_phi = sincos(action[..., 1] * cfg.max_steer, xp)
    omega = v * sin_phi / (cos_phi * cfg.wheelbase)
    return v, omega


def wrap_angle(angle):
    """The same angle in [-pi, pi], for floats, NumPy and JAX arrays (np.round defers to the
    array's own round; rounding is several times cheaper than a float modulo under XLA)."""
    return angle - 2 * math.pi * np.round(angle / (2 * math.pi))


def step(state: SimState, action, cfg: SimConfig, xp=jnp) -> tuple[SimState, StepInfo]:
    """Advance one step of cfg.dt in cfg.substeps exact arcs, checking events after each.

    action: (..., n, 2) [a_vel, a_phi]. A vehicle that crashes or arrives becomes inactive at
    that sub-step: it stops, stops colliding and is invisible to lasers. A crash takes
    precedence over an arrival in the same sub-step. Inactive vehicles ignore their actions.
    Under constant controls every sub-step turns by the same angle, so the chord of each arc is
    one fixed rotation of the previous one: no trigonometry inside the sub-step loop.
    """
    v, omega = controls(action, cfg, xp)
    h = cfg.dt / cfg.substeps
    x, y, theta = state.pose[..., 0], state.pose[..., 1], state.pose[..., 2]
    tx, ty = state.target[..., 0], state.target[..., 1]
    half, v = materialise((omega * h / 2, v), xp)
    (sin_half, cos_half), (sin_t, cos_t) = materialise((sincos(half, xp), sincos(theta, xp)), xp)
    small = xp.abs(half) < 1e-6
    chord = v * h * xp.where(small, 1.0, sin_half / xp.where(small, 1.0, half))
    cos_turn, sin_turn = 1 - 2 * sin_half ** 2, 2 * sin_half * cos_half
    chord_x = chord * (cos_t * cos_half - sin_t * sin_half)
    chord_y = chord * (sin_t * cos_half + cos_t * sin_half)
    start_distance = _distance(x, y, state.target, cfg, xp)
    no = xp.zeros_like(state.active)

    def substep(carry):
        x, y, chord_x, chord_y, active, crashed, moves = carry
        x = xp.where(active, x + chord_x, x)
        y = xp.where(active, y + chord_y, y)
        moves = moves + active
        chord_x, chord_y = (cos_turn * chord_x - sin_turn * chord_y,
                            sin_turn * chord_x + cos_turn * chord_y)
        crash_now = collisions(x, y, active, cfg, xp, state.obstacles)
        reach_now = active & ~crash_now & ((tx - x) ** 2 + (ty - y) ** 2 < cfg.reach_radius ** 2)
        return x, y, chord_x, chord_y, active & ~crash_now & ~reach_now, crashed | crash_now, moves

    carry = (x, y, chord_x, chord_y, state.active, no, xp.zeros(no.shape, dtype=x.dtype))
    x, y, _, _, active, crashed, moves = _repeat(substep, carry, cfg.substeps, xp)
    arrived = state.active & ~active & ~crashed  # every other stop is an arrival
    theta = wrap_angle(theta + moves * 2 * half)
    end_distance = _distance(x, y, state.target, cfg, xp)
    shaping = xp.where(state.active, cfg.progress_coef * (start_distance - end_distance), 0.0)
    reward = shaping + cfg.r_reach * arrived + cfg.r_crash * crashed
    info = StepInfo(reward=reward, shaping=shaping, crashed=crashed, arrived=arrived,
                    active=active)
    pose = xp.stack([x, y, theta], axis=-1)
    return state.replace(pose=pose, active=active), info


def _distance(x, y, target, cfg: SimConfig, xp):
    """Distance to the target that progress shaping counts: straight, or around the walls."""
    if cfg.progress == "geodesic":
        return geodesic.geodesic_distance(xp.stack([x, y], axis=-1), target, cfg, xp)
    return xp.sqrt((target[..., 0] - x) ** 2 + (target[..., 1] - y) ** 2)


def _repeat(body, carry, times: int, xp):
    """body applied `times` times: a compiled loop under JAX (unrolling the sub-steps lets XLA
    recompute the chain in every consumer), a plain loop under NumPy."""
    if xp is jnp:
        return jax.lax.fori_loop(0, times, lambda _, c: body(c), carry)
    for _ in range(times):
        carry = body(carry)
    return carry


def collisions(x, y, active, cfg: SimConfig, xp=jnp, obstacles=None):
    """(..., n) bool: active vehicles whose disc overlaps another active one's, a wall or one
    of `obstacles` (an `Obstacles` set, or None).

    x, y: (..., n) centres. All n x n pairs at once: under XLA one broadcast beats a loop over
    the n (n - 1) / 2 pairs, whose stacked columns it transposes back every sub-step.
    """
    n = active.shape[-1]
    limit = (2 * cfg.vehicle_radius) ** 2
    dx, dy = x[..., :, None] - x[..., None, :], y[..., :, None] - y[..., None, :]
    near = dx * dx + dy * dy < limit
    pair = active[..., :, None] & active[..., None, :] & ~np.eye(n, dtype=bool)
    hit = xp.any(near & pair, axis=-1)
    if cfg.walls:
        wall = cfg.arena_half_size - cfg.vehicle_radius
        hit = hit | (active & ((xp.abs(x) > wall) | (xp.abs(y) > wall)))
    if obstacles is not None:
        hit = hit | (active & touches(x, y, cfg.vehicle_radius, obstacles, xp))
    return hit
