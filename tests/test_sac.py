"""SAC: networks, the squashed Gaussian, losses, Polyak targets, temperature, replay buffer."""

import math
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mfsjax.sac import (
    SACConfig,
    Transition,
    buffer_add,
    buffer_init,
    buffer_sample,
    make_sac,
    polyak,
    sample_action,
    squashed_log_prob,
)
from mfsjax.sim import SimConfig
from mfsjax.train import RunSpec, TrainConfig, raise_if_nonfinite_updates

OBS = 6
CFG = SACConfig(hidden=(16, 16), batch_size=8, buffer_size=64)
SAC = make_sac(CFG, OBS)
update = jax.jit(SAC.update)
add = jax.jit(buffer_add)
update_k = jax.jit(chex.assert_max_traces(SAC.update_k, n=1), static_argnames="k")  # one shape


def random_rows(key, m, obs_dim=OBS, reward=None):
    k_obs, k_action, k_reward, k_next = jax.random.split(key, 4)
    return Transition(
        obs=jax.random.normal(k_obs, (m, obs_dim)),
        action=jax.random.uniform(k_action, (m, 2), minval=-1, maxval=1),
        reward=jax.random.normal(k_reward, (m,)) if reward is None else jnp.full((m,), reward),
        next_obs=jax.random.normal(k_next, (m, obs_dim)),
        terminated=jnp.zeros((m,), bool))


@pytest.fixture(scope="module")
def filled():
    agent = jax.jit(SAC.init)(jax.random.PRNGKey(0))
    buffer = add(buffer_init(CFG.buffer_size, OBS, 2), random_rows(jax.random.PRNGKey(1), 40))
    return agent, buffer


def test_shapes(filled):
    agent, _ = filled
    obs = jnp.ones((3, 5, OBS))  # leading axes: environments, vehicles
    mean, log_std = SAC.networks.actor_apply(agent.actor_params, obs)
    assert mean.shape == log_std.shape == (3, 5, 2)
    q = SAC.networks.critic_apply(agent.critic_params, obs, jnp.zeros((3, 5, 2)))
    assert q.shape == (2, 3, 5)
    action = SAC.act(agent.actor_params, obs, jax.random.PRNGKey(2))
    assert action.shape == (3, 5, 2) and bool(jnp.all(jnp.abs(action) <= 1))
    assert SAC.act_mean(agent.actor_params, obs).shape == (3, 5, 2)
    # the twins are two different networks
    assert not np.allclose(q[0], q[1])


def test_paper_preset_defaults():
    cfg = SACConfig()
    assert (cfg.hidden, cfg.layer_norm, cfg.gamma, cfg.tau, cfg.init_temperature) == \
        ((128, 128), True, 0.99, 0.005, 0.2)
    assert (cfg.target_entropy, cfg.batch_size, cfg.buffer_size, cfg.actor_lr,
            cfg.critic_lr, cfg.warmup_steps) == (-2.0, 256, 100_000, 3e-3, 3e-3, 100)
    assert hash(SACConfig(hidden=[64, 64])) == hash(SACConfig(hidden=(64, 64)))


def test_squashed_log_prob_matches_numpy_formula():
    rng = np.random.default_rng(0)
    mean, log_std = rng.normal(size=(50, 2)), rng.uniform(-2, 1, size=(50, 2))
    action = rng.uniform(-0.999, 0.999, size=(50, 2))
    u = np.arctanh(action)
    sigma = np.exp(log_std)
    expected = np.sum(-0.5 * ((u - mean) / sigma) ** 2 - np.log(sigma * np.sqrt(2 * np.pi))
                      - np.log(1 - action ** 2), axis=-1)
    got = squashed_log_prob(jnp.asarray(u, jnp.float32), jnp.asarray(mean, jnp.float32),
                            jnp.asarray(log_std, jnp.float32))
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)


def test_squashed_density_integrates_to_one():
    a = np.linspace(-1 + 1e-6, 1 - 1e-6, 200_001)
    u = jnp.asarray(np.arctanh(a)[:, None], jnp.float32)
    density = np.exp(np.asarray(squashed_log_prob(u, jnp.array([[0.7]]), jnp.array([[-0.3]]))))
    assert abs(np.trapezoid(density, a) - 1.0) < 1e-3


def test_samples_follow_their_log_prob():
    """Monte-Carlo: E[-log pi] over samples is the entropy, which a fine histogram also gives."""
    mean, log_std = jnp.full((200_000, 1), 0.3), jnp.full((200_000, 1), -0.5)
    action, log_prob = sample_action(jax.random.PRNGKey(3), mean, log_std)
    counts, edges = np.histogram(np.asarray(action[:, 0]), bins=50, range=(-1, 1), density=True)
    centres = (edges[1:] + edges[:-1]) / 2
    model = np.exp(np.asarray(squashed_log_prob(
        jnp.asarray(np.arctanh(centres)[:, None], jnp.float32), mean[:50], log_std[:50])))
    np.testing.assert_allclose(counts, model, atol=0.03 * model.max())
    fine = np.linspace(-1 + 1e-6, 1 - 1e-6, 100_001)
    density = np.exp(np.asarray(squashed_log_prob(
        jnp.asarray(np.arctanh(fine)[:, None], jnp.float32), jnp.array([[0.3]]),
        jnp.array([[-0.5]]))))
    entropy = -np.trapezoid(density * np.log(density), fine)
    assert abs(-float(jnp.mean(log_prob)) - entropy) < 0.01


def test_polyak_formula_and_the_update_applies_it(filled):
    target = {"w": jnp.array([1.0, 2.0]), "b": jnp.array(3.0)}
    online = {"w": jnp.array([5.0, -2.0]), "b": jnp.array(0.0)}
    mixed = polyak(target, online, 0.25)
    np.testing.assert_allclose(mixed["w"], [2.0, 1.0])
    np.testing.assert_allclose(mixed["b"], 2.25)
    agent, buffer = filled
    new, _ = update(agent, buffer, jax.random.PRNGKey(4))
    jax.tree.map(lambda t_new, t_old, c_new: np.testing.assert_allclose(
        t_new, CFG.tau * c_new + (1 - CFG.tau) * t_old, rtol=1e-6, atol=1e-7),
        new.target_critic_params, agent.target_critic_params, new.critic_params)


def with_log_std(agent, value):
    """The actor with log std fixed at `value` (zero kernel, constant bias of its head)."""
    params = jax.tree.map(lambda x: x, agent.actor_params)
    head = dict(params["Dense_1"])
    head["kernel"] = jnp.zeros_like(head["kernel"])
    head["bias"] = jnp.full_like(head["bias"], value)
    return agent.replace(actor_params={**params, "Dense_1": head})


@pytest.mark.parametrize("log_std, direction", [(1.0, -1), (-4.0, +1)])
def test_temperature_moves_toward_the_target_entropy(filled, log_std, direction):
    """Entropy above the target (-2) lowers alpha; below it raises alpha."""
    agent, buffer = filled
    agent = with_log_std(agent, log_std)
    new, metrics = update(agent, buffer, jax.random.PRNGKey(5))
    assert (float(metrics.entropy) - CFG.target_entropy) * direction < 0
    assert (float(new.log_alpha) - float(agent.log_alpha)) * direction > 0


@pytest.mark.slow  # a learning test: 800 updates
def test_critic_learns_a_known_q():
    """A probe: constant reward 1 and no terminals give Q = 1 / (1 - gamma) at the fixed point
    (the entropy bonus vanishes with a tiny temperature)."""
    cfg = SACConfig(hidden=(16, 16), batch_size=64, buffer_size=256, gamma=0.5, tau=0.05,
                    init_temperature=1e-6, temperature_lr=1e-12, critic_lr=3e-3)
    sac = make_sac(cfg, OBS)
    buffer = add(buffer_init(256, OBS, 2), random_rows(jax.random.PRNGKey(6), 256, reward=1.0))
    agent, metrics = jax.jit(sac.update_k, static_argnames="k")(
        jax.jit(sac.init)(jax.random.PRNGKey(7)), buffer, jax.random.PRNGKey(8), k=800)
    assert abs(float(metrics.q[-1]) - 1 / (1 - cfg.gamma)) < 0.1


def test_update_k_equals_k_updates_and_traces_once(filled):
    agent, buffer = filled
    key = jax.random.PRNGKey(9)
    fused, metrics = update_k(agent, buffer, key, k=2)
    assert metrics.critic_loss.shape == (2,) and metrics.update.tolist() == [0, 1]
    stepped = agent
    for step_key in jax.random.split(key, 2):
        stepped, _ = update(stepped, buffer, step_key)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=2e-5, atol=2e-6),
                 fused, stepped)
    update_k(fused, buffer, jax.random.PRNGKey(10), k=2)  # a second call must not retrace


def test_nonfinite_loss_is_not_applied_and_reported_with_its_step(filled):
    agent, _ = filled
    poisoned = add(buffer_init(CFG.buffer_size, OBS, 2),
                          random_rows(jax.random.PRNGKey(11), 40, reward=float("nan")))
    agent = agent.replace(updates=jnp.int32(41))
    new, metrics = update_k(agent, poisoned, jax.random.PRNGKey(12), k=2)
    assert not metrics.finite.any()
    jax.tree.map(np.testing.assert_array_equal, new.actor_params, agent.actor_params)
    jax.tree.map(np.testing.assert_array_equal, new.critic_params, agent.critic_params)
    batched = jax.tree.map(lambda x: x[None], metrics)  # (seeds=1, K)
    with pytest.raises(FloatingPointError, match="update step 41 \\(cycle 7, seed index 0\\)"):
        raise_if_nonfinite_updates(batched, cycle=7)


def ring_reference(capacity, batches):
    """NumPy ring buffer: the ids stored at each slot, the position and the size."""
    slots, position, size = np.full(capacity, -1), 0, 0
    for ids in batches:
        for i in ids:
            slots[position] = i
            position = (position + 1) % capacity
            size = min(size + 1, capacity)
    return slots, position, size


def id_rows(ids):
    ids = jnp.asarray(ids, jnp.float32)
    return Transition(obs=jnp.stack([ids, -ids], axis=1), action=jnp.stack([ids, ids], axis=1),
                      reward=ids, next_obs=jnp.stack([ids + 0.5, ids], axis=1),
                      terminated=ids > 1e9)



@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(1, 7), min_size=1, max_size=8))
def test_buffer_wraps_around_like_a_ring(sizes):
    capacity = 7
    buffer, batches, next_id = buffer_init(capacity, 2, 2), [], 0
    for m in sizes:
        ids = list(range(next_id, next_id + m))
        next_id += m
        batches.append(ids)
        buffer = add(buffer, id_rows(ids))
    slots, position, size = ring_reference(capacity, batches)
    assert int(buffer.position) == position and int(buffer.size) == size
    filled = slots >= 0
    np.testing.assert_array_equal(np.asarray(buffer.data.reward)[filled], slots[filled])
    np.testing.assert_array_equal(np.asarray(buffer.data.next_obs)[filled, 0], slots[filled] + 0.5)


def test_buffer_valid_mask_keeps_order_and_old_rows():
    buffer = add(buffer_init(5, 2, 2), id_rows([0, 1, 2, 3]))
    buffer = add(buffer, id_rows([10, 11, 12, 13]), jnp.array([False, True, False, True]))
    np.testing.assert_array_equal(buffer.data.reward, [13, 1, 2, 3, 11])
    assert int(buffer.position) == 1 and int(buffer.size) == 5


def test_buffer_rejects_a_batch_larger_than_capacity():
    with pytest.raises(ValueError, match="capacity 3"):
        buffer_add(buffer_init(3, 2, 2), id_rows([0, 1, 2, 3]))
    with pytest.raises(ValueError, match="capacity=0"):
        buffer_init(0, 2, 2)


def test_buffer_samples_only_filled_rows_uniformly():
    buffer = add(buffer_init(50, 2, 2), id_rows(list(range(20))))
    batch = jax.jit(buffer_sample, static_argnums=2)(buffer, jax.random.PRNGKey(13), 20_000)
    ids = np.asarray(batch.reward).astype(int)
    assert ids.min() == 0 and ids.max() == 19
    counts = np.bincount(ids, minlength=20)
    assert counts.min() > 800 and counts.max() < 1200  # 1000 expected each
    np.testing.assert_array_equal(np.asarray(batch.obs)[:, 0], ids)  # fields stay aligned


@pytest.mark.parametrize("changes, message", [
    ({"gamma": 1.0}, "SACConfig.gamma=1.0 is invalid: allowed in [0, 1)"),
    ({"hidden": []}, "SACConfig.hidden=[] is invalid"),
    ({"hidden": [64, 0]}, "SACConfig.hidden"),
    ({"batch_size": 0}, "SACConfig.batch_size=0 is invalid: allowed an int >= 1"),
    ({"tau": 0.0}, "SACConfig.tau=0.0"),
    ({"actor_lr": -1.0}, "SACConfig.actor_lr=-1.0"),
    ({"init_temperature": math.inf}, "SACConfig.init_temperature=inf"),
    ({"log_std_max": -30.0}, "SACConfig.log_std_max=-30.0 is invalid: allowed a finite number > "
                             "log_std_min"),
])
def test_sac_config_validation(changes, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        SACConfig(**changes)


@pytest.mark.parametrize("changes, message", [
    ({"method": "ppo"}, "TrainConfig.method='ppo' is invalid: allowed one of ('sac', 'mfs', "
                        "'expert')"),
    ({"cycles": 25}, "TrainConfig.cycles=25 is invalid: allowed a multiple of eval_every (10)"),
    ({"num_envs": 0}, "TrainConfig.num_envs=0 is invalid: allowed an int >= 1"),
    ({"seeds": 1.5}, "TrainConfig.seeds=1.5 is invalid: allowed an int"),
    ({"checkpoint_every": -1}, "TrainConfig.checkpoint_every=-1"),
])
def test_train_config_validation(changes, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        TrainConfig(**changes)


def test_buffer_must_hold_one_cycle():
    with pytest.raises(ValueError, match="SACConfig.buffer_size=1000 is invalid: allowed >= "
                                         "the rows one cycle stores"):
        RunSpec(TrainConfig(num_envs=4), SimConfig(), SACConfig(buffer_size=1000))
