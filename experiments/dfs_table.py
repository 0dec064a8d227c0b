"""Paper Table 1 (V.C): success rate and mean LF steps of the depth-first puzzle search for
n_vehicles 2-6 x t_multi 1, 2, 3, at the paper's budget t_max = 10^4 and at the default 100.

Scene distribution. The paper says only "random scenarios"; the authors' search script draws
each one with the environment's random reset, so the default `scene=reset` is
`mfsjax.sim.reset` with n vehicles: uniform poses and headings in the [-2, 2]^2 arena,
vehicles 3 r apart, each target at least 0.6 m from its vehicle and 3 r from other targets.
Such scenes mix interacting and independent vehicles, and targets behind or inside a turning
circle need manoeuvres. `scene=crossing` (`mfsjax.sim.crossing_scene`: every direct path
crosses the centre) is a harder, all-interacting alternative. The same scenes (seeded by
`seed` and n) serve every t_multi, budget and variant, so the cells compare paired.

Each cell reports the rate, the mean LF steps over the solved puzzles (as the paper does) and
over all, and speed: the search's own wall time per puzzle, puzzles and LF steps per second.
`lf_steps` is the paper's count (t_multi per tried child); the search evaluates them through
one vectorised expansion per node (mfsjax.puzzle.lf), so LF steps per second is that rate.
Variants: `paper` (the default search: 6 actions, the 100-step plan horizon), `code` (the
authors' 3 actions per vehicle and dropping the undoing child), `visited` (visited-state
pruning), `unbounded` (no plan horizon, as in the authors' code); each changes only what it
names. The budget t_max counts LF steps (the authors' code counted search iterations). A
separate single-process timing gives ms per 2- and 3-vehicle puzzle at t_multi 2, t_max 100,
the default search inside training.
"""

from __future__ import annotations

import dataclasses
import json
import multiprocessing
import time
from dataclasses import dataclass, field
from pathlib import Path

import jax
import numpy as np
from matplotlib.figure import Figure
from tqdm import tqdm

from experiments.conf import ExperimentConfig, to_dataclass
from mfsjax import sim
from mfsjax.puzzle import SearchConfig, solve
from mfsjax.sim.layouts import scene_record
from mfsjax.validation import require_all

PAPER = {  # Table 1: t_multi -> rate and mean steps for n = 2..6 (t_max = 10^4)
    1: ((0.98, 0.95, 0.91, 0.86, 0.78), (25.0, 51.1, 126.5, 295.8, 489.3)),
    2: ((0.96, 0.92, 0.83, 0.74, 0.63), (21.9, 37.0, 66.3, 118.2, 241.4)),
    3: ((0.81, 0.59, 0.42, 0.29, 0.20), (34.4, 53.0, 84.4, 139.3, 255.2)),
}
VARIANTS = {
    "paper": {},
    "code": {"n_actions": 3, "drop_undo": True},
    "visited": {"prune_visited": True},
    "mfs": {"drop_undo": True, "prune_visited": True},  # MFSConfig's default search
    "unbounded": {"horizon": None},
}
SCENES = {"reset": sim.reset, "crossing": sim.crossing_scene}


@dataclass
class Config(ExperimentConfig):
    name: str = "dfs_table"
    scenes: int = 200  # puzzle scenes per cell
    scene: str = "reset"  # "reset" (random training scenes) or "crossing"
    vehicles: list[int] = field(default_factory=lambda: [2, 3, 4, 5, 6])
    t_multi: list[int] = field(default_factory=lambda: [1, 2, 3])
    budgets: list[int] = field(default_factory=lambda: [10_000, 100])  # t_max values
    variants: list[str] = field(default_factory=lambda: list(VARIANTS))
    workers: int = 2  # processes solving cells in parallel
    timing_scenes: int = 200  # puzzles per vehicle count in the single-process timing
    plot: bool = True


def _validate(exp) -> None:
    positive = lambda values: len(values) > 0 and all(v >= 1 for v in values)
    checks = [
        ("scenes", exp.scenes, exp.scenes >= 1, ">= 1"),
        ("scene", exp.scene, exp.scene in SCENES, f"one of {sorted(SCENES)}"),
        ("vehicles", list(exp.vehicles), positive(exp.vehicles), "a non-empty list of ints >= 1"),
        ("t_multi", list(exp.t_multi), positive(exp.t_multi), "a non-empty list of ints >= 1"),
        ("budgets", list(exp.budgets), positive(exp.budgets), "a non-empty list of ints >= 1"),
        ("variants", list(exp.variants), len(exp.variants) > 0 and set(exp.variants) <= set(
            VARIANTS), f"a non-empty list from {list(VARIANTS)}"),
        ("workers", exp.workers, exp.workers >= 1, ">= 1"),
        ("timing_scenes", exp.timing_scenes, exp.timing_scenes >= 0, ">= 0"),
    ]
    require_all("experiment", checks)


def make_scenes(sim_cfg: sim.SimConfig, scene: str, count: int, seed: int, n: int):
    """(pose (count, n, 3), target (count, n, 2)) as float64, one key per scene, and each
    scene's walls (segments, discs) where sim.scene has maps (None per scene otherwise)."""
    cfg = sim_cfg.replace(n_vehicles=n)
    keys = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), n), count)
    states = jax.jit(jax.vmap(SCENES[scene], in_axes=(0, None)), static_argnums=1)(keys, cfg)
    walls = [None] * count
    if states.obstacles is not None:
        o = sim.to_numpy(states).obstacles
        walls = [(o.segments[i][o.segment_mask[i]], o.discs[i][o.disc_mask[i]])
                 for i in range(count)]
    return np.asarray(states.pose, np.float64), np.asarray(states.target, np.float64), walls


def solve_cell(task):
    """Worker: solve one cell's puzzles -> (task key, per-puzzle outcomes)."""
    key, pose, target, walls, cfg, options = task
    rows = []
    for p, t, w in zip(pose, target, walls):
        start = time.perf_counter()
        plan = solve(p, t, cfg, walls=w, **options)
        rows.append((plan.success, plan.lf_steps, plan.nodes, plan.depth,
                     time.perf_counter() - start))
    return key, rows


def summarise(rows, t_multi: int, n: int) -> dict:
    success, lf_steps, nodes, depth, wall = (np.array(c) for c in zip(*rows))
    rate, steps = PAPER.get(t_multi, ((None,) * 5, (None,) * 5))
    index = n - 2 if 2 <= n <= 6 else None
    solved = lf_steps[success]
    return {
        "rate": float(success.mean()),
        "mean_lf_steps": float(solved.mean()) if solved.size else None,
        "mean_lf_steps_all": float(lf_steps.mean()),
        "p99_lf_steps_solved": float(np.percentile(solved, 99)) if solved.size else None,
        "mean_nodes": float(nodes.mean()),
        "mean_depth_solved": float(depth[success].mean()) if solved.size else None,
        "ms_per_puzzle": float(1e3 * wall.mean()),
        "puzzles_per_s": float(len(wall) / wall.sum()),
        "solved_per_s": float(success.sum() / wall.sum()),
        "lf_steps_per_s": float(lf_steps.sum() / wall.sum()),
        "paper_rate": rate[index] if index is not None else None,
        "paper_steps": steps[index] if index is not None else None,
    }


def timing(sim_cfg, scene, count, seed) -> dict:
    """Single-process wall time of the default search (t_multi 2, t_max 100) per puzzle."""
    out = {}
    for n in (2, 3):
        pose, target, walls = make_scenes(sim_cfg, scene, count, seed + 1, n)
        _, rows = solve_cell((None, pose, target, walls, sim_cfg.replace(n_vehicles=n), {}))
        wall = np.array([r[4] for r in rows])
        out[f"ms_per_puzzle_{n}_vehicles"] = float(1e3 * wall.mean())
        out[f"p95_ms_{n}_vehicles"] = float(1e3 * np.percentile(wall, 95))
        out[f"lf_steps_per_s_{n}_vehicles"] = float(sum(r[1] for r in rows) / wall.sum())
    return out


def format_table(cells: list[dict], variant: str, t_max: int, vehicles, t_multis) -> str:
    lookup = {(c["n_vehicles"], c["t_multi"]): c for c in cells
              if c["variant"] == variant and c["t_max"] == t_max}
    fmt = lambda r, s: f"{r:.2f}/{s:6.1f}" if s is not None else f"{r:.2f}/   -  "
    lines = [f"Table 1 [{variant}, t_max={t_max}]: rate/mean LF steps, ours (paper at 10^4)",
             " n | " + " | ".join(f"t_multi={t:<18d}" for t in t_multis)]
    for n in vehicles:
        row = []
        for t in t_multis:
            c = lookup[(n, t)]
            paper = (fmt(c["paper_rate"], c["paper_steps"]) if c["paper_rate"] is not None
                     else "     -     ")
            row.append(f"{fmt(c['rate'], c['mean_lf_steps'])} ({paper})")
        lines.append(f"{n:2d} | " + " | ".join(row))
    return "\n".join(lines)


def plot(cells: list[dict], t_max: int, variants, t_multis, path: Path) -> None:
    fig = Figure(figsize=(4 * len(t_multis), 6), layout="constrained")
    axes = fig.subplots(2, len(t_multis), squeeze=False)
    for col, t in enumerate(t_multis):
        for variant in variants:
            mine = sorted((c for c in cells if c["variant"] == variant and c["t_max"] == t_max
                           and c["t_multi"] == t), key=lambda c: c["n_vehicles"])
            ns = [c["n_vehicles"] for c in mine]
            axes[0, col].plot(ns, [c["rate"] for c in mine], "o-", label=variant)
            axes[1, col].plot(ns, [c["mean_lf_steps"] or np.nan for c in mine], "o-",
                              label=variant)
        if t in PAPER:
            axes[0, col].plot(range(2, 7), PAPER[t][0], "k--", label="paper (10^4)")
            axes[1, col].plot(range(2, 7), PAPER[t][1], "k--", label="paper (10^4)")
        axes[0, col].set(title=f"t_multi = {t}, t_max = {t_max}", ylim=(0, 1.02),
                         ylabel="success rate")
        axes[1, col].set(xlabel="vehicles", ylabel="mean LF steps (solved)", yscale="log")
    axes[0, 0].legend(fontsize=8)
    fig.savefig(path, dpi=110)


def run(cfg, run_dir: Path) -> dict:
    exp = cfg.experiment
    _validate(exp)
    sim_cfg = to_dataclass(sim.SimConfig, cfg.sim).lf()
    vehicles, t_multis = list(exp.vehicles), list(exp.t_multi)
    budgets, variants = list(exp.budgets), list(exp.variants)
    for t in t_multis:
        for b in budgets:
            for v in variants:
                SearchConfig(t_multi=t, t_max=b, **VARIANTS[v])  # fail before any work
    start = time.perf_counter()
    tasks = []
    for n in vehicles:
        pose, target, walls = make_scenes(sim_cfg, exp.scene, exp.scenes, cfg.seed, n)
        for v in variants:
            for b in budgets:
                for t in t_multis:
                    options = dict(VARIANTS[v], t_multi=t, t_max=b)
                    tasks.append(((v, b, n, t), pose, target, walls,
                                  sim_cfg.replace(n_vehicles=n), options))
    tasks.sort(key=lambda task: -task[0][1] * task[0][2])  # big cells first: better balance
    if exp.workers > 1:
        with multiprocessing.get_context("spawn").Pool(exp.workers) as pool:
            done = list(tqdm(pool.imap_unordered(solve_cell, tasks), total=len(tasks),
                             desc="dfs_table cells"))
    else:
        done = [solve_cell(task) for task in tqdm(tasks, desc="dfs_table cells")]
    cells = []
    for (v, b, n, t), rows in sorted(done):
        cell = {"variant": v, "t_max": b, "n_vehicles": n, "t_multi": t}
        cell.update(summarise(rows, t, n))
        cells.append(cell)
    table_s = time.perf_counter() - start
    speed = timing(sim_cfg, exp.scene, exp.timing_scenes, cfg.seed) if exp.timing_scenes else {}
    tables = [format_table(cells, v, b, vehicles, t_multis) for v in variants for b in budgets]
    print("\n\n".join(tables))
    if speed:
        print("default search (t_multi 2, t_max 100), one process: " + ", ".join(
            f"{k} {value:.3g}" for k, value in speed.items()))
    at_least_paper = {
        f"{v}@{b}": all(c["rate"] >= c["paper_rate"] for c in cells
                        if c["variant"] == v and c["t_max"] == b and c["paper_rate"] is not None)
        for v in variants for b in budgets}
    print("success rate >= the paper's in every cell: " + json.dumps(at_least_paper))
    plots = []
    if exp.plot:
        for b in budgets:
            path = run_dir / f"dfs_table_t{b}.png"
            plot(cells, b, variants, t_multis, path)
            plots.append(str(path))
    return {
        "scene": exp.scene, "scenes_per_cell": exp.scenes, "seed": cfg.seed,
        "world": scene_record(sim_cfg),  # sim.scene and its parameters
        "variants": {v: VARIANTS[v] for v in variants},
        "search_defaults": dataclasses.asdict(SearchConfig()),
        "paper_table_t_max_10000": {str(t): {"rate": r, "steps": s} for t, (r, s) in
                                    PAPER.items()},
        "cells": cells, "tables": tables, "speed": speed, "at_least_paper_rate": at_least_paper,
        "table_wall_s": table_s, "workers": exp.workers, "plots": plots,
    }
