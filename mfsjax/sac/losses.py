"""SAC losses as pure functions of parameters and a batch (Haarnoja et al. 2018, v2).

The critic target bootstraps unless the transition is a true terminal: a time-limit truncation
keeps its next observation and is bootstrapped through (the buffer stores the observation
before any reset). The actions are reparameterised by standard normal noise drawn by the
caller (the update draws it for all its steps at once).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp

from mfsjax.sac.config import SACConfig
from mfsjax.sac.networks import Networks, squash
from mfsjax.sac.replay_buffer import Transition


class Losses(NamedTuple):
    # noise: (B, action_dim) standard normal, the reparameterisation of the sampled actions
    critic: Callable  # critic_params, target_params, actor_params, alpha, batch, noise -> loss, aux
    actor: Callable  # actor_params, critic_params, alpha, obs, noise -> loss, log_prob (B,)
    temperature: Callable  # log_alpha, log_prob (B,) -> loss


def make_losses(networks: Networks, cfg: SACConfig) -> Losses:
    def critic_loss(critic_params, target_params, actor_params, alpha, batch: Transition, noise):
        next_mean, next_log_std = networks.actor_apply(actor_params, batch.next_obs)
        next_action, next_log_prob = squash(noise, next_mean, next_log_std)
        next_q = jnp.min(networks.critic_apply(target_params, batch.next_obs, next_action), axis=0)
        bootstrap = 1.0 - batch.terminated.astype(next_q.dtype)
        target = jax.lax.stop_gradient(
            batch.reward + cfg.gamma * bootstrap * (next_q - alpha * next_log_prob))
        q = networks.critic_apply(critic_params, batch.obs, batch.action)  # (2, B)
        return jnp.mean(jnp.sum((q - target) ** 2, axis=0)) * 0.5, jnp.mean(q)

    def actor_loss(actor_params, critic_params, alpha, obs, noise):
        mean, log_std = networks.actor_apply(actor_params, obs)
        action, log_prob = squash(noise, mean, log_std)
        q = jnp.min(networks.critic_apply(critic_params, obs, action), axis=0)
        return jnp.mean(alpha * log_prob - q), log_prob

    def temperature_loss(log_alpha, log_prob):
        entropy_gap = jax.lax.stop_gradient(-log_prob - cfg.target_entropy)
        return jnp.mean(jnp.exp(log_alpha) * entropy_gap)

    return Losses(critic=critic_loss, actor=actor_loss, temperature=temperature_loss)
