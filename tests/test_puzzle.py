"""The search's actions, its LF simulator and the depth-first search, each against a second way
of knowing: Figure 5's regions by hand, brute-force orders, np_step and the JAX step, a plain
reference DFS on np_step, and every plan replayed in the JAX simulator."""

import itertools
import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

from mfsjax import sim
from mfsjax.puzzle import (
    ACTIONS,
    INVERSE,
    SearchConfig,
    action_index,
    child_state,
    combined_actions,
    combined_order,
    crashes,
    expand,
    preference_queue,
    prior_action,
    solve,
    solve_many,
)
from mfsjax.puzzle.search import FRONTIER_MIN, parse_puzzle, solve_generators
from mfsjax.sim import SimConfig

LF = SimConfig().lf()
RHO = LF.turning_radius  # 0.651 m
HORIZON = 100


def lf(n, **changes):
    return SimConfig(n_vehicles=n, **changes).lf()


@partial(jax.jit, static_argnames="cfg")
def replay(state, actions, cfg):
    """Roll the JAX simulator over (HORIZON, n, 2) actions; -> final state, ever crashed."""
    def body(carry, action):
        state, crashed = carry
        state, info = sim.step(state, action, cfg)
        return (state, crashed | info.crashed), None
    (state, crashed), _ = jax.lax.scan(body, (state, jnp.zeros_like(state.active)), actions)
    return state, crashed


def replay_plan(plan, pose, target, cfg):
    """The plan in the float32 JAX simulator at LF: -> (all arrived, any crash)."""
    actions = np.zeros((HORIZON,) + plan.actions.shape[1:], np.float32)
    actions[:len(plan.actions)] = plan.actions[:HORIZON]
    state, crashed = replay(sim.make_state(pose, target, cfg), jnp.asarray(actions), cfg)
    arrived = np.linalg.norm(np.asarray(state.pose)[:, :2] - target, axis=-1) < cfg.reach_radius
    return bool(np.all(~np.asarray(state.active) & arrived)), bool(np.any(crashed))


def random_scenes(n, count, seed=0, scene=sim.reset):
    cfg = lf(n)
    make = jax.jit(scene, static_argnums=1)
    keys = jax.random.split(jax.random.PRNGKey(seed), count)
    return [sim.to_numpy(make(key, cfg)) for key in keys]


# Figure 5 regions, vehicle at the origin heading +x: (target x, y) -> (speed, steer)
REGIONS = {
    "ahead in the band": ((1.5, 0.05), (1, 0)),
    "behind in the band": ((-1.5, -0.05), (-1, 0)),
    "ahead left, outside": ((1.0, 1.2), (1, 1)),
    "ahead right, outside": ((1.0, -1.2), (1, -1)),
    "behind left, outside": ((-1.0, 1.2), (-1, 1)),
    "behind right, outside": ((-1.0, -1.2), (-1, -1)),
    "inside left circle, ahead": ((0.3, 0.5), (-1, -1)),
    "inside left circle, behind": ((-0.3, 0.5), (1, -1)),
    "inside right circle, ahead": ((0.3, -0.5), (-1, 1)),
    "inside right circle, behind": ((-0.3, -0.5), (1, 1)),
}


@pytest.mark.parametrize("region", REGIONS)
def test_prior_action_in_every_region_of_figure_5(region):
    (x, y), expected = REGIONS[region]
    inside = x * x + (abs(y) - RHO) ** 2 < RHO ** 2
    assert inside == region.startswith("inside")  # the case really lies in its region
    assert prior_action((0.0, 0.0, 0.0), (x, y), LF) == expected


@settings(max_examples=60, deadline=None)
@given(st.floats(-1.9, 1.9), st.floats(-1.9, 1.9), st.floats(-math.pi, math.pi),
       st.floats(-1.5, 1.5), st.floats(-1.5, 1.5))
def test_prior_action_depends_only_on_the_vehicle_frame(x, y, theta, dx, dy):
    boundaries = (dx, abs(dy) - LF.reach_radius / 2, dx * dx + (abs(dy) - RHO) ** 2 - RHO ** 2)
    assume(min(abs(b) for b in boundaries) > 1e-9)  # rounding may cross a region's edge
    c, s = math.cos(theta), math.sin(theta)
    world_target = (x + c * dx - s * dy, y + s * dx + c * dy)
    assert prior_action((x, y, theta), world_target, LF) == prior_action((0, 0, 0), (dx, dy), LF)


def test_following_the_prior_reaches_any_target():
    """Figure 5's point: driven step by step, the prior action alone gets a lone vehicle home,
    from targets in every region (including inside the turning circles)."""
    cfg = lf(1)
    rng = np.random.default_rng(0)
    for target in rng.uniform(-1.5, 1.5, (100, 2)):
        state = sim.np_make_state([[0.0, 0.0, 0.0]], [target])
        for _ in range(80):
            action = ACTIONS[action_index(*prior_action(state.pose[0], target, cfg))]
            state, info = sim.np_step(state, action[None], cfg)
            if info.arrived[0]:
                break
        assert info.arrived[0], target


@pytest.mark.parametrize("region", REGIONS)
def test_preference_queue(region):
    (x, y), prior = REGIONS[region]
    six = preference_queue((0.0, 0.0, 0.0), (x, y), LF)
    three = preference_queue((0.0, 0.0, 0.0), (x, y), LF, n_actions=3)
    assert sorted(six) == list(range(6)) and six[0] == action_index(*prior)
    assert three == six[:3]
    assert all(ACTIONS[a][0] == prior[0] for a in three)  # the code's: same speed sign
    assert [tuple(ACTIONS[a]) for a in six[3:]] == [(-s, -p) for s, p in ACTIONS[list(three)]]


@pytest.mark.parametrize("n,size", [(1, 6), (2, 3), (2, 6), (3, 3), (3, 6), (4, 3)])
def test_combined_order_is_the_brute_force_sort(n, size):
    brute = sorted(itertools.product(range(size), repeat=n), key=lambda t: (sum(t), t))
    assert list(combined_actions(n, size)) == brute
    assert list(combined_order(n, size)) == brute


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.sampled_from([3, 6]), st.data())
def test_combined_order_is_lazy_and_sorted(n, size, data):
    order = combined_order(n, size)
    i = data.draw(st.integers(0, min(len(order), 3000) - 1))
    j = data.draw(st.integers(i, min(len(order), 3000) - 1))
    assert order[0] == (0,) * n
    rank = lambda t: (sum(t), t)
    assert rank(order[i]) < rank(order[j]) or i == j
    assert len(order._tuples) <= 3000  # never built all 46,656 tuples of 6 x 6


def test_inverse_retraces_the_arc():
    cfg = lf(1)
    start = sim.np_make_state([[0.3, -0.2, 0.7]], [[1.9, 1.9]])
    for a in range(6):
        there, _ = sim.np_step(start, ACTIONS[a][None], cfg)
        back, _ = sim.np_step(there, ACTIONS[INVERSE[a]][None], cfg)
        np.testing.assert_allclose(back.pose, start.pose, atol=1e-12)


def lf_outcomes(pose, target, rows, cfg, t_multi, step, dtype):
    """Reference: the simulator's own step, t_multi times -> (any crash, pose, active)."""
    state = sim.SimState(pose=jnp.asarray(pose, dtype) if dtype else pose,
                         target=jnp.asarray(target, dtype) if dtype else target,
                         active=np.ones(len(pose), bool))
    crashed = False
    for _ in range(t_multi):
        state, info = step(state, ACTIONS[rows].astype(dtype or np.float64), cfg)
        crashed |= bool(np.any(info.crashed))
    return crashed, np.asarray(state.pose), np.asarray(state.active)


@pytest.mark.parametrize("changes", [{}, {"substeps": 3}, {"walls": True}])
def test_lf_expansion_agrees_with_np_step_and_the_jax_step(changes):
    n = 3
    cfg = lf(n).replace(**changes)
    jax_step = jax.jit(sim.step, static_argnames="cfg")
    rng = np.random.default_rng(1)
    crashes_seen = arrivals_seen = 0
    for trial in range(40):
        pose = np.column_stack([rng.uniform(-0.6, 0.6, (n, 2)),
                                rng.uniform(-math.pi, math.pi, n)])
        if trial % 3 == 0:  # near a wall and targets close by, to see walls and arrivals
            pose[:, :2] *= 2.5
        target = pose[:, :2] + rng.uniform(-0.5, 0.5, (n, 2))
        t_multi = 1 + trial % 3
        queue = rng.permuted(np.tile(np.arange(6), (n, 1)), axis=1)
        expansion = expand(pose, target, np.arange(n), queue, cfg, t_multi)
        for positions in itertools.islice(combined_actions(n, 6), 0, 216, 7):
            rows = queue[np.arange(n), positions]
            crashed, ref_pose, ref_active = lf_outcomes(pose, target, rows, cfg, t_multi,
                                                        sim.np_step, None)
            assert crashes(expansion, positions) == crashed
            j_crashed, j_pose, j_active = lf_outcomes(pose, target, rows, cfg, t_multi,
                                                      jax_step, np.float32)
            assert j_crashed == crashed
            crashes_seen += crashed
            if not crashed:
                got_pose, got_active = child_state(expansion, positions, pose, np.ones(n, bool))
                np.testing.assert_array_equal(got_active, ref_active)
                np.testing.assert_array_equal(j_active, ref_active)
                wrap = lambda p: np.concatenate([p[:, :2], np.cos(p[:, 2:]), np.sin(p[:, 2:])], 1)
                np.testing.assert_allclose(wrap(got_pose), wrap(ref_pose), atol=1e-12)
                np.testing.assert_allclose(wrap(j_pose), wrap(ref_pose), atol=1e-4)
                arrivals_seen += int(np.sum(~got_active))
    assert crashes_seen > 20 and arrivals_seen > 10  # both events were exercised


def reference_dfs(pose, target, cfg, t_multi, t_max, horizon):
    """The paper's DFS written plainly on np_step, with the brute-force child order."""
    n = len(pose)
    budget = [0]

    def search(state, depth):
        if depth >= horizon // t_multi:
            return None
        moving = np.flatnonzero(state.active)
        queues = [preference_queue(state.pose[i], target[i], cfg) for i in moving]
        for positions in sorted(itertools.product(range(6), repeat=len(moving)),
                                key=lambda t: (sum(t), t)):
            if budget[0] + t_multi > t_max:
                raise StopIteration
            budget[0] += t_multi
            action = np.zeros((n, 2))
            action[moving] = ACTIONS[[q[p] for q, p in zip(queues, positions)]]
            child, crashed = state, False
            for _ in range(t_multi):
                child, info = sim.np_step(child, action, cfg)
                crashed |= bool(info.crashed.any())
            if crashed:
                continue
            if not child.active.any():
                return [action] * t_multi
            rest = search(child, depth + 1)
            if rest is not None:
                return [action] * t_multi + rest
        return None

    try:
        actions = search(sim.np_make_state(pose, target), 0)
    except StopIteration:
        actions = None
    return actions, budget[0]


@pytest.mark.parametrize("n,t_multi,t_max", [(2, 2, 100), (2, 1, 300), (3, 3, 150)])
def test_solve_matches_a_plain_reference_dfs(n, t_multi, t_max):
    cfg = lf(n)
    scenes = random_scenes(n, 6, seed=n + t_multi)
    if n == 2:  # a puzzle with backtracking
        scenes.append(sim.to_numpy(sim.head_on_scene(cfg)))
    for scene in scenes:
        plan = solve(scene.pose, scene.target, cfg, t_multi=t_multi, t_max=t_max, margin=0.0,
                     horizon=40)
        actions, spent = reference_dfs(scene.pose, scene.target, cfg, t_multi, t_max, 40)
        assert plan.success == (actions is not None)
        assert plan.lf_steps == spent
        if plan.success:
            np.testing.assert_array_equal(plan.actions, np.array(actions))
            assert plan.depth * t_multi == len(plan.actions)


def mixed_puzzles(seed=30):
    """2 to 6 vehicles (1 too), half of them with fixed obstacles, and the head-on puzzle."""
    rng = np.random.default_rng(seed)
    puzzles = []
    for n in (1, 2, 3, 4, 6):
        for scene in random_scenes(n, 2 if n in (1, 6) else 5, seed=seed + n):
            count = rng.integers(1, 4)
            obstacles = rng.uniform(-1.5, 1.5, (count, 2)) if rng.random() < 0.5 else None
            puzzles.append((scene.pose, scene.target, obstacles))
    head_on = sim.to_numpy(sim.head_on_scene(lf(2)))
    return puzzles + [(head_on.pose, head_on.target, None), (head_on.pose, head_on.target,
                                                             np.array([[0.0, 0.6]]))]


@pytest.mark.parametrize("options", [{}, {"t_multi": 3, "t_max": 400, "prune_visited": True},
                                     {"drop_undo": True, "prune_visited": True},
                                     {"n_actions": 3, "drop_undo": True, "horizon": 1},
                                     {"n_actions": 3, "drop_undo": True, "horizon": None,
                                      "t_max": 300}])
def test_solve_many_answers_each_puzzle_as_solve_alone(options):
    """A batch mixing 1 to 6 vehicles with and without obstacles (the vectorised frontier),
    each puzzle alone (`solve`) and the generator search (`solve_generators`, record=True's
    path) give the same plans."""
    puzzles = mixed_puzzles()
    assert len(puzzles) >= FRONTIER_MIN  # so the batch runs as the frontier, alone does not
    batch = solve_many(puzzles, lf(6), **options)
    reference = solve_generators([parse_puzzle(i, p) for i, p in enumerate(puzzles)], lf(6),
                                  SearchConfig(**options))
    for (pose, target, obstacles), plan, generated in zip(puzzles, batch, reference):
        alone = solve(pose, target, lf(len(pose)), obstacles=obstacles, **options)
        for other in (alone, generated):
            assert (plan.success, plan.lf_steps, plan.nodes, plan.depth) == (
                other.success, other.lf_steps, other.nodes, other.depth)
            np.testing.assert_array_equal(plan.actions, other.actions)
            assert plan.actions.shape == other.actions.shape
    assert any(plan.success for plan in batch) or options.get("horizon") == 1
    assert not all(plan.success for plan in batch)


@pytest.mark.parametrize("changes", [{"walls": True}, {"substeps": 3}])
def test_frontier_matches_the_generator_search_on_other_simulators(changes):
    puzzles = mixed_puzzles(seed=50)
    cfg = lf(6).replace(**changes)
    for options in ({"t_multi": 1, "t_max": 60, "drop_undo": True, "prune_visited": True},
                    {"margin": 0.0}):
        batch = solve_many(puzzles, cfg, **options)
        reference = solve_generators([parse_puzzle(i, p) for i, p in enumerate(puzzles)], cfg,
                                      SearchConfig(**options))
        assert [(p.success, p.lf_steps, p.nodes, p.depth) for p in batch] == [
            (p.success, p.lf_steps, p.nodes, p.depth) for p in reference]
        for plan, other in zip(batch, reference):
            np.testing.assert_array_equal(plan.actions, other.actions)


def test_record_keeps_the_plan_of_the_frontier():
    puzzles = mixed_puzzles()[:12]
    for plan, traced in zip(solve_many(puzzles, lf(6)), solve_many(puzzles, lf(6), record=True)):
        assert plan.trace is None and traced.trace
        assert (plan.success, plan.lf_steps, plan.nodes, plan.depth) == (
            traced.success, traced.lf_steps, traced.nodes, traced.depth)
        np.testing.assert_array_equal(plan.actions, traced.actions)


def test_solve_many_names_the_puzzle_with_a_bad_shape():
    with pytest.raises(ValueError, match=r"puzzle 1: pose \(2, 3\) and target \(3, 2\)"):
        solve_many([(np.zeros((2, 3)), np.zeros((2, 2))), (np.zeros((2, 3)), np.zeros((3, 2)))],
                   lf(2))


@pytest.mark.parametrize("n", [2, 3, 4])
def test_every_successful_plan_replays_in_the_jax_simulator(n):
    cfg = lf(n)
    solved = 0
    for scene in random_scenes(n, 12, seed=10 + n):
        for options in ({}, {"t_multi": 3, "t_max": 400}, {"prune_visited": True},
                        {"n_actions": 3, "drop_undo": True}):
            plan = solve(scene.pose, scene.target, cfg, **options)
            assert plan.lf_steps <= options.get("t_max", 100)
            if plan.success:
                solved += 1
                arrived, crashed = replay_plan(plan, scene.pose, scene.target, cfg)
                assert arrived and not crashed, options
    assert solved >= 24


def test_head_on_puzzle_is_solved():
    cfg = lf(2)
    scene = sim.to_numpy(sim.head_on_scene(cfg))
    plan = solve(scene.pose, scene.target, cfg)
    assert plan.success and plan.lf_steps <= 100
    assert plan.actions.shape == (2 * plan.depth, 2, 2)
    assert replay_plan(plan, scene.pose, scene.target, cfg) == (True, False)
    # the direct drive crashes: the plan must have swerved
    direct = np.tile(ACTIONS[action_index(1, 0)], (HORIZON, 2, 1)).astype(np.float32)
    _, crashed = replay(sim.make_state(scene.pose, scene.target, cfg), jnp.asarray(direct), cfg)
    assert bool(np.any(crashed))


def test_four_way_crossing_is_solved():
    cfg = lf(4)
    scene = sim.to_numpy(sim.crossing_scene(jax.random.PRNGKey(3), cfg, jitter=0.0,
                                            heading_noise=0.0))
    plan = solve(scene.pose, scene.target, cfg, t_max=10_000)
    assert plan.success
    assert replay_plan(plan, scene.pose, scene.target, cfg) == (True, False)
    visited = solve(scene.pose, scene.target, cfg, t_max=10_000, prune_visited=True)
    assert visited.success and replay_plan(visited, scene.pose, scene.target, cfg) == (True, False)


def test_budget_is_respected_and_failure_reported():
    cfg = lf(6)
    scene = random_scenes(6, 1, seed=0, scene=sim.crossing_scene)[0]
    for t_multi, t_max in [(1, 37), (2, 100), (3, 301)]:
        plan = solve(scene.pose, scene.target, cfg, t_multi=t_multi, t_max=t_max, record=True)
        assert not plan.success and plan.actions.shape == (0, 6, 2)
        assert t_max - t_multi < plan.lf_steps <= t_max
        assert len(plan.trace) * t_multi == plan.lf_steps and plan.nodes >= 1
    assert solve(scene.pose, scene.target, cfg, t_max=1).lf_steps == 0


def test_exhausted_tree_is_a_failure_before_the_budget():
    cfg = lf(2)
    # one pose for both: no pair of moves gets them 2 r apart in one step, every child crashes
    pose = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    plan = solve(pose, np.array([[1.0, 1.0], [-1.0, -1.0]]), cfg, t_max=1000)
    assert not plan.success and plan.lf_steps == 36 * 2 and plan.nodes == 1 and plan.depth == 0


def test_horizon_bounds_the_plan():
    cfg = lf(2)
    scene = sim.to_numpy(sim.head_on_scene(cfg))
    # 6 steps cover at most 6 v_max = 1.1 m, short of the 1.4 m to either target's reach
    assert not solve(scene.pose, scene.target, cfg, t_max=3000, horizon=6).success
    plan = solve(scene.pose, scene.target, cfg, t_max=10_000, horizon=30)
    assert plan.success and len(plan.actions) <= 30


def undos(trace) -> int:
    """Pushed children that put every vehicle back where its parent came from."""
    came_from, count = {}, 0
    for edge in trace:
        if edge.outcome == "crash":
            continue
        grandparent = came_from.get((edge.depth, edge.start.tobytes()))
        count += grandparent is not None and np.allclose(edge.end, grandparent, atol=1e-9)
        came_from[(edge.depth + 1, edge.end.tobytes())] = edge.start
    return count


def test_drop_undo_never_takes_the_undoing_child():
    cfg = lf(3)
    scenes = random_scenes(3, 6, seed=7)
    run = lambda scene, drop: solve(scene.pose, scene.target, cfg, t_max=3000, n_actions=3,
                                    drop_undo=drop, record=True).trace
    assert sum(undos(run(scene, False)) for scene in scenes) > 0
    assert sum(undos(run(scene, True)) for scene in scenes) == 0


def test_search_config_is_validated():
    with pytest.raises(ValueError, match="t_multi"):
        SearchConfig(t_multi=0)
    with pytest.raises(ValueError, match="n_actions"):
        SearchConfig(n_actions=4)
    with pytest.raises(ValueError, match="horizon"):
        SearchConfig(horizon=0)
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        solve(np.zeros((2, 3)), np.zeros((2, 2)), lf(3))


def test_draw_search_shows_the_tried_children_and_the_plan():
    from mfsjax.puzzle.draw import draw_search, plan_path

    cfg = lf(2)
    scene = sim.to_numpy(sim.head_on_scene(cfg))
    plan = solve(scene.pose, scene.target, cfg, record=True)
    figure = draw_search(plan, scene.pose, scene.target, cfg)
    ax = figure.axes[0]
    drawn = {c.get_gid(): len(c.get_segments()) for c in ax.collections}
    moving = lambda o: sum(int(e.moving.sum()) for e in plan.trace if e.outcome == o)
    assert drawn["search:crash"] == moving("crash") > 0 and drawn["search:open"] == moving("open")
    assert sum(line.get_gid() == "plan" for line in ax.lines) == 2
    path = plan_path(plan, scene.pose, scene.target, cfg)
    assert np.all(np.linalg.norm(path[-1, :, :2] - scene.target, axis=-1) < cfg.reach_radius)
    with pytest.raises(ValueError, match="record=True"):
        draw_search(solve(scene.pose, scene.target, cfg), scene.pose, scene.target, cfg)
