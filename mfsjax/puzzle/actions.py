"""The search's discrete actions: Figure 5's prior action, each vehicle's preference queue, and
the lazy order of combined actions (paper IV.B).

A discrete action is a (speed sign, steer sign) pair, speed in {+1 forward, -1 backward} and
steer in {+1 left, 0 straight, -1 right}; it maps to the continuous action [speed, steer] (full
speed, full lock). `ACTIONS` lists the six and rows index them everywhere below.

Each vehicle's queue ranks the six from its prior action a_0 = (s, phi0):
  1. at the prior's speed s, the steering choices by distance from phi0 (phi0 first; from a
     straight prior, the target's side before the other side);
  2. then the same three mirrored, (-s, -phi): reversing with the opposite lock turns the
     heading the same way, the other half of a three-point turn.
`n_actions=3` keeps the first half only: the prior and the two other steering choices at the
same speed sign, as the authors' code searched.
"""

from __future__ import annotations

import functools
from collections.abc import Iterator, Sequence

import numpy as np

from mfsjax.sim.config import SimConfig

ACTIONS = np.array([[1.0, 1.0], [1.0, 0.0], [1.0, -1.0],
                    [-1.0, 1.0], [-1.0, 0.0], [-1.0, -1.0]])  # (6, 2) [a_vel, a_phi]
ACTION_SETS = (6, 3)  # allowed n_actions


def action_index(speed: int, steer: int) -> int:
    """Row of ACTIONS for speed sign +-1 and steer sign -1, 0 or +1."""
    return (0 if speed > 0 else 3) + (1 - steer)


INVERSE = tuple(action_index(-int(s), int(p)) for s, p in ACTIONS)  # retraces the same arc


def target_in_frame(pose, target):
    """The target's (x ahead, y left) in the frame of a vehicle at pose (x, y, theta); pose
    (..., 3) and target (..., 2) give arrays (...)."""
    pose, target = np.asarray(pose, dtype=np.float64), np.asarray(target, dtype=np.float64)
    dx, dy = target[..., 0] - pose[..., 0], target[..., 1] - pose[..., 1]
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    return dx * c + dy * s, dy * c - dx * s


def prior_action(pose, target, cfg: SimConfig) -> tuple[int, int]:
    """Figure 5's prior action (speed sign, steer sign) for one vehicle, the authors' rule.

    Target in the band |y| < reach_radius / 2: straight, forward if ahead (also exactly
    abeam) else backward. Otherwise, with `inside` = the target lies in the turning circle on
    its side: speed -1 if inside XOR behind else +1, steer right if inside XOR (y < 0) else
    left. Outside the circles this drives the arc towards the target; inside, the opposite
    manoeuvre makes room.
    """
    speed, steer = _priors()[_situation(*target_in_frame(pose, target), cfg)]
    return int(speed), int(steer)


def _situation(x, y, cfg: SimConfig):
    """Figure 5's case of targets at (x ahead, y left) in the vehicles' frames as one code,
    8 band + 4 inside + 2 behind + right, the row of `_priors` and `_queue_table`."""
    rho, across = cfg.turning_radius, np.abs(y)
    return ((across < cfg.reach_radius / 2) * 8 + (x * x + (across - rho) ** 2 < rho * rho) * 4
            + (x < 0.0) * 2 + (y < 0.0))


@functools.cache
def _priors() -> np.ndarray:
    """(16, 2): prior_action's (speed, steer) of each `_situation` code."""
    table = np.zeros((16, 2), dtype=np.int64)
    for code in range(16):
        band, inside, behind, right = (bool(code >> bit & 1) for bit in (3, 2, 1, 0))
        if band:
            table[code] = (-1 if behind else 1), 0
        else:
            table[code] = (-1 if inside != behind else 1), (-1 if inside != right else 1)
    return table


@functools.cache
def _queue(speed: int, steer: int, side: int, n_actions: int) -> tuple[int, ...]:
    steers = sorted((1, 0, -1), key=lambda p: (abs(p - steer), p != side))
    ranked = [(speed, p) for p in steers] + [(-speed, -p) for p in steers]
    return tuple(action_index(s, p) for s, p in ranked[:n_actions])


@functools.cache
def _queue_table(n_actions: int) -> np.ndarray:
    """(16, n_actions): the preference queue of each `_situation` code."""
    return np.array([_queue(speed, steer, -1 if code & 1 else 1, n_actions)
                     for code, (speed, steer) in enumerate(_priors().tolist())], dtype=np.int64)


def queues_in_frame(x, y, cfg: SimConfig, n_actions: int) -> np.ndarray:
    """`preference_queues` of targets at (x ahead, y left) in the vehicles' frames."""
    return _queue_table(n_actions)[_situation(x, y, cfg)]


def preference_queues(pose, target, cfg: SimConfig, n_actions: int = 6) -> np.ndarray:
    """The preference queues of vehicles at pose (..., 3) aiming at target (..., 2): their
    actions (rows of ACTIONS) in order of preference, the prior first, (..., n_actions)."""
    if n_actions not in ACTION_SETS:
        raise ValueError(f"n_actions={n_actions!r} is invalid: allowed one of {ACTION_SETS}")
    return queues_in_frame(*target_in_frame(pose, target), cfg, n_actions)


def preference_queue(pose, target, cfg: SimConfig, n_actions: int = 6) -> tuple[int, ...]:
    """One vehicle's actions (rows of ACTIONS) in order of preference, the prior first."""
    return tuple(preference_queues(pose, target, cfg, n_actions).tolist())


def combined_actions(n: int, size: int) -> Iterator[tuple[int, ...]]:
    """Every tuple of n queue positions in [0, size), ascending by their sum, ties in
    lexicographic order; lazily, so 6 vehicles x 6 actions never builds all 46,656 at once."""
    for total in range(n * (size - 1) + 1):
        yield from _with_sum(n, size, total)


def _with_sum(n: int, size: int, total: int) -> Iterator[tuple[int, ...]]:
    if n == 1:
        yield (total,)
        return
    for first in range(max(0, total - (n - 1) * (size - 1)), min(size - 1, total) + 1):
        for rest in _with_sum(n - 1, size, total - first):
            yield (first, *rest)


class CombinedOrder(Sequence):
    """`combined_actions(n, size)` as a sequence that is generated only as far as it is read,
    and shared by every search node (the order of queue positions is the same at each node)."""

    def __init__(self, n: int, size: int):
        self.n, self.size = n, size
        self._tuples: list[tuple[int, ...]] = []
        self._source = combined_actions(n, size)

    def __len__(self) -> int:
        return self.size ** self.n

    def __getitem__(self, i):
        if isinstance(i, slice):
            return [self[k] for k in range(*i.indices(len(self)))]
        if not 0 <= i < len(self):
            raise IndexError(i)
        while len(self._tuples) <= i:
            self._tuples.append(next(self._source))
        return self._tuples[i]


@functools.cache
def combined_order(n: int, size: int) -> CombinedOrder:
    """The shared lazy order for n vehicles with `size` actions each."""
    return CombinedOrder(n, size)
