"""Laser ranges and observations.

A ray needs no trigonometry per obstacle: with d_k the ray's unit direction (a rotation of a
constant table by the vehicle's heading) and c the obstacle centre relative to the ray origin,
the ray meets the disc iff t = c.d_k > 0 and |c|^2 - t^2 < r^2, at t - sqrt(r^2 - |c|^2 + t^2).
"""

from __future__ import annotations

import numpy as np
import jax.numpy as jnp

from mfsjax.sim.config import SimConfig
from mfsjax.sim.state import SimState


def ray_angles(n_laser: int) -> np.ndarray:
    """(n_laser,) angles of the rays relative to the heading: 2 pi k / n_laser."""
    return 2 * np.pi * np.arange(n_laser) / max(n_laser, 1)


def lidar(state: SimState, cfg: SimConfig, xp=jnp):
    """(..., n, n_laser) range along each ray to the nearest active vehicle (or wall).

    Ray k of vehicle i points at theta_i + 2 pi k / n_laser from its centre; no hit reads
    cfg.laser_range. The vehicle itself and inactive vehicles are not seen.
    """
    n, k = state.active.shape[-1], cfg.n_laser
    pose = state.pose
    if k == 0:
        return xp.full(pose.shape[:-1] + (0,), cfg.laser_range, dtype=pose.dtype)
    base = ray_angles(k)
    cos_b, sin_b = np.cos(base).astype(np.float32), np.sin(base).astype(np.float32)
    cos_t, sin_t = xp.cos(pose[..., 2:3]), xp.sin(pose[..., 2:3])
    ray_x = cos_t * cos_b - sin_t * sin_b  # (..., n, k)
    ray_y = sin_t * cos_b + cos_t * sin_b
    rel = pose[..., None, :, :2] - pose[..., :, None, :2]  # (..., i, j, 2): centre j from i
    along = ray_x[..., :, :, None] * rel[..., :, None, :, 0] + \
        ray_y[..., :, :, None] * rel[..., :, None, :, 1]  # (..., i, k, j)
    centre_sq = xp.sum(rel * rel, axis=-1)[..., :, None, :]
    gap = cfg.vehicle_radius ** 2 - centre_sq + along * along  # > 0 iff the ray's line meets disc
    visible = (state.active[..., None, :] & ~xp.eye(n, dtype=bool))[..., :, None, :]
    hit = visible & (along > 0) & (gap > 0)
    distance = xp.where(hit, along - xp.sqrt(xp.where(hit, gap, 0.0)), cfg.laser_range)
    ranges = xp.min(distance, axis=-1)
    if cfg.walls:
        ranges = xp.minimum(ranges, _wall_distance(pose[..., :2], ray_x, ray_y, cfg, xp))
    return xp.clip(ranges, 0.0, cfg.laser_range)


def _wall_distance(position, ray_x, ray_y, cfg: SimConfig, xp):
    """Distance from inside the arena to its boundary along each ray."""
    a = cfg.arena_half_size
    tiny = 1e-9

    def axis(p, d):
        bound = xp.where(d > 0, a, -a)
        return xp.where(xp.abs(d) > tiny, (bound - p[..., None]) / xp.where(
            xp.abs(d) > tiny, d, 1.0), cfg.laser_range)

    return xp.minimum(axis(position[..., 0], ray_x), axis(position[..., 1], ray_y))


def laser_block_index(cfg: SimConfig) -> np.ndarray:
    """(obs_laser_dim,) which ray fills each slot of the observation's laser block."""
    return (np.arange(cfg.obs_laser_dim) * cfg.n_laser) // cfg.obs_laser_dim


def observe(state: SimState, cfg: SimConfig, xp=jnp):
    """(..., n, 2 + obs_laser_dim) per-vehicle observation, about [-1, 1].

    The target in the vehicle's frame (x ahead, y left) divided by the arena side, then the
    laser block divided by laser_range: with fewer rays than slots each reading is repeated,
    with no rays the block is constant 1 (paper footnote 1), so one policy fits every level.
    """
    pose = state.pose
    delta = state.target - pose[..., :2]
    cos_t, sin_t = xp.cos(pose[..., 2]), xp.sin(pose[..., 2])
    scale = 2 * cfg.arena_half_size
    local = xp.stack([(cos_t * delta[..., 0] + sin_t * delta[..., 1]) / scale,
                      (-sin_t * delta[..., 0] + cos_t * delta[..., 1]) / scale], axis=-1)
    if cfg.n_laser == 0:
        block = xp.ones(pose.shape[:-1] + (cfg.obs_laser_dim,), dtype=local.dtype)
    else:
        block = lidar(state, cfg, xp)[..., laser_block_index(cfg)] / cfg.laser_range
    return xp.concatenate([local, block.astype(local.dtype)], axis=-1)
