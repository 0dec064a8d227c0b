"""`solve_many`'s engine: every puzzle's depth-first search advanced as one vectorised frontier.

Each round every unfinished search takes one step, and the steps of all searches are a fixed
number of NumPy calls, whatever the number of puzzles: the top nodes not yet expanded are
expanded together (their active vehicles' free trajectories, one row per vehicle, and for
each node the crash flags of its first children in the combined order, one column each);
then every search takes its next child at its top node, pops the node when it has none left,
or stops when the budget is spent. No search keeps Python state per node (the nodes live in
shared arrays), so the cost per puzzle is that of the rows it adds.

Only the first `budget + 2` children of a node are ever looked at (budget = t_max // t_multi
children per search; one more may be the dropped undo child), so a node of 6 vehicles with
46,656 combined actions costs no more than one of 2 vehicles with 36. The arithmetic is that
of `mfsjax.puzzle.lf`, element by element, so each search takes the same steps as
`search._search` alone.

A round's arrays hold a few hundred rows, so a NumPy call's overhead, not its arithmetic, sets
its cost: rows are gathered with `take` (a quarter of the cost of fancy indexing), booleans
counted with `count_nonzero`, and the constants a round compares against are arrays of the
operands' dtype (a Python int beside a float array costs twice the operation).
"""

from __future__ import annotations

import functools

import jax
import numpy as np

from mfsjax.puzzle.actions import ACTIONS, INVERSE, combined_order, queues_in_frame
from mfsjax.puzzle.lf import arc_table, steer_points
from mfsjax.puzzle.visited import state_keys
from mfsjax.sim import dynamics
from mfsjax.sim.config import SimConfig
from mfsjax.sim.obstacles import Obstacles, touches

FAR = 1e9  # where padded obstacles stand: never within reach of a trajectory
RUNNING, SOLVED, FAILED = 0, 1, 2


@functools.cache
def _orders(n_max: int, size: int, length: int):
    """The first `length` combined actions of k = 0..n_max vehicles: positions (n_max + 1,
    length, n_max) (zeros past k and past the last), counts (n_max + 1,) of those that exist,
    and rank (flat) / rank_start (n_max + 1,): rank[rank_start[k] + code] is the column of the
    tuple with code sum(p_i size^i) among the first `length`, else -1."""
    positions = np.zeros((n_max + 1, length, n_max), dtype=np.int64)
    counts = np.zeros(n_max + 1, dtype=np.int64)
    ranks = [np.full(1, -1)]
    for k in range(1, n_max + 1):
        order = combined_order(k, size)
        count = min(len(order), length)
        rows = np.array(order[:count], dtype=np.int64).reshape(count, k)
        positions[k, :count, :k] = rows
        counts[k] = count
        rank = np.full(size ** k, -1, dtype=np.int64)
        rank[rows @ size ** np.arange(k)] = np.arange(count)
        ranks.append(rank)
    start = np.cumsum([0] + [len(r) for r in ranks[:-1]])
    return positions, counts, np.concatenate(ranks), start


@functools.cache
def _pairs(n_max: int):
    """first, second (n_max + 1, P): the slots of each pair i < j of k vehicles; count
    (n_max + 1,)."""
    width = max(1, n_max * (n_max - 1) // 2)
    first = np.zeros((n_max + 1, width), dtype=np.int64)
    second = np.zeros_like(first)
    count = np.zeros(n_max + 1, dtype=np.int64)
    for k in range(n_max + 1):
        i, j = np.triu_indices(k, 1)
        first[k, :len(i)], second[k, :len(j)], count[k] = i, j, len(i)
    return first, second, count


def _segments(counts):
    """(segment of each item, item's index within it, start of each segment) for counts."""
    start = np.cumsum(counts) - counts
    owner = np.repeat(np.arange(len(counts)), counts)
    return owner, np.arange(len(owner)) - start[owner], start


class _Table:
    """Named arrays that share a first axis and grow by doubling; new rows hold each
    column's fill value (name=(shape, dtype[, fill]), fill 0 unless given; None leaves them
    unset, for columns always written before they are read)."""

    def __init__(self, capacity: int, **columns):
        self.size, self.capacity = 0, capacity
        self.fill = {name: spec[2] if len(spec) > 2 else 0 for name, spec in columns.items()}
        self.columns = {name: self._new((capacity,) + spec[0], name, spec[1])
                        for name, spec in columns.items()}
        self.__dict__.update(self.columns)

    def add(self, count: int) -> slice:
        """Rows for `count` new entries (a slice: writing to one is cheaper than to indices)."""
        if self.size + count > self.capacity:
            self.capacity = max(2 * self.capacity, self.size + count)
            for name, old in self.columns.items():
                new = self._new((self.capacity,) + old.shape[1:], name, old.dtype)
                new[:self.size] = old[:self.size]
                self.columns[name] = new
            self.__dict__.update(self.columns)
        self.size += count
        return slice(self.size - count, self.size)

    def _new(self, shape, name, dtype):
        fill = self.fill[name]
        if fill is None:
            return np.empty(shape, dtype)
        return np.zeros(shape, dtype) if fill == 0 else np.full(shape, fill, dtype)


class _Setup:
    """What every round of `solve_frontier` reads and never changes: the search's sizes, the
    combined orders and pairs of up to `width` vehicles, the arcs, the distances that decide a
    crash or an arrival, and the puzzles' targets and obstacles padded to (B, width / M, 2)."""

    def __init__(self, puzzles, cfg: SimConfig, search):
        self.cfg, self.search = cfg, search
        self.sizes = np.array([len(p[0]) for p in puzzles])
        fixed_sizes = np.array([len(p[2]) for p in puzzles])
        self.width = width = int(self.sizes.max())
        self.actions, self.t_multi = actions, t_multi = search.n_actions, search.t_multi
        self.budget = budget = search.t_max // t_multi  # children a search can afford
        # a node's children looked at: the budget is spent before the (budget + 2)th (one
        # more may be the dropped undo child)
        self.length = length = min(budget + 2, actions ** width)
        self.positions, self.counts, self.rank, self.rank_start = _orders(width, actions, length)
        self.first, self.second, self.pair_counts = _pairs(width)
        self.max_depth = budget + 1 if search.horizon is None else search.horizon // t_multi
        self.arcs = np.stack(arc_table(cfg, t_multi))  # (3, 6, S): forward, left, turn
        self.steps = self.arcs.shape[-1]
        # (2, S, 6): sub-steps first, so the reductions over them run on whole rows
        self.sweeps = np.ascontiguousarray(self.arcs[:2].transpose(0, 2, 1))
        self.turns = self.arcs[2].ravel()  # action a's heading change at sub-step i: a S + i
        self.last_step = np.array(self.steps - 1)
        self.threshold = (2 * cfg.vehicle_radius + search.margin) ** 2
        self.reach = (cfg.reach_radius - search.margin) ** 2
        grid = search.visited_grid
        self.cell_size = np.array([grid[0], grid[0], grid[1]])  # prune_visited's cells
        self.limit = cfg.arena_half_size - cfg.vehicle_radius - search.margin
        # no trajectory leaves the disc of this radius around its start (rotation keeps
        # lengths; the slack covers rounding): obstacles and pairs farther apart are never
        # checked
        travel = float(np.hypot(self.arcs[0], self.arcs[1]).max()) + 1e-6
        self.obstacle_reach = (travel + np.sqrt(self.threshold)) ** 2
        self.pair_reach = (2 * travel + np.sqrt(self.threshold)) ** 2

        self.owner_v, self.slot_v, _ = _segments(self.sizes)
        self.target = np.zeros((len(puzzles), width, 2))
        self.target[self.owner_v, self.slot_v] = np.concatenate([p[1] for p in puzzles])
        self.obstacles = np.full((len(puzzles), int(fixed_sizes.max()), 2), FAR)
        if self.obstacles.shape[1]:
            owner_o, slot_o, _ = _segments(fixed_sizes)
            self.obstacles[owner_o, slot_o] = np.concatenate([p[2] for p in puzzles])

        self.walls = _pad_walls([p[3] for p in puzzles])  # the scenes' static obstacles
        self.wall_clearance = cfg.vehicle_radius + search.margin
        self.columns = np.arange(length)
        self.no_column = np.array(-1)
        self.inverse = np.asarray(INVERSE)
        self.place_value = actions ** np.arange(width)  # a combined action's code: sum p_i A^i
        self.sub_steps = np.arange(self.steps)[:, None, None]
        # (width + 1, width, L): the queue position of each slot's action in each child
        self.by_slot = np.ascontiguousarray(self.positions.transpose(0, 2, 1))
        # (width + 1, P, L): a_i A + a_j of pair (i, j)'s queue positions in each child
        counts_k = np.arange(width + 1)[:, None]
        self.pair_code = (self.by_slot[counts_k, self.first] * actions
                          + self.by_slot[counts_k, self.second])
        self.beyond = self.columns >= self.counts[:, None]  # (width + 1, L): past the last action
        self.pair_valid = np.arange(self.first.shape[1]) < self.pair_counts[:, None]
        self.slot_valid = np.arange(width) < np.arange(width + 1)[:, None]


def _pad_walls(walls: list):
    """The puzzles' scene obstacles (NumPy `Obstacles` or None each) padded to one shape
    (B, M, ...) with masked rows; None when no puzzle has any."""
    if all(w is None for w in walls):
        return None
    b = len(walls)
    m = max(w.segments.shape[0] for w in walls if w is not None)
    k = max(w.discs.shape[0] for w in walls if w is not None)
    out = Obstacles(segments=np.zeros((b, m, 4)), segment_mask=np.zeros((b, m), bool),
                    discs=np.ones((b, k, 3)), disc_mask=np.zeros((b, k), bool),
                    map_id=np.zeros(b, np.int32))
    for b, w in enumerate(walls):
        if w is not None:
            ms, ks = w.segments.shape[0], w.discs.shape[0]
            out.segments[b, :ms], out.segment_mask[b, :ms] = w.segments, w.segment_mask
            out.discs[b, :ks], out.disc_mask[b, :ks] = w.discs, w.disc_mask
    return out


class _Searches:
    """The searches' shared state: the node and row tables, and per search its stack of nodes
    (B, depth + 1) and top, status and LF steps; with prune_visited, one set of the states the
    searches have visited (`state_keys`)."""

    def __init__(self, puzzles, setup: _Setup):
        count, width, search = len(puzzles), setup.width, setup.search
        self.nodes = _Table(16 * count, pose=((width, 3), np.float64), active=((width,), bool),
                            action=((width,), np.int64), depth=((), np.int64),
                            owner=((), np.int64), expanded=((), bool), k=((), np.int64),
                            row=((), np.int64), cursor=((), np.int64), undo=((), np.int64, -1),
                            crash=((setup.length,), bool, None))  # new: not expanded, no undo
        self.rows = _Table(32 * count, vehicle=((), np.int64, None),  # written by _expand
                           queue=((setup.actions,), np.int64, None),
                           end=((setup.actions, 3), np.float64, None),
                           arrived=((setup.actions,), bool, None))
        nodes = self.nodes
        nodes.add(count)
        roots = np.arange(count)
        nodes.pose[setup.owner_v, setup.slot_v] = np.concatenate([p[0] for p in puzzles])
        nodes.active[roots] = np.arange(width) < setup.sizes[:, None]
        nodes.action[roots] = -1
        nodes.owner[roots] = roots

        self.stack = np.zeros((count, min(setup.max_depth, setup.budget) + 1), dtype=np.int64)
        self.stack[:, 0] = roots
        self.top = np.zeros(count, dtype=np.int64)
        self.status = np.zeros(count, dtype=np.int8)
        self.lf_steps = np.zeros(count, dtype=np.int64)
        self.visited = None
        if search.prune_visited:
            self.visited = set(state_keys(roots, nodes.pose[roots], nodes.active[roots],
                                          setup.cell_size))


def solve_frontier(puzzles, cfg: SimConfig, search) -> list[tuple]:
    """The searches of puzzles [(pose (n, 3), target (n, 2), obstacles (m, 2))] (arrays,
    copied into float64 tables) under SearchConfig `search` (its trace aside): per puzzle
    (success, actions (steps, n, 2), lf_steps, nodes, depth) as in `search.Plan`."""
    if len(puzzles) == 0:
        return []
    setup = _Setup(puzzles, cfg, search)
    state = _Searches(puzzles, setup)
    run = np.arange(len(puzzles))
    while run.size:
        run = _round(setup, state, run)
    nodes = state.nodes
    owner, depth = nodes.owner[:nodes.size], nodes.depth[:nodes.size]
    expanded = np.bincount(owner[nodes.expanded[:nodes.size]], minlength=len(puzzles))
    deepest = np.zeros(len(puzzles), dtype=np.int64)
    np.maximum.at(deepest, owner, depth)  # the deepest node each search pushed
    return _plans(setup.sizes, state.status, state.stack, state.top, nodes.action,
                  state.lf_steps, expanded, deepest, setup.t_multi)


def _round(setup: _Setup, state: _Searches, run):
    """One step of each running search `run`: back off the nodes at the horizon, expand the
    fresh tops, then take each top's next open child, pop the node with none left, or fail
    where the budget is spent. -> the searches still running."""
    nodes, top, status = state.nodes, state.top, state.status
    ids = state.stack[run, top[run]]
    fresh = ~nodes.expanded[ids]
    deep = fresh & (nodes.depth[ids] >= setup.max_depth)
    if np.count_nonzero(deep):  # a node at the horizon has no children: back to its parent
        top[run[deep]] -= 1
        status[run[deep & (top[run] < 0)]] = FAILED
        run = run[status[run] == RUNNING]
        ids = state.stack[run, top[run]]
        fresh = ~nodes.expanded[ids]
    if np.count_nonzero(fresh):
        _expand(setup, state, ids[fresh])
    go = _choose(setup, state, run, ids)
    if go[0].size:
        _push(setup, state, *go)
    return run[status[run] == RUNNING]


def _choose(setup: _Setup, state: _Searches, run, ids):
    """Move the cursor of each top `ids` of searches `run` past its next open child, counting
    the children tried; fail a search whose budget is spent first, pop a top with no open
    child left (failing an emptied search). -> (run, ids, column) of the children to push."""
    nodes, top, status = state.nodes, state.top, state.status
    cursor, undo = nodes.cursor[ids], nodes.undo[ids]
    columns = setup.columns
    open_ = ~nodes.crash.take(ids, 0) & (columns >= cursor[:, None]) & (columns != undo[:, None])
    has = open_.any(1)
    column = open_.argmax(1)
    stop = np.where(has, column + 1, setup.counts[nodes.k[ids]])
    tried = stop - cursor - ((undo >= cursor) & (undo < stop))
    left_ = (setup.search.t_max - state.lf_steps[run]) // setup.t_multi
    spent = tried > left_  # the budget ends before the child (or the node's last child)
    state.lf_steps[run] += np.minimum(tried, left_) * setup.t_multi
    go = has & ~spent
    nodes.cursor[ids[go]] = column[go] + 1
    back = ~has & ~spent
    height = top[run] - back
    top[run] = height
    status[run[spent | (height < 0)]] = FAILED
    return run[go], ids[go], column[go]


def _expand(setup: _Setup, state: _Searches, ids):
    """Fill the expansion of nodes `ids`: their active vehicles' rows (queue, end pose,
    arrival of each action), the crash flags of their first children, their undo column."""
    nodes = state.nodes
    active = nodes.active.take(ids, 0)
    k = active.sum(1)
    node_r, vehicle = active.nonzero()  # node-major, vehicles ascending
    row_start = np.add.accumulate(k) - k
    slot = np.arange(len(vehicle)) - row_start[node_r]
    parent = ids[node_r]
    owner, start = nodes.owner[parent], nodes.pose[parent, vehicle]  # (V,), (V, 3)
    queue, x, y, presence, arrived, end = _trajectories(setup, start, setup.target[owner, vehicle])
    crash = setup.beyond.take(k, 0)
    wall = _solo_crashes(setup, start, owner, x, y, presence)
    if wall is not None:
        chosen = setup.by_slot[k[node_r], slot]  # (V, L) each row's queue position per child
        crash |= np.logical_or.reduceat(wall[np.arange(len(wall))[:, None], chosen], row_start)
    if setup.width > 1:
        _add_pair_crashes(setup, crash, k, row_start, start, x, y, presence)
    nodes.k[ids], nodes.crash[ids], nodes.expanded[ids] = k, crash, True
    if setup.search.drop_undo:
        nodes.undo[ids] = _undo_columns(setup, nodes, ids, parent, vehicle, queue, k, slot,
                                        row_start)
    new = state.rows.add(len(vehicle))
    nodes.row[ids] = new.start + row_start
    rows = state.rows
    rows.vehicle[new], rows.queue[new], rows.end[new], rows.arrived[new] = (
        vehicle, queue, end, arrived)


def _trajectories(setup: _Setup, start, aim):
    """The free trajectories of vehicles at `start` (V, 3) aiming at `aim` (V, 2), one per
    action of their preference queues: queue (V, A); sub-step positions x, y and presence
    (S, V, A) (present up to the sub-step it arrives at); arrived (V, A); end (V, A, 3)."""
    c, s = np.cos(start[:, 2]), np.sin(start[:, 2])
    steer = steer_points(start, aim, setup.cfg)
    dx, dy = steer[:, 0] - start[:, 0], steer[:, 1] - start[:, 1]
    queue = queues_in_frame(dx * c + dy * s, dy * c - dx * s, setup.cfg, setup.actions)
    ahead, side = setup.sweeps.take(queue, 2)  # (S, V, A) each
    c, s = c[:, None], s[:, None]
    x = start[:, 0, None] + ahead * c - side * s
    y = start[:, 1, None] + ahead * s + side * c
    near_aim = (aim[:, 0, None] - x) ** 2 + (aim[:, 1, None] - y) ** 2 < setup.reach
    arrived = np.logical_or.reduce(near_aim, 0)
    last = np.where(arrived, near_aim.argmax(0), setup.last_step)  # (V, A) sub-step it stops
    presence = setup.sub_steps <= last
    at_last = last * queue.size + np.arange(queue.size).reshape(queue.shape)  # into (S, V, A)
    end = np.empty(queue.shape + (3,))
    end[..., 0], end[..., 1] = x.take(at_last), y.take(at_last)
    end[..., 2] = dynamics.wrap_angle(start[:, 2, None]
                                      + setup.turns.take(queue * setup.steps + last))
    return queue, x, y, presence, arrived, end


def _solo_crashes(setup: _Setup, start, owner, x, y, presence):
    """(V, A): whether each trajectory leaves the walls or meets one of its puzzle's
    obstacles (only the obstacles it can reach from `start` are checked); None where no
    trajectory can."""
    wall = None
    if setup.cfg.walls:
        limit = setup.limit
        wall = np.any(presence & ((np.abs(x) > limit) | (np.abs(y) > limit)), axis=0)
    if setup.walls is not None:  # the scene's own obstacles, per vehicle: (1, V, ...)
        scene = jax.tree.map(lambda a: a[owner][None], setup.walls)
        hit = np.any(presence & touches(x, y, setup.wall_clearance, scene, np), axis=0)
        wall = hit if wall is None else wall | hit
    if setup.obstacles.shape[1]:
        fixed = setup.obstacles[owner]  # (V, M, 2)
        gap = ((fixed - start[:, None, :2]) ** 2).sum(-1)
        close = np.flatnonzero((gap < setup.obstacle_reach).any(1))
        if close.size:
            wall = np.zeros(x.shape[1:], dtype=bool) if wall is None else wall
            fixed = fixed[close][:, None]  # (C, 1, M, 2)
            near = ((x[:, close, :, None] - fixed[..., 0]) ** 2
                    + (y[:, close, :, None] - fixed[..., 1]) ** 2 < setup.threshold).any(-1)
            wall[close] |= np.any(presence[:, close] & near, axis=0)
    return wall


def _add_pair_crashes(setup: _Setup, crash, k, row_start, start, x, y, presence):
    """Flag in crash (N, L) the children where a pair of the node's vehicles meets (only the
    pairs that start within reach of each other are checked)."""
    node_p, pair = setup.pair_valid.take(k, 0).nonzero()  # node-major
    if not node_p.size:
        return
    k_p, base = k[node_p], row_start[node_p]
    ri, rj = base + setup.first[k_p, pair], base + setup.second[k_p, pair]
    gap = start.take(ri, 0)[:, :2] - start.take(rj, 0)[:, :2]
    near = (np.add.reduce(gap * gap, 1) < setup.pair_reach).nonzero()[0]
    if not near.size:
        return
    if near.size < len(ri):
        node_p, pair, k_p, ri, rj = node_p[near], pair[near], k_p[near], ri[near], rj[near]
    dx = x.take(ri, 1)[..., None] - x.take(rj, 1)[:, :, None]  # (S, P, A, A)
    dy = y.take(ri, 1)[..., None] - y.take(rj, 1)[:, :, None]
    both = presence.take(ri, 1)[..., None] & presence.take(rj, 1)[:, :, None]
    meets = np.logical_or.reduce((dx * dx + dy * dy < setup.threshold) & both, 0)  # (P, A, A)
    hits = meets.reshape(len(ri), -1)[np.arange(len(ri))[:, None], setup.pair_code[k_p, pair]]
    new_node = np.ones(len(node_p), dtype=bool)  # each node's first checked pair
    np.not_equal(node_p[1:], node_p[:-1], out=new_node[1:])
    first = new_node.nonzero()[0]
    crash[node_p[first]] |= np.logical_or.reduceat(hits, first)


def _undo_columns(setup: _Setup, nodes, ids, parent, vehicle, queue, k, slot, row_start):
    """(N,): the column of the child that exactly retraces each node's move (every vehicle
    takes its parent action's inverse), -1 where there is none (roots, or beyond `length`)."""
    match = queue == setup.inverse[nodes.action[parent, vehicle], None]
    found = np.logical_and.reduceat(np.logical_or.reduce(match, 1), row_start)
    code = np.add.reduceat(match.argmax(1) * setup.place_value[slot], row_start)
    code *= found
    return np.where(found & (nodes.depth[ids] > 0), setup.rank[setup.rank_start[k] + code],
                    setup.no_column)


def _push(setup: _Setup, state: _Searches, run, ids, column):
    """Take child `column` of nodes `ids`, the tops of searches `run` (with prune_visited,
    not where its state was visited before)."""
    nodes, rows = state.nodes, state.rows
    k = nodes.k[ids]
    which, slot = setup.slot_valid.take(k, 0).nonzero()
    r = nodes.row[ids][which] + slot
    p = setup.positions[k[which], column[which], slot]
    vehicle = rows.vehicle[r]
    pose, active = nodes.pose.take(ids, 0), nodes.active.take(ids, 0)
    action = np.empty(active.shape, np.int64)
    action.fill(-1)
    pose[which, vehicle] = rows.end[r, p]
    active[which, vehicle] = ~rows.arrived[r, p]
    action[which, vehicle] = rows.queue[r, p]
    if state.visited is not None:
        fresh = _unvisited(setup, state.visited, run, pose, active)
        if not fresh.all():
            run, ids, pose, active, action = (a[fresh] for a in (run, ids, pose, active, action))
    new = nodes.add(len(run))
    depth = nodes.depth[ids] + 1
    nodes.pose[new], nodes.active[new], nodes.action[new] = pose, active, action
    nodes.depth[new], nodes.owner[new] = depth, run
    state.top[run] += 1
    state.stack[run, state.top[run]] = np.arange(new.start, new.stop)
    state.status[run[~np.logical_or.reduce(active, 1)]] = SOLVED


def _unvisited(setup: _Setup, visited: set, run, pose, active) -> np.ndarray:
    """(G,) bool: whether each new state of searches `run` (one each) is one its search has
    not visited (each is marked visited)."""
    keys = state_keys(run, pose, active, setup.cell_size)
    seen = np.fromiter(map(visited.__contains__, keys), bool, len(keys))
    visited.update(keys)
    return ~seen


def _plans(sizes, status, stack, top, action, lf_steps, expanded, deepest, t_multi):
    solved = np.flatnonzero(status == SOLVED)
    moves = None
    if solved.size:
        chosen = action[stack[solved, 1:top[solved].max() + 1]]  # (solved, depth, width)
        moves = np.where((chosen >= 0)[..., None], ACTIONS[chosen], 0.0)
        moves = np.repeat(moves, t_multi, axis=1)
    where = np.full(len(sizes), -1)
    where[solved] = np.arange(solved.size)
    plans = []
    for n, depth, spent, count, deep, at in zip(
            sizes.tolist(), top.tolist(), lf_steps.tolist(), expanded.tolist(),
            deepest.tolist(), where.tolist()):
        if at >= 0:
            plans.append((True, moves[at, :depth * t_multi, :n], spent, count, depth))
        else:
            plans.append((False, np.zeros((0, n, 2)), spent, count, deep))
    return plans
