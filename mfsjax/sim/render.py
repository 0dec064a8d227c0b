"""Pictures of the simulator: a state as a matplotlib figure, an episode as a GIF or MP4.

Drawing happens on the host with the NumPy twin's lidar, so it needs no compile, and on bare
matplotlib Figures (no pyplot), so it needs no display or GUI backend. Every artist
carries a `gid` saying what it shows ("vehicle:<status>", "heading", "target", "link", "rays",
"crash", "arena") so that tests and users can find them.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np
from matplotlib import animation
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.colors import to_rgba
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Rectangle

from mfsjax.sim.config import SimConfig
from mfsjax.sim.laser import ray_angles
from mfsjax.sim.numpy_sim import np_lidar, to_numpy
from mfsjax.sim.state import SimState, StepInfo

VEHICLE_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink",
                   "tab:olive", "tab:cyan", "tab:gray", "tab:red")
STATUS_STYLE = {  # status -> (face alpha, edge colour, hatch)
    "active": (1.0, "black", None),
    "arrived": (0.3, "tab:green", None),
    "crashed": (0.3, "tab:red", "xxxx"),
    "inactive": (0.2, "gray", "////"),
}


def vehicle_status(active, crashed=None, arrived=None) -> list[str]:
    """Per-vehicle status for drawing: "active", "crashed", "arrived" (parked) or "inactive".

    active, crashed, arrived: (n,) bool. Without flags an inactive vehicle is just "inactive"
    (the state alone cannot tell a crash from an arrival).
    """
    active = np.asarray(active, dtype=bool)
    crashed = np.zeros_like(active) if crashed is None else np.asarray(crashed, dtype=bool)
    arrived = np.zeros_like(active) if arrived is None else np.asarray(arrived, dtype=bool)
    return ["crashed" if c else "arrived" if a else "active" if on else "inactive"
            for on, c, a in zip(active, crashed, arrived)]


def draw_state(state: SimState, cfg: SimConfig, ax: Axes | None = None, *, crashed=None,
               arrived=None, rays: bool = True, title: str | None = None) -> Figure:
    """Draw one scene (no batch axes) and return the figure it is on.

    Vehicles are discs of vehicle_radius with a heading line, each linked by a dashed line to
    its target (a cross of the same colour, with a circle of reach_radius). Active vehicles
    cast their cfg.n_laser rays to the lidar reading. crashed/arrived: optional (n,) bool
    flags, e.g. accumulated from StepInfo; crashed vehicles are red-hatched, parked ones green.
    """
    state = to_numpy(state)
    if state.pose.ndim != 2:
        raise ValueError(f"state.pose has shape {state.pose.shape}: draw_state needs one scene "
                         f"(n, 3); index the batch or time axis first")
    if ax is None:
        ax = Figure(figsize=(4, 4), layout="constrained").add_subplot()
    status = vehicle_status(state.active, crashed, arrived)
    a = cfg.arena_half_size
    ax.add_patch(Rectangle((-a, -a), 2 * a, 2 * a, fill=False, edgecolor="black", lw=1.0,
                           gid="arena"))
    if state.obstacles is not None:
        a = max(a, _draw_obstacles(ax, state.obstacles))
    if rays and cfg.n_laser > 0:
        ax.add_collection(_ray_lines(state, cfg, len(status)))
    for i, (pose, target, how) in enumerate(zip(state.pose, state.target, status)):
        _draw_vehicle(ax, pose, target, how, _colour(i), cfg)
    margin = 2 * cfg.vehicle_radius
    ax.set_xlim(-a - margin, a + margin)
    ax.set_ylim(-a - margin, a + margin)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7)
    if title is not None:
        ax.set_title(title, fontsize=9)
    return ax.figure


def _draw_obstacles(ax: Axes, obstacles) -> float:
    """Segments as dark walls, discs as grey pillars (gid "obstacles"); returns the largest
    coordinate drawn, so that a map bigger than the arena stays in view."""
    segments = obstacles.segments[obstacles.segment_mask]
    discs = obstacles.discs[obstacles.disc_mask]
    ax.add_collection(LineCollection(segments.reshape(-1, 2, 2), colors="0.25", linewidths=2.5,
                                     gid="obstacles"))
    for x, y, r in discs:
        ax.add_patch(Circle((x, y), r, facecolor="0.6", edgecolor="0.25", gid="obstacles"))
    reach = [np.abs(segments).max(initial=0.0)]
    if len(discs):
        reach.append((np.abs(discs[:, :2]) + discs[:, 2:]).max())
    return float(max(reach))


def _ray_lines(state: SimState, cfg: SimConfig, n: int) -> LineCollection:
    """One segment per ray of each active vehicle, from its centre to the lidar reading;
    rays that hit something are drawn stronger than those that read laser_range."""
    ranges = np_lidar(state, cfg)  # (n, k)
    angle = state.pose[:, 2:3] + ray_angles(cfg.n_laser)  # (n, k)
    start = np.broadcast_to(state.pose[:, None, :2], angle.shape + (2,))
    end = start + ranges[..., None] * np.stack([np.cos(angle), np.sin(angle)], axis=-1)
    colour = np.array([to_rgba(_colour(i)) for i in range(n)])[:, None, :].repeat(
        cfg.n_laser, axis=1)  # (n, k, 4)
    colour[..., 3] = np.where(ranges < cfg.laser_range, 0.6, 0.1)
    keep = state.active
    return LineCollection(np.stack([start, end], axis=-2)[keep].reshape(-1, 2, 2),
                          colors=colour[keep].reshape(-1, 4), linewidths=0.5, zorder=1,
                          gid="rays")


def _colour(i: int) -> str:
    return VEHICLE_COLOURS[i % len(VEHICLE_COLOURS)]


def _draw_vehicle(ax: Axes, pose, target, status: str, colour: str, cfg: SimConfig) -> None:
    alpha, edge, hatch = STATUS_STYLE[status]
    x, y, theta = pose
    r = cfg.vehicle_radius
    ax.add_patch(Circle((target[0], target[1]), cfg.reach_radius, fill=False, edgecolor=colour,
                        lw=0.8, ls=":", gid="target"))
    ax.plot([target[0]], [target[1]], marker="x", color=colour, ms=5, gid="target")
    if status in ("active", "inactive"):
        ax.plot([x, target[0]], [y, target[1]], color=colour, lw=0.8, ls="--", alpha=0.6,
                gid="link")
    ax.add_patch(Circle((x, y), r, facecolor=to_rgba(colour, alpha), edgecolor=edge,
                        hatch=hatch, lw=1.2, zorder=3, gid=f"vehicle:{status}"))
    ax.plot([x, x + r * np.cos(theta)], [y, y + r * np.sin(theta)], color="black", lw=1.5,
            zorder=4, gid="heading")
    if status == "crashed":
        ax.plot([x], [y], marker="X", color="tab:red", ms=8, zorder=5, gid="crash")


def episode_flags(infos: StepInfo) -> tuple[np.ndarray, np.ndarray]:
    """(T, n) crashed and arrived flags per frame from the StepInfo of each step.

    infos[t] is the step taken from frame t (what `lax.scan` emits as (state, info)), so frame
    t marks the vehicles that crashed or arrived in an earlier step.
    """
    def before(events):
        events = np.asarray(events, dtype=bool)
        return np.concatenate([np.zeros_like(events[:1]),
                               np.logical_or.accumulate(events, axis=0)[:-1]])
    return before(infos.crashed), before(infos.arrived)


def save_episode(states: SimState, cfg: SimConfig, path, infos: StepInfo | None = None,
                 fps: int = 10, dpi: int = 80, rays: bool = True) -> Path:
    """Write an episode, states with a leading time axis (T, n, ...), as a GIF or an MP4.

    The format follows the suffix: .gif uses Pillow, .mp4 needs ffmpeg on the PATH.
    infos: optional StepInfo with the same time axis, to mark crashed and parked vehicles.
    """
    path = Path(path)
    writer = _writer(path.suffix.lower(), fps)
    states = to_numpy(states)
    frames = states.pose.shape[0]
    crashed, arrived = episode_flags(infos) if infos is not None else (None, None)
    figure = Figure(figsize=(4, 4.2), dpi=dpi)
    ax = figure.add_axes((0.01, 0.01, 0.98, 0.92))  # fixed layout, no ticks: faster frames

    def draw(t):
        ax.clear()
        frame = jax.tree.map(lambda x: x[t], states)
        draw_state(frame, cfg, ax, crashed=None if crashed is None else crashed[t],
                   arrived=None if arrived is None else arrived[t], rays=rays,
                   title=f"step {t}")
        ax.set_axis_off()
        return []

    path.parent.mkdir(parents=True, exist_ok=True)
    animation.FuncAnimation(figure, draw, frames=frames, blit=False).save(path, writer=writer,
                                                                          dpi=dpi)
    return path


def save_gif(states: SimState, cfg: SimConfig, path, infos: StepInfo | None = None,
             fps: int = 10, dpi: int = 80, rays: bool = True) -> Path:
    """save_episode to a .gif file (the suffix is forced)."""
    return save_episode(states, cfg, Path(path).with_suffix(".gif"), infos, fps, dpi, rays)


def mp4_available() -> bool:
    return animation.writers.is_available("ffmpeg")


def _writer(suffix: str, fps: int) -> animation.AbstractMovieWriter:
    if suffix == ".gif":
        return animation.PillowWriter(fps=fps)
    if suffix == ".mp4":
        if not mp4_available():
            raise RuntimeError("writing .mp4 needs ffmpeg on the PATH; save a .gif instead")
        return animation.FFMpegWriter(fps=fps)
    raise ValueError(f"episode file suffix {suffix!r} is invalid: allowed '.gif' or '.mp4'")
