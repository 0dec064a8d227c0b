"""The local puzzle solver: depth-first search on the low-fidelity simulator (paper IV.B, Fig. 6).

From the puzzle's state the search takes children in the combined-action order (ascending sum
of queue positions, the all-prior child first); a child repeats its combined action t_multi LF
steps; a child in which vehicles crash is pruned; a vehicle that arrives is parked (it leaves
the world, as in the bare simulator); the search succeeds when every vehicle has arrived and
fails when the budget t_max of LF steps is spent, when the tree is exhausted, or never goes
deeper than the plan horizon. The defaults are the paper's algorithm; the options are the
improvements the `dfs_table` experiment reports separately.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from mfsjax.puzzle.actions import ACTION_SETS, ACTIONS, INVERSE, combined_order
from mfsjax.puzzle.lf import Expansion, child_state, crashes, expand_many
from mfsjax.puzzle.vector_dfs import solve_frontier
from mfsjax.puzzle.visited import state_key as _key
from mfsjax.sim.config import SimConfig
from mfsjax.sim.obstacles import make_obstacles
from mfsjax.validation import checker

_check = checker("SearchConfig")
# below this many puzzles the generators are faster: a frontier round costs a fixed ~200 NumPy
# calls, so one puzzle alone runs cheaper as a generator
FRONTIER_MIN = 2
_NO_OBSTACLES = np.zeros((0, 2))


@dataclass(frozen=True)
class SearchConfig:
    """Settings of the depth-first search; the defaults are the paper's algorithm.

    horizon: the longest plan in MDP steps (a node at depth d has children only while
    (d + 1) * t_multi <= horizon); 100 is the paper preset's episode length, which a plan
    must fit in; None is unbounded, as in the authors' code. n_actions 6 = {forward,
    backward} x {left, straight, right} (Figure 5); 3 = the authors' code, the prior and the
    two other steering choices at its speed sign. drop_undo: skip the child that exactly
    retraces its parent's move (every vehicle reverses its speed under the same lock), as the
    authors' code does.
    prune_visited: skip a child whose state (each vehicle's pose on a grid of visited_grid
    metres and radians, and which vehicles are parked) was reached before. margin: see
    `mfsjax.puzzle.lf.expand`. record: keep every tried child in Plan.trace, for drawing.
    """

    t_multi: int = 2
    t_max: int = 100  # budget in LF steps; each tried child costs t_multi
    n_actions: int = 6
    horizon: int | None = 100
    drop_undo: bool = False
    prune_visited: bool = False
    visited_grid: tuple[float, float] = (0.05, 0.1)
    margin: float = 1e-4
    record: bool = False

    def __post_init__(self) -> None:
        for name in ("t_multi", "t_max"):
            value = getattr(self, name)
            _check(isinstance(value, int) and not isinstance(value, bool) and value >= 1,
                     name, value, "an int >= 1")
        _check(self.n_actions in ACTION_SETS, "n_actions", self.n_actions,
                 f"one of {ACTION_SETS}")
        _check(self.horizon is None or (isinstance(self.horizon, int) and self.horizon >= 1),
                 "horizon", self.horizon, "None or an int >= 1")
        _check(len(self.visited_grid) == 2 and all(g > 0 for g in self.visited_grid),
                 "visited_grid", self.visited_grid, "two cell sizes > 0 (metres, radians)")
        object.__setattr__(self, "visited_grid", tuple(self.visited_grid))  # Hydra's list too
        _check(isinstance(self.margin, (int, float)) and 0 <= self.margin < 0.1, "margin",
                 self.margin, "a number in [0, 0.1) metres")


class SearchEdge(NamedTuple):
    """One child the search tried (recorded with record=True)."""

    depth: int  # depth of the parent node
    start: np.ndarray  # (n, 3) parent poses
    end: np.ndarray  # (n, 3) poses after the child's t_multi steps
    moving: np.ndarray  # (n,) bool: vehicles not parked at the parent
    outcome: str  # "crash" (pruned), "visited" (pruned), "open" (pushed) or "success"


class Plan(NamedTuple):
    """The search's answer for one puzzle."""

    success: bool
    actions: np.ndarray  # (steps, n, 2) each vehicle's action per MDP step; zeros once parked
    lf_steps: int  # LF steps spent (t_multi per tried child)
    nodes: int  # nodes expanded (children generated), the root included
    depth: int  # search actions in the plan; on failure the deepest node reached
    trace: list[SearchEdge] | None  # every tried child, in order, with record=True


class _Node:
    __slots__ = ("pose", "active", "depth", "action", "expansion", "order", "cursor", "undo")

    def __init__(self, pose, active, depth, action):
        self.pose, self.active, self.depth, self.action = pose, active, depth, action
        self.expansion: Expansion | None = None
        self.cursor = 0


def solve(pose, target, cfg: SimConfig, t_multi: int = 2, t_max: int = 100,
          obstacles=None, walls=None, **options) -> Plan:
    """Depth-first search for a crash-free plan that brings every vehicle to its target.

    pose (n, 3), target (n, 2) are the puzzle's vehicles at t_start; cfg is their LF
    SimConfig (cfg.n_vehicles == n, usually `SimConfig(...).lf()`). obstacles (m, 2): fixed
    discs of the vehicles' radius a plan must not touch (the puzzle's other vehicles, frozen).
    walls: the scene's static obstacles as (segments (M, 4), discs (K, 3)), or None.
    options: the other fields of SearchConfig.
    """
    n = cfg.n_vehicles
    if np.shape(pose) != (n, 3) or np.shape(target) != (n, 2):
        raise ValueError(f"pose {np.shape(pose)} and target {np.shape(target)}: allowed "
                         f"({n}, 3) and ({n}, 2) for cfg.n_vehicles={n}")
    return solve_many([(pose, target, obstacles, walls)], cfg, t_multi, t_max, **options)[0]


def solve_many(puzzles, cfg: SimConfig, t_multi: int = 2, t_max: int = 100,
               **options) -> list[Plan]:
    """`solve` of many puzzles, (pose (n, 3), target (n, 2)[, obstacles (m, 2) or None[, walls
    (segments, discs) or None]]) each
    with its own n (cfg's n_vehicles is ignored): the searches advance in lockstep as one
    vectorised frontier (`mfsjax.puzzle.vector_dfs`), a round of all of them a fixed number of
    NumPy calls, so a chunk's thousands of puzzles cost tens of microseconds each. Each search
    takes the same steps as alone. With record=True (the trace), or fewer than FRONTIER_MIN
    puzzles, the searches run as generators instead (`solve_generators`), the same plans."""
    search = SearchConfig(t_multi=t_multi, t_max=t_max, **options)
    parsed = [parse_puzzle(index, puzzle) for index, puzzle in enumerate(puzzles)]
    if search.record or len(parsed) < FRONTIER_MIN:
        return solve_generators(parsed, cfg, search)
    return [Plan(*fields, None) for fields in solve_frontier(parsed, cfg, search)]


def parse_puzzle(index: int, puzzle) -> tuple:
    """(pose, target[, obstacles]) -> arrays (pose (n, 3), target (n, 2), obstacles (m, 2)),
    checked, in the dtype given: the frontier converts them to float64 in one copy per
    chunk, the generators one by one."""
    pose, target, *fixed = puzzle
    pose, target = np.asarray(pose), np.asarray(target)
    walls = fixed[1] if len(fixed) > 1 and fixed[1] is not None else None
    if walls is not None:
        walls = make_obstacles(*walls, xp=np)
    if pose.ndim != 2 or pose.shape[1] != 3 or target.shape != (len(pose), 2):
        raise ValueError(f"puzzle {index}: pose {pose.shape} and target {target.shape}: "
                         f"allowed (n, 3) and (n, 2)")
    obstacles = fixed[0] if fixed and fixed[0] is not None else _NO_OBSTACLES
    obstacles = np.asarray(obstacles)
    if obstacles.ndim != 2 or obstacles.shape[1] < 2:
        raise ValueError(f"puzzle {index}: obstacles {obstacles.shape}: allowed (m, 2)")
    return pose, target, obstacles[:, :2], walls


def solve_generators(puzzles, cfg: SimConfig, search: SearchConfig) -> list[Plan]:
    """The parsed puzzles' searches as `_search` generators, the nodes they expand in one
    round simulated by one `expand_many`: record=True's path, and the reference the frontier
    is tested against."""
    plans: list[Plan | None] = [None] * len(puzzles)
    searches, pending = {}, {}  # index -> its search; index -> its expansion request

    def resume_search(index, expansion):
        try:
            pending[index] = searches[index].send(expansion)
        except StopIteration as stop:
            plans[index] = stop.value
            pending.pop(index, None)

    for index, (*arrays, walls) in enumerate(puzzles):
        searches[index] = _search(*(np.asarray(a, dtype=np.float64) for a in arrays), walls,
                                  search)
        resume_search(index, None)
    while pending:
        requests = list(pending.items())
        expansions = expand_many([request for _, request in requests], cfg, search.t_multi,
                                 search.margin, search.n_actions)
        for (index, _), expansion in zip(requests, expansions):
            resume_search(index, expansion)
    return plans


def _search(pose, target, obstacles, walls, search: SearchConfig):
    """The search of one puzzle as a generator: it yields each node's expansion request
    (pose, target, vehicles, None for the preference queues, obstacles, walls), is sent the
    Expansion, and returns the Plan."""
    n, t_multi, t_max = len(pose), search.t_multi, search.t_max
    max_depth = math.inf if search.horizon is None else search.horizon // t_multi
    root = _Node(pose, np.ones(n, dtype=bool), 0, None)
    stack = [root]
    visited = {_key(root.pose, root.active, search.visited_grid)}
    trace = [] if search.record else None
    lf_steps = nodes = deepest = 0
    while stack:
        node = stack[-1]
        if node.expansion is None:
            if node.depth >= max_depth:
                stack.pop()
                continue
            node.expansion = yield _request(node, target, obstacles, walls)
            _set_order(node, search)
            nodes += 1
        positions = _next_child(node)
        if positions is None:
            stack.pop()
            continue
        if lf_steps + t_multi > t_max:
            break
        lf_steps += t_multi
        crashed = crashes(node.expansion, positions)
        if crashed and trace is None:
            continue
        child_pose, child_active = child_state(node.expansion, positions, node.pose,
                                               node.active)
        outcome = "crash" if crashed else "open"
        if not crashed and search.prune_visited:
            key = _key(child_pose, child_active, search.visited_grid)
            outcome = "visited" if key in visited else outcome
            visited.add(key)
        if not child_active.any() and outcome == "open":
            outcome = "success"
        if trace is not None:
            trace.append(SearchEdge(node.depth, node.pose, child_pose, node.active, outcome))
        if outcome in ("crash", "visited"):
            continue
        action = np.full(n, -1)
        action[node.expansion.vehicles] = node.expansion.queue[
            np.arange(len(positions)), positions]
        stack.append(_Node(child_pose, child_active, node.depth + 1, action))
        deepest = max(deepest, node.depth + 1)
        if outcome == "success":
            return Plan(True, _plan_actions(stack[1:], t_multi), lf_steps, nodes,
                        len(stack) - 1, trace)
    return Plan(False, np.zeros((0, n, 2)), lf_steps, nodes, deepest, trace)


def _request(node: _Node, target, obstacles, walls) -> tuple:
    """The node's expansion request for `expand_many`: its active vehicles, their preference
    queues, the fixed obstacles."""
    return node.pose, target, np.flatnonzero(node.active), None, obstacles, walls


def _set_order(node: _Node, search: SearchConfig) -> None:
    """The expanded node's child order, and the child that undoes its move (drop_undo)."""
    vehicles = node.expansion.vehicles
    node.order = combined_order(len(vehicles), search.n_actions)
    node.undo = None
    if search.drop_undo and node.action is not None:
        queue = node.expansion.queue.tolist()
        undo = [INVERSE[node.action[i]] for i in vehicles]
        if all(u in q for u, q in zip(undo, queue)):
            node.undo = tuple(q.index(u) for u, q in zip(undo, queue))


def _next_child(node: _Node) -> tuple[int, ...] | None:
    while node.cursor < len(node.order):
        positions = node.order[node.cursor]
        node.cursor += 1
        if positions != node.undo:
            return positions
    return None


def _plan_actions(path: list[_Node], t_multi: int) -> np.ndarray:
    moves = np.stack([np.where((node.action >= 0)[:, None], ACTIONS[node.action], 0.0)
                      for node in path])
    return np.repeat(moves, t_multi, axis=0)
