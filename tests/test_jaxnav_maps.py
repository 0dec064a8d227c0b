"""Our lidar against JaxNav's on JaxNav's own random maps: the same occupancy arrays, one agent
at many free poses. JaxNav marches samples along each beam and reports the first inside a
wall, so on beams that see only the map it reads the exact range rounded up to its next sample
(0.05 m apart): the two agree within that on at least 99% of beams."""

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfsjax.sim.gridmap import grid_segments
from mfsjax.sim.obstacles import clearance, grid_obstacles, obstacle_ranges

jaxnav_env = pytest.importorskip("jaxmarl.environments.jaxnav.jaxnav_env")

RANGE = 3.0


def test_our_lidar_reads_jaxnavs_maps_as_jaxnav_does():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", (UserWarning, FutureWarning))
        env = jaxnav_env.JaxNav(num_agents=1, lidar_num_beams=64, lidar_max_range=RANGE)
        _, states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 6))
        sense = jax.jit(jax.vmap(lambda s: env._lidar_sense(0, s)))
    rng = np.random.default_rng(0)
    resolution = float(env.lidar_ranges[1] - env.lidar_ranges[0])  # JaxNav's sample spacing
    gaps, total = [], 0
    for index in range(6):
        grid = np.asarray(states.map_data[index])
        walls = grid_obstacles(grid, xp=np)  # packed cells: the lidar reads the grid lines
        segments = walls.replace(cells=None)  # the same walls tested segment by segment
        # poses in free cells, clear of the walls by more than a sample
        points = rng.uniform(1, grid.shape[0] - 1, size=(400, 2))
        free = grid[points[:, 1].astype(int), points[:, 0].astype(int)] == 0
        free &= clearance(points[:, 0], points[:, 1], segments, np) > 0.1
        points = points[free][:40]
        theta = rng.uniform(-np.pi, np.pi, len(points))
        one = jax.tree.map(lambda x: jnp.repeat(x[index][None], len(points), axis=0), states)
        one = one.replace(pos=jnp.asarray(points[:, None], jnp.float32),
                          theta=jnp.asarray(theta[:, None], jnp.float32))
        theirs = np.asarray(sense(one)).reshape(len(points), -1)
        angles = theta[:, None] + np.asarray(env.lidar_angles)[None]
        rays = points[:, 0], points[:, 1], np.cos(angles), np.sin(angles)
        ours = np.minimum(obstacle_ranges(*rays, walls, RANGE, np), RANGE)
        exact = np.minimum(obstacle_ranges(*rays, segments, RANGE, np), RANGE)
        assert np.abs(ours - exact).max() < 1e-9
        gaps.append((theirs - ours).ravel())
        total += ours.size
    gap = np.concatenate(gaps)
    assert total >= 1000
    agree = np.mean((gap >= -1e-4) & (gap <= resolution + 1e-4))
    assert agree >= 0.99, f"{agree:.3f} of {total} beams within one sample"


def test_jaxnavs_maps_batch_as_padded_obstacle_sets():
    grids = np.zeros((2, 5, 5), np.int8)
    grids[:, 0, :] = grids[:, -1, :] = grids[:, :, 0] = grids[:, :, -1] = 1
    grids[1, 2, 2] = 1
    obstacles = grid_obstacles(grids)
    counts = np.asarray(obstacles.segment_mask).sum(-1)
    assert counts.tolist() == [len(grid_segments(g)) for g in grids]
    assert obstacles.segments.shape[:2] == (2, counts.max())
