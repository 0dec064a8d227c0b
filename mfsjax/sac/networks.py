"""The actor and the twin critics (flax Linen), shared by all vehicles, as init/apply pairs.

The actor maps one vehicle's observation to a Gaussian over pre-tanh actions; the critic is two
MLPs over (observation, action) with separate parameters, evaluated together by nn.vmap.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from mfsjax.sac.config import SACConfig

N_CRITICS = 2


class MLP(nn.Module):
    """Dense -> (LayerNorm) -> ReLU per hidden width."""

    hidden: tuple[int, ...]
    layer_norm: bool

    @nn.compact
    def __call__(self, x):
        for width in self.hidden:
            x = nn.Dense(width)(x)
            if self.layer_norm:
                x = nn.LayerNorm()(x)
            x = nn.relu(x)
        return x


class Actor(nn.Module):
    """(..., obs_dim) -> mean, log_std (..., action_dim) of the pre-tanh Gaussian."""

    hidden: tuple[int, ...]
    layer_norm: bool
    action_dim: int
    log_std_min: float
    log_std_max: float

    @nn.compact
    def __call__(self, obs):
        x = MLP(self.hidden, self.layer_norm)(obs)
        mean = nn.Dense(self.action_dim)(x)
        log_std = jnp.clip(nn.Dense(self.action_dim)(x), self.log_std_min, self.log_std_max)
        return mean, log_std


class Critic(nn.Module):
    """(..., obs_dim), (..., action_dim) -> Q (...,).

    The first layer is Dense(concat(obs, action)) written as two Denses, initialised with the
    concatenation's fan-in: the same function and initial distribution, but the actor loss's
    backward pass then skips the gradient with respect to the observation (13% fewer FLOPs).
    """

    hidden: tuple[int, ...]
    layer_norm: bool

    @nn.compact
    def __call__(self, obs, action):
        fan_in = obs.shape[-1] + action.shape[-1]
        init = lambda part: nn.initializers.variance_scaling(part / fan_in, "fan_in",
                                                             "truncated_normal")
        x = nn.Dense(self.hidden[0], kernel_init=init(obs.shape[-1]))(obs) + nn.Dense(
            self.hidden[0], use_bias=False, kernel_init=init(action.shape[-1]))(action)
        if self.layer_norm:
            x = nn.LayerNorm()(x)
        x = MLP(self.hidden[1:], self.layer_norm)(nn.relu(x))
        return nn.Dense(1)(x)[..., 0]


class TwinCritic(nn.Module):
    """Two independent critics: -> Q (N_CRITICS, ...).

    The inputs are broadcast to a leading twin axis rather than shared, so every layer is a
    batched matmul with the twin axis first (shared inputs make XLA transpose a fused wide
    first layer, forward and backward, which costs more on a CPU).
    """

    hidden: tuple[int, ...]
    layer_norm: bool

    @nn.compact
    def __call__(self, obs, action):
        twins = nn.vmap(Critic, variable_axes={"params": 0}, split_rngs={"params": True},
                        in_axes=0, out_axes=0, axis_size=N_CRITICS)
        twin = lambda x: jnp.broadcast_to(x, (N_CRITICS,) + x.shape)
        return twins(self.hidden, self.layer_norm)(twin(obs), twin(action))


class Networks(NamedTuple):
    """Pure init/apply functions of the actor and the twin critic."""

    actor_init: Callable  # key -> actor params
    actor_apply: Callable  # params, obs (..., obs_dim) -> mean, log_std (..., action_dim)
    critic_init: Callable  # key -> critic params (both critics)
    critic_apply: Callable  # params, obs, action -> Q (N_CRITICS, ...)


def make_networks(cfg: SACConfig, obs_dim: int, action_dim: int) -> Networks:
    actor = Actor(cfg.hidden, cfg.layer_norm, action_dim, cfg.log_std_min, cfg.log_std_max)
    critic = TwinCritic(cfg.hidden, cfg.layer_norm)
    obs, action = jnp.zeros((1, obs_dim)), jnp.zeros((1, action_dim))
    return Networks(
        actor_init=lambda key: actor.init(key, obs)["params"],
        actor_apply=lambda params, o: actor.apply({"params": params}, o),
        critic_init=lambda key: critic.init(key, obs, action)["params"],
        critic_apply=lambda params, o, a: critic.apply({"params": params}, o, a),
    )


def squashed_log_prob(pre_tanh, mean, log_std):
    """(...,) log-density of tanh(pre_tanh) when pre_tanh ~ N(mean, exp(log_std)^2) per axis.

    The Jacobian term log(1 - tanh(u)^2) is written as 2 (log 2 - u - softplus(-2 u)), which
    stays finite where tanh saturates.
    """
    z = (pre_tanh - mean) * jnp.exp(-log_std)
    gaussian = -0.5 * z * z - log_std - 0.5 * jnp.log(2 * jnp.pi)
    log_det = 2 * (jnp.log(2.0) - pre_tanh - jax.nn.softplus(-2 * pre_tanh))
    return jnp.sum(gaussian - log_det, axis=-1)


def squash(noise, mean, log_std):
    """tanh(mean + exp(log_std) * noise) (..., action_dim) and its log-density (...,), for
    standard normal noise of mean's shape."""
    pre_tanh = mean + jnp.exp(log_std) * noise
    return jnp.tanh(pre_tanh), squashed_log_prob(pre_tanh, mean, log_std)


def sample_action(key, mean, log_std):
    """A reparameterised tanh-Gaussian sample (..., action_dim) and its log-density (...,)."""
    return squash(jax.random.normal(key, mean.shape, mean.dtype), mean, log_std)
