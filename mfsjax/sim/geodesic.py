"""Paths around the walls of a one-map scene: geodesic distances and waypoints on a grid.

Straight-line progress and a target seen through a wall point a vehicle into the wall that
stands between two rooms. On a scene with one fixed map (bottleneck, intersection, a user's
map) a planning grid of PLAN_CELL cells, the cells where a vehicle's disc clears the walls by
PLANNER_MARGIN, gives every pair of cells its shortest 8-connected path. `progress='geodesic'`
shapes the reward by that path's length, and `waypoint_lookahead` > 0 makes the observation,
the naive policy and the search's preferences aim at the point that far along the path.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import shortest_path

from mfsjax.sim import layouts
from mfsjax.sim.obstacles import clearance, make_obstacles

PLAN_CELL = 0.1  # metres
PLANNER_MARGIN = 0.05  # metres of clearance beyond the vehicle's radius
MAX_CELLS = 4096  # planning cells at most: the all-pairs tables hold MAX_CELLS^2 entries each


class PathTable(NamedTuple):
    """All-pairs shortest paths between the cells of a scene's planning grid (C cells)."""

    origin: np.ndarray  # (2,) the grid's lower-left corner
    shape: tuple  # (rows, columns)
    cell_of: np.ndarray  # (rows * columns,) the free cell each grid cell stands for
    centre: np.ndarray  # (C, 2) cell centres
    distance: np.ndarray  # (C, C) float32 path length in metres
    waypoint: np.ndarray  # (C, C) int32: the cell waypoint_lookahead along the path


def planning_cells(cfg) -> int:
    """How many cells the scene's planning grid has (free or not)."""
    return len(_axis(layouts.build_layout(layouts.scene_key(cfg)), cfg.arena_half_size)) ** 2


def _axis(scene: layouts.Layout, half: float) -> np.ndarray:
    extent = max(half, np.abs(scene.segments[0][scene.segment_mask[0]]).max(initial=0.0))
    return np.arange(-extent + PLAN_CELL / 2, extent, PLAN_CELL)


@functools.cache
def _tables(key: tuple, lookahead: float) -> PathTable:
    scene = layouts.build_layout(key)
    segments = scene.segments[0][scene.segment_mask[0]]
    discs = scene.discs[0][scene.disc_mask[0]]
    radius = key[2]
    axis = _axis(scene, key[3])
    extent = -axis[0] + PLAN_CELL / 2
    x, y = np.meshgrid(axis, axis)
    gap = clearance(x.ravel(), y.ravel(), make_obstacles(segments, discs, np), np)
    free = (gap >= radius + PLANNER_MARGIN).reshape(x.shape)
    free &= (np.abs(x) < extent - radius) & (np.abs(y) < extent - radius)
    labels, count = ndimage.label(free, structure=np.ones((3, 3)))
    largest = 1 + np.argmax(ndimage.sum(free, labels, index=np.arange(1, count + 1)))
    free = labels == largest
    index = -np.ones(free.shape, np.int64)
    index[free] = np.arange(free.sum())
    rows, cols = np.nonzero(free)
    edges = []
    for di, dj in ((0, 1), (1, 0), (1, 1), (1, -1)):
        i, j = rows + di, cols + dj
        ok = (i < free.shape[0]) & (j >= 0) & (j < free.shape[1])
        ok[ok] &= free[i[ok], j[ok]]
        edges.append((index[rows[ok], cols[ok]], index[i[ok], j[ok]],
                      np.full(ok.sum(), PLAN_CELL * math.hypot(di, dj))))
    a, b, w = (np.concatenate(e) for e in zip(*edges))
    c = int(free.sum())
    graph = csr_matrix((np.concatenate([w, w]), (np.concatenate([a, b]), np.concatenate([b, a]))),
                       shape=(c, c))
    distance, previous = shortest_path(graph, method="D", return_predecessors=True)
    # previous[t, p] is the cell before p on the path from t: p's next step towards t
    step = np.where(previous.T < 0, np.arange(c)[:, None], previous.T)  # at the target: stay
    waypoint = np.tile(np.arange(c)[:, None], (1, c))
    for _ in range(int(round(lookahead / PLAN_CELL))):
        waypoint = step[waypoint, np.arange(c)[None, :]]
    nearest = ndimage.distance_transform_edt(~free, return_distances=False, return_indices=True)
    cell_of = index[nearest[0], nearest[1]].ravel()
    return PathTable(origin=np.array([-extent, -extent]), shape=free.shape, cell_of=cell_of,
                     centre=np.column_stack([axis[cols], axis[rows]]),
                     distance=np.where(np.isfinite(distance), distance, 1e3).astype(np.float32),
                     waypoint=waypoint.astype(np.int32))


def path_table(cfg) -> PathTable:
    """The scene's path table (cached per scene and lookahead)."""
    return _tables(layouts.scene_key(cfg), cfg.waypoint_lookahead)


def _cells(table: PathTable, xy, xp):
    """Free-cell index of points (..., 2)."""
    rows, cols = table.shape
    j = xp.clip(xp.floor((xy[..., 0] - table.origin[0]) / PLAN_CELL), 0, cols - 1)
    i = xp.clip(xp.floor((xy[..., 1] - table.origin[1]) / PLAN_CELL), 0, rows - 1)
    flat = (i * cols + j).astype(np.int32)
    return xp.asarray(table.cell_of, np.int32)[flat]


def _norm(v, xp):
    return xp.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2)


def geodesic_distance(xy, target, cfg, xp=jnp):
    """(...,) length of the way from points (..., 2) to targets (..., 2) around the walls:
    each to its cell's centre, then the cells' shortest path."""
    table = path_table(cfg)
    return _way(table, xy, target, _cells(table, xy, xp), _cells(table, target, xp), xp)


def _way(table: PathTable, xy, target, here, there, xp):
    centre = xp.asarray(table.centre, xy.dtype)
    return (_norm(xy - centre[here], xp) + xp.asarray(table.distance)[here, there]
            + _norm(target - centre[there], xp))


def aim_point(xy, target, cfg, xp=jnp):
    """(..., 2) where a vehicle at xy heading for target should aim: the point
    waypoint_lookahead along the way, or the target itself once it is nearer than that."""
    table = path_table(cfg)
    here, there = _cells(table, xy, xp), _cells(table, target, xp)
    ahead = xp.asarray(table.centre, xy.dtype)[xp.asarray(table.waypoint)[here, there]]
    near = _way(table, xy, target, here, there, xp) <= cfg.waypoint_lookahead
    return xp.where(near[..., None], target, ahead)
