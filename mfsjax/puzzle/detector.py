"""The local puzzle detector (paper IV.A, Figure 4): when vehicles crash into each other at step
t, the puzzle is those vehicles' poses and targets T_H steps earlier.

The device part is a ring buffer of the last T_H + 1 states (`History`, so that the state at
t - T_H is still there when the step from t crashes) and `detect`, which returns fixed-shape
flags; both take any leading batch axes (environments, or time then environments when stacked
by a scan over a chunk) and are jit/vmap-able. `extract_puzzles` turns the flags into puzzle
records on the host.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mfsjax.sim.config import SimConfig
from mfsjax.sim.state import SimState

T_H = 7  # back steps of the paper preset
LINK_TOLERANCE = 1e-3  # metres: crashed vehicles closer than 2 r + this are linked


@struct.dataclass
class History:
    """The last T_H + 1 states of each environment; slot t % (T_H + 1) holds step t."""

    states: SimState  # each field with a slot axis before the vehicles: pose (..., T_H+1, n, 3)
    t: jax.Array  # (...,) int32 episode step of the newest state; -1 before the first

    @property
    def t_h(self) -> int:
        return self.t_slots - 1

    @property
    def t_slots(self) -> int:
        return self.states.active.shape[-2]


class PuzzleFlags(NamedTuple):
    """What `detect` found in one step of each environment (leading batch axes as given)."""

    found: jax.Array  # (...,) bool: some vehicle crashed this step
    component: jax.Array  # (..., n) int32: -1 unless crashed, else its component's lowest index
    t_start: jax.Array  # (...,) int32 max(t - T_H, 0): where the puzzle starts
    t: jax.Array  # (...,) int32 episode step of the state the crashing step started from
    pose: jax.Array  # (..., n, 3) every vehicle's pose at t_start
    target: jax.Array  # (..., n, 2) every vehicle's target at t_start
    obstacles: Any = None  # the scene's Obstacles at t_start (None in the open arena)


class Puzzle(NamedTuple):
    """One local puzzle: the dep vehicles of one crash and their state at t_start."""

    env: int  # environment index (the last batch axis of the flags)
    t_start: int
    t: int
    dep: tuple[int, ...]  # vehicle indices, ascending
    pose: np.ndarray  # (len(dep), 3) at t_start
    target: np.ndarray  # (len(dep), 2) at t_start
    others: np.ndarray  # (n - len(dep), 2) the other vehicles' positions at t_start
    walls: tuple | None = None  # the scene's obstacles: segments (M, 4), discs (K, 3); or None


def init_history(state: SimState, t_h: int = T_H) -> History:
    """An empty history shaped like `state` (any leading batch axes) with T_H = t_h."""
    if not isinstance(t_h, int) or isinstance(t_h, bool) or t_h < 0:
        raise ValueError(f"t_h={t_h!r} is invalid: allowed an int >= 0 (the paper uses 7)")
    batch = state.active.ndim - 1
    states = jax.tree.map(
        lambda x: jnp.zeros(x.shape[:batch] + (t_h + 1,) + x.shape[batch:], x.dtype), state)
    return History(states=states, t=jnp.full(state.active.shape[:-1], -1, jnp.int32))


def record(history: History, state: SimState, episode_start) -> History:
    """Store the state S_t an environment is about to step from (Algorithm 1's history[t]).

    episode_start (...,) bool: S_t is the first state of an episode (t = 0), else t + 1.
    """
    t = jnp.where(episode_start, 0, history.t + 1).astype(jnp.int32)
    batch = t.ndim
    here = jnp.arange(history.t_slots) == (t % history.t_slots)[..., None]  # (..., T_H + 1)

    def write(slots, new):
        mask = here.reshape(here.shape + (1,) * (new.ndim - batch))
        return jnp.where(mask, jnp.expand_dims(new, batch), slots)

    return History(states=jax.tree.map(write, history.states, state), t=t)


def _slot(history: History, x, t):
    """x (..., T_H + 1, ...) at the slot of episode step t (...,)."""
    batch = t.ndim
    index = (t % history.t_slots).reshape(t.shape + (1,) * (x.ndim - batch))
    return jnp.take_along_axis(x, index, axis=batch).squeeze(batch)


def detect(history: History, crashed, crash_pose, cfg: SimConfig, floor=0) -> PuzzleFlags:
    """The puzzles of the step from the newest stored state S_t.

    crashed (..., n) bool: vehicles that crashed in that step; crash_pose (..., n, 3): where
    they stopped, the bare simulator's pose after the step (before any respawn). Crashed
    vehicles closer than 2 r there are linked; each connected component is one puzzle's dep
    set (a vehicle that hit a wall alone is a puzzle of one). floor (...,) int: the earliest
    episode step whose stored state is current (after a rewind to t_start, the slots of the
    steps before it hold the abandoned branch), so t_start = max(t - T_H, floor).
    """
    crashed = jnp.asarray(crashed, dtype=bool)
    xy = jnp.asarray(crash_pose)[..., :2]
    gap = jnp.sum((xy[..., :, None, :] - xy[..., None, :, :]) ** 2, axis=-1)
    # the pair was < 2 r apart in the simulator's own arithmetic, maybe fused differently
    near = gap < (2 * cfg.vehicle_radius + LINK_TOLERANCE) ** 2
    link = near & crashed[..., :, None] & crashed[..., None, :]
    n = crashed.shape[-1]
    for _ in range(max(1, (n - 1).bit_length())):
        link = link | jnp.any(link[..., :, :, None] & link[..., None, :, :], axis=-2)
    component = jnp.where(crashed, jnp.argmax(link, axis=-1), -1).astype(jnp.int32)
    t_start = jnp.maximum(history.t - history.t_h, jnp.maximum(floor, 0)).astype(jnp.int32)
    obstacles = history.states.obstacles
    if obstacles is not None:
        obstacles = jax.tree.map(lambda x: _slot(history, x, t_start), obstacles)
    return PuzzleFlags(found=jnp.any(crashed, axis=-1), component=component, t_start=t_start,
                       t=history.t, pose=_slot(history, history.states.pose, t_start),
                       target=_slot(history, history.states.target, t_start),
                       obstacles=obstacles)


def extract_puzzles(flags: PuzzleFlags) -> list[Puzzle]:
    """Host side: one Puzzle per crash component, in the flags' order (time, then environment
    when the flags carry a leading time axis from a chunk; env 0 without batch axes), each
    environment's components by ascending label. The components of all the flags are cut out
    at once, so a chunk's thousands cost a few NumPy calls and one Puzzle each."""
    flags = jax.tree.map(np.asarray, flags)
    n = flags.component.shape[-1]
    found = np.flatnonzero(flags.found)  # flat (time, env) indices
    component = flags.component.reshape(-1, n)[found]  # (F, n)
    ranked = np.sort(component, axis=-1)
    label = (ranked >= 0) & np.concatenate(
        [np.ones((len(found), 1), bool), ranked[:, 1:] != ranked[:, :-1]], axis=-1)
    row, slot = np.nonzero(label)  # one per puzzle, rows in order, labels ascending
    if not row.size:
        return []
    where = found[row]
    dep = component[row] == ranked[row, slot][:, None]  # (P, n)
    pose = flags.pose.reshape(-1, n, 3)[where]
    target = flags.target.reshape(-1, n, 2)[where]
    size = dep.sum(-1)
    mine, theirs = _bounds(size), _bounds(n - size)
    envs = flags.found.shape[-1] if flags.found.ndim else 1
    vehicles, dep_pose, dep_target = np.nonzero(dep)[1], pose[dep], target[dep]
    others = pose[~dep][:, :2]
    walls = _walls(flags.obstacles, where)
    return [Puzzle(env=env, t_start=t_start, t=t, dep=tuple(vehicles[a:b].tolist()),
                   pose=dep_pose[a:b], target=dep_target[a:b], others=others[c:d], walls=w)
            for env, t_start, t, (a, b), (c, d), w in zip(
                (where % envs).tolist(), flags.t_start.reshape(-1)[where].tolist(),
                flags.t.reshape(-1)[where].tolist(), mine, theirs, walls)]


def _walls(obstacles, where: np.ndarray) -> list:
    """Per puzzle (flat flag index `where`), its scene's (segments, discs) without padding."""
    if obstacles is None:
        return [None] * len(where)
    flat = lambda x, *shape: np.asarray(x).reshape((-1,) + shape)[where]
    segments, discs = flat(obstacles.segments, *obstacles.segments.shape[-2:]), flat(
        obstacles.discs, *obstacles.discs.shape[-2:])
    segment_mask = flat(obstacles.segment_mask, obstacles.segment_mask.shape[-1])
    disc_mask = flat(obstacles.disc_mask, obstacles.disc_mask.shape[-1])
    return [(s[m], d[k]) for s, m, d, k in zip(segments, segment_mask, discs, disc_mask)]


def _bounds(sizes: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) of consecutive segments of these sizes (slices are cheaper than np.split)."""
    stop = np.cumsum(sizes)
    return list(zip((stop - sizes).tolist(), stop.tolist()))
