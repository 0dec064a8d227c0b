"""Static obstacles: line segments and discs, fixed for a scene, carried in the state.

Segments (M, 4) are x1, y1, x2, y2 (walls, the edges of boxes and polygons); discs (K, 3) are
x, y, r. Both are padded arrays with a mask, so environments with different maps share shapes
and still jit, vmap and scan together. Every function takes the array module `xp` (jax.numpy
or numpy), as the rest of the simulator does.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from flax import struct

from mfsjax.sim.arrays import materialise
from mfsjax.sim.gridcells import GridCells, fits, grid_cells, grid_ranges, grid_touches
from mfsjax.sim.gridmap import grid_segments
from mfsjax.sim.state import Array, SimState


@struct.dataclass
class Obstacles:
    """One scene's fixed obstacles (leading batch axes allowed); masked-out rows are absent."""

    segments: Array  # (..., M, 4) x1, y1, x2, y2
    segment_mask: Array  # (..., M) bool
    discs: Array  # (..., K, 3) x, y, r
    disc_mask: Array  # (..., K) bool
    map_id: Array  # (...,) int32: which of the scene's maps this is (-1: a user's own set)
    cells: GridCells | None = None  # a grid map's walls packed, when the segments are exactly
    # its `grid_segments`: lidar and crash tests then read the cells instead of the segments


def make_obstacles(segments=None, discs=None, xp=jnp, map_id: int = -1) -> Obstacles:
    """Obstacles from segments (M, 4) and discs (K, 3), all present; None or empty for none.

    Raises ValueError naming the argument when a shape or a radius is not allowed.
    """
    segments = _rows(segments, 4, "segments", "x1, y1, x2, y2")
    discs = _rows(discs, 3, "discs", "x, y, r")
    if discs.size and not np.all(discs[:, 2] > 0):
        raise ValueError(f"discs has a radius {discs[:, 2].min()}: allowed radii > 0")
    dtype = np.float64 if xp is np else np.float32
    return Obstacles(segments=xp.asarray(segments, dtype),
                     segment_mask=xp.ones(len(segments), bool), discs=xp.asarray(discs, dtype),
                     disc_mask=xp.ones(len(discs), bool), map_id=xp.asarray(map_id, np.int32))


def _rows(values, width: int, name: str, columns: str) -> np.ndarray:
    array = np.zeros((0, width)) if values is None else np.asarray(values, dtype=np.float64)
    if array.size == 0:
        return np.zeros((0, width))
    if array.ndim != 2 or array.shape[1] != width:
        raise ValueError(f"{name} has shape {array.shape}: allowed (count, {width}) as {columns}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} holds a non-finite value: allowed finite numbers")
    return array


def with_obstacles(state: SimState, segments=None, discs=None) -> SimState:
    """`state` with exactly these obstacles: segments (M, 4) as x1, y1, x2, y2, discs (K, 3) as
    x, y, r (None for none). Lidar sees them and a vehicle whose disc touches one crashes.

    A state with batch axes gets the same obstacles in every scene; to give each its own, build
    one state per scene (same M and K) and stack them.
    """
    xp = np if isinstance(state.pose, np.ndarray) else jnp
    obstacles = make_obstacles(segments, discs, xp)
    batch = state.active.shape[:-1]
    if batch:
        obstacles = type(obstacles)(**{
            name: xp.broadcast_to(value, batch + value.shape)
            for name, value in vars(obstacles).items()})
    return state.replace(obstacles=obstacles)


def grid_obstacles(grids, cell_size: float = 1.0, origin=(0.0, 0.0), xp=jnp) -> Obstacles:
    """Obstacles of one (H, W) occupancy grid or of stacked (..., H, W) grids (1 = wall; see
    `grid_segments` for the convention): their merged segments, padded to the longest map's
    count and masked, no discs, map_id -1. Grids of at most 32 cells a side also carry their
    packed cells, so lidar and crashes test a few grid lines instead of every segment."""
    grids = np.asarray(grids)
    flat = grids.reshape((-1,) + grids.shape[-2:])
    per_map = [grid_segments(g, cell_size, origin) for g in flat]
    m = max(1, max(len(s) for s in per_map))
    segments, mask = np.zeros((len(per_map), m, 4)), np.zeros((len(per_map), m), bool)
    for i, s in enumerate(per_map):
        segments[i, :len(s)], mask[i, :len(s)] = s, True
    batch = grids.shape[:-2]
    dtype = np.float64 if xp is np else np.float32
    return Obstacles(segments=xp.asarray(segments.reshape(batch + (m, 4)), dtype),
                     segment_mask=xp.asarray(mask.reshape(batch + (m,))),
                     discs=xp.zeros(batch + (0, 3), dtype), disc_mask=xp.zeros(batch + (0,), bool),
                     map_id=xp.full(batch, -1, np.int32),
                     cells=grid_cells(grids, cell_size, origin, xp) if fits(flat[0]) else None)


def with_grid(state: SimState, grid, cell_size: float = 1.0, origin=(0.0, 0.0)) -> SimState:
    """`state` with an occupancy grid's walls as its obstacles (`grid_obstacles`): a (H, W)
    grid for every scene of a batched state, or (..., H, W) grids, one per scene."""
    xp = np if isinstance(state.pose, np.ndarray) else jnp
    grid = np.asarray(grid)
    batch = state.active.shape[:-1]
    if grid.ndim == 2 and batch:
        grid = np.broadcast_to(grid, batch + grid.shape)
    return state.replace(obstacles=grid_obstacles(grid, cell_size, origin, xp))


def segment_ranges(x, y, ray_x, ray_y, obstacles: Obstacles, xp=jnp):
    """(..., n, rays) distance along each ray to the nearest segment (inf where none is hit).

    x, y (..., n) ray origins, ray_x, ray_y (..., n, rays) unit directions. Ray p + t d meets
    segment a + s e where t = (w x e) / (d x e) and s = (w x d) / (d x e), w = a - p. The
    hit test needs no division: t >= 0 and 0 <= s <= 1 are sign tests on the numerators
    against d x e, and the one division is t's. The terms without d are computed once per
    vehicle and segment.
    """
    seg = obstacles.segments[..., None, :, :]  # (..., 1, M, 4)
    ex, ey = seg[..., 2] - seg[..., 0], seg[..., 3] - seg[..., 1]
    wx, wy = seg[..., 0] - x[..., None], seg[..., 1] - y[..., None]  # (..., n, M)
    cross = wx * ey - wy * ex
    cross = xp.where(obstacles.segment_mask[..., None, :], cross, np.nan)  # nan: never hit
    wx, wy, ex, ey, cross = (a[..., None, :] for a in materialise((wx, wy, ex, ey, cross), xp))
    dx, dy = ray_x[..., None], ray_y[..., None]
    denom = dx * ey - dy * ex
    along = wx * dy - wy * dx  # s * denom
    flip = xp.where(denom < 0, -1.0, 1.0)
    size = denom * flip  # |denom|
    hit = (cross * flip >= 0) & (along * flip >= 0) & (along * flip <= size) & (size > 1e-12)
    return xp.min(xp.where(hit, cross / xp.where(hit, denom, 1.0), np.inf), axis=-1)


def disc_ranges(x, y, ray_x, ray_y, obstacles: Obstacles, xp=jnp):
    """(..., n, rays) distance along each ray to the nearest obstacle disc (inf where none).

    Origins lie outside every disc (a vehicle inside one has crashed), so the entry point
    along - sqrt(r^2 - |c|^2 + along^2) is the hit, for along > 0.
    """
    disc = obstacles.discs[..., None, None, :, :]  # (..., 1, 1, K, 3)
    cx, cy = disc[..., 0] - x[..., None, None], disc[..., 1] - y[..., None, None]
    along = ray_x[..., None] * cx + ray_y[..., None] * cy
    gap = disc[..., 2] ** 2 - (cx * cx + cy * cy) + along * along
    hit = (along > 0) & (gap >= 0) & obstacles.disc_mask[..., None, None, :]
    return xp.min(xp.where(hit, along - xp.sqrt(xp.where(hit, gap, 0.0)), np.inf), axis=-1)


def obstacle_ranges(x, y, ray_x, ray_y, obstacles: Obstacles, laser_range: float, xp=jnp):
    """(..., n, rays) distance to the nearest obstacle of either kind (inf, or with a grid
    beyond laser_range, where none)."""
    ranges = None
    if obstacles.cells is not None:
        ranges = grid_ranges(x, y, ray_x, ray_y, obstacles.cells, laser_range, xp)
    elif obstacles.segments.shape[-2]:
        ranges = segment_ranges(x, y, ray_x, ray_y, obstacles, xp)
    if obstacles.discs.shape[-2]:
        discs = disc_ranges(x, y, ray_x, ray_y, obstacles, xp)
        ranges = discs if ranges is None else xp.minimum(ranges, discs)
    return xp.full(ray_x.shape, np.inf, ray_x.dtype) if ranges is None else ranges


def _segment_distance_sq(x, y, obstacles: Obstacles, xp):
    """(..., n) squared distance from each point to the nearest segment (inf where none)."""
    seg = obstacles.segments[..., None, :, :]  # (..., 1, M, 4)
    ax, ay = seg[..., 0], seg[..., 1]
    ex, ey = seg[..., 2] - ax, seg[..., 3] - ay
    px, py = x[..., None] - ax, y[..., None] - ay
    u = xp.clip((px * ex + py * ey) / xp.maximum(ex * ex + ey * ey, 1e-12), 0.0, 1.0)
    sq = (px - u * ex) ** 2 + (py - u * ey) ** 2
    return xp.min(xp.where(obstacles.segment_mask[..., None, :], sq, np.inf), axis=-1)


def clearance(x, y, obstacles: Obstacles, xp=jnp):
    """(..., n) distance from each point to the nearest obstacle's edge (inf where none)."""
    gap = xp.full(x.shape, np.inf, dtype=x.dtype)
    if obstacles.segments.shape[-2]:
        gap = xp.minimum(gap, xp.sqrt(_segment_distance_sq(x, y, obstacles, xp)))
    if obstacles.discs.shape[-2]:
        disc = obstacles.discs[..., None, :, :]
        centre = xp.sqrt((x[..., None] - disc[..., 0]) ** 2 + (y[..., None] - disc[..., 1]) ** 2)
        edge = xp.where(obstacles.disc_mask[..., None, :], centre - disc[..., 2], np.inf)
        gap = xp.minimum(gap, xp.min(edge, axis=-1))
    return gap


def touches(x, y, radius: float, obstacles: Obstacles, xp=jnp):
    """(..., n) bool: the disc of `radius` at each point overlaps an obstacle (no square
    roots: it runs every sub-step)."""
    hit = xp.zeros(x.shape, dtype=bool)
    if obstacles.cells is not None:
        hit = grid_touches(x, y, radius, obstacles.cells, xp)
    elif obstacles.segments.shape[-2]:
        hit = _segment_distance_sq(x, y, obstacles, xp) < radius ** 2
    if obstacles.discs.shape[-2]:
        disc = obstacles.discs[..., None, :, :]
        sq = (x[..., None] - disc[..., 0]) ** 2 + (y[..., None] - disc[..., 1]) ** 2
        near = (sq < (radius + disc[..., 2]) ** 2) & obstacles.disc_mask[..., None, :]
        hit = hit | xp.any(near, axis=-1)
    return hit


def has_obstacles(state: SimState) -> bool:
    """Whether the state carries an obstacle set (static: a pytree structure, not a value)."""
    return getattr(state, "obstacles", None) is not None
