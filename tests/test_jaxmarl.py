"""The JaxMARL adapter (mfsjax.interop.jaxmarl): the same rollouts as our API across the
time-limit reset, JaxMARL's LogWrapper counting our returns, the spaces, jit and vmap."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("jaxmarl")

from jaxmarl.wrappers.baselines import LogWrapper  # noqa: E402

from mfsjax.env import NavigationEnv  # noqa: E402
from mfsjax.interop.jaxmarl import JaxMARLNavigation  # noqa: E402
from mfsjax.sim import SimConfig, observe  # noqa: E402

CFG = SimConfig(n_vehicles=3, n_laser=8, max_steps=10)
STEPS = 15  # past the time limit at step 10


@pytest.fixture(scope="module")
def env():
    return JaxMARLNavigation(CFG)


@pytest.fixture(scope="module")
def ours():
    return ours_rollout()


def actions_at(t):
    """(n, 2) fixed pseudo-random actions of step t, shared by both rollouts."""
    return jax.random.uniform(jax.random.key(100 + t), (CFG.n_vehicles, 2), minval=-1, maxval=1)


def as_dict(env, rows):
    return {a: rows[i] for i, a in enumerate(env.agents)}


def stack(env, tree):
    return np.stack([np.asarray(tree[a]) for a in env.agents])


def ours_rollout():
    """Our API with the keys the base class's step uses: split(key) -> (step, reset)."""
    ours = NavigationEnv(CFG)
    step, reset = jax.jit(ours.step), jax.jit(ours.reset)
    obs, state = reset(jax.random.key(0))
    rows = [(np.asarray(obs), None, None, int(state.t))]
    for t in range(STEPS):
        k_step, k_reset = jax.random.split(jax.random.key(1000 + t))
        obs, state, reward, _, truncated, _ = step(k_step, state, actions_at(t))
        done = bool(truncated)
        if done:
            obs, state = reset(k_reset)
        rows.append((np.asarray(obs), np.asarray(reward), done, int(state.t)))
    return rows


def adapter_rollout(env):
    obs, state = env.reset(jax.random.key(0))
    rows = [(stack(env, obs), None, None, int(state.t))]
    for t in range(STEPS):
        obs, state, reward, dones, _ = env.step(jax.random.key(1000 + t), state,
                                                as_dict(env, actions_at(t)))
        rows.append((stack(env, obs), stack(env, reward), bool(dones["__all__"]), int(state.t)))
    return rows


def test_rollout_equals_our_api_across_the_time_limit_reset(env, ours):
    theirs = adapter_rollout(env)
    assert [r[2] for r in theirs[1:]] == [t + 1 == CFG.max_steps for t in range(STEPS)]
    assert [r[3] for r in theirs] == [0, *range(1, 10), 0, *range(1, 6)]  # fresh episode, t = 0
    for t, (a, b) in enumerate(zip(ours, theirs)):
        np.testing.assert_array_equal(a[0], b[0], err_msg=f"obs at step {t}")
        if t:
            np.testing.assert_array_equal(a[1], b[1], err_msg=f"reward at step {t}")
            assert a[2:] == b[2:]


def test_dones_and_info(env):
    _, state = env.reset(jax.random.key(0))
    state = state.replace(t=jnp.asarray(CFG.max_steps - 1, jnp.int32))
    _, _, reward, dones, info = env.step(jax.random.key(1), state, as_dict(env, actions_at(0)))
    assert set(dones) == {*env.agents, "__all__"} and all(bool(d) for d in dones.values())
    assert set(reward) == set(env.agents) and reward["vehicle_0"].shape == ()
    assert {k: v.shape for k, v in info.items()} == {
        k: (CFG.n_vehicles,) for k in ("crashed", "arrived", "shaping", "terminated", "truncated")}
    assert bool(info["truncated"].all()) and not bool(info["terminated"].any())


def test_full_info_keeps_the_observation_before_the_auto_reset():
    env = JaxMARLNavigation(CFG, full_info=True)
    ours = NavigationEnv(CFG)
    _, state = env.reset(jax.random.key(0))
    state = state.replace(t=jnp.asarray(CFG.max_steps - 1, jnp.int32))
    key = jax.random.key(1)
    obs, _, _, _, info = env.step(key, state, as_dict(env, actions_at(0)))
    last, *_ = jax.jit(ours.step)(jax.random.split(key)[0], state, actions_at(0))
    np.testing.assert_array_equal(info["next_obs"], last)
    np.testing.assert_array_equal(stack(env, obs), jax.jit(ours.reset)(jax.random.split(key)[1])[0])
    assert info["pose"].shape == (CFG.n_vehicles, 3)


def test_log_wrapper_counts_our_episode_returns(env, ours):
    logged = LogWrapper(env)
    _, state = logged.reset(jax.random.key(0))
    for t in range(STEPS):
        _, state, _, _, info = logged.step(jax.random.key(1000 + t), state,
                                           as_dict(env, actions_at(t)))
        if t + 1 == CFG.max_steps:
            episode = info
    rewards = np.stack([row[1] for row in ours[1:]])  # (STEPS, n) from our API
    np.testing.assert_allclose(episode["returned_episode_returns"],
                               rewards[:CFG.max_steps].sum(0), rtol=1e-5)
    np.testing.assert_array_equal(episode["returned_episode_lengths"], CFG.max_steps)
    assert bool(episode["returned_episode"].all())
    # after the time limit the running return restarts with the fresh episode
    np.testing.assert_allclose(state.episode_returns, rewards[CFG.max_steps:].sum(0), rtol=1e-5)
    np.testing.assert_array_equal(state.episode_lengths, STEPS - CFG.max_steps)


def test_spaces_shapes_bounds_and_samples(env):
    obs_dim = 2 + CFG.obs_laser_dim
    for agent in env.agents:
        act, ob = env.action_space(agent), env.observation_space(agent)
        assert act.shape == (2,) and act.low == -1.0 and act.high == 1.0
        assert ob.shape == (obs_dim,)
        np.testing.assert_array_equal(ob.low[:2], -np.inf)
        np.testing.assert_allclose(ob.low[2:], 0.0, atol=1e-6)  # less a rounding margin
        np.testing.assert_array_equal(ob.high, [np.inf, np.inf] + [1.0] * CFG.obs_laser_dim)
    keys = jax.random.split(jax.random.key(3), CFG.n_vehicles)
    sampled = {a: env.action_space(a).sample(k) for a, k in zip(env.agents, keys)}
    assert all(bool(env.action_space(a).contains(x)) for a, x in sampled.items())
    obs, state = env.reset(jax.random.key(0))
    for t in range(3):
        obs, state, *_ = env.step(jax.random.key(t), state, sampled)
        assert all(bool(env.observation_space(a).contains(o)) for a, o in obs.items())


def test_walls_bound_the_target_inputs():
    cfg = CFG.replace(walls=True, observation="range")
    env = JaxMARLNavigation(cfg)
    space = env.observation_space("vehicle_0")
    reach = np.float32(2 * np.sqrt(2) * cfg.arena_half_size)
    np.testing.assert_array_equal(space.low[:2], -reach)
    assert (space.low[2:] < 0).all() and (space.low[2:] > -1e-5).all()
    np.testing.assert_array_equal(space.high[:2], reach)
    np.testing.assert_array_equal(space.high[2:], cfg.laser_range)

    def rollout(key):
        obs, state = env.reset(key)
        step = lambda s, k: (lambda out: (out[1], out[0]))(env.step(
            k, s, {a: jnp.array([1.0, 0.3]) for a in env.agents}))
        _, seen = jax.lax.scan(step, state, jax.random.split(key, 25))
        return seen

    seen = jax.jit(jax.vmap(rollout))(jax.random.split(jax.random.key(4), 4))
    assert all(bool(jax.vmap(jax.vmap(space.contains))(o).all()) for o in seen.values())


def test_jit_and_vmap_over_keys(env):
    keys = jax.random.split(jax.random.key(5), 4)
    obs, start = jax.jit(jax.vmap(env.reset))(keys)
    assert obs["vehicle_2"].shape == (4, 2 + CFG.obs_laser_dim) and start.t.shape == (4,)
    action = jnp.array([0.5, -0.5])
    obs, state, reward, dones, info = jax.jit(jax.vmap(env.step))(
        keys, start, {a: jnp.tile(action, (4, 1)) for a in env.agents})
    assert reward["vehicle_0"].shape == (4,) and dones["__all__"].shape == (4,)
    assert info["crashed"].shape == (4, CFG.n_vehicles) and state.t.tolist() == [1] * 4
    one = env.step(keys[1], jax.tree.map(lambda x: x[1], start),
                   {a: action for a in env.agents})
    np.testing.assert_allclose(stack(env, obs)[:, 1], stack(env, one[0]), atol=1e-6)


def test_importing_mfsjax_does_not_import_jaxmarl():
    code = ("import sys, mfsjax, mfsjax.env, mfsjax.interop; "
            "assert 'jaxmarl' not in sys.modules, 'jaxmarl imported'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_the_adapter_takes_a_scene_and_its_walls():
    cfg = SimConfig(n_vehicles=2, n_laser=8, max_steps=5, scene="bottleneck")
    env = JaxMARLNavigation(cfg)
    obs, state = jax.jit(env.reset)(jax.random.key(0))
    assert state.sim.obstacles is not None and bool(state.sim.obstacles.segment_mask.any())
    step = jax.jit(env.step)
    for t in range(7):  # across the time-limit reset, which draws a new scene of the same map
        actions = as_dict(env, actions_at(t)[:2])
        obs, state, reward, done, info = step(jax.random.key(t), state, actions)
        assert state.sim.obstacles.segments.shape == (6, 4)
    np.testing.assert_allclose(obs[env.agents[0]], observe(state.sim, cfg)[0], atol=1e-6)
