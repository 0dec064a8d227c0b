"""The SAC agent's state and its update: one gradient step, and K of them fused by lax.scan.

An update's random draws (batch rows, the noise of its two sampled actions) depend only on its
key and the buffer's size, so update_k draws all K updates' before the scan: the same numbers
as K calls of update, without K rounds of small random-number kernels inside the loop.

An update whose losses or gradients are not finite is not applied (the state is kept) and is
flagged in the metrics, so the host can report the update step where it happened.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mfsjax.sac.config import SACConfig
from mfsjax.sac.losses import make_losses
from mfsjax.sac.networks import Networks, make_networks, sample_action
from mfsjax.sac.replay_buffer import ReplayBuffer, buffer_gather, buffer_index

Array = Any


@struct.dataclass
class AgentState:
    actor_params: Any  # actor MLP parameters
    critic_params: Any  # both critics, leading axis 2 on every leaf
    target_critic_params: Any  # Polyak average of critic_params
    log_alpha: Array  # () log of the entropy temperature
    actor_opt: Any  # optax Adam state
    critic_opt: Any
    temperature_opt: Any
    updates: Array  # () int32 updates attempted (a non-finite one is counted, not applied)


class UpdateMetrics(NamedTuple):
    """Per update (a leading K axis after update_k)."""

    critic_loss: Array
    actor_loss: Array
    temperature_loss: Array
    temperature: Array  # alpha used by this update
    entropy: Array  # -mean log pi of the sampled actions
    q: Array  # mean Q of the batch
    finite: Array  # bool: losses and gradients finite, the update was applied
    update: Array  # int32 the update's index (AgentState.updates before it)


class SAC(NamedTuple):
    """The pure functions of one SAC configuration."""

    networks: Networks
    init: Callable  # key -> AgentState
    update: Callable  # state, buffer, key -> state, UpdateMetrics
    update_k: Callable  # state, buffer, key, k (static) -> state, UpdateMetrics with (k, ...)
    act: Callable  # actor_params, obs (..., obs_dim), key -> sampled action (..., action_dim)
    act_mean: Callable  # actor_params, obs -> tanh(mean) (..., action_dim)


def polyak(target, online, tau: float):
    """tau * online + (1 - tau) * target, leaf by leaf (optax.incremental_update)."""
    return optax.incremental_update(online, target, tau)


def _all_finite(tree) -> Array:
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))


def make_sac(cfg: SACConfig, obs_dim: int, action_dim: int = 2) -> SAC:
    networks = make_networks(cfg, obs_dim, action_dim)
    losses = make_losses(networks, cfg)
    actor_opt = optax.adam(cfg.actor_lr)
    critic_opt = optax.adam(cfg.critic_lr)
    temperature_opt = optax.adam(cfg.temperature_lr)

    def init(key) -> AgentState:
        k_actor, k_critic = jax.random.split(key)
        actor_params = networks.actor_init(k_actor)
        critic_params = networks.critic_init(k_critic)
        log_alpha = jnp.log(jnp.float32(cfg.init_temperature))
        return AgentState(
            actor_params=actor_params, critic_params=critic_params,
            target_critic_params=jax.tree.map(jnp.copy, critic_params), log_alpha=log_alpha,
            actor_opt=actor_opt.init(actor_params), critic_opt=critic_opt.init(critic_params),
            temperature_opt=temperature_opt.init(log_alpha), updates=jnp.int32(0))

    def draw(buffer: ReplayBuffer, key):
        """An update's random inputs: batch rows (B,), critic and actor noise (B, action_dim)."""
        k_batch, k_critic, k_actor = jax.random.split(key, 3)
        noise = lambda k: jax.random.normal(k, (cfg.batch_size, action_dim), jnp.float32)
        return buffer_index(buffer, k_batch, cfg.batch_size), noise(k_critic), noise(k_actor)

    def step(state: AgentState, buffer: ReplayBuffer, draws):
        """One step on the batch of draws; all three losses read the state before the step."""
        index, critic_noise, actor_noise = draws
        batch = buffer_gather(buffer, index)
        alpha = jnp.exp(state.log_alpha)
        (critic_loss, q), critic_grad = jax.value_and_grad(losses.critic, has_aux=True)(
            state.critic_params, state.target_critic_params, state.actor_params, alpha, batch,
            critic_noise)
        (actor_loss, log_prob), actor_grad = jax.value_and_grad(losses.actor, has_aux=True)(
            state.actor_params, state.critic_params, alpha, batch.obs, actor_noise)
        temperature_loss, temperature_grad = jax.value_and_grad(losses.temperature)(
            state.log_alpha, log_prob)

        critic_step, critic_opt_state = critic_opt.update(critic_grad, state.critic_opt)
        actor_step, actor_opt_state = actor_opt.update(actor_grad, state.actor_opt)
        temperature_step, temperature_opt_state = temperature_opt.update(
            temperature_grad, state.temperature_opt)
        critic_params = optax.apply_updates(state.critic_params, critic_step)
        stepped = AgentState(
            actor_params=optax.apply_updates(state.actor_params, actor_step),
            critic_params=critic_params,
            target_critic_params=polyak(state.target_critic_params, critic_params, cfg.tau),
            log_alpha=optax.apply_updates(state.log_alpha, temperature_step),
            actor_opt=actor_opt_state, critic_opt=critic_opt_state,
            temperature_opt=temperature_opt_state, updates=state.updates + 1)
        finite = _all_finite((critic_loss, actor_loss, temperature_loss, critic_grad, actor_grad,
                              temperature_grad))
        new_state = jax.tree.map(lambda new, old: jnp.where(finite, new, old), stepped, state)
        new_state = new_state.replace(updates=state.updates + 1)
        metrics = UpdateMetrics(
            critic_loss=critic_loss, actor_loss=actor_loss, temperature_loss=temperature_loss,
            temperature=alpha, entropy=-jnp.mean(log_prob), q=q, finite=finite,
            update=state.updates)
        return new_state, metrics

    def update(state: AgentState, buffer: ReplayBuffer, key):
        """One step on a fresh batch; all three losses read the state before the step."""
        return step(state, buffer, draw(buffer, key))

    def update_k(state: AgentState, buffer: ReplayBuffer, key, k: int):
        """k updates in one compiled loop; metrics gain a leading (k,) axis. The same numbers
        as update with each of jax.random.split(key, k) in turn."""
        draws = jax.vmap(draw, in_axes=(None, 0))(buffer, jax.random.split(key, k))
        return jax.lax.scan(lambda s, d: step(s, buffer, d), state, draws)

    def act(actor_params, obs, key):
        mean, log_std = networks.actor_apply(actor_params, obs)
        return sample_action(key, mean, log_std)[0]

    def act_mean(actor_params, obs):
        return jnp.tanh(networks.actor_apply(actor_params, obs)[0])

    return SAC(networks=networks, init=init, update=update, update_k=update_k, act=act,
               act_mean=act_mean)
