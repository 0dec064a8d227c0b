"""The low-fidelity simulator as the search uses it: every child of a node simulated at once.

Between crashes the vehicles move independently, so a combined action's outcome factorises:
each vehicle's free trajectory under each of its actions (an arc per sub-step, frozen once it
arrives) and, per pair of vehicles, whether those two trajectories ever overlap while both are
present. One vectorised `expand` per node then answers every child by table look-up. A child
crashes in the bare simulator iff some pair of free trajectories overlaps (the first overlap is
the first crash), and without a crash its poses and arrivals are the free ones, so this is
`mfsjax.sim.step` at the same fidelity (cfg.substeps sub-steps per step, events after each)
repeated t_multi times; tests check it against np_step and the JAX step. Fixed obstacles
(the puzzle's other vehicles frozen where they stood) act like walls: a trajectory that comes
within 2 r of one crashes on its own.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import numpy as np

from mfsjax.puzzle.actions import ACTIONS, preference_queues
from mfsjax.sim import dynamics, geodesic
from mfsjax.sim.config import SimConfig
from mfsjax.sim.obstacles import touches


class Expansion(NamedTuple):
    """All actions of the k active vehicles of a node, each simulated for t_multi steps."""

    vehicles: np.ndarray  # (k,) indices of the node's active vehicles
    queue: np.ndarray  # (k, A) each vehicle's actions (rows of ACTIONS) in preference order
    pose: np.ndarray  # (k, A, 3) pose after the t_multi steps (where it stopped if it arrived)
    arrived: np.ndarray  # (k, A) bool: reached its target within the t_multi steps
    wall: list  # (k, A) nested list of bool: i under a crashes into a wall or an obstacle
    pair_crash: list  # [(i, j, flat)] for i < j: flat[a * A + b] = i under a meets j under b


@functools.cache
def arc_table(cfg: SimConfig, t_multi: int):
    """Each action's displacement in the vehicle frame and turn after every sub-step of the
    t_multi steps: (forward (6, S), left (6, S), turn (6, S)), S = t_multi * cfg.substeps.

    Under constant controls the pose after time t is the exact arc of `mfsjax.sim.step`:
    chord v t sinc(omega t / 2) at half the turn, so it depends on the action alone.
    """
    v, omega = dynamics.controls(ACTIONS, cfg, np)
    t = cfg.dt / cfg.substeps * np.arange(1, t_multi * cfg.substeps + 1)
    turn = omega[:, None] * t
    chord = v[:, None] * t * np.sinc(turn / (2 * np.pi))
    return chord * np.cos(turn / 2), chord * np.sin(turn / 2), turn


def expand(pose, target, vehicles, queue, cfg: SimConfig, t_multi: int,
           margin: float = 0.0, obstacles=None, walls=None) -> Expansion:
    """Simulate every queued action of each vehicle in `vehicles` from `pose` (n, 3).

    queue: (k, A) rows of ACTIONS per vehicle. All t_multi * cfg.substeps sub-steps of all
    actions are one vectorised evaluation of `arc_table` rotated into each vehicle's frame.
    margin (metres) makes the search cautious: a crash counts from 2 r + margin, an arrival
    only within reach_radius - margin, a wall margin early, so a plan survives replay in
    float32; margin=0 is the simulator. obstacles (m, 2): fixed discs of radius r; walls: the
    scene's static obstacles (a NumPy `Obstacles`), or None.
    """
    return expand_many([(pose, target, vehicles, queue, obstacles, walls)], cfg, t_multi,
                       margin)[0]


def expand_many(requests, cfg: SimConfig, t_multi: int, margin: float = 0.0,
                n_actions: int = 6) -> list:
    """`expand` of many nodes, (pose, target, vehicles, queue[, obstacles[, walls]]) each,
    possibly of different puzzles; a queue None stands for the vehicles' preference queues of
    n_actions actions, obstacles None for none, walls (a NumPy `Obstacles` of the scene) None
    for none. The nodes with the same numbers of vehicles, obstacles and walls are evaluated
    as one batch, element by element the same arithmetic as one node alone."""
    expansions = [None] * len(requests)
    groups: dict[tuple, list[int]] = {}
    obstacles = [_obstacles(request) for request in requests]
    walls = [request[5] if len(request) > 5 else None for request in requests]
    for index, request in enumerate(requests):
        shape = None if walls[index] is None else (walls[index].segments.shape,
                                                   walls[index].discs.shape)
        groups.setdefault((len(request[2]), len(obstacles[index]), shape), []).append(index)
    for indices in groups.values():
        vehicles = [np.asarray(requests[i][2]) for i in indices]
        start = np.stack([np.asarray(requests[i][0], dtype=np.float64)[v]
                          for i, v in zip(indices, vehicles)])  # (B, k, 3)
        aim = np.stack([np.asarray(requests[i][1], dtype=np.float64)[v]
                        for i, v in zip(indices, vehicles)])  # (B, k, 2)
        given = [requests[i][3] for i in indices]
        preferred = (preference_queues(start, steer_points(start, aim, cfg), cfg, n_actions)
                     if any(q is None for q in given) else None)
        queue = np.stack([preferred[b] if q is None else np.asarray(q)
                          for b, q in enumerate(given)])  # (B, k, A)
        fixed = np.stack([obstacles[i] for i in indices])  # (B, m, 2)
        scene = (None if walls[indices[0]] is None else
                 jax.tree.map(lambda *a: np.stack(a), *(walls[i] for i in indices)))
        pose, arrived, wall, pair_crash = _expand_batch(start, aim, queue, fixed, scene, cfg,
                                                        t_multi, margin)
        for b, i in enumerate(indices):
            expansions[i] = Expansion(vehicles=vehicles[b], queue=queue[b], pose=pose[b],
                                      arrived=arrived[b], wall=wall[b], pair_crash=pair_crash[b])
    return expansions


def steer_points(start, aim, cfg: SimConfig):
    """Where the vehicles at `start` (..., 3) steer for targets `aim` (..., 2): the targets,
    or with cfg.waypoint_lookahead > 0 the waypoints on the way around the walls."""
    if cfg.waypoint_lookahead == 0:
        return aim
    return geodesic.aim_point(start[..., :2], aim, cfg, np)


def _obstacles(request) -> np.ndarray:
    fixed = request[4] if len(request) > 4 else None
    return np.zeros((0, 2)) if fixed is None else np.asarray(fixed, dtype=np.float64)[:, :2]


def _expand_batch(start, aim, queue, obstacles, walls, cfg: SimConfig, t_multi: int,
                  margin: float):
    """start (B, k, 3), aim (B, k, 2), queue (B, k, A), obstacles (B, m, 2), walls (B, ...)
    or None -> end poses (B, k, A, 3), arrived (B, k, A), and per node the wall (k, A) and
    pair-crash lists of Expansion."""
    forward, left, turn = (table[queue] for table in arc_table(cfg, t_multi))  # (B, k, A, S)
    start, aim = start[:, :, None, None, :], aim[:, :, None, None, :]
    c, s = np.cos(start[..., 2]), np.sin(start[..., 2])
    x = start[..., 0] + forward * c - left * s
    y = start[..., 1] + forward * s + left * c
    reach = (aim[..., 0] - x) ** 2 + (aim[..., 1] - y) ** 2 < (cfg.reach_radius - margin) ** 2
    size = turn.shape[-1]
    arrived = reach.any(-1)
    last = np.where(arrived, reach.argmax(-1), size - 1)[..., None]  # sub-step it stops at
    presence = np.arange(size) <= last
    threshold = (2 * cfg.vehicle_radius + margin) ** 2
    wall = np.zeros(queue.shape, dtype=bool)
    if cfg.walls:
        limit = cfg.arena_half_size - cfg.vehicle_radius - margin
        wall = np.any(presence & ((np.abs(x) > limit) | (np.abs(y) > limit)), axis=-1)
    if obstacles.shape[1]:
        fixed = obstacles[:, None, None, None]  # (B, 1, 1, 1, m, 2)
        near = ((x[..., None] - fixed[..., 0]) ** 2 + (y[..., None] - fixed[..., 1]) ** 2
                < threshold).any(-1)  # (B, k, A, S)
        wall = wall | np.any(presence & near, axis=-1)
    if walls is not None:  # broadcast over the vehicles and actions: (B, 1, 1, ...)
        scene = jax.tree.map(lambda a: a[:, None, None], walls)
        wall = wall | np.any(presence & touches(x, y, cfg.vehicle_radius + margin, scene, np),
                             axis=-1)
    rows, stop = np.arange(last.size), last.ravel()
    at_last = lambda a: a.reshape(-1, size)[rows, stop].reshape(queue.shape)
    end = np.empty(queue.shape + (3,))
    end[..., 0], end[..., 1] = at_last(x), at_last(y)
    end[..., 2] = dynamics.wrap_angle(start[..., 0, 2] + at_last(turn))
    return end, arrived, wall.tolist(), _pair_crash(x, y, presence, threshold)


@functools.cache
def _pairs(k: int):
    i, j = np.triu_indices(k, 1)
    return i, j, list(zip(i.tolist(), j.tolist()))


def _pair_crash(x, y, presence, threshold) -> list:
    """x, y, presence (B, k, A, S) -> per node [(i, j, flat (A*A) list)] for i < j."""
    batch, k, size = presence.shape[:3]
    i, j, pairs = _pairs(k)
    if not pairs:
        return [[] for _ in range(batch)]
    dx = x[:, i][:, :, :, None] - x[:, j][:, :, None, :]  # (B, P, A, A, S)
    dy = y[:, i][:, :, :, None] - y[:, j][:, :, None, :]
    both = presence[:, i][:, :, :, None] & presence[:, j][:, :, None, :]
    meets = np.any((dx * dx + dy * dy < threshold) & both, axis=-1)
    return [[(a, b, m) for (a, b), m in zip(pairs, node)]
            for node in meets.reshape(batch, len(i), size * size).tolist()]


def crashes(expansion: Expansion, positions: tuple[int, ...]) -> bool:
    """Whether the combined action (one queue position per active vehicle) crashes."""
    size = expansion.queue.shape[1]
    for i, j, meets in expansion.pair_crash:
        if meets[positions[i] * size + positions[j]]:
            return True
    return any(row[p] for row, p in zip(expansion.wall, positions))


def child_state(expansion: Expansion, positions: tuple[int, ...], pose, active):
    """(pose (n, 3), active (n,)) after a crash-free combined action; parked vehicles stay."""
    pose = np.array(pose, dtype=np.float64)
    active = np.array(active, dtype=bool)
    for row, (vehicle, position) in enumerate(zip(expansion.vehicles.tolist(), positions)):
        pose[vehicle] = expansion.pose[row, position]
        active[vehicle] = not expansion.arrived[row, position]
    return pose, active
