"""The simulator's carried state and a step's per-vehicle events."""

from __future__ import annotations

from typing import Any, NamedTuple

from flax import struct

Array = Any  # a jax.Array on the device, a numpy.ndarray in the host twin


@struct.dataclass
class SimState:
    """All vehicles of one scene; leading batch axes (environments) are allowed."""

    pose: Array  # (..., n, 3) x, y, theta of each vehicle's centre
    target: Array  # (..., n, 2) x, y of each vehicle's target
    active: Array  # (..., n) bool: still driving (not arrived, not crashed)
    obstacles: Any = None  # an `Obstacles` set, or None: the open arena (no obstacles)


class StepInfo(NamedTuple):
    """What happened to each vehicle during one step."""

    reward: Array  # (..., n) shaping + r_reach * arrived + r_crash * crashed
    shaping: Array  # (..., n) the progress-shaping part of reward alone
    crashed: Array  # (..., n) bool: crashed during this step
    arrived: Array  # (..., n) bool: reached its target during this step
    active: Array  # (..., n) bool: still active after this step
