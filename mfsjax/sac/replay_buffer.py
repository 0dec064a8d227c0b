"""A replay buffer on the device: flat arrays with a write position that wraps around.

Rows are written with two dynamic_update_slice windows, [min(p, C - m), +m) and [0, m), each
keeping its old rows except where the batch lands, so a batch of m <= C rows that runs past
the end continues at the start without rolling the whole buffer.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

Array = Any


class Transition(NamedTuple):
    """One vehicle's step (leading batch axes allowed)."""

    obs: Array  # (..., obs_dim) o_i
    action: Array  # (..., action_dim) a_i in [-1, 1]
    reward: Array  # (...,) r_i
    next_obs: Array  # (..., obs_dim) o'_i, before any reset of the environment
    terminated: Array  # (...,) bool done_i: a true terminal (a time limit is not one)


@struct.dataclass
class ReplayBuffer:
    data: Transition  # each field (capacity, ...)
    position: Array  # () int32: the next row to write
    size: Array  # () int32: rows filled, at most capacity

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]


def buffer_init(capacity: int, obs_dim: int, action_dim: int) -> ReplayBuffer:
    """An empty buffer of `capacity` rows (required: it fixes the arrays' shapes)."""
    if not isinstance(capacity, int) or isinstance(capacity, bool) or capacity < 1:
        raise ValueError(f"capacity={capacity!r} is invalid: allowed an int >= 1")
    data = Transition(
        obs=jnp.zeros((capacity, obs_dim), jnp.float32),
        action=jnp.zeros((capacity, action_dim), jnp.float32),
        reward=jnp.zeros((capacity,), jnp.float32),
        next_obs=jnp.zeros((capacity, obs_dim), jnp.float32),
        terminated=jnp.zeros((capacity,), bool))
    return ReplayBuffer(data=data, position=jnp.int32(0), size=jnp.int32(0))


def _write(column, rows, start, count):
    """column with rows[:count] written at start, start + 1, ... (mod capacity)."""
    capacity, m = column.shape[0], rows.shape[0]
    for window in (jnp.minimum(start, capacity - m), jnp.int32(0)):
        offset = (window + jnp.arange(m) - start) % capacity  # which row lands at each slot
        take = (offset < count).reshape((m,) + (1,) * (column.ndim - 1))
        old = jax.lax.dynamic_slice_in_dim(column, window, m)
        new = jnp.where(take, rows[jnp.minimum(offset, m - 1)], old)
        column = jax.lax.dynamic_update_slice_in_dim(column, new, window, axis=0)
    return column


def buffer_add(buffer: ReplayBuffer, batch: Transition, valid=None) -> ReplayBuffer:
    """Append the m rows of batch (each field (m, ...)), overwriting the oldest when full.

    valid: optional (m,) bool; only those rows are stored, in order (the rest are dropped, as
    a rewind drops transitions), and the position advances by their number. A () bool valid
    stores all rows or none (a rollout with a non-finite action), at no extra cost.
    """
    m = batch.reward.shape[0]
    if m > buffer.capacity:
        raise ValueError(f"a batch of {m} rows does not fit a buffer of capacity "
                         f"{buffer.capacity}: allowed at most capacity rows per add")
    if valid is None:
        count = jnp.int32(m)
    elif jnp.ndim(valid) == 0:
        count = jnp.where(valid, jnp.int32(m), jnp.int32(0))
    else:
        order = jnp.argsort(~valid, stable=True)  # valid rows first, in order
        batch = jax.tree.map(lambda x: x[order], batch)
        count = jnp.sum(valid, dtype=jnp.int32)
    data = jax.tree.map(lambda column, rows: _write(column, rows, buffer.position, count),
                        buffer.data, batch)
    return ReplayBuffer(data=data, position=(buffer.position + count) % buffer.capacity,
                        size=jnp.minimum(buffer.size + count, buffer.capacity))


def buffer_index(buffer: ReplayBuffer, key, batch_size: int) -> Array:
    """(batch_size,) int32 rows drawn uniformly with replacement from the filled part."""
    return jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))


def buffer_gather(buffer: ReplayBuffer, index) -> Transition:
    """The rows at index (any shape of int indices; each field gains index's axes)."""
    return jax.tree.map(lambda column: column[index], buffer.data)


def buffer_sample(buffer: ReplayBuffer, key, batch_size: int) -> Transition:
    """batch_size rows drawn uniformly with replacement from the filled part (size >= 1)."""
    return buffer_gather(buffer, buffer_index(buffer, key, batch_size))
