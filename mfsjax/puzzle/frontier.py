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
"""

from __future__ import annotations

import functools

import numpy as np

from mfsjax.puzzle.actions import ACTIONS, INVERSE, _prior, _queue_table, combined_order
from mfsjax.puzzle.lf import arc_table
from mfsjax.sim import dynamics
from mfsjax.sim.config import SimConfig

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


def _queues(x, y, cfg: SimConfig, n_actions: int) -> np.ndarray:
    """`preference_queues` from the targets' (x ahead, y left) in the vehicles' frames."""
    speed, steer = _prior(x, y, cfg)
    return _queue_table(n_actions)[speed + 1, steer + 1, np.where(y >= 0, 2, 0)]


def _segments(counts):
    """(segment of each item, item's index within it, start of each segment) for counts."""
    start = np.cumsum(counts) - counts
    owner = np.repeat(np.arange(len(counts)), counts)
    return owner, np.arange(len(owner)) - start[owner], start


class _Table:
    """Named arrays that share a first axis and grow by doubling; new rows hold each
    column's fill value (name=(shape, dtype[, fill]), fill 0 unless given)."""

    def __init__(self, capacity: int, **columns):
        self.size, self.capacity = 0, capacity
        self.fill = {name: spec[2] if len(spec) > 2 else 0 for name, spec in columns.items()}
        self.columns = {name: self._new((capacity,) + spec[0], name, spec[1])
                        for name, spec in columns.items()}
        self.__dict__.update(self.columns)

    def add(self, count: int) -> np.ndarray:
        if self.size + count > self.capacity:
            self.capacity = max(2 * self.capacity, self.size + count)
            for name, old in self.columns.items():
                new = self._new((self.capacity,) + old.shape[1:], name, old.dtype)
                new[:self.size] = old[:self.size]
                self.columns[name] = new
            self.__dict__.update(self.columns)
        ids = np.arange(self.size, self.size + count)
        self.size += count
        return ids

    def _new(self, shape, name, dtype):
        fill = self.fill[name]  # zeros are allocated lazily, so a generous capacity is free
        return np.zeros(shape, dtype) if fill == 0 else np.full(shape, fill, dtype)


def state_key(pose, active, grid) -> tuple:
    """A state's key for prune_visited: which vehicles are active and their cells."""
    cell = np.floor(pose[active] / (grid[0], grid[0], grid[1])).astype(np.int64)
    return (active.tobytes(), cell.tobytes())


def solve_frontier(puzzles, cfg: SimConfig, search) -> list[tuple]:
    """The searches of puzzles [(pose (n, 3), target (n, 2), obstacles (m, 2))] (float64
    arrays) under SearchConfig `search` (its trace aside): per puzzle (success, actions
    (steps, n, 2), lf_steps, nodes, depth) as in `search.Plan`."""
    count = len(puzzles)
    if count == 0:
        return []
    sizes = np.array([len(p[0]) for p in puzzles])
    fixed_sizes = np.array([len(p[2]) for p in puzzles])
    width = int(sizes.max())
    actions, t_multi = search.n_actions, search.t_multi
    budget = search.t_max // t_multi  # children a search can afford
    length = min(budget + 2, actions ** width)  # a node's children looked at; the budget
    # is spent before the (budget + 2)th (one more may be the dropped undo child)
    positions, counts, rank, rank_start = _orders(width, actions, length)
    first, second, pair_counts = _pairs(width)
    max_depth = budget + 1 if search.horizon is None else search.horizon // t_multi
    arcs = np.stack(arc_table(cfg, t_multi))  # (3, 6, S): forward, left, turn
    steps = arcs.shape[-1]
    threshold = (2 * cfg.vehicle_radius + search.margin) ** 2
    reach = (cfg.reach_radius - search.margin) ** 2
    limit = cfg.arena_half_size - cfg.vehicle_radius - search.margin
    # no trajectory leaves the disc of this radius around its start (rotation keeps lengths;
    # the slack covers rounding): obstacles and pairs farther apart are never checked
    travel = float(np.hypot(arcs[0], arcs[1]).max()) + 1e-6

    owner_v, slot_v, _ = _segments(sizes)
    target = np.zeros((count, width, 2))
    target[owner_v, slot_v] = np.concatenate([p[1] for p in puzzles])
    obstacles = np.full((count, int(fixed_sizes.max()), 2), FAR)
    if obstacles.shape[1]:
        owner_o, slot_o, _ = _segments(fixed_sizes)
        obstacles[owner_o, slot_o] = np.concatenate([p[2] for p in puzzles])

    nodes = _Table(16 * count, pose=((width, 3), np.float64), active=((width,), bool),
                   action=((width,), np.int64), depth=((), np.int64), owner=((), np.int64),
                   expanded=((), bool), k=((), np.int64), row=((), np.int64),
                   cursor=((), np.int64), undo=((), np.int64, -1),
                   crash=((length,), bool))  # a new node: not expanded, cursor 0, no undo
    rows = _Table(32 * count, vehicle=((), np.int64), queue=((actions,), np.int64),
                  end=((actions, 3), np.float64), arrived=((actions,), bool))
    roots = nodes.add(count)
    nodes.pose[owner_v, slot_v] = np.concatenate([p[0] for p in puzzles])
    nodes.active[roots] = np.arange(width) < sizes[:, None]
    nodes.action[roots] = -1
    nodes.owner[roots] = roots

    stack = np.zeros((count, min(max_depth, budget) + 1), dtype=np.int64)
    stack[:, 0] = roots
    top = np.zeros(count, dtype=np.int64)
    status = np.zeros(count, dtype=np.int8)
    lf_steps = np.zeros(count, dtype=np.int64)
    expanded = np.zeros(count, dtype=np.int64)
    deepest = np.zeros(count, dtype=np.int64)
    visited = None
    if search.prune_visited:
        visited = [{state_key(nodes.pose[b, :n], nodes.active[b, :n], search.visited_grid)}
                   for b, n in enumerate(sizes.tolist())]
    columns = np.arange(length)
    sub_steps = np.arange(steps)
    by_slot = np.ascontiguousarray(positions.transpose(0, 2, 1))  # (width + 1, width, L)
    beyond = columns >= counts[:, None]  # (width + 1, L): past the last combined action
    pair_valid = np.arange(first.shape[1]) < pair_counts[:, None]
    slot_valid = np.arange(width) < np.arange(width + 1)[:, None]
    obstacle_reach = (travel + np.sqrt(threshold)) ** 2

    def expand(ids):
        """Fill the expansion of nodes `ids` (their active vehicles' rows, crash flags,
        undo column)."""
        active = nodes.active[ids]
        k = active.sum(1)
        node_r, vehicle = np.nonzero(active)  # node-major, vehicles ascending
        row_start = np.cumsum(k) - k
        slot = np.arange(len(vehicle)) - row_start[node_r]
        parent = ids[node_r]
        start = nodes.pose[parent, vehicle]  # (V, 3)
        aim = target[nodes.owner[parent], vehicle]  # (V, 2)
        c, s = np.cos(start[:, 2]), np.sin(start[:, 2])
        dx, dy = aim[:, 0] - start[:, 0], aim[:, 1] - start[:, 1]
        queue = _queues(dx * c + dy * s, dy * c - dx * s, cfg, actions)  # `preference_queues`
        ahead, side, turned = arcs[:, queue]  # (V, A, S) each
        c, s = c[:, None, None], s[:, None, None]
        x = start[:, 0, None, None] + ahead * c - side * s
        y = start[:, 1, None, None] + ahead * s + side * c
        near_aim = (aim[:, 0, None, None] - x) ** 2 + (aim[:, 1, None, None] - y) ** 2 < reach
        arrived = near_aim.any(-1)
        last = np.where(arrived, near_aim.argmax(-1), steps - 1)  # (V, A) sub-step it stops at
        presence = sub_steps <= last[..., None]
        wall = np.zeros(queue.shape, dtype=bool)
        if cfg.walls:
            wall = np.any(presence & ((np.abs(x) > limit) | (np.abs(y) > limit)), axis=-1)
        if obstacles.shape[1]:
            fixed = obstacles[nodes.owner[parent]]  # (V, M, 2)
            gap = ((fixed - start[:, None, :2]) ** 2).sum(-1)
            close = np.flatnonzero((gap < obstacle_reach).any(1))
            if close.size:
                fixed = fixed[close][:, None, None]  # (C, 1, 1, M, 2)
                near = ((x[close][..., None] - fixed[..., 0]) ** 2
                        + (y[close][..., None] - fixed[..., 1]) ** 2 < threshold).any(-1)
                wall[close] |= np.any(presence[close] & near, axis=-1)
        at = np.arange(last.size) * steps + last.ravel()
        end = np.stack([x.ravel()[at], y.ravel()[at], dynamics.wrap_angle(
            start[:, 2, None] + turned.reshape(-1)[at].reshape(last.shape)).ravel()], -1)

        # crash flags of the first `length` children: a wall or obstacle, or a pair that meets
        chosen = by_slot[k[node_r], slot]  # (V, L) each row's queue position per child
        crash = np.logical_or.reduceat(wall[np.arange(len(wall))[:, None], chosen],
                                       row_start) | beyond[k]
        if width > 1 and k.max() > 1:
            node_p, pair = np.nonzero(pair_valid[k])  # node-major
            ri = row_start[node_p] + first[k[node_p], pair]
            rj = ri + (second - first)[k[node_p], pair]
            dx = x[ri][:, :, None] - x[rj][:, None, :]  # (P, A, A, S)
            dy = y[ri][:, :, None] - y[rj][:, None, :]
            both = presence[ri][:, :, None] & presence[rj][:, None, :]
            meets = np.any((dx * dx + dy * dy < threshold) & both, axis=-1)  # (P, A, A)
            hits = meets[np.arange(len(ri))[:, None], chosen[ri], chosen[rj]]  # (P, L)
            count_p = pair_counts[k]
            paired = np.flatnonzero(count_p)
            crash[paired] |= np.logical_or.reduceat(hits, (np.cumsum(count_p) - count_p)[paired])
        nodes.k[ids], nodes.crash[ids], nodes.expanded[ids] = k, crash, True
        if search.drop_undo:
            inverse = np.asarray(INVERSE)[nodes.action[parent, vehicle]]
            match = queue == inverse[:, None]
            found = np.logical_and.reduceat(match.any(1), row_start)
            code = np.add.reduceat(match.argmax(1) * actions ** slot, row_start)
            code = np.where(found, code, 0)
            nodes.undo[ids] = np.where(found & (nodes.depth[ids] > 0),
                                       rank[rank_start[k] + code], -1)
        new = rows.add(len(vehicle))
        nodes.row[ids] = new[row_start]
        rows.vehicle[new], rows.queue[new], rows.end[new], rows.arrived[new] = (
            vehicle, queue, end.reshape(queue.shape + (3,)), arrived)

    def push(run, ids, column):
        """Take child `column` of nodes `ids`, the tops of searches `run`."""
        k = nodes.k[ids]
        which, slot = np.nonzero(slot_valid[k])
        r = nodes.row[ids][which] + slot
        p = positions[k[which], column[which], slot]
        vehicle = rows.vehicle[r]
        pose, active = nodes.pose[ids], nodes.active[ids]
        action = np.full(active.shape, -1)
        pose[which, vehicle] = rows.end[r, p]
        active[which, vehicle] = ~rows.arrived[r, p]
        action[which, vehicle] = rows.queue[r, p]
        if visited is not None:
            fresh = np.ones(len(run), dtype=bool)
            for g, (b, n) in enumerate(zip(run.tolist(), sizes[run].tolist())):
                state = state_key(pose[g, :n], active[g, :n], search.visited_grid)
                fresh[g] = state not in visited[b]
                visited[b].add(state)
            run, ids, pose, active, action = (a[fresh] for a in (run, ids, pose, active, action))
        new = nodes.add(len(run))
        depth = nodes.depth[ids] + 1
        nodes.pose[new], nodes.active[new], nodes.action[new] = pose, active, action
        nodes.depth[new], nodes.owner[new] = depth, run
        top[run] += 1
        stack[run, top[run]] = new
        deepest[run] = np.maximum(deepest[run], depth)
        status[run[~active.any(1)]] = SOLVED

    run = np.arange(count)
    while run.size:
        ids = stack[run, top[run]]
        fresh = ~nodes.expanded[ids]
        deep = fresh & (nodes.depth[ids] >= max_depth)
        if deep.any():  # a node at the horizon has no children: back to its parent
            top[run[deep]] -= 1
            status[run[deep & (top[run] < 0)]] = FAILED
            run = run[status[run] == RUNNING]
            ids = stack[run, top[run]]
            fresh = ~nodes.expanded[ids]
        if fresh.any():
            expand(ids[fresh])
            expanded[run[fresh]] += 1
        cursor, undo = nodes.cursor[ids], nodes.undo[ids]
        open_ = ~nodes.crash[ids] & (columns >= cursor[:, None]) & (columns != undo[:, None])
        has = open_.any(1)
        column = open_.argmax(1)
        stop = np.where(has, column + 1, counts[nodes.k[ids]])
        tried = stop - cursor - ((undo >= cursor) & (undo < stop))
        left_ = (search.t_max - lf_steps[run]) // t_multi
        spent = tried > left_  # the budget ends before the child (or the node's last child)
        lf_steps[run] += np.minimum(tried, left_) * t_multi
        status[run[spent]] = FAILED
        back = ~has & ~spent
        top[run[back]] -= 1
        status[run[back & (top[run] < 0)]] = FAILED
        go = has & ~spent
        if go.any():
            nodes.cursor[ids[go]] = column[go] + 1
            push(run[go], ids[go], column[go])
        run = run[status[run] == RUNNING]

    return _plans(sizes, status, stack, top, nodes.action, lf_steps, expanded,
                  deepest, t_multi)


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
    for b, (n, depth, spent, count, deep, at) in enumerate(zip(
            sizes.tolist(), top.tolist(), lf_steps.tolist(), expanded.tolist(),
            deepest.tolist(), where.tolist())):
        if at >= 0:
            plans.append((True, moves[at, :depth * t_multi, :n], spent, count, depth))
        else:
            plans.append((False, np.zeros((0, n, 2)), spent, count, deep))
    return plans
