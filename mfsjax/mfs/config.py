"""The settings of methods mfs and expert (`MFSConfig`, its search preset `MFS_SEARCH`) and the
check of the ones that are valid alone but not with the run's (`check_mfs`)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from mfsjax.puzzle import T_H, SearchConfig
from mfsjax.validation import ConfigError, checker, is_int

SEARCH_WINDOWS = ("crash", "start")
SEARCH_FADES = ("cycle", "reaches")
FAILED_SEARCH = ("stand", "retry")
LF_NEIGHBOURS = ("absent", "frozen")


_check = checker("MFSConfig")


# the search that solved the most real crash puzzles at t_max 100 (experiment crash_puzzles)
MFS_SEARCH = SearchConfig(drop_undo=True, prune_visited=True)


@dataclass(frozen=True)
class MFSConfig:
    """Settings of the methods `mfs` and `expert` (method `sac` ignores them).

    search: the DFS's settings; by default the paper's t_multi 2, t_max 100 and Figure 5's six
    actions with drop_undo and prune_visited, which solved 98-99% of real crash puzzles
    against 76-80% for the paper's plain search (SearchConfig()); n_actions=3 and drop_undo
    are the authors' code. Its horizon, the longest plan in MDP steps, must be an int here
    (plans have a fixed buffer).
    search_once_per_window: after a rewind for a crash at episode step t, crashes at steps
    <= t of that episode start no search (as the authors' code). Without it an environment
    whose plan crashes again the same way is searched again from the same restored state,
    gets the same plan and can be rewound forever (seen with 3 vehicles, all in the
    puzzle), so a cycle need not end. workers: processes solving
    the puzzles of one chunk when it has at least parallel_min of them (-1: one per CPU, but
    one fewer with overlap_search, whose rollout keeps a CPU busy; 0 or 1, the default: in
    this process, since a batch's vectorised search pays per round, not per puzzle, and
    halving the batch over two processes made it slower).
    search_decay: the search gate of the authors' code; a crash the window allows starts a
    search with probability exp(-search_decay * cycle / cycles), else it stands as an
    ordinary crash (0: every crash is searched). search_fade: what the gate fades over;
    "cycle", training's progress in cycles as above; "reaches", the policy's measured
    progress, p = exp(-search_decay * reached), reached being the share of vehicles that
    reached their target in the stored episodes (a moving average over about 10 cycles),
    so the search stays while the policy still fails to arrive. search_window: which crashes
    a window covers: "crash", those up to the rewound crash's step; "start", those at steps t with
    t - t_h - 1 <= the last search's t_start (-1 at an episode's start), as the authors'
    code. failed_search: "stand", the crash of a failed search stands; "retry", it is dropped,
    every vehicle goes back one step and draws a fresh action, and the crashed vehicles are
    marked: the next crash of a marked vehicle stands. lf_neighbours: "absent", the search
    sees the dep vehicles only; "frozen", the other vehicles too, fixed at their t_start
    positions. open_loop_plans: a dep vehicle follows its plan for the plan's whole length
    (the authors' code) instead of handing back to the policy when it arrives or crashes.
    overlap_search: let the next chunk run while the host searches; it pays where the rollout
    runs on an accelerator, but on a CPU-only machine the search takes the cores the rollout
    needs, so it is off by default (docs/performance.md has the timings).
    expert_path: an actor saved by a previous run (its run directory's actor.msgpack), required
    by method=expert; its dep vehicles then follow the expert's mean action for
    expert_horizon steps after the rewind, or until they arrive or crash (100: the longest
    plan a DFS with the default t_max can return).
    """

    chunk_steps: int = 0  # HF steps between the points where a chunk may end; 0: see chunk_length
    t_h: int = T_H  # back steps: t_start = t - t_h
    keep_crash_transitions: bool = False  # store the transitions a rewind drops
    search_once_per_window: bool = True
    run_ahead: int = 1  # episodes an environment may work ahead of the cycle's (0: it waits)
    search_decay: float = 11.513  # p = 0.1 at 20% of training, 1e-5 at the end
    search_fade: str = "cycle"
    search_window: str = "crash"
    failed_search: str = "stand"
    lf_neighbours: str = "absent"
    open_loop_plans: bool = False
    search: SearchConfig = MFS_SEARCH  # a mapping of its fields is converted
    overlap_search: bool = False  # decide a chunk's puzzles while the next chunk runs
    workers: int = 0
    parallel_min: int = 16
    expert_path: str = ""
    expert_horizon: int = 100

    def __post_init__(self) -> None:
        for name, low in (("chunk_steps", 0), ("t_h", 0), ("run_ahead", 0), ("workers", -1),
                          ("parallel_min", 1), ("expert_horizon", 1)):
            value = getattr(self, name)
            _check(is_int(value) and value >= low, name, value, f"an int >= {low}")
        for name, allowed in (("search_fade", SEARCH_FADES), ("search_window", SEARCH_WINDOWS),
                              ("failed_search", FAILED_SEARCH), ("lf_neighbours", LF_NEIGHBOURS)):
            value = getattr(self, name)
            _check(value in allowed, name, value, f"one of {allowed}")
        _check(isinstance(self.search_decay, (int, float)) and not isinstance(
            self.search_decay, bool) and 0 <= self.search_decay < math.inf, "search_decay",
            self.search_decay, "a finite number >= 0")
        for name in ("keep_crash_transitions", "search_once_per_window", "overlap_search",
                     "open_loop_plans"):
            _check(isinstance(getattr(self, name), bool), name, getattr(self, name),
                     "True or False")
        _check(isinstance(self.expert_path, str), "expert_path", self.expert_path,
                 "a file path (str)")
        if isinstance(self.search, Mapping):  # from Hydra or a checkpoint's record
            try:
                object.__setattr__(self, "search", SearchConfig(**self.search))
            except ConfigError as error:
                raise error.within("MFSConfig.search") from None
        _check(isinstance(self.search, SearchConfig), "search", self.search,
               "a SearchConfig or a mapping of its fields")
        _check(is_int(self.search.horizon), "search.horizon", self.search.horizon,
               "an int >= 1 (a plan's buffer is that long)")

    def chunk_length(self, num_envs: int, max_steps: int) -> int:
        """The steps between the points where a chunk may end: chunk_steps, or by default a
        whole episode for one environment (its pause ends a chunk anyway) and 5 steps for more
        (a paused environment idles until the next such point and, with overlap_search,
        through the next chunk). A chunk ends at such a point only if some environment is
        paused there, so a stretch without searches is one chunk."""
        return self.chunk_steps or (max_steps if num_envs == 1 else 5)

    def plan_horizon(self, max_steps: int) -> int:
        """The longest plan kept: a plan spends t_multi LF steps per t_multi MDP steps, so it
        is at most t_max steps long, and at most the search horizon and the episode."""
        return min(self.search.t_max, self.search.horizon, max_steps)

    def replace(self, **changes) -> MFSConfig:
        return dataclasses.replace(self, **changes)


def check_mfs(method: str, mfs_cfg: MFSConfig, steps_per_cycle: int, max_steps: int,
              buffer_size: int, num_envs: int, n_vehicles: int) -> None:
    """Settings of an mfs or expert run that are valid alone but not together."""
    if not isinstance(mfs_cfg, MFSConfig):
        raise ConfigError("", "mfs_cfg", mfs_cfg, "an MFSConfig")
    rows = (mfs_cfg.t_h + 1) * num_envs * n_vehicles
    if mfs_cfg.keep_crash_transitions and buffer_size < rows:
        raise ConfigError("SACConfig", "buffer_size", buffer_size,
                          f">= the rows one rewind stores at most ((t_h + 1) * num_envs * "
                          f"n_vehicles = {rows})", context=" with keep_crash_transitions")
    if steps_per_cycle != max_steps:
        raise ConfigError("TrainConfig", "steps_per_cycle", steps_per_cycle,
                          f"sim.max_steps ({max_steps}), a cycle is one episode of each "
                          f"environment", context=f" for method={method!r}")
    if method == "expert" and not Path(mfs_cfg.expert_path).is_file():
        raise ConfigError("MFSConfig", "expert_path", mfs_cfg.expert_path,
                          "the path of an actor saved by a previous run (its run directory's "
                          "actor.msgpack), which method='expert' needs")
