"""The prune_visited keys of search states: one definition of a visited state, so that the
one-by-one search (`state_key`) and the frontier (`state_keys`) prune alike."""

import numpy as np


def state_key(pose, active, grid) -> bytes:
    """One state's key for prune_visited (pose (n, 3), active (n,), grid: visited_grid), as
    `state_keys` gives it, so the one-by-one search and the frontier prune alike."""
    return state_keys(np.zeros(1, np.int64), pose[None], active[None],
                      np.array([grid[0], grid[0], grid[1]]))[0]


def state_keys(owner, pose, active, cell_size) -> list[bytes]:
    """The prune_visited keys of G states (pose (G, n, 3), active (G, n)) of the searches
    `owner` (G,), one bytes string each: two are equal exactly when the search, the active
    flags and the active vehicles' cells are (a parked vehicle's cell reads 0).
    cell_size: (3,) the grid's (metres, metres, radians)."""
    count, n = active.shape
    cell = np.floor(pose / cell_size).astype(np.int64)
    cell *= active[..., None]
    rows = np.empty((count, 1 + 4 * n), np.int64)
    rows[:, 0], rows[:, 1:n + 1], rows[:, n + 1:] = owner, active, cell.reshape(count, -1)
    return rows.view(np.dtype((np.void, rows.shape[1] * 8))).ravel().tolist()
