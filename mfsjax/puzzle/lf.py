"""The low-fidelity simulator as the search uses it: every child of a node simulated at once.

Between crashes the vehicles move independently, so a combined action's outcome factorises:
each vehicle's free trajectory under each of its actions (an arc per sub-step, frozen once it
arrives) and, per pair of vehicles, whether those two trajectories ever overlap while both are
present. One vectorised `expand` per node then answers every child by table look-up. A child
crashes in the bare simulator iff some pair of free trajectories overlaps (the first overlap is
the first crash), and without a crash its poses and arrivals are the free ones, so this is
`mfsjax.sim.step` at the same fidelity (cfg.substeps sub-steps per step, the same `arc`),
repeated t_multi times; tests check it against np_step and the JAX step.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from mfsjax.puzzle.actions import ACTIONS
from mfsjax.sim import dynamics
from mfsjax.sim.config import SimConfig


class Expansion(NamedTuple):
    """All actions of the k active vehicles of a node, each simulated for t_multi steps."""

    vehicles: np.ndarray  # (k,) indices of the node's active vehicles
    queue: np.ndarray  # (k, A) each vehicle's actions (rows of ACTIONS) in preference order
    pose: np.ndarray  # (k, A, 3) pose after the t_multi steps (where it stopped if it arrived)
    arrived: np.ndarray  # (k, A) bool: reached its target within the t_multi steps
    wall: list  # (k, A) nested list of bool: i under a crashes into a wall (cfg.walls only)
    pair_crash: list  # [(i, j, flat)] for i < j: flat[a * A + b] = i under a meets j under b


def expand(pose, target, vehicles, queue, cfg: SimConfig, t_multi: int,
           margin: float = 0.0) -> Expansion:
    """Simulate every queued action of each vehicle in `vehicles` from `pose` (n, 3).

    queue: (k, A) rows of ACTIONS per vehicle. Under constant controls the pose after time t
    is the exact arc of `mfsjax.sim.step` (chord v t sinc(omega t / 2) at the mid heading), so
    all t_multi * cfg.substeps sub-steps of all actions are one vectorised evaluation. margin
    (metres) makes the search cautious: a crash counts from 2 r + margin, an arrival only
    within reach_radius - margin, a wall margin early, so a plan survives replay in float32;
    margin=0 is the simulator.
    """
    vehicles = np.asarray(vehicles)
    queue = np.asarray(queue)
    start = np.asarray(pose, dtype=np.float64)[vehicles][:, None, None, :]  # (k, 1, 1, 3)
    aim = np.asarray(target, dtype=np.float64)[vehicles][:, None, None, :]
    v, omega = dynamics.controls(ACTIONS[queue], cfg, np)
    v, omega = v[..., None], omega[..., None]  # (k, A, 1)
    t = cfg.dt / cfg.substeps * np.arange(1, t_multi * cfg.substeps + 1)  # (S,)
    turn = omega * t  # (k, A, S)
    chord = v * t * np.sinc(turn / (2 * np.pi))
    mid = start[..., 2] + turn / 2
    x = start[..., 0] + chord * np.cos(mid)
    y = start[..., 1] + chord * np.sin(mid)
    reach = (aim[..., 0] - x) ** 2 + (aim[..., 1] - y) ** 2 < (cfg.reach_radius - margin) ** 2
    arrival = np.where(reach.any(-1), reach.argmax(-1), t.size - 1)  # (k, A) last sub-step
    presence = np.arange(t.size) <= arrival[..., None]
    wall = np.zeros(queue.shape, dtype=bool)
    if cfg.walls:
        limit = cfg.arena_half_size - cfg.vehicle_radius - margin
        wall = np.any(presence & ((np.abs(x) > limit) | (np.abs(y) > limit)), axis=-1)
    last = arrival[..., None]
    end = np.stack([np.take_along_axis(x, last, -1)[..., 0],
                    np.take_along_axis(y, last, -1)[..., 0],
                    dynamics.wrap_angle(start[..., 0, 2] + omega[..., 0] * t[arrival])], axis=-1)
    return Expansion(vehicles=vehicles, queue=queue, pose=end, arrived=reach.any(-1),
                     wall=wall.tolist(),
                     pair_crash=_pair_crash(np.stack([x, y], -1), presence,
                                            (2 * cfg.vehicle_radius + margin) ** 2))


def _pair_crash(positions, presence, threshold) -> list:
    """positions (k, A, S, 2), presence (k, A, S) -> [(i, j, flat (A*A) list)] for i < j."""
    k, size = presence.shape[:2]
    i, j = np.triu_indices(k, 1)
    if len(i) == 0:
        return []
    gap = positions[i][:, :, None] - positions[j][:, None, :]  # (P, A, A, S, 2)
    close = np.sum(gap * gap, axis=-1) < threshold
    both = presence[i][:, :, None] & presence[j][:, None, :]
    meets = np.any(close & both, axis=-1).reshape(len(i), size * size).tolist()
    return list(zip(i.tolist(), j.tolist(), meets))


def crashes(expansion: Expansion, positions: tuple[int, ...]) -> bool:
    """Whether the combined action (one queue position per active vehicle) crashes."""
    size = expansion.queue.shape[1]
    for i, j, meets in expansion.pair_crash:
        if meets[positions[i] * size + positions[j]]:
            return True
    return any(row[p] for row, p in zip(expansion.wall, positions))


def child_state(expansion: Expansion, positions: tuple[int, ...], pose, active):
    """(pose (n, 3), active (n,)) after a crash-free combined action; parked vehicles stay."""
    rows = np.arange(len(positions))
    pose = np.array(pose, dtype=np.float64)
    active = np.array(active, dtype=bool)
    pose[expansion.vehicles] = expansion.pose[rows, positions]
    active[expansion.vehicles] = ~expansion.arrived[rows, positions]
    return pose, active
