"""Pictures of a search: every child it tried, and the plan it found (Figure 6 as paths)."""

from __future__ import annotations

import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from mfsjax.puzzle.search import Plan
from mfsjax.sim.config import SimConfig
from mfsjax.sim.numpy_sim import np_make_state, np_step
from mfsjax.sim.render import VEHICLE_COLOURS, draw_state

OUTCOME_STYLE = {"open": ("0.55", 0.5), "crash": ("tab:red", 0.35),
                 "visited": ("tab:olive", 0.35), "success": ("tab:green", 0.9)}


def plan_path(plan: Plan, pose, target, cfg: SimConfig) -> np.ndarray:
    """(steps + 1, n, 3) poses of the plan replayed step by step in the NumPy LF twin."""
    state = np_make_state(pose, target)
    poses = [state.pose]
    for action in plan.actions:
        state, _ = np_step(state, action, cfg)
        poses.append(state.pose)
    return np.stack(poses)


def draw_search(plan: Plan, pose, target, cfg: SimConfig, ax: Axes | None = None,
                title: str | None = None) -> Figure:
    """The puzzle at t_start, each tried child as a segment per moving vehicle (grey pushed,
    red crashed, olive already visited) and the plan's path in each vehicle's colour.

    plan must come from `solve(..., record=True)`; cfg is the puzzle's LF config.
    """
    if plan.trace is None:
        raise ValueError("plan.trace is None: draw_search needs solve(..., record=True)")
    figure = draw_state(np_make_state(pose, target), cfg, ax, rays=False, title=title)
    ax = figure.axes[0] if ax is None else ax
    for outcome, (colour, alpha) in OUTCOME_STYLE.items():
        segments = [np.stack([edge.start[i, :2], edge.end[i, :2]])
                    for edge in plan.trace if edge.outcome == outcome
                    for i in np.flatnonzero(edge.moving)]
        if segments:
            ax.add_collection(LineCollection(segments, colors=colour, alpha=alpha, lw=0.7,
                                             zorder=2, gid=f"search:{outcome}"))
    if plan.success:
        path = plan_path(plan, pose, target, cfg)
        for i in range(path.shape[1]):
            colour = VEHICLE_COLOURS[i % len(VEHICLE_COLOURS)]
            ax.plot(path[:, i, 0], path[:, i, 1], color=colour, lw=2.0, zorder=4, gid="plan")
    return figure
