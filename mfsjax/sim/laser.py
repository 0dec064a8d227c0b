"""Laser ranges and observations.

A ray needs no trigonometry per obstacle: with d_k the ray's unit direction (a rotation of a
constant table by the vehicle's heading) and c the obstacle centre relative to the ray origin,
the ray meets the disc iff t = c.d_k > 0 and |c|^2 - t^2 < r^2, at t - sqrt(r^2 - |c|^2 + t^2).
Obstacles are looped over (n is small) so each operation runs over the long ray axis. Active
discs never overlap (they would have crashed), so the chords a ray cuts are disjoint and
ordered like their midpoints t: the nearest hit is the hit of least t, and one square root per
ray suffices.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from mfsjax.sim.arrays import materialise, sincos
from mfsjax.sim.config import SimConfig
from mfsjax.sim.obstacles import obstacle_ranges
from mfsjax.sim.policy import aim_in_vehicle_frame
from mfsjax.sim.state import SimState


def ray_angles(n_laser: int) -> np.ndarray:
    """(n_laser,) angles of the rays relative to the heading: 2 pi k / n_laser."""
    return 2 * np.pi * np.arange(n_laser) / max(n_laser, 1)


def lidar(state: SimState, cfg: SimConfig, xp=jnp):
    """(..., n, n_laser) range along each ray to the nearest active vehicle, obstacle or wall.

    Ray k of vehicle i points at theta_i + 2 pi k / n_laser from its centre; no hit reads
    cfg.laser_range. The vehicle itself and inactive vehicles are not seen.
    """
    n, k = state.active.shape[-1], cfg.n_laser
    x, y, theta = state.pose[..., 0], state.pose[..., 1], state.pose[..., 2]
    if k == 0:
        return xp.full(x.shape + (0,), cfg.laser_range, dtype=x.dtype)
    ray_x, ray_y = materialise(ray_directions(theta, k, xp), xp)
    radius_sq = cfg.vehicle_radius ** 2
    nearest = xp.full(ray_x.shape, np.inf, dtype=ray_x.dtype)  # `along` of the nearest hit
    nearest_gap = xp.zeros(ray_x.shape, dtype=ray_x.dtype)
    for j in range(n):
        dx, dy = x[..., j:j + 1] - x, y[..., j:j + 1] - y  # (..., n): vehicle j from each i
        visible = state.active[..., j:j + 1] & (np.arange(n) != j)
        centre_sq = xp.where(visible, dx * dx + dy * dy, np.inf)[..., None]
        along = ray_x * dx[..., None] + ray_y * dy[..., None]
        gap = radius_sq - centre_sq + along * along  # > 0 iff the ray's line meets the disc
        nearer = (along > 0) & (gap > 0) & (along < nearest)
        nearest = xp.where(nearer, along, nearest)
        nearest_gap = xp.where(nearer, gap, nearest_gap)
    ranges = xp.where(nearest < np.inf, nearest - xp.sqrt(nearest_gap), cfg.laser_range)
    if state.obstacles is not None:
        ranges = xp.minimum(ranges, obstacle_ranges(x, y, ray_x, ray_y, state.obstacles,
                                                        cfg.laser_range, xp))
    if cfg.walls:
        ranges = xp.minimum(ranges, _wall_distance(x, y, ray_x, ray_y, cfg, xp))
    return xp.clip(ranges, 0.0, cfg.laser_range)


def ray_directions(theta, n_laser: int, xp=jnp):
    """Unit vectors (..., n, n_laser) x and y of every ray: the constant table rotated by theta."""
    base = ray_angles(n_laser)
    cos_b, sin_b = np.cos(base).astype(np.float32), np.sin(base).astype(np.float32)
    sin_t, cos_t = (u[..., None] for u in sincos(theta, xp))
    return cos_t * cos_b - sin_t * sin_b, sin_t * cos_b + cos_t * sin_b


def _wall_distance(x, y, ray_x, ray_y, cfg: SimConfig, xp):
    """Distance from inside the arena to its boundary along each ray."""
    a = cfg.arena_half_size
    tiny = 1e-9

    def axis(p, d):
        bound = xp.where(d > 0, a, -a)
        return xp.where(xp.abs(d) > tiny, (bound - p[..., None]) / xp.where(
            xp.abs(d) > tiny, d, 1.0), cfg.laser_range)

    return xp.minimum(axis(x, ray_x), axis(y, ray_y))


def laser_block_index(cfg: SimConfig) -> np.ndarray:
    """(obs_laser_dim,) which ray fills each slot of the observation's laser block."""
    return (np.arange(cfg.obs_laser_dim) * cfg.n_laser) // cfg.obs_laser_dim


def _fill_block(ranges, cfg: SimConfig):
    """(..., n, obs_laser_dim) from (..., n, n_laser): slot k holds ray laser_block_index[k].

    A product with a constant 0/1 matrix, exact for finite ranges: on XLA's CPU it is cheaper
    than a gather or a broadcast-reshape (docs/performance.md).
    """
    if cfg.n_laser == cfg.obs_laser_dim:
        return ranges
    select = np.zeros((cfg.n_laser, cfg.obs_laser_dim), np.float32)
    select[laser_block_index(cfg), np.arange(cfg.obs_laser_dim)] = 1.0
    return ranges @ select.astype(ranges.dtype)


def observe(state: SimState, cfg: SimConfig, xp=jnp):
    """(..., n, 2 + obs_laser_dim) per-vehicle observation.

    cfg.observation "proximity" (about [-1, 1]): the target in the vehicle's frame (x ahead,
    y left) divided by the arena side, then the laser block as proximity, 1 - range /
    laser_range: 0 where a ray sees nothing, so the (mostly empty) block does not drown the
    two target inputs. "range" (the authors' layout): the target in metres and the ranges in
    metres, laser_range where nothing is seen. With fewer rays than slots each reading is
    repeated; with no rays the block is constant (nothing seen, paper footnote 1), so one
    policy fits every level.
    """
    # Each piece is computed before the observation is assembled: fused into the assembly, XLA
    # evaluates its producers (the heading's update and its sine and cosine) once per slot.
    metres = cfg.observation == "range"
    local = aim_in_vehicle_frame(state, cfg, xp)
    local = materialise(local if metres else local / (2 * cfg.arena_half_size), xp)
    if cfg.n_laser == 0:
        return _with_constant_block(local, cfg.laser_range if metres else 0.0,
                                    cfg.obs_laser_dim, xp)
    ranges = _fill_block(lidar(state, cfg, xp), cfg).astype(local.dtype)
    block = materialise(ranges if metres else 1 - ranges / cfg.laser_range, xp)
    return xp.concatenate([local, block], axis=-1)


def _with_constant_block(local, value: float, width: int, xp):
    """(..., 2 + width): the two target inputs, then `width` copies of value.

    Chosen slot by slot: XLA's CPU writes a select in one vectorised pass, where it copies a
    concatenation (or a pad) row by row.
    """
    slot = np.arange(2 + width)
    return xp.where(slot == 0, local[..., :1], xp.where(slot == 1, local[..., 1:],
                                                        xp.asarray(value, local.dtype)))
