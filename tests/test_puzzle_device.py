"""The detector and the mixer: ring buffer, dep sets against a plain graph search, t_start at and
after the episode start, batching and jit, plan hand-back, and detect -> solve -> mix end to end."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfsjax import sim
from mfsjax.puzzle import (
    detect,
    extract_puzzles,
    following,
    init_history,
    init_plans,
    install_plans,
    mixed_action,
    record,
    solve,
    step_plans,
)
from mfsjax.puzzle.detector import LINK_TOLERANCE, PuzzleFlags
from mfsjax.sim import SimConfig

N = 3
CFG = SimConfig(n_vehicles=N)
LF = CFG.lf()


@partial(jax.jit, static_argnames=("cfg", "steps", "t_h"))
def naive_rollout(state, cfg, steps, t_h=7):
    """The bare simulator under the naive policy, recording and detecting at every step."""
    def body(carry, _):
        state, history, start = carry
        history = record(history, state, start)
        moved, info = sim.step(state, sim.naive_policy(state, cfg), cfg)
        flags = detect(history, info.crashed, moved.pose, cfg)
        return (moved, history, jnp.zeros_like(start)), (state, flags)
    history = init_history(state, t_h)
    start = jnp.ones(state.active.shape[:-1], bool)
    return jax.lax.scan(body, (state, history, start), None, length=steps)[1]


def head_on_and_bystander(half_gap):
    pose = [[-half_gap, 0.0, 0.0], [1.5, 1.5, 0.0], [half_gap, 0.0, np.pi]]
    target = [[half_gap, 0.0], [1.8, -1.5], [-half_gap, 0.0]]
    return sim.make_state(pose, target, CFG)


@pytest.mark.parametrize("half_gap", [0.7, 1.9])
def test_detector_finds_the_dep_set_and_t_start(half_gap):
    states, flags = naive_rollout(head_on_and_bystander(half_gap), CFG, 20)
    found = np.flatnonzero(np.asarray(flags.found))
    step = found[0]  # the first crash: vehicles 0 and 2 meet head-on
    closing = 2 * CFG.v_max * CFG.dt
    assert step == int(np.ceil((2 * half_gap - 2 * CFG.vehicle_radius) / closing)) - 1
    assert np.asarray(flags.component[step]).tolist() == [0, -1, 0]
    assert int(flags.t[step]) == step
    t_start = max(step - 7, 0)  # at the episode start for the short gap
    assert int(flags.t_start[step]) == t_start and (t_start == 0) == (half_gap < 1)
    np.testing.assert_array_equal(flags.pose[step], states.pose[t_start])
    np.testing.assert_array_equal(flags.target[step], states.target[t_start])
    (puzzle,) = extract_puzzles(jax.tree.map(lambda x: x[step], flags))
    assert (puzzle.env, puzzle.t, puzzle.t_start, puzzle.dep) == (0, step, t_start, (0, 2))
    np.testing.assert_array_equal(puzzle.pose, np.asarray(states.pose[t_start])[[0, 2]])


def test_ring_buffer_keeps_the_last_t_h_plus_one_states():
    state = head_on_and_bystander(1.0)
    history = init_history(state, t_h=3)
    for t in range(13):
        history = record(history, state.replace(pose=state.pose + t), t == 0)
    assert int(history.t) == 12
    stored = np.asarray(history.states.pose[:, 0, 0]) - float(state.pose[0, 0])
    np.testing.assert_allclose(sorted(stored), [9, 10, 11, 12], atol=1e-5)
    flags = detect(history, jnp.array([True, False, True]), jnp.zeros((N, 3)), CFG)
    assert int(flags.t_start) == 9
    np.testing.assert_allclose(flags.pose, state.pose + 9, atol=1e-5)
    history = record(history, state, True)  # a new episode restarts the clock
    assert int(history.t) == 0
    assert int(detect(history, jnp.ones(N, bool), jnp.zeros((N, 3)), CFG).t_start) == 0


def components_by_search(crashed, xy, reach):
    """Plain graph search over crashed vehicles closer than `reach`."""
    label = [-1] * len(crashed)
    for i in range(len(crashed)):
        if crashed[i] and label[i] < 0:
            todo, label[i] = [i], i
            while todo:
                a = todo.pop()
                for b in range(len(crashed)):
                    if crashed[b] and label[b] < 0 and np.linalg.norm(xy[a] - xy[b]) < reach:
                        label[b] = i
                        todo.append(b)
    return label


def test_dep_sets_are_the_connected_components():
    n, envs = 6, 200
    cfg = SimConfig(n_vehicles=n)
    rng = np.random.default_rng(0)
    pose = np.concatenate([rng.uniform(-0.8, 0.8, (envs, n, 2)), np.zeros((envs, n, 1))], -1)
    crashed = rng.random((envs, n)) < 0.7
    state = sim.make_state(np.zeros((envs, n, 3)), np.zeros((envs, n, 2)), cfg)
    history = record(init_history(state), state, jnp.ones(envs, bool))
    flags = jax.jit(detect, static_argnames="cfg")(history, crashed, pose, cfg)
    for e in range(envs):
        assert np.asarray(flags.component[e]).tolist() == components_by_search(
            crashed[e], pose[e, :, :2], 2 * cfg.vehicle_radius + LINK_TOLERANCE), e
    assert np.asarray(flags.found).tolist() == crashed.any(-1).tolist()
    sizes = [len(p.dep) for p in extract_puzzles(flags)]
    assert max(sizes) >= 3 and min(sizes) == 1 and sum(sizes) == crashed.sum()


def test_extraction_matches_a_loop_over_each_environments_labels():
    """Puzzles cut out of (T, E) flags at once are those of a loop over the found environments
    and each one's distinct labels (any vehicle index may label a component), and unbatched
    flags give env 0."""
    steps, envs, n = 3, 5, 6
    rng = np.random.default_rng(1)
    component = np.where(rng.random((steps, envs, n)) < 0.6,
                         rng.integers(0, n, (steps, envs, n)), -1).astype(np.int32)
    flags = PuzzleFlags(found=rng.random((steps, envs)) < 0.7, component=component,
                        t_start=rng.integers(0, 50, (steps, envs)),
                        t=rng.integers(50, 99, (steps, envs)),
                        pose=rng.normal(size=(steps, envs, n, 3)),
                        target=rng.normal(size=(steps, envs, n, 2)))
    expected = []
    for t, e in np.argwhere(flags.found):
        for label in np.unique(component[t, e][component[t, e] >= 0]):
            dep = component[t, e] == label
            expected.append((e, flags.t_start[t, e], flags.t[t, e], tuple(np.flatnonzero(dep)),
                             flags.pose[t, e][dep], flags.target[t, e][dep],
                             flags.pose[t, e][~dep, :2]))
    puzzles = extract_puzzles(flags)
    assert len(puzzles) == len(expected) > 10
    for got, want in zip(puzzles, expected):
        assert (got.env, got.t_start, got.t, got.dep) == want[:4]
        for a, b in zip(got[4:], want[4:]):
            np.testing.assert_array_equal(a, b)
    one = jax.tree.map(lambda x: x[0, 0], flags)._replace(found=np.bool_(True))
    assert [p.dep for p in extract_puzzles(one)] == [
        tuple(np.flatnonzero(component[0, 0] == label))
        for label in np.unique(component[0, 0][component[0, 0] >= 0])]
    assert all(p.env == 0 for p in extract_puzzles(one))
    assert extract_puzzles(one._replace(found=np.bool_(False))) == []


def test_detector_batches_over_environments_and_chunks():
    """A batch of E environments (leading axis) gives what each environment gives alone, and
    flags stacked over a chunk (T, E) are read out time-major."""
    states = jax.tree.map(lambda *x: jnp.stack(x), *[head_on_and_bystander(g)
                                                   for g in (0.7, 1.9, 1.3)])
    _, batched = naive_rollout(states, CFG, 14)
    for e, gap in enumerate((0.7, 1.9, 1.3)):
        _, alone = naive_rollout(head_on_and_bystander(gap), CFG, 14)
        jax.tree.map(lambda b, a: np.testing.assert_array_equal(b[:, e], a), batched, alone)
    puzzles = extract_puzzles(batched)
    firsts = {}
    for p in puzzles:
        firsts.setdefault(p.env, p.t)
    assert [p.t for p in puzzles] == sorted(p.t for p in puzzles)
    assert firsts[0] < firsts[2] < firsts[1]


def test_mixer_hands_back_on_arrival_and_at_the_end_of_the_plan():
    plans = init_plans(N, horizon=4, batch_shape=(2,))
    plan = np.arange(3 * 2 * 2, dtype=np.float32).reshape(3, 2, 2) / 10  # 3 steps, dep (0, 2)
    plans = install_plans(plans, [(1, (0, 2), plan)])
    policy = -jnp.ones((2, N, 2))
    step = jax.jit(mixed_action)
    arrived = jnp.zeros((2, N), bool)
    for t in range(4):
        action, used = step(plans, policy)
        expect = np.zeros((2, N), bool)
        expect[1, 0] = t < 1  # vehicle 0 arrives during step 1
        expect[1, 2] = t < 3  # vehicle 2 runs its whole 3-step plan
        np.testing.assert_array_equal(used, expect)
        np.testing.assert_array_equal(following(plans), expect)
        np.testing.assert_allclose(action[1, 2], plan[t, 1] if t < 3 else -1.0)
        np.testing.assert_allclose(action[0], -1.0)
        np.testing.assert_allclose(action[1, 1], -1.0)
        plans = jax.jit(step_plans)(plans, arrived.at[1, 0].set(t == 0))
    vmapped, _ = jax.vmap(mixed_action)(install_plans(plans, [(0, (1,), plan[:, :1])]), policy)
    np.testing.assert_allclose(vmapped[0, 1], plan[0, 0])


def test_install_merges_puzzles_and_cuts_at_the_horizon():
    plans = init_plans(N, horizon=5, batch_shape=(3,))
    long = np.ones((9, 1, 2), np.float32)
    plans = install_plans(plans, [(2, (0,), long), (2, (2,), 2 * long[:3]), (0, (1,), long)])
    np.testing.assert_array_equal(plans.length, [[0, 5, 0], [0, 0, 0], [5, 0, 3]])
    np.testing.assert_array_equal(plans.active, plans.length > 0)
    plans = install_plans(plans, [(2, (1,), 3 * long[:2])])  # the others keep their plans
    np.testing.assert_array_equal(plans.length[2], [5, 2, 3])
    with pytest.raises(ValueError, match="env=3"):
        install_plans(plans, [(3, (0,), long)])


@partial(jax.jit, static_argnames=("cfg", "steps"))
def mixed_rollout(state, plans, cfg, steps):
    """The bare simulator under the mixed policy (plans for dep, naive for the others)."""
    def body(carry, _):
        state, plans = carry
        action, _ = mixed_action(plans, sim.naive_policy(state, cfg))
        state, info = sim.step(state, action, cfg)
        return (state, step_plans(plans, info.arrived)), info
    (_, plans), infos = jax.lax.scan(body, (state, plans), None, length=steps)
    return plans, infos


def test_detect_solve_and_mix_end_to_end():
    """A head-on crash is detected, its puzzle solved on LF, the environment rewound to
    t_start and rolled out with the mixed policy: the dep vehicles now arrive, no crash."""
    states, flags = naive_rollout(head_on_and_bystander(1.9), LF, 20)
    (puzzle, *_) = extract_puzzles(flags)
    plan = solve(puzzle.pose, puzzle.target, LF.replace(n_vehicles=len(puzzle.dep)), t_max=2000)
    assert plan.success
    plans = install_plans(init_plans(N, batch_shape=(1,)), [(0, puzzle.dep, plan.actions)])
    plans = jax.tree.map(lambda x: x[0], plans)
    start = jax.tree.map(lambda x: x[puzzle.t_start], states)
    plans, infos = mixed_rollout(start, plans, LF, 100)
    assert not np.any(infos.crashed)
    assert np.asarray(infos.arrived).any(0)[list(puzzle.dep)].all()
    assert not np.asarray(following(plans)).any()
