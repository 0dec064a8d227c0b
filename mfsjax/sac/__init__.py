"""Soft actor-critic in JAX: shared decentralised actor, twin critics, learned
temperature, a device replay buffer, and K updates fused in one compiled call."""

from mfsjax.sac.agent import SAC, AgentState, UpdateMetrics, make_sac, polyak
from mfsjax.sac.config import SACConfig
from mfsjax.sac.losses import Losses, make_losses
from mfsjax.sac.networks import (
    Networks,
    make_networks,
    sample_action,
    squash,
    squashed_log_prob,
)
from mfsjax.sac.replay_buffer import (
    ReplayBuffer,
    Transition,
    buffer_add,
    buffer_gather,
    buffer_index,
    buffer_init,
    buffer_sample,
)

__all__ = [
    "SAC", "AgentState", "Losses", "Networks", "ReplayBuffer", "SACConfig", "Transition",
    "UpdateMetrics", "buffer_add", "buffer_gather", "buffer_index", "buffer_init",
    "buffer_sample", "make_losses", "make_networks", "make_sac", "polyak", "sample_action",
    "squash", "squashed_log_prob",
]
