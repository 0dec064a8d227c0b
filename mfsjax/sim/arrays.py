"""Helpers shared by the array-module-generic (jax.numpy or numpy) simulator code."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def materialise(arrays, xp):
    """Compute `arrays` once, as their own XLA kernels.

    XLA fuses cheap-looking elementwise producers such as sin, cos and tan into every consumer
    and so evaluates them again per consumer (per ray and obstacle in the laser); a barrier
    keeps them computed once. A no-op under NumPy.
    """
    return jax.lax.optimization_barrier(arrays) if xp is jnp else arrays


_HALF_PI_HIGH = 1.5707963705062866  # float32(pi / 2)
_HALF_PI_LOW = -4.371139000186243e-08  # pi / 2 - float32(pi / 2)


def sincos(angle, xp=jnp):
    """(sin, cos) of `angle` from one range reduction and two short polynomials.

    XLA's CPU sine and cosine are scalar library calls (~15 ns each on small arrays); this is
    plain vector arithmetic, accurate to about 1e-7 in float32 for |angle| < 1e4. NumPy (the
    float64 host twin) keeps its own exact functions.
    """
    if xp is not jnp:
        return xp.sin(angle), xp.cos(angle)
    quarter_turns = xp.round(angle * (2 / math.pi))
    r = angle - quarter_turns * _HALF_PI_HIGH - quarter_turns * _HALF_PI_LOW  # |r| <= pi/4
    r2 = r * r
    sin_r = r + r * r2 * (-1 / 6 + r2 * (1 / 120 + r2 * (-1 / 5040 + r2 * (1 / 362880))))
    cos_r = 1 + r2 * (-1 / 2 + r2 * (1 / 24 + r2 * (-1 / 720 + r2 * (1 / 40320))))
    quadrant = quarter_turns.astype(xp.int32) & 3
    odd = (quadrant & 1) == 1
    sin = xp.where(odd, cos_r, sin_r)
    cos = xp.where(odd, sin_r, cos_r)
    return (xp.where(quadrant >= 2, -sin, sin),
            xp.where((quadrant == 1) | (quadrant == 2), -cos, cos))


_TAN_PI_8 = 0.41421356237309503


def arctan2(y, x, xp=jnp):
    """The angle of (x, y) in [-pi, pi], from one reduction to [0, tan(pi / 8)] and a short
    polynomial (Cephes' single-precision atan), accurate to about 2e-7 in float32.

    XLA's CPU atan2 is a scalar library call, and in the naive policy it cost more than the
    whole simulator step. NumPy keeps its own exact function.
    """
    if xp is not jnp:
        return xp.arctan2(y, x)
    ax, ay = xp.abs(x), xp.abs(y)
    high, low = xp.maximum(ax, ay), xp.minimum(ax, ay)
    ratio = low / xp.where(high > 0, high, 1.0)  # in [0, 1]
    reduced = ratio > _TAN_PI_8
    r = xp.where(reduced, (ratio - 1) / (ratio + 1), ratio)  # |r| <= tan(pi / 8)
    z = r * r
    angle = ((((8.05374449538e-2 * z - 1.38776856032e-1) * z + 1.99777106478e-1) * z
              - 3.33329491539e-1) * z * r + r + xp.where(reduced, math.pi / 4, 0.0))
    angle = xp.where(ay > ax, math.pi / 2 - angle, angle)
    angle = xp.where(x < 0, math.pi - angle, angle)
    return xp.where(y < 0, -angle, angle)
