"""The RL environment: continuing task, respawns, time limit, gymnax-style signatures."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mfsjax import sim
from mfsjax.env import NavigationEnv, respawn_many

ENV = NavigationEnv(sim.SimConfig(n_vehicles=2, max_steps=5))
step = jax.jit(ENV.step)
reset = jax.jit(ENV.reset)


def at(pose, target):
    cfg = ENV.cfg
    return reset(jax.random.PRNGKey(0))[1].replace(sim=sim.make_state(pose, target, cfg))


def test_reset_shapes_and_determinism():
    obs, state = reset(jax.random.PRNGKey(1))
    assert obs.shape == (2, ENV.obs_dim) == (2, 130) and int(state.t) == 0
    np.testing.assert_array_equal(obs, reset(jax.random.PRNGKey(1))[0])


def test_arrived_vehicle_gets_a_new_target_and_carries_on():
    state = at([[0, 0, 0], [-1.5, -1.5, 0]], [[0.3, 0], [1.5, 1.5]])
    obs, state, reward, terminated, truncated, info = step(
        jax.random.PRNGKey(2), state, jnp.array([[1.0, 0], [0, 0]]))
    assert info["arrived"].tolist() == [True, False]
    assert reward[0] > ENV.cfg.r_reach - 1 and state.sim.active.all()
    new_target = np.asarray(state.sim.target[0])
    assert np.linalg.norm(new_target - np.array([0.3, 0])) > 1e-3
    assert np.linalg.norm(new_target - np.asarray(state.sim.pose[0, :2])) >= \
        ENV.cfg.min_target_distance
    np.testing.assert_allclose(state.sim.target[1], [1.5, 1.5])  # others keep theirs
    assert not terminated.any() and not truncated


def test_crashed_vehicles_respawn_at_free_spots():
    state = at([[-0.25, 0, 0], [0.25, 0, math.pi]], [[1.5, 0], [-1.5, 0]])
    _, state, reward, terminated, _, info = step(jax.random.PRNGKey(3), state,
                                                 jnp.array([[1.0, 0], [1.0, 0]]))
    assert info["crashed"].all() and (reward < 0).all() and not terminated.any()
    crash_gap = np.linalg.norm(np.asarray(info["pose"][0, :2] - info["pose"][1, :2]))
    assert crash_gap < 2 * ENV.cfg.vehicle_radius  # where they crashed, before the respawn
    pos = np.asarray(state.sim.pose[:, :2])
    assert np.linalg.norm(pos[0] - pos[1]) >= sim.scenes.spawn_gap(ENV.cfg)
    assert np.abs(pos).max() <= ENV.cfg.arena_half_size
    np.testing.assert_allclose(state.sim.target, [[1.5, 0], [-1.5, 0]])
    assert state.sim.active.all()


def respawn_one_by_one(key, state, crashed, arrived, cfg):
    """One environment's respawn, point after point with place_points."""
    k_target, k_position, k_heading = jax.random.split(key, 3)
    gap, near = sim.scenes.spawn_gap(cfg), cfg.min_target_distance
    position = state.pose[:, :2]
    target = sim.place_points(k_target, state.target, ~arrived, gap, cfg, anchor=position,
                              anchor_dist=near)
    position = sim.place_points(k_position, position, ~crashed, gap, cfg, anchor=target,
                                anchor_dist=near)
    heading = jnp.where(crashed, sim.scenes.random_heading(k_heading, cfg.n_vehicles),
                        state.pose[:, 2])
    return jnp.concatenate([position, heading[:, None]], axis=-1), target


def test_respawns_of_many_environments_are_each_environments_own():
    cfg = sim.SimConfig(n_vehicles=5)
    num = 40
    state = jax.vmap(lambda key: sim.reset(key, cfg))(jax.random.split(jax.random.PRNGKey(7), num))
    crashed, arrived = jax.random.uniform(jax.random.PRNGKey(8), (2, num, 5)) < 0.3
    keys = jax.random.split(jax.random.PRNGKey(9), num)
    pose, target = jax.vmap(lambda *args: respawn_one_by_one(*args, cfg))(
        keys, state, crashed, arrived)
    many = jax.jit(lambda *args: respawn_many(*args, cfg))(keys, state, crashed, arrived)
    np.testing.assert_array_equal(many.pose, pose)
    np.testing.assert_array_equal(many.target, target)
    assert many.active.all() and (crashed.any(-1) & arrived.any(-1)).any()


def test_time_limit_truncates_without_terminating():
    obs, state = reset(jax.random.PRNGKey(4))
    flags = []
    for t in range(ENV.cfg.max_steps):
        obs, state, _, terminated, truncated, _ = step(
            jax.random.PRNGKey(t), state, sim.naive_policy(state.sim, ENV.cfg))
        flags.append(bool(truncated))
        assert not terminated.any()
    assert flags == [False] * (ENV.cfg.max_steps - 1) + [True]
    assert int(state.t) == ENV.cfg.max_steps


def test_vmapped_rollout_is_finite():
    keys = jax.random.split(jax.random.PRNGKey(5), 4)
    obs, state = jax.jit(jax.vmap(ENV.reset))(keys)

    def body(carry, key):
        obs, state = carry
        action = jax.random.uniform(key, (4, 2, 2), minval=-1, maxval=1)
        obs, state, reward, *_ = jax.vmap(ENV.step)(jax.random.split(key, 4), state, action)
        return (obs, state), reward

    (obs, state), rewards = jax.jit(lambda c, k: jax.lax.scan(body, c, k))(
        (obs, state), jax.random.split(jax.random.PRNGKey(6), 20))
    assert np.isfinite(obs).all() and np.isfinite(rewards).all() and rewards.shape == (20, 4, 2)


def test_params_must_be_a_sim_config():
    with pytest.raises(ValueError, match="params=.*allowed a SimConfig"):
        ENV.reset(jax.random.PRNGKey(0), params={"n_vehicles": 2})
