"""Packed grid maps: the lidar and crash tests read off the grid lines give what the exact
segments give, on random maps, cell sizes, origins and ranges; a ray worked by hand; a grid
scene steps as it did on segments; grids too large to pack keep the segments."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfsjax import sim
from mfsjax.sim.gridcells import MAX_CELLS, grid_cells, grid_ranges, pack_grid
from mfsjax.sim.layouts import random_grid
from mfsjax.sim.obstacles import grid_obstacles, obstacle_ranges, segment_ranges, touches, with_grid


def free_points(grid, rng, count, cell, origin):
    """(count, 2) uniform points inside free cells of `grid`, and a ring of points outside it."""
    rows, columns = grid.shape
    points = []
    while len(points) < count:
        j, i = rng.uniform(-1, columns + 1), rng.uniform(-1, rows + 1)
        inside = 0 <= i < rows and 0 <= j < columns
        if not inside or grid[int(i), int(j)] == 0:
            points.append((origin[0] + j * cell, origin[1] + i * cell))
    return np.asarray(points)


def without_cells(obstacles):
    return obstacles.replace(cells=None)


@pytest.mark.parametrize("seed, cell, origin, reach", [
    (0, 1.0, (0.0, 0.0), 3.0), (1, 1.0, (-5.5, -5.5), 2.3), (2, 0.35, (1.2, -0.7), 1.9),
    (3, 0.6, (0.0, 3.0), 0.5)])
def test_grid_lidar_gives_the_segments_ranges(seed, cell, origin, reach):
    rng = np.random.default_rng(seed)
    grid = random_grid(rng, 11, 0.3)
    grid[rng.integers(1, 10), :] = 1  # a long wall: one merged segment each side
    obstacles = grid_obstacles(grid, cell, origin, xp=np)
    assert obstacles.cells is not None
    points = free_points(grid, rng, 300, cell, origin)
    angles = rng.uniform(-np.pi, np.pi, (len(points), 1)) + 2 * np.pi * np.arange(64) / 64
    args = points[:, 0], points[:, 1], np.cos(angles), np.sin(angles)
    fast = np.minimum(grid_ranges(*args, obstacles.cells, reach, np), reach)
    exact = np.minimum(segment_ranges(*args, obstacles, np), reach)
    assert np.abs(fast - exact).max() < 1e-9
    assert 0.05 < np.mean(exact < reach) < 0.99  # the rays do meet walls, and not all of them


@pytest.mark.parametrize("cell, radius", [(1.0, 0.2), (0.35, 0.2), (0.15, 0.2), (1.0, 0.6)])
def test_grid_crash_test_gives_the_segments_crashes(cell, radius):
    rng = np.random.default_rng(7)
    grid = random_grid(rng, 11, 0.3)
    origin = (-0.3, 0.4)
    obstacles = grid_obstacles(grid, cell, origin, xp=np)
    points = free_points(grid, rng, 2000, cell, origin)
    fast = touches(points[:, 0], points[:, 1], radius, obstacles, np)
    exact = touches(points[:, 0], points[:, 1], radius, without_cells(obstacles), np)
    np.testing.assert_array_equal(fast, exact)
    assert 0 < fast.mean() < 1  # some discs touch a wall, some do not


def test_a_ray_worked_by_hand():
    grid = np.zeros((3, 4), np.int8)
    grid[1, 2] = 1  # x in [2, 3), y in [1, 2)
    cells = grid_cells(grid, xp=np)
    angle = math.atan2(0.75, 1.5)  # from (0.5, 0.5) it crosses x = 2 at y = 1.25, into [1, 2]
    x, y = np.array([0.5, 0.5, 0.5]), np.array([1.5, 0.5, 1.5])
    theta = np.array([[0.0], [angle], [np.pi]])
    ranges = grid_ranges(x, y, np.cos(theta), np.sin(theta), cells, 3.0, np)[:, 0]
    np.testing.assert_allclose(ranges[:2], [1.5, math.hypot(1.5, 0.75)], rtol=1e-12)
    assert ranges[2] == np.inf  # nothing behind


def test_a_grid_scene_steps_as_it_did_on_segments():
    cfg = sim.SimConfig(scene="grid", n_vehicles=4, arena_half_size=5.5, n_laser=16)
    states = jax.vmap(lambda key: sim.reset(key, cfg))(jax.random.split(jax.random.PRNGKey(0), 16))
    assert states.obstacles.cells is not None
    plain = states.replace(obstacles=without_cells(states.obstacles))

    @jax.jit
    def rollout(state):
        def body(state, _):
            state, _ = sim.step(state, sim.naive_policy(state, cfg), cfg)
            return state, sim.lidar(state, cfg)
        return jax.lax.scan(body, state, None, 10)

    (end, ranges), (plain_end, plain_ranges) = jax.vmap(rollout)(states), jax.vmap(rollout)(plain)
    np.testing.assert_array_equal(np.asarray(end.pose), np.asarray(plain_end.pose))
    np.testing.assert_allclose(np.asarray(ranges), np.asarray(plain_ranges), atol=1e-4)
    twin = sim.to_numpy(jax.tree.map(lambda a: a[0], states))
    np.testing.assert_allclose(sim.np_lidar(twin, cfg), np.asarray(sim.lidar(
        jax.tree.map(lambda a: a[0], states), cfg)), atol=1e-4)


def test_with_grid_gives_each_scene_its_grid():
    grid = random_grid(np.random.default_rng(3), 11, 0.3)
    state = sim.make_state(jnp.zeros((2, 2, 3)) + jnp.array([5.5, 5.5, 0.0]),
                           jnp.zeros((2, 2, 2)), sim.SimConfig(n_vehicles=2))
    state = with_grid(state, grid)
    assert state.obstacles.cells.columns.shape == (2, 11)
    assert state.obstacles.segments.shape[:1] == (2,)


def test_grids_too_large_to_pack_keep_the_segments():
    big = np.zeros((MAX_CELLS + 1, 5), np.int8)
    big[3, 2] = 1
    with pytest.raises(ValueError, match=r"grid has shape \(33, 5\): allowed at most 32"):
        pack_grid(big)
    obstacles = grid_obstacles(big, xp=np)
    assert obstacles.cells is None
    ranges = obstacle_ranges(np.array([2.5]), np.array([0.5]), np.array([[0.0, 1.0]]),
                             np.array([[1.0, 0.0]]), obstacles, 3.0, np)
    np.testing.assert_allclose(ranges, [[2.5, np.inf]])
