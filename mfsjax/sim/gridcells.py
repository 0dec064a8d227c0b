"""An occupancy grid packed as bit masks: exact lidar and crash tests that read a few words.

A grid map's walls are its segments (`grid_segments`), and testing every ray against every
segment costs rays x segments, about 60 on JaxNav's 11 x 11 maps. On the grid a ray can only
enter a wall cell where it crosses a grid line, and a ray of range R crosses at most
floor(R / c) + 1 lines of each direction. So each ray makes about 8 tests on a 3 m lidar with
1 m cells, whatever the map holds. A grid of at most 32 x 32 cells is held as one 32-bit word
per column (bit i: row i is a wall) and one per row, and a test shifts a word each vehicle read
once, without a look-up per ray into each environment's map.

The walls are exactly the segments' (the edges between wall and free cells, outside the grid
free), so both give the same ranges and the same crashes for a vehicle in free space; the
segments stay in the state for everything else.
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
from flax import struct

from mfsjax.sim.gridmap import check_grid
from mfsjax.sim.state import Array

MAX_CELLS = 32  # rows and columns a packed grid may have: one 32-bit word per row and column


@struct.dataclass
class GridCells:
    """A grid map of at most MAX_CELLS x MAX_CELLS cells as bit masks (leading batch axes
    allowed). Cell [i, j] (row i = y, column j = x, JaxNav's order) covers x in
    origin_x + [j, j + 1) c and y in origin_y + [i, i + 1) c."""

    columns: Array  # (..., W) uint32: bit i of word j set iff cell [i, j] is a wall
    rows: Array  # (..., H) uint32: bit j of word i set iff cell [i, j] is a wall
    cell_size: float = struct.field(pytree_node=False, default=1.0)
    origin: tuple = struct.field(pytree_node=False, default=(0.0, 0.0))


def fits(grid) -> bool:
    """Whether a grid is small enough to be packed (at most MAX_CELLS along each axis)."""
    return max(np.shape(grid)) <= MAX_CELLS


def pack_grid(grid) -> tuple[np.ndarray, np.ndarray]:
    """(columns (..., W), rows (..., H)) uint32 bit masks of (..., H, W) 0/1 grids."""
    walls = np.asarray(grid).astype(np.uint64)
    h, w = walls.shape[-2:]
    if max(h, w) > MAX_CELLS:
        raise ValueError(f"grid has shape {(h, w)}: allowed at most {MAX_CELLS} cells along "
                         f"each axis to be packed")
    columns = np.sum(walls << np.arange(h, dtype=np.uint64)[:, None], axis=-2)
    rows = np.sum(walls << np.arange(w, dtype=np.uint64), axis=-1)
    return columns.astype(np.uint32), rows.astype(np.uint32)


def grid_cells(grid, cell_size: float = 1.0, origin=(0.0, 0.0), xp=jnp) -> GridCells:
    """A GridCells of one (H, W) grid, or of stacked (..., H, W) grids of one shape."""
    grid = np.asarray(grid)
    for g in grid.reshape((-1,) + grid.shape[-2:]):
        check_grid(g)
    columns, rows = pack_grid(grid)
    return GridCells(columns=xp.asarray(columns), rows=xp.asarray(rows),
                     cell_size=float(cell_size), origin=(float(origin[0]), float(origin[1])))


def _word(words, index, xp):
    """(..., n) the word at `index` (..., n) of words (..., L); 0 (free) outside the grid."""
    inside = (index >= 0) & (index < words.shape[-1])
    clipped = xp.clip(index, 0, words.shape[-1] - 1).astype(np.int32)
    picked = xp.take_along_axis(words, clipped, axis=-1)
    return xp.where(inside, picked, xp.zeros((), words.dtype))


def _near_words(words, base, count: int, xp):
    """(..., n, 2 count) the words at base - count .. base - 1, then base + 1 .. base + count
    of words (..., L), for base (..., n); 0 (free) outside the grid. One look-up per vehicle
    into a copy of the words with zeros around them."""
    pad = count + 1
    padded = xp.pad(words, [(0, 0)] * (words.ndim - 1) + [(pad, pad)])[..., None, :]
    offsets = np.concatenate([np.arange(-count, 0), np.arange(1, count + 1)]) + pad
    index = xp.clip(base[..., None] + offsets, 0, padded.shape[-1] - 1).astype(np.int32)
    return xp.take_along_axis(padded, index, axis=-1)


def _bit(word, index, size: int, xp):
    """Whether bit `index` of `word` is set; False for an index outside [0, size)."""
    inside = (index >= 0) & (index < size)
    shift = xp.clip(index, 0, MAX_CELLS - 1).astype(np.uint32)
    return inside & (((word >> shift) & np.uint32(1)) == 1)


def _crossings(p, q, d_p, d_q, words, size_q: int, count: int, xp):
    """(..., n, rays) least ray length, in cells, at which a ray enters a wall cell across a
    grid line of constant p (inf where none of the first `count` lines does).

    p, q (..., n): the origin along and across those lines, in cells; d_p, d_q (..., n, rays):
    the ray's direction. `words` (..., L) hold, per line index, the walls along q.
    """
    base = xp.floor(p)
    forward = d_p >= 0
    inverse = 1 / xp.where(forward, xp.maximum(d_p, 1e-12), xp.minimum(d_p, -1e-12))
    near = _near_words(words, base, count, xp)
    best = xp.full(d_p.shape, np.inf, dtype=d_p.dtype)
    for m in range(count):
        ahead, behind = base + 1 + m, base - m  # the m-th line each way
        word = xp.where(forward, near[..., count + m, None], near[..., count - 1 - m, None])
        line = xp.where(forward, ahead[..., None], behind[..., None])
        t = (line - p[..., None]) * inverse
        wall = _bit(word, xp.floor(q[..., None] + t * d_q), size_q, xp) & (t >= 0)
        best = xp.where(wall & (t < best), t, best)
    return best


def grid_ranges(x, y, ray_x, ray_y, cells: GridCells, laser_range: float, xp=jnp):
    """(..., n, rays) distance along each ray to the grid's nearest wall (inf where none
    within laser_range). x, y (..., n) ray origins in free space, ray_x, ray_y (..., n, rays)
    unit directions; cells with x's batch axes."""
    c = cells.cell_size
    u, v = (x - cells.origin[0]) / c, (y - cells.origin[1]) / c
    count = math.floor(laser_range / c) + 1
    height, width = cells.rows.shape[-1], cells.columns.shape[-1]
    across_columns = _crossings(u, v, ray_x, ray_y, cells.columns, height, count, xp)
    across_rows = _crossings(v, u, ray_y, ray_x, cells.rows, width, count, xp)
    return xp.minimum(across_columns, across_rows) * c


def grid_touches(x, y, radius: float, cells: GridCells, xp=jnp):
    """(..., n) bool: the disc of `radius` at each centre overlaps a wall cell. Only the
    columns from floor(u - r) to floor(u + r) and the rows alike can hold one: 2 x 2 cells
    for a disc narrower than a cell."""
    c = cells.cell_size
    u, v = (x - cells.origin[0]) / c, (y - cells.origin[1]) / c
    r = radius / c
    span = math.floor(2 * r) + 2  # floor(u + r) - floor(u - r) < span
    first_column, first_row = xp.floor(u - r), xp.floor(v - r)
    height = cells.rows.shape[-1]
    hit = xp.zeros(x.shape, dtype=bool)
    for dj in range(span):
        column = first_column + dj
        word = _word(cells.columns, column, xp)
        gap_x = xp.maximum(xp.maximum(column - u, u - column - 1), 0.0)
        for di in range(span):
            row = first_row + di
            gap_y = xp.maximum(xp.maximum(row - v, v - row - 1), 0.0)
            near = gap_x * gap_x + gap_y * gap_y < r * r
            hit = hit | (near & _bit(word, row, height, xp))
    return hit
