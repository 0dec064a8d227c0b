"""The simulator against analytic cases, a plain per-ray NumPy loop and its NumPy twin."""

import math
import re
from functools import partial

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mfsjax import sim
from mfsjax.sim import SimConfig

CFG = SimConfig()
ONE = CFG.replace(n_vehicles=1)  # one vehicle
R = CFG.vehicle_radius
jit_step = jax.jit(sim.step, static_argnames="cfg")
jit_lidar = jax.jit(sim.lidar, static_argnames="cfg")
jit_observe = jax.jit(sim.observe, static_argnames="cfg")
jit_reset = jax.jit(sim.reset, static_argnames="cfg")
jit_collisions = jax.jit(sim.collisions, static_argnames="cfg")


def scene(poses, targets=None, active=None, cfg=CFG):
    poses = np.asarray(poses, np.float32)
    targets = np.full((len(poses), 2), 1.9, np.float32) if targets is None else targets
    state = sim.make_state(poses, targets, cfg.replace(n_vehicles=len(poses)))
    return state if active is None else state.replace(active=jnp.asarray(active))


def loop_lidar(pose, active, cfg):
    """Reference: every ray against every other active disc, one at a time, in float64."""
    pose = np.asarray(pose, np.float64)
    n, k = len(pose), cfg.n_laser
    out = np.full((n, k), cfg.laser_range)
    for i in range(n):
        for ray in range(k):
            angle = pose[i, 2] + 2 * math.pi * ray / k
            d = np.array([math.cos(angle), math.sin(angle)])
            best = cfg.laser_range
            for j in range(n):
                if j == i or not active[j]:
                    continue
                c = pose[j, :2] - pose[i, :2]
                t = c @ d
                q = cfg.vehicle_radius ** 2 - (c @ c - t * t)
                if t > 0 and q > 0:
                    best = min(best, t - math.sqrt(q))
            if cfg.walls:
                for axis in range(2):
                    if abs(d[axis]) > 1e-12:
                        bound = cfg.arena_half_size * np.sign(d[axis])
                        best = min(best, (bound - pose[i, axis]) / d[axis])
            out[i, ray] = best
    return out


@pytest.fixture(scope="module")
def random_states():
    keys = jax.random.split(jax.random.PRNGKey(3), 8)
    return jax.vmap(jit_reset, in_axes=(0, None))(keys, CFG)


class TestLidar:
    @pytest.mark.parametrize("ray", [0, 5, 32, 77])
    @pytest.mark.parametrize("d", [0.5, 1.3, 2.9])
    def test_centre_straight_along_ray_reads_d_minus_r(self, ray, d):
        angle = 2 * math.pi * ray / 128 + 0.3
        other = [d * math.cos(angle), d * math.sin(angle), 0.0]
        ranges = jit_lidar(scene([[0, 0, 0.3], other]), CFG.replace(n_vehicles=2))
        np.testing.assert_allclose(ranges[0, ray], d - R, atol=1e-5)

    def test_beyond_range_reads_range(self):
        ranges = jit_lidar(scene([[-1.6, 0, 0], [1.6, 0, 0]]), CFG.replace(n_vehicles=2))
        np.testing.assert_array_equal(ranges, CFG.laser_range)

    def test_nearer_of_two_occluding_wins(self):
        state = scene([[0, 0, 0], [1.5, 0, 0], [0.8, 0.05, 0]])
        ranges = jit_lidar(state, CFG.replace(n_vehicles=3))
        expected = 0.8 - math.sqrt(R ** 2 - 0.05 ** 2)
        np.testing.assert_allclose(ranges[0, 0], expected, atol=1e-5)

    @pytest.mark.parametrize("hidden", ["parked", "crashed"])
    def test_inactive_vehicles_are_invisible(self, hidden):
        # parked and crashed vehicles are both inactive in the bare simulator
        state = scene([[0, 0, 0], [1.0, 0, 0]], active=[True, False])
        ranges = jit_lidar(state, CFG.replace(n_vehicles=2))
        np.testing.assert_array_equal(ranges[0], CFG.laser_range)

    @pytest.mark.parametrize("walls", [False, True])
    def test_matches_plain_loop_on_random_scenes(self, random_states, walls):
        cfg = CFG.replace(walls=walls)
        states = random_states.replace(active=random_states.active.at[:, 1].set(False))
        ranges = np.asarray(jax.vmap(partial(jit_lidar, cfg=cfg))(states))
        for e in range(states.active.shape[0]):
            expected = loop_lidar(states.pose[e], np.asarray(states.active[e]), cfg)
            np.testing.assert_allclose(ranges[e], expected, atol=2e-4)
        assert (ranges < cfg.laser_range).mean() > 0.05  # some rays do hit

    @settings(max_examples=30, deadline=None)
    @given(d=st.floats(0.45, 2.5), bearing=st.floats(-math.pi, math.pi),
           heading=st.floats(-math.pi, math.pi))
    def test_no_reading_closer_than_the_disc(self, d, bearing, heading):
        other = [d * math.cos(bearing), d * math.sin(bearing), 0.0]
        ranges = np.asarray(jit_lidar(scene([[0, 0, heading], other]), CFG.replace(n_vehicles=2)))
        assert ranges[0].min() >= d - R - 1e-5
        worst = math.pi / 128  # the nearest ray is at most half a ray spacing off the bearing
        assert ranges[0].min() <= d * math.cos(worst) - math.sqrt(
            R ** 2 - (d * math.sin(worst)) ** 2) + 1e-5

    def test_no_rays(self):
        assert jit_lidar(scene([[0, 0, 0], [1, 0, 0]]), CFG.replace(n_vehicles=2, n_laser=0)
                         ).shape == (2, 0)


class TestDynamics:
    def one(self, action, theta=0.4, cfg=ONE):
        state = sim.make_state([[0.0, 0.0, theta]], [[5.0, 5.0]], cfg)
        return jit_step(state, jnp.asarray([action], jnp.float32), cfg)

    def test_straight_drive(self):
        moved, _ = self.one([1.0, 0.0])
        np.testing.assert_allclose(moved.pose[0], [CFG.v_max * math.cos(0.4),
                                                   CFG.v_max * math.sin(0.4), 0.4], atol=1e-6)

    def test_reverse_half_speed(self):
        moved, _ = self.one([-0.5, 0.0])
        np.testing.assert_allclose(moved.pose[0, :2], [-0.5 * CFG.v_max * math.cos(0.4),
                                                      -0.5 * CFG.v_max * math.sin(0.4)], atol=1e-6)

    @pytest.mark.parametrize("side", [1.0, -1.0])
    def test_full_lock_circle_of_the_turning_radius(self, side):
        rho = CFG.turning_radius
        period = 2 * math.pi * rho / CFG.v_max
        cfg = CFG.replace(n_vehicles=1, dt=period / 8, substeps=3)
        state = sim.make_state([[0.0, 0.0, 0.0]], [[5.0, 5.0]], cfg)
        centre = np.array([0.0, side * rho])
        for eighth in range(8):
            state, _ = jit_step(state, jnp.array([[1.0, side]]), cfg)
            np.testing.assert_allclose(np.linalg.norm(state.pose[0, :2] - centre), rho, rtol=1e-4)
            expected_theta = sim.wrap_angle(side * 2 * math.pi * (eighth + 1) / 8)
            assert abs(sim.wrap_angle(state.pose[0, 2] - expected_theta)) < 1e-4
        np.testing.assert_allclose(state.pose[0, :2], [0.0, 0.0], atol=1e-4)

    def test_actions_are_clipped(self):
        np.testing.assert_allclose(self.one([3.0, -7.0])[0].pose, self.one([1.0, -1.0])[0].pose)

    def test_substeps_keep_the_exact_arc(self):
        fine, _ = self.one([0.7, 0.6], cfg=CFG.replace(n_vehicles=1, substeps=10))
        coarse, _ = self.one([0.7, 0.6], cfg=CFG.replace(n_vehicles=1, substeps=1))
        np.testing.assert_allclose(fine.pose, coarse.pose, atol=1e-5)


class TestEvents:
    cfg2 = CFG.replace(n_vehicles=2)

    def test_head_on_crash(self):
        state = scene([[-0.3, 0, 0], [0.3, 0, math.pi]], targets=[[1.0, 0], [-1.0, 0]])
        moved, info = jit_step(state, jnp.array([[1.0, 0], [1.0, 0]]), self.cfg2)
        assert info.crashed.tolist() == [True, True] and not info.arrived.any()
        assert not moved.active.any()
        # each stopped at the first sub-step with centres closer than 2 r
        gap = float(moved.pose[1, 0] - moved.pose[0, 0])
        assert 2 * R - 2 * CFG.v_max * CFG.dt / CFG.substeps <= gap < 2 * R
        np.testing.assert_allclose(info.reward, CFG.r_crash + info.shaping, atol=1e-6)
        np.testing.assert_allclose(info.shaping, (0.3 - gap / 2) * CFG.progress_coef, atol=1e-5)

    def test_coarse_substeps_can_miss_a_brush(self):
        # they pass 0.36 apart mid-step but are 0.4025 apart at both ends of the step
        state = scene([[-0.09, 0, 0], [0.09, 0.36, math.pi]], targets=[[1.5, 0], [-1.5, 0.36]])
        action = jnp.array([[1.0, 0.0], [1.0, 0.0]])
        _, fine = jit_step(state, action, self.cfg2)
        _, coarse = jit_step(state, action, self.cfg2.replace(substeps=1))
        assert fine.crashed.all() and not coarse.crashed.any()

    def test_reach_reward_and_parking(self):
        state = scene([[0, 0, 0], [1.0, 1.0, 0]], targets=[[0.3, 0.0], [-1.0, -1.0]])
        moved, info = jit_step(state, jnp.array([[1.0, 0], [0.0, 0]]), self.cfg2)
        assert info.arrived.tolist() == [True, False] and not info.crashed.any()
        assert moved.active.tolist() == [False, True]
        x = float(moved.pose[0, 0])
        assert 0.3 - R < x <= 0.3 - R + CFG.v_max / CFG.substeps + 1e-6  # stopped on arrival
        np.testing.assert_allclose(info.reward[0], CFG.r_reach + x * CFG.progress_coef, atol=1e-5)
        np.testing.assert_allclose(info.reward[1], 0.0, atol=1e-7)

    def test_inactive_vehicles_leave_the_world(self):
        # an inactive vehicle ignores its action and nobody collides with it
        state = scene([[0, 0, 0], [0.3, 0, 0]], targets=[[1.5, 0], [1.5, 1]],
                      active=[True, False])
        moved, info = jit_step(state, jnp.array([[1.0, 0], [1.0, 1.0]]), self.cfg2)
        np.testing.assert_allclose(moved.pose[1], state.pose[1])
        assert not info.crashed.any() and moved.active.tolist() == [True, False]
        np.testing.assert_allclose(info.shaping[1], 0.0)

    @settings(max_examples=25, deadline=None)
    @given(seed=st.integers(0, 2 ** 31 - 1), walls=st.booleans())
    def test_collisions_match_a_plain_pair_loop(self, seed, walls):
        rng = np.random.default_rng(seed)
        cfg = CFG.replace(walls=walls)
        x, y = (rng.uniform(-2.0, 2.0, (4, 6)).astype(np.float32) for _ in range(2))
        active = rng.random((4, 6)) < 0.8
        expected = np.zeros_like(active)
        for e, i, j in np.ndindex(4, 6, 6):
            close = (x[e, i] - x[e, j]) ** 2 + (y[e, i] - y[e, j]) ** 2 < (2 * R) ** 2
            expected[e, i] |= i != j and close and active[e, i] and active[e, j]
        if walls:
            wall = cfg.arena_half_size - R
            expected |= active & ((np.abs(x) > wall) | (np.abs(y) > wall))
        assert (sim.collisions(x, y, active, cfg, xp=np) == expected).all()
        assert (np.asarray(jit_collisions(x, y, active, cfg)) == expected).all()

    @pytest.mark.parametrize("walls", [False, True])
    def test_arena_edge(self, walls):
        cfg = CFG.replace(n_vehicles=1, walls=walls)
        state = sim.make_state([[1.75, 0.0, 0.0]], [[-1.0, 0.0]], cfg)
        moved, info = jit_step(state, jnp.array([[1.0, 0.0]]), cfg)
        assert bool(info.crashed[0]) == walls
        if not walls:  # without walls the plane goes on past the arena
            assert float(moved.pose[0, 0]) > cfg.arena_half_size - cfg.vehicle_radius


class TestObservation:
    @pytest.mark.parametrize("n_laser", [0, 8, 32, 128])
    def test_width_and_repetition(self, random_states, n_laser):
        cfg = CFG.replace(n_laser=n_laser)
        obs = np.asarray(jax.vmap(partial(jit_observe, cfg=cfg))(random_states))
        assert obs.shape == (8, 6, 2 + 128)
        block = obs[..., 2:]
        if n_laser == 0:
            np.testing.assert_array_equal(block, 0.0)
        else:
            ranges = np.asarray(jax.vmap(partial(jit_lidar, cfg=cfg))(random_states))
            np.testing.assert_allclose(block, 1 - np.repeat(ranges, 128 // n_laser, axis=-1) / 3.0,
                                       atol=1e-6)
        assert np.abs(obs).max() <= 1.5

    def test_target_in_own_frame(self):
        state = scene([[1.0, 1.0, math.pi / 2]], targets=[[1.0, 2.0]], cfg=ONE)
        obs = jit_observe(state, ONE)
        np.testing.assert_allclose(obs[0, :2], [1.0 / 4.0, 0.0], atol=1e-6)


class TestTransforms:
    def test_jit_vmap_scan_agree_with_a_python_loop(self, random_states):
        cfg = CFG

        def body(state, _):
            state, info = sim.step(state, sim.naive_policy(state, cfg), cfg)
            return state, (info.reward, sim.observe(state, cfg))

        scanned = jax.jit(jax.vmap(lambda s: jax.lax.scan(body, s, None, length=5)))
        final, (rewards, obs) = scanned(random_states)
        for e in [0, 5]:
            state = jax.tree.map(lambda x: x[e], random_states)
            for t in range(5):
                state, info = sim.step(state, sim.naive_policy(state, cfg), cfg)
                np.testing.assert_allclose(rewards[e, t], info.reward, atol=1e-5)
                np.testing.assert_allclose(obs[e, t], sim.observe(state, cfg), atol=1e-5)
            np.testing.assert_allclose(final.pose[e], state.pose, atol=1e-5)

    def test_one_trace_for_repeated_calls(self, random_states):
        @jax.jit
        @chex.assert_max_traces(n=1)
        def rollout(state):
            return sim.step(state, sim.naive_policy(state, CFG), CFG)[0]

        state = rollout(random_states)
        rollout(state)

    def test_same_key_same_scene(self):
        a, b = jit_reset(jax.random.PRNGKey(7), CFG), jit_reset(jax.random.PRNGKey(7), CFG)
        c = jit_reset(jax.random.PRNGKey(8), CFG)
        np.testing.assert_array_equal(a.pose, b.pose)
        np.testing.assert_array_equal(a.target, b.target)
        assert not np.allclose(a.pose, c.pose)


class TestScenes:
    def test_random_scene_has_room(self, random_states):
        pos = np.asarray(random_states.pose[..., :2])
        gaps = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1) + np.eye(6) * 9
        assert gaps.min() >= sim.scenes.spawn_gap(CFG) - 1e-6
        assert np.abs(pos).max() <= CFG.arena_half_size - R
        to_target = np.linalg.norm(np.asarray(random_states.target) - pos, axis=-1)
        assert to_target.min() >= CFG.min_target_distance

    @pytest.mark.parametrize("slots, anchored", [(1, True), (3, False), (None, True)])
    def test_place_points_many_places_as_place_points_does_scene_by_scene(
            self, random_states, slots, anchored):
        """Whatever number of points a pass takes, the positions are the same bit for bit."""
        num, n = random_states.active.shape
        keys = jax.random.split(jax.random.PRNGKey(11), num)
        placed = jax.random.uniform(jax.random.PRNGKey(12), (num, n)) > 0.6
        placed = placed.at[0].set(False).at[1].set(True)  # all of a scene to place; none
        points = random_states.pose[..., :2]
        anchor = random_states.target if anchored else None
        one = jax.vmap(lambda key, points, placed, anchor: sim.place_points(
            key, points, placed, 0.6, CFG, anchor=anchor, anchor_dist=0.7))
        many = jax.jit(lambda *args: sim.place_points_many(
            *args, 0.6, CFG, anchor=anchor, anchor_dist=0.7, slots=slots))
        expected = one(keys, points, placed, anchor)
        np.testing.assert_array_equal(many(keys, points, placed), expected)
        assert not np.array_equal(expected[~placed], points[~placed])
        np.testing.assert_array_equal(expected[placed], points[placed])

    def test_batched_reset_compiles_no_constant_that_grows_with_the_scenes(self):
        """Folded into constants, the first point's search would cost seconds of compile time
        at E in the thousands; the compiled program's constants stay smaller than E."""
        num = 64
        keys = jax.random.split(jax.random.PRNGKey(0), num)
        batched = jax.jit(jax.vmap(sim.reset, in_axes=(0, None)), static_argnums=1)
        text = batched.lower(keys, CFG.replace(n_vehicles=4)).compile().as_text()
        shapes = re.findall(r"\[([\d,]*)\]\{[^}]*\} constant\(", text)
        assert shapes, "no constants found: the HLO text format changed"
        assert max(math.prod(int(d) for d in s.split(",") if d) for s in shapes) < num

    def test_crossing_paths_interfere(self):
        cfg = CFG.replace(n_vehicles=4)
        state = sim.crossing_scene(jax.random.PRNGKey(0), cfg, jitter=0.0, heading_noise=0.0)
        steps = jax.jit(lambda s: jax.lax.scan(
            lambda s, _: (lambda r: (r[0], r[1].crashed))(sim.step(s, sim.naive_policy(s, cfg),
                                                                  cfg)), s, None, length=20))
        _, crashed = steps(state)
        assert np.asarray(crashed).any()  # driving straight at the targets collides

    def test_head_on_scene_needs_two(self):
        with pytest.raises(ValueError, match="n_vehicles=3"):
            sim.head_on_scene(CFG.replace(n_vehicles=3))


class TestNumpyTwin:
    @pytest.mark.parametrize("fidelity", ["hf", "lf"])
    def test_agrees_with_jax(self, random_states, fidelity):
        cfg = getattr(CFG, fidelity)()
        actions = jax.random.uniform(jax.random.PRNGKey(1), (6, 8, 6, 2), minval=-1, maxval=1)
        device = random_states
        host = sim.to_numpy(random_states)
        step = jax.jit(jax.vmap(partial(sim.step, cfg=cfg)))
        for action in actions:
            device, info = step(device, action)
            host, host_info = sim.np_step(host, np.asarray(action, np.float64), cfg)
            np.testing.assert_allclose(host.pose[..., :2], device.pose[..., :2], atol=1e-4)
            np.testing.assert_array_equal(host.active, device.active)
            np.testing.assert_allclose(host_info.reward, info.reward, atol=1e-4)
        np.testing.assert_allclose(sim.np_observe(host, cfg), jax.vmap(
            partial(jit_observe, cfg=cfg))(device), atol=1e-4)
        assert isinstance(host.pose, np.ndarray)


class TestConfig:
    @pytest.mark.parametrize("field, value, allowed", [
        ("n_vehicles", 0, ">= 1"), ("n_laser", -1, ">= 0"), ("n_vehicles", 2.5, "an int"),
        ("substeps", 0, ">= 1"), ("laser_range", 0.0, "> 0"), ("dt", float("nan"), "finite"),
        ("max_steer", 2.0, "(0, pi/2)"), ("walls", 1, "True or False"),
        ("arena_half_size", 0.1, "vehicle_radius"), ("r_crash", float("inf"), "finite"),
    ])
    def test_bad_values_name_field_value_and_allowed(self, field, value, allowed):
        with pytest.raises(ValueError) as error:
            SimConfig(**{field: value})
        message = str(error.value)
        assert f"SimConfig.{field}={value!r}" in message and allowed in message

    def test_fidelity_levels(self):
        assert (CFG.hf().n_laser, CFG.hf().substeps) == (128, 10)
        assert (CFG.lf().n_laser, CFG.lf().substeps) == (0, 1)
        assert CFG.lf().replace(n_laser=32).hf() == CFG

    def test_paper_preset(self):
        assert (CFG.n_vehicles, CFG.arena_half_size, 2 * CFG.vehicle_radius) == (6, 2.0, 0.4)
        assert (CFG.dt, CFG.substeps, CFG.n_laser, CFG.max_steps) == (1.0, 10, 128, 100)
        np.testing.assert_allclose(CFG.turning_radius, 0.2 / math.tan(math.radians(17.1)))

    def test_make_state_shape_error(self):
        with pytest.raises(ValueError, match="pose has shape"):
            sim.make_state(np.zeros((3, 3)), np.zeros((3, 2)), CFG)


@pytest.mark.parametrize("n_laser", [0, 8])
def test_the_range_observation_is_the_proximity_one_in_metres(n_laser):
    """observation=range: the target in metres and the ranges in metres (laser_range where
    nothing is seen), the same readings as the proximity layout, 1 - range / laser_range."""
    proximity = SimConfig(n_vehicles=4, n_laser=n_laser, obs_laser_dim=8)
    metres = proximity.replace(observation="range")
    state = sim.reset(jax.random.PRNGKey(11), proximity)
    near, far = np.asarray(sim.observe(state, proximity)), np.asarray(sim.observe(state, metres))
    np.testing.assert_allclose(far[..., :2], near[..., :2] * 2 * proximity.arena_half_size,
                               rtol=1e-6)
    np.testing.assert_allclose(far[..., 2:], (1 - near[..., 2:]) * proximity.laser_range,
                               atol=1e-5)
    np.testing.assert_allclose(far, sim.np_observe(jax.tree.map(np.asarray, state), metres),
                               atol=1e-5)
    if n_laser == 0:
        assert (far[..., 2:] == proximity.laser_range).all()
    else:
        assert (far[..., 2:] < proximity.laser_range).any()  # something is seen


def test_the_vectorised_arctan2_is_numpys_to_float32_rounding():
    from mfsjax.sim.arrays import arctan2
    rng = np.random.default_rng(0)
    scale = rng.choice([1e-4, 1.0, 1e4], 20_000)
    y = (rng.normal(size=20_000) * scale).astype(np.float32)
    x = rng.normal(size=20_000).astype(np.float32)
    edges = np.array([0.0, 1.0, -1.0, 0.0, 1.0, -1.0, 1e-30, -3.0], np.float32)
    y, x = np.concatenate([y, edges]), np.concatenate([x, edges[::-1]])
    got = np.asarray(jax.jit(arctan2)(y, x))
    np.testing.assert_allclose(got, np.arctan2(y.astype(np.float64), x.astype(np.float64)),
                               rtol=0, atol=3e-7)
    assert arctan2(np.float64(1.0), np.float64(-1.0), np) == math.atan2(1.0, -1.0)


def test_interleaved_timings_take_their_samples_in_turn(monkeypatch):
    """Each run's median over its own samples, the runs called in turn (warm-ups first); a
    fake clock that only the runs advance makes the medians exact."""
    from mfsjax.sim import timing
    clock, calls = [0.0], []

    def run(name, seconds):
        def call():
            calls.append(name)
            clock[0] += seconds
        return call

    monkeypatch.setattr(timing.time, "perf_counter", lambda: clock[0])
    medians = timing.interleaved_median_seconds([run("a", 0.2), run("b", 0.3)], repeats=3)
    assert medians == pytest.approx([0.2, 0.3])
    assert calls == ["a", "b"] * 4  # warm-ups, then 3 samples each taking turns
    clock[0], calls[:] = 0.0, []
    assert timing.median_seconds(run("c", 0.01), repeats=2) == pytest.approx(0.01)
    assert calls == ["c"] * (2 + 2 * 10)  # warm-up, a first call, then 2 samples of 10 calls
