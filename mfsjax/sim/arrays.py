"""Helpers shared by the array-module-generic (jax.numpy or numpy) simulator code."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def materialise(arrays, xp):
    """Compute `arrays` once, as their own XLA kernels.

    XLA fuses cheap-looking elementwise producers such as sin, cos and tan into every consumer
    and so evaluates them again per consumer (per ray and obstacle in the laser); a barrier
    keeps them computed once. A no-op under NumPy.
    """
    return jax.lax.optimization_barrier(arrays) if xp is jnp else arrays
