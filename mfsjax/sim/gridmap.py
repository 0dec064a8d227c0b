"""Occupancy-grid maps: walls as segments, under JaxNav's convention.

A grid is a 2-D 0/1 array, 1 = wall. As in JaxNav, `grid[i, j]` is the cell of row i and
column j, covering x in [j c, (j + 1) c) and y in [i c, (i + 1) c) for cells of side c, the
origin at the corner of cell [0, 0]: column = x, row = y. So one array gives both simulators
the same walls, and their lidars can be compared beam by beam.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class GridError(ValueError):
    """A grid or map file that is not allowed; `allowed` says what would be."""

    def __init__(self, message: str, allowed: str):
        self.allowed = allowed
        super().__init__(f"{message}: allowed {allowed}")


def check_grid(grid, name: str = "grid") -> np.ndarray:
    """The grid as an int8 array; ValueError naming `name` unless it is 2-D and 0/1."""
    array = np.asarray(grid)
    if array.ndim != 2 or min(array.shape, default=0) < 1:
        raise GridError(f"{name} has shape {array.shape}", "a 2-D array (rows, columns)")
    if not np.isin(array, (0, 1)).all():
        raise GridError(f"{name} holds values {np.unique(array)[:6].tolist()}", "0 (free) "
                         "and 1 (wall)")
    return array.astype(np.int8)


def grid_segments(grid, cell_size: float = 1.0, origin=(0.0, 0.0)) -> np.ndarray:
    """(M, 4) segments x1, y1, x2, y2 along every edge between a wall cell and a free one.

    Edges on one grid line are merged into maximal runs, so a straight wall of any length is
    one segment. Outside the grid counts as free: a wall cell on the border shows its outer
    face too. `origin` is the position of the grid's corner (0, 0) in the world.
    """
    walls = check_grid(grid).astype(bool)
    if not (np.isfinite(cell_size) and cell_size > 0):
        raise ValueError(f"cell_size={cell_size!r} is invalid: allowed a finite number > 0")
    padded = np.pad(walls, 1)
    # horizontal edges: grid line y = k lies between rows k - 1 and k
    horizontal = padded[:-1, 1:-1] != padded[1:, 1:-1]  # (H + 1, W)
    vertical = padded[1:-1, :-1] != padded[1:-1, 1:]  # (H, W + 1): line x = k, columns k-1, k
    segments = [(x1, k, x2, k) for k, (x1, x2) in _runs(horizontal)]
    segments += [(k, y1, k, y2) for k, (y1, y2) in _runs(vertical.T)]
    ox, oy = origin
    out = np.asarray(segments, dtype=np.float64).reshape(-1, 4) * cell_size
    return out + np.array([ox, oy, ox, oy])


def _runs(lines: np.ndarray):
    """(line index, (start, end)) of every maximal run of True along each row of `lines`."""
    for k, row in enumerate(lines):
        edges = np.diff(np.concatenate([[0], row.astype(np.int8), [0]]))
        for start, end in zip(np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)):
            yield k, (float(start), float(end))


def load_grid(path: str | Path) -> np.ndarray:
    """An occupancy grid from a `.npy` file (0/1) or an image (dark pixels are walls).

    An image is read as you see it: its top row is the map's highest row, so it is flipped
    to JaxNav's row = y order.
    """
    path = Path(path)
    if not path.is_file():
        raise GridError(f"map_path={str(path)!r} is invalid", "an existing .npy or .png "
                         "file")
    if path.suffix == ".npy":
        return check_grid(np.load(path), "map_path")
    if path.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp"):
        import matplotlib.image

        pixels = np.asarray(matplotlib.image.imread(path), dtype=np.float64)
        if pixels.ndim == 3:
            pixels = pixels[..., :3].mean(-1)
        if pixels.max() > 1:
            pixels = pixels / 255.0
        return (pixels[::-1] < 0.5).astype(np.int8)
    raise GridError(f"map_path={str(path)!r} is invalid", "a .npy or .png file")
