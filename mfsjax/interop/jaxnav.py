"""JaxNav's maps and scenes in our simulator: the same occupancy grids as segments, the same
starts and goals, so that the two can be timed and their lidars compared on identical worlds.

Only NumPy and JAX are needed here: the arrays come from a JaxNav `State` (jaxmarl's
`jaxmarl.environments.jaxnav`), whose `map_data[i, j]` is the cell of row i (y) and column j
(x) with 1 m cells from the origin, as `mfsjax.sim.grid_segments` reads a grid.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from mfsjax.sim import SimConfig, SimState
from mfsjax.sim.obstacles import grid_obstacles


def states_from_jaxnav(state, cfg: SimConfig) -> SimState:
    """Our SimState of a (batched) JaxNav State: its agents' positions, headings and goals on
    its maps, every vehicle active. cfg fixes the vehicle count, which must be JaxNav's."""
    pos, theta = np.asarray(state.pos), np.asarray(state.theta)
    if pos.shape[-2] != cfg.n_vehicles:
        raise ValueError(f"n_vehicles={cfg.n_vehicles}: allowed JaxNav's agent count "
                         f"{pos.shape[-2]}")
    pose = np.concatenate([pos[..., :2], theta[..., None]], axis=-1).astype(np.float32)
    return SimState(pose=jnp.asarray(pose), target=jnp.asarray(state.goal, jnp.float32),
                    active=jnp.ones(pose.shape[:-1], bool),
                    obstacles=grid_obstacles(state.map_data))
