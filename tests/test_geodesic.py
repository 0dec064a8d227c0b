"""Paths around walls: geodesic distances against a hand-worked door path and the straight
line, waypoints that lead to the door, the naive follower and the NumPy twin with them."""

import math

import jax
import numpy as np
import pytest

from mfsjax import sim
from mfsjax.env import NavigationEnv
from mfsjax.sim import geodesic
from mfsjax.validation import ConfigError

DOOR = sim.SimConfig(scene="bottleneck", n_vehicles=2, door_width=1.2, progress="geodesic",
                     waypoint_lookahead=0.5)
CLEAR = DOOR.vehicle_radius + geodesic.PLANNER_MARGIN  # a centre keeps this from a wall


def distance(a, b, cfg=DOOR):
    return float(geodesic.geodesic_distance(np.array([a]), np.array([b]), cfg, np)[0])


def test_through_the_door_the_way_is_the_path_past_its_edge():
    # from (-1, 1) to (1, 1) a centre must cross x = 0 below y = 0.6 - CLEAR
    shortest = 2 * math.hypot(1.0, 1.0 - (0.6 - CLEAR))
    way = distance((-1.0, 1.0), (1.0, 1.0))
    assert shortest <= way <= 1.09 * shortest + 2 * geodesic.PLAN_CELL  # 8-connected grid


def test_in_one_room_the_way_is_the_straight_line():
    a, b = (-1.5, -1.2), (-0.5, 1.3)
    # an 8-connected grid path is at most 8.2% longer than the line, plus the cells' snapping
    assert math.dist(a, b) - 0.15 <= distance(a, b) <= 1.083 * math.dist(a, b) + 0.1


def test_the_way_is_never_shorter_than_the_straight_line():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(-1.7, 1.7, size=(2, 500, 2))
    way = geodesic.geodesic_distance(a, b, DOOR, np)
    assert np.all(way >= np.hypot(*(a - b).T) - 2 * math.sqrt(2) * geodesic.PLAN_CELL)


def test_the_waypoint_leads_to_the_door():
    start, target = np.array([[-1.5, 1.5]]), np.array([[1.5, 1.5]])
    aim = geodesic.aim_point(start, target, DOOR, np)[0]
    assert aim[0] < 0 and aim[1] < 1.5  # still in the left room, down towards the door
    hops = round(0.5 / geodesic.PLAN_CELL)  # that many cells along, straight or diagonal
    assert hops * geodesic.PLAN_CELL - 0.1 <= math.dist(aim, start[0]) <= hops * math.sqrt(
        2) * geodesic.PLAN_CELL + 0.1
    near = np.array([[1.3, 1.4]])
    assert np.allclose(geodesic.aim_point(near, target, DOOR, np), target)  # nearer: the target


def _naive_reaches(cfg):
    env = NavigationEnv(cfg.replace(n_laser=0))
    _, states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(2), 32))
    step = jax.jit(env.step_many)
    reaches = 0
    for t in range(100):
        action = jax.vmap(lambda s: sim.naive_policy(s, env.cfg))(states.sim)
        _, states, _, _, _, info = step(jax.random.split(jax.random.PRNGKey(t), 32), states,
                                        action)
        reaches += int(info["arrived"].sum())
    return reaches / (32 * cfg.n_vehicles)


@pytest.mark.slow
def test_the_naive_policy_reaches_more_when_it_follows_the_waypoints():
    straight = _naive_reaches(DOOR.replace(waypoint_lookahead=0.0, progress="euclid"))
    assert _naive_reaches(DOOR) > 1.5 * straight


def test_the_numpy_twin_shapes_and_observes_along_the_way_in_lockstep():
    cfg = DOOR.replace(n_laser=8, obs_laser_dim=8)
    _, state = NavigationEnv(cfg).reset(jax.random.PRNGKey(1))
    device, host = state.sim, sim.to_numpy(state.sim)
    step = jax.jit(sim.step, static_argnames="cfg")
    rng = np.random.default_rng(0)
    for _ in range(10):
        action = rng.uniform(-1, 1, size=(2, 2)).astype(np.float32)
        device, info = step(device, action, cfg)
        host, host_info = sim.np_step(host, action, cfg)
        np.testing.assert_allclose(np.asarray(info.reward), host_info.reward, atol=1e-3)
        np.testing.assert_allclose(np.asarray(sim.observe(device, cfg)), sim.np_observe(host, cfg),
                                   atol=1e-3)


@pytest.mark.parametrize("changes,message", [
    (dict(progress="geodesic"), "SimConfig.progress='geodesic' is invalid: allowed 'euclid' "),
    (dict(waypoint_lookahead=0.5), "SimConfig.waypoint_lookahead=0.5 is invalid: allowed 0 "),
    (dict(scene="bottleneck", progress="path"), "SimConfig.progress='path' is invalid"),
    (dict(scene="bottleneck", waypoint_lookahead=-1.0), "allowed metres >= 0"),
])
def test_paths_need_one_fixed_map(changes, message):
    with pytest.raises(ConfigError, match=message):
        sim.SimConfig(**changes)


def test_a_map_too_large_for_the_path_tables_is_refused(tmp_path):
    grid = np.zeros((20, 20), np.int8)
    grid[0] = grid[-1] = grid[:, 0] = grid[:, -1] = 1
    np.save(tmp_path / "hall.npy", grid)
    with pytest.raises(ConfigError, match="at most 4096 planning cells of 0.1 m .*40000"):
        sim.SimConfig(scene="map", map_path=str(tmp_path / "hall.npy"), progress="geodesic")
