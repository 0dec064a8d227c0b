"""Static obstacles and maps: exact lidar against a plain reference, crashes, grid maps under
JaxNav's convention, the scenes' spawn rules, the NumPy twin in lockstep, and bad input."""

import functools
import math
from pathlib import Path

import jax
import numpy as np
import pytest

from mfsjax import sim
from mfsjax.env import NavigationEnv, respawn_many
from mfsjax.sim import layouts
from mfsjax.sim.gridmap import grid_segments, load_grid
from mfsjax.sim.obstacles import clearance, make_obstacles, with_obstacles
from mfsjax.validation import ConfigError

CFG = sim.SimConfig(n_vehicles=2, n_laser=16)
jit_lidar = jax.jit(sim.lidar, static_argnames="cfg")
jit_step = jax.jit(sim.step, static_argnames="cfg")


def reference_ranges(origin, angles, segments, discs, limit):
    """Nearest hit of each ray by solving each ray-segment 2 x 2 system and each ray-disc
    quadratic on its own, in plain Python floats."""
    out = []
    for angle in angles:
        d = np.array([math.cos(angle), math.sin(angle)])
        best = limit
        for x1, y1, x2, y2 in segments:
            a, e = np.array([x1, y1]), np.array([x2 - x1, y2 - y1])
            matrix = np.array([d, -e]).T
            if abs(np.linalg.det(matrix)) < 1e-12:
                continue
            t, s = np.linalg.solve(matrix, a - origin)
            if t >= 0 and 0 <= s <= 1:
                best = min(best, t)
        for cx, cy, r in discs:
            c = np.array([cx, cy]) - origin
            b, q = c @ d, c @ c - r * r
            if b * b - q >= 0 and b - math.sqrt(b * b - q) > 0:
                best = min(best, b - math.sqrt(b * b - q))
        out.append(best)
    return np.array(out)


def alone(x, y, theta, cfg=CFG):
    """A state with vehicle 0 at (x, y, theta) and vehicle 1 parked out of sight."""
    state = sim.make_state([[x, y, theta], [50.0, 50.0, 0.0]], [[0.0, 0.0], [50.0, 51.0]], cfg)
    return state.replace(active=np.array([True, False]))


@pytest.mark.parametrize("seed", range(4))
def test_lidar_matches_a_plain_reference_on_random_obstacles(seed):
    rng = np.random.default_rng(seed)
    segments = rng.uniform(-2, 2, size=(7, 4))
    discs = np.column_stack([rng.uniform(-2, 2, size=(4, 2)), rng.uniform(0.1, 0.4, 4)])
    origin = np.array([0.0, 0.0])
    discs = discs[np.hypot(discs[:, 0], discs[:, 1]) > discs[:, 2] + 0.05]
    theta = rng.uniform(-math.pi, math.pi)
    state = with_obstacles(alone(0.0, 0.0, theta), segments, discs)
    expected = reference_ranges(origin, theta + sim.ray_angles(CFG.n_laser), segments, discs,
                                CFG.laser_range)
    np.testing.assert_allclose(np.asarray(jit_lidar(state, CFG))[0], expected, atol=2e-5)
    np.testing.assert_allclose(sim.np_lidar(sim.to_numpy(state), CFG)[0], expected, atol=1e-6)


def test_lidar_in_a_box_reads_the_distance_to_its_walls():
    box = [(-1, -1, 1, -1), (1, -1, 1, 1), (1, 1, -1, 1), (-1, 1, -1, -1)]
    ranges = np.asarray(jit_lidar(with_obstacles(alone(0.5, 0.0, 0.0), box), CFG))[0]
    assert ranges[0] == pytest.approx(0.5)  # east wall
    assert ranges[4] == pytest.approx(1.0)  # north
    assert ranges[8] == pytest.approx(1.5)  # west
    assert ranges[2] == pytest.approx(math.hypot(0.5, 0.5), abs=1e-6)  # the north-east corner


def test_the_nearest_of_vehicle_obstacle_and_arena_wall_wins():
    cfg = CFG.replace(walls=True)
    state = sim.make_state([[0.0, 0.0, 0.0], [1.2, 0.0, 0.0]], [[0, 1], [1, 1]], cfg)
    far_wall = with_obstacles(state, [(1.8, -1, 1.8, 1)])
    near_wall = with_obstacles(state, [(0.6, -1, 0.6, 1)])
    assert float(jit_lidar(far_wall, cfg)[0, 0]) == pytest.approx(1.0)  # the vehicle at 1.2
    assert float(jit_lidar(near_wall, cfg)[0, 0]) == pytest.approx(0.6)
    assert float(jit_lidar(far_wall, cfg)[1, 8]) == pytest.approx(1.0, abs=1e-6)  # vehicle 0
    assert float(jit_lidar(with_obstacles(state), cfg)[1, 0]) == pytest.approx(0.8)  # arena


@pytest.mark.parametrize("obstacle", ["segment", "disc"])
def test_driving_into_an_obstacle_crashes_where_the_disc_touches_it(obstacle):
    # full speed east from x = 0: the disc (r = 0.2) touches x = 1 once x > 0.8
    state = (with_obstacles(alone(0.0, 0.0, 0.0), segments=[(1.0, -1, 1.0, 1)])
             if obstacle == "segment" else with_obstacles(alone(0.0, 0.0, 0.0),
                                                          discs=[(1.3, 0.0, 0.3)]))
    state = state.replace(target=np.array([[3.0, 0.0], [50.0, 51.0]], np.float32))
    action = np.array([[1.0, 0.0], [0.0, 0.0]], np.float32)
    h = CFG.v_max / CFG.substeps
    crash_step = math.floor(math.floor(0.8 / h + 1) / CFG.substeps)  # 0-based step index
    host = sim.to_numpy(state)
    for t in range(crash_step + 1):
        state, info = jit_step(state, action, CFG)
        host, host_info = sim.np_step(host, action, CFG)
        assert bool(info.crashed[0]) == (t == crash_step) == bool(host_info.crashed[0])
    assert float(info.reward[0]) == pytest.approx(CFG.r_crash + float(info.shaping[0]))
    assert float(state.pose[0, 0]) == pytest.approx(0.8, abs=h)


def test_obstacles_batch_with_their_own_maps_under_vmap():
    states = [with_obstacles(alone(0.0, 0.0, 0.0), [(x, -1, x, 1)]) for x in (0.5, 1.0, 2.0)]
    stacked = jax.tree.map(lambda *a: np.stack(a), *states)
    ranges = jax.vmap(lambda s: sim.lidar(s, CFG))(stacked)
    np.testing.assert_allclose(np.asarray(ranges)[:, 0, 0], [0.5, 1.0, 2.0], atol=1e-6)


def test_masked_obstacles_are_absent():
    state = with_obstacles(alone(0.0, 0.0, 0.0), [(0.5, -1, 0.5, 1)], [(0.0, 1.0, 0.3)])
    hidden = state.obstacles.replace(segment_mask=np.array([False]),
                                     disc_mask=np.array([False]))
    ranges = np.asarray(jit_lidar(state.replace(obstacles=hidden), CFG))[0]
    np.testing.assert_allclose(ranges, CFG.laser_range)


@pytest.mark.parametrize("kind,bad,message", [
    ("segments", np.zeros((3, 3)), r"segments has shape \(3, 3\): allowed \(count, 4\)"),
    ("discs", np.zeros((2, 4)), r"discs has shape \(2, 4\): allowed \(count, 3\)"),
    ("discs", [[0.0, 0.0, -1.0]], "allowed radii > 0"),
    ("segments", [[0, 0, np.nan, 1]], "segments holds a non-finite value"),
])
def test_obstacle_arrays_of_the_wrong_shape_are_one_line_errors(kind, bad, message):
    with pytest.raises(ValueError, match=message):
        with_obstacles(alone(0, 0, 0), **{kind: bad})


def test_grid_segments_follow_jaxnavs_convention_and_merge_runs():
    grid = np.zeros((4, 5), np.int8)
    grid[1, 2] = 1  # row 1 = y in [1, 2), column 2 = x in [2, 3)
    box = grid_segments(grid)
    assert sorted(map(tuple, box.tolist())) == sorted(
        [(2, 1, 3, 1), (2, 2, 3, 2), (2, 1, 2, 2), (3, 1, 3, 2)])
    grid[1, 1:4] = 1  # a wall three cells long: still four segments, the long sides merged
    assert len(grid_segments(grid)) == 4
    assert np.allclose(grid_segments(grid, 0.5, origin=(1, 1)).max(0), [3, 2, 3, 2])


@pytest.mark.parametrize("seed", range(3))
def test_grid_segments_trace_every_wall_free_edge_once(seed):
    grid = layouts.random_grid(np.random.default_rng(seed), 9, 0.4)
    segments = grid_segments(grid)
    padded = np.pad(grid, 1)
    edges = (np.sum(padded[:-1, 1:-1] != padded[1:, 1:-1])
             + np.sum(padded[1:-1, :-1] != padded[1:-1, 1:]))
    length = np.hypot(segments[:, 2] - segments[:, 0], segments[:, 3] - segments[:, 1]).sum()
    assert length == pytest.approx(edges)  # 1 m cells: one metre per edge
    # every free cell's centre sees walls no nearer than its own cell's edges
    i, j = np.nonzero(grid == 0)
    gap = clearance(j + 0.5, i + 0.5, make_obstacles(segments, xp=np), np)
    assert np.all(gap >= 0.5 - 1e-9)


@pytest.mark.parametrize("bad,message", [
    (np.zeros(5), r"shape \(5,\): allowed a 2-D array"),
    (np.full((3, 3), 2), r"allowed 0 \(free\) and 1 \(wall\)"),
])
def test_bad_grids_are_one_line_errors(bad, message):
    with pytest.raises(ValueError, match=message):
        grid_segments(bad)


def test_a_png_map_reads_as_you_see_it(tmp_path):
    import matplotlib.image

    picture = np.ones((3, 4))
    picture[0, 3] = 0  # top-right pixel dark: the map's highest row, last column
    matplotlib.image.imsave(tmp_path / "map.png", picture, cmap="gray", vmin=0, vmax=1)
    grid = load_grid(tmp_path / "map.png")
    assert grid.shape == (3, 4) and grid[2, 3] == 1 and grid.sum() == 1


TWO_ROOMS = str(Path(__file__).parent / "data" / "two_rooms.npy")  # joined below y = -2

SCENES = {
    "bottleneck": dict(scene="bottleneck", n_vehicles=4),
    "intersection": dict(scene="intersection", n_vehicles=4, door_width=1.0),
    "obstacles": dict(scene="obstacles", n_vehicles=3, n_maps=4),
    "grid": dict(scene="grid", n_vehicles=3, arena_half_size=5.5, n_maps=4),
    "map": dict(scene="map", n_vehicles=3, arena_half_size=4.0, map_path=TWO_ROOMS),
}


@functools.cache
def scene_env(name):
    return NavigationEnv(sim.SimConfig(n_laser=8, obs_laser_dim=8, **SCENES[name]))


def _check_spawns(state, cfg, placed=None, retargeted=None):
    """Starts (where `placed`) and targets (where `retargeted`; default all) clear every
    obstacle, keep spawn_gap from the other vehicles' (or targets'), and each new target or
    start lies in the region across from its partner point."""
    layout = layouts.layout(cfg)
    everything = np.ones(state.active.shape, bool)
    placed = everything if placed is None else np.asarray(placed)
    retargeted = everything if retargeted is None else np.asarray(retargeted)
    x, y = np.asarray(state.pose[..., 0]), np.asarray(state.pose[..., 1])
    tx, ty = np.asarray(state.target[..., 0]), np.asarray(state.target[..., 1])
    obstacles = sim.to_numpy(state).obstacles
    for px, py, new in ((x, y, placed), (tx, ty, retargeted)):
        assert np.all(clearance(px, py, obstacles, np) > cfg.vehicle_radius)
        gap = np.hypot(px[..., :, None] - px[..., None, :], py[..., :, None] - py[..., None, :])
        gap[..., np.arange(cfg.n_vehicles), np.arange(cfg.n_vehicles)] = np.inf
        assert np.all(gap.min(-1)[new] >= sim.scenes.spawn_gap(cfg) - 1e-6)
    start = layouts.region_of(x, y, layout.regions)
    across = layouts.region_of(tx, ty, layout.regions) == layouts.partner(start, layout.n_regions)
    assert np.all(across[placed | retargeted])


@pytest.mark.parametrize("name", SCENES)
def test_starts_targets_and_respawns_follow_the_scene_rules(name):
    env = scene_env(name)
    cfg = env.cfg
    keys = jax.random.split(jax.random.PRNGKey(0), 16)
    _, state = jax.vmap(env.reset)(keys)
    _check_spawns(state.sim, cfg)
    if name == "bottleneck":  # half of the vehicles start in each room
        assert np.all((np.asarray(state.sim.pose[..., 0]) >= 0) == (np.arange(4) % 2 == 1))
    step = jax.jit(env.step_many)
    events = 0
    for t in range(12):
        action = jax.vmap(lambda s: sim.naive_policy(s, cfg))(state.sim)
        _, state, _, _, _, info = step(jax.random.split(jax.random.PRNGKey(t), 16), state, action)
        _check_spawns(state.sim, cfg, info["crashed"], info["arrived"])
        events += int(info["crashed"].sum() + info["arrived"].sum())
    assert events > 0  # the respawn rules were exercised


@pytest.mark.parametrize("name", SCENES)
def test_the_numpy_twin_steps_every_scene_in_lockstep(name):
    cfg = scene_env(name).cfg
    _, state = scene_env(name).reset(jax.random.PRNGKey(3))
    device, host = state.sim, sim.to_numpy(state.sim)
    rng = np.random.default_rng(0)
    for _ in range(15):
        action = rng.uniform(-1, 1, size=(cfg.n_vehicles, 2)).astype(np.float32)
        device, info = jit_step(device, action, cfg)
        host, host_info = sim.np_step(host, action, cfg)
        np.testing.assert_allclose(np.asarray(device.pose), host.pose, atol=2e-4)
        assert (np.asarray(info.crashed) == host_info.crashed).all()
        np.testing.assert_allclose(np.asarray(jit_lidar(device, cfg)), sim.np_lidar(host, cfg),
                                   atol=2e-3)


@pytest.mark.parametrize("changes,message", [
    (dict(scene="bottleneck", door_width=0.3), r"SimConfig.door_width=0.3 is invalid: allowed > "),
    (dict(scene="bottleneck", n_vehicles=80), r"SimConfig.n_vehicles=80 is invalid"),
    (dict(scene="hall"), r"SimConfig.scene='hall' is invalid: allowed one of"),
    (dict(scene="grid"), r"SimConfig.arena_half_size=2.0 is invalid: allowed grid_size / 2"),
    (dict(scene="map"), r"SimConfig.map_path='' is invalid"),
    (dict(scene="obstacles", obstacle_density=0.9), r"obstacle_density=0.9 is invalid"),
])
def test_scene_settings_that_cannot_work_are_one_line_errors(changes, message):
    with pytest.raises(ConfigError, match=message):
        sim.SimConfig(**changes)


def test_a_map_with_no_room_joined_up_is_an_error(tmp_path):
    grid = np.ones((7, 7), np.int8)
    grid[1, 1] = grid[5, 5] = grid[3, 3] = 0  # three pockets of one cell, none joined
    np.save(tmp_path / "pockets.npy", grid)
    with pytest.raises(ConfigError, match="SimConfig.n_vehicles=3 is invalid: allowed fewer"):
        sim.SimConfig(scene="map", map_path=str(tmp_path / "pockets.npy"), n_vehicles=3,
                      arena_half_size=3.5)  # a pocket holds two 0.6 m apart, never three
    with pytest.raises(ConfigError, match=r"SimConfig.map_path=.* allowed 0 \(free\) and 1"):
        np.save(tmp_path / "bad.npy", np.full((5, 5), 3))
        sim.SimConfig(scene="map", map_path=str(tmp_path / "bad.npy"))


GIVEN = np.array([[-2.5, -2.5, 1.5, 2.5], [-2.5, 2.5, 2.5, -2.5], [-1.0, 0.0, 2.5, 0.0]])


def given_cfg(path, **changes):
    return sim.SimConfig(**{**SCENES["map"], "n_laser": 8, "obs_laser_dim": 8,
                            "starts_path": str(path), **changes})


def test_given_starts_and_targets_are_where_vehicles_start_shuttle_and_respawn(tmp_path):
    np.savetxt(tmp_path / "given.csv", GIVEN, delimiter=",")
    cfg = given_cfg(tmp_path / "given.csv")
    start, target = GIVEN[:, :2], GIVEN[:, 2:]
    states = jax.vmap(lambda key: sim.reset(key, cfg))(jax.random.split(jax.random.PRNGKey(0), 4))
    np.testing.assert_allclose(states.pose[..., :2], np.broadcast_to(start, (4, 3, 2)))
    np.testing.assert_allclose(states.target, np.broadcast_to(target, (4, 3, 2)))
    # vehicle 0 arrives and is sent back to its start; vehicle 1 crashes on its way out and is
    # put back at its start; vehicle 2 crashes on its way back (its target is its start) and is
    # put at the far end, its given target
    state = jax.tree.map(lambda x: x[0], states)
    state = state.replace(pose=state.pose.at[:, :2].set(
        np.array([target[0], (0.0, -2.5), (-1.5, -2.5)])), target=state.target.at[2].set(start[2]))
    respawn = jax.jit(lambda s, crashed, arrived: jax.tree.map(
        lambda x: x[0], respawn_many(jax.random.split(jax.random.PRNGKey(1), 1),
                                     jax.tree.map(lambda x: x[None], s), crashed[None],
                                     arrived[None], cfg)))
    after = respawn(state, np.array([False, True, True]), np.array([True, False, False]))
    np.testing.assert_allclose(after.target[0], start[0])  # back to where it started
    np.testing.assert_allclose(after.pose[1, :2], start[1])
    np.testing.assert_allclose(after.pose[2, :2], target[2])  # the far end from its target
    # a given point another vehicle blocks falls back to a free random one
    blocked = state.replace(pose=state.pose.at[0, :2].set(start[1] + 0.1))
    after = respawn(blocked, np.array([False, True, False]), np.array([False, False, False]))
    moved = np.asarray(after.pose[1, :2])
    assert np.hypot(*(moved - start[1])) > 0.1
    assert np.hypot(*(moved - np.asarray(blocked.pose[0, :2]))) >= sim.scenes.spawn_gap(cfg)
    obstacles = sim.to_numpy(after).obstacles
    assert clearance(moved[:1], moved[1:], obstacles, np)[0] > cfg.vehicle_radius


@pytest.mark.parametrize("rows,changes,message", [
    (GIVEN[:, :3], {}, r"an existing .npy, .csv or .txt file of 3 rows .* shape \(3, 3\)"),
    (np.vstack([[0.5, 0.0, 2.5, 0.0], GIVEN[1:]]), {}, r"vehicle 0's start \(0.5, 0\) is not"),
    (np.vstack([GIVEN[:2], [[-2.5, -2.0, 2.5, 0.0]]]), {},
     r"starts spawn_gap = 0.6 m apart: vehicles 0 and 2 are 0.5 m apart"),
    (np.vstack([GIVEN[:2], [[-1.0, 0.0, -1.2, 0.0]]]), {},
     r"each target min_target_distance = 0.6 m or more from its start: vehicle 2's is 0.2 m"),
    (GIVEN, {"scene": "obstacles", "n_maps": 1, "map_path": ""},
     r"'' unless scene is one of"),
])
def test_given_starts_that_cannot_work_are_one_line_errors(tmp_path, rows, changes, message):
    np.save(tmp_path / "given.npy", rows)
    pattern = f"SimConfig.starts_path=.* is invalid: allowed .*{message}"
    with pytest.raises(ConfigError, match=pattern):
        given_cfg(tmp_path / "given.npy", **changes)


def test_given_points_with_no_free_path_between_them_are_an_error(tmp_path):
    grid = np.load(TWO_ROOMS)
    grid[1, :] = 1  # close the passage: two rooms with no way between them
    np.save(tmp_path / "closed.npy", grid)
    np.save(tmp_path / "given.npy", GIVEN)
    with pytest.raises(ConfigError, match=r"joined to each other by a free path: vehicle \d"):
        given_cfg(tmp_path / "given.npy", map_path=str(tmp_path / "closed.npy"))


def _door_puzzles(count, seed=0):
    """Vehicles in the bottleneck's left room, targets in the right room: (pose, target,
    None, walls) puzzles of 1 or 2 vehicles."""
    cfg = sim.SimConfig(scene="bottleneck", n_vehicles=2)
    layout = layouts.layout(cfg)
    walls = (layout.segments[0][layout.segment_mask[0]], np.zeros((0, 3)))
    rng = np.random.default_rng(seed)
    puzzles = []
    for index in range(count):
        n = 1 + index % 2
        left, right = layout.spawn[0, 0, :layout.spawn_count[0, 0]], layout.spawn[
            0, 1, :layout.spawn_count[0, 1]]
        start = left[rng.choice(len(left), n, replace=False)]
        goal = right[rng.choice(len(right), n, replace=False)]
        apart = lambda points: np.hypot(*(points[0] - points[-1])) >= 0.6
        if n == 2 and not (apart(start) and apart(goal)):
            start, goal = start[:1], goal[:1]
        pose = np.column_stack([start, rng.uniform(-np.pi, np.pi, len(start))])
        puzzles.append((pose, goal, None, walls))
    return puzzles


def _replay(plan, pose, target, walls, cfg):
    """LF replay of a plan with the scene's walls: (crashed ever, all arrived)."""
    state = with_obstacles(sim.np_make_state(pose, target), *walls)
    crashed = arrived = np.zeros(len(pose), bool)
    for action in plan.actions:
        state, info = sim.np_step(state, action, cfg)
        crashed, arrived = crashed | info.crashed, arrived | info.arrived
    return crashed.any(), arrived.all()


def test_the_search_plans_through_the_door_and_never_into_a_wall():
    from mfsjax.puzzle import solve, solve_many

    puzzles = _door_puzzles(24)
    lf = sim.SimConfig(n_vehicles=2).lf()
    plans = solve_many(puzzles, lf, t_multi=2, t_max=2000)  # the vectorised frontier
    reference = [solve(p, t, lf.replace(n_vehicles=len(p)), t_multi=2, t_max=2000, walls=w)
                 for p, t, _, w in puzzles]  # the generator search, one by one
    assert [p.success for p in plans] == [r.success for r in reference]
    for plan, ref in zip(plans, reference):
        np.testing.assert_array_equal(plan.actions, ref.actions)
    solved = 0
    for plan, (pose, target, _, walls) in zip(plans, puzzles):
        if plan.success:
            crashed, arrived = _replay(plan, pose, target, walls, lf.replace(n_vehicles=len(pose)))
            assert not crashed and arrived
            solved += 1
    assert solved >= 4  # 6 of the 24: a greedy queue rarely finds the door within t_max
    blind = solve_many([(p, t) for p, t, _, _ in puzzles], lf, t_multi=2, t_max=2000)
    hits = [_replay(b, p, t, w, lf.replace(n_vehicles=len(p)))[0]
            for b, (p, t, _, w) in zip(blind, puzzles) if b.success]
    assert any(hits)  # without the walls, plans drive through them
