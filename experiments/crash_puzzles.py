"""The search options on real crash puzzles rather than Table 1's random scenes.

Puzzles are captured from mfs rollouts of the paper preset (every crash searched, E
environments, the actor's own sampled actions) for each actor in `actors` ("" is a fresh
actor; a path is a saved actor.msgpack, such as a half-trained SAC's), then every captured
puzzle is solved under each option set at t_max 100 (the training budget), with the other
vehicles absent from the search and frozen in it. Reported per actor, option set and
neighbour mode: success rate, mean LF steps per puzzle and search time per puzzle (the whole
batch through `solve_many` in this process, best of `repeats`).

`python -m experiments.run experiment=crash_puzzles experiment.actors='["",<run>/actor.msgpack]'`
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from experiments.conf import ExperimentConfig, to_dataclass
from mfsjax.puzzle import solve_many
from mfsjax.puzzle_capture import capture
from mfsjax.sim import SimConfig
from mfsjax.tables import markdown_table
from mfsjax.validation import require

OPTIONS = {f"{n} actions{', drop_undo' if undo else ''}{', prune_visited' if visited else ''}":
           {"n_actions": n, "drop_undo": undo, "prune_visited": visited}
           for n, undo, visited in itertools.product((6, 3), (False, True), (False, True))}


@dataclass
class Config(ExperimentConfig):
    name: str = "crash_puzzles"
    actors: list[str] = field(default_factory=lambda: [""])  # "": a fresh actor
    num_envs: int = 128
    cycles: int = 2  # rollout cycles captured per actor
    t_max: int = 100
    repeats: int = 3  # timings per option set (the best is reported)


def measure(puzzles: list, sim_cfg: SimConfig, options: dict, frozen: bool, t_max: int,
            repeats: int) -> dict:
    """Success rate, LF steps and search time per puzzle of one option set."""
    tasks = [(p.pose, p.target, p.others if frozen else None) for p in puzzles]
    best = np.inf
    for _ in range(repeats):
        started = time.perf_counter()
        plans = solve_many(tasks, sim_cfg.lf(), t_max=t_max, **options)
        best = min(best, time.perf_counter() - started)
    solved = np.array([plan.success for plan in plans])
    steps = np.array([plan.lf_steps for plan in plans], float)
    return {"success_rate": float(solved.mean()), "lf_steps": float(steps.mean()),
            "lf_steps_solved": float(steps[solved].mean()) if solved.any() else None,
            "ms_per_puzzle": 1e3 * best / len(puzzles)}


def run(cfg, run_dir: Path) -> dict:
    exp = cfg.experiment
    require(bool(exp.actors) and not any(a and not Path(a).is_file() for a in exp.actors),
            "experiment", "actors", list(exp.actors), "a non-empty list of '' (a fresh actor) "
            "or saved actor.msgpack paths")
    sim_cfg = to_dataclass(SimConfig, cfg.sim)
    rows = []
    for actor in exp.actors:
        puzzles = [p for batch in capture(sim_cfg, actor, exp.num_envs, exp.cycles, cfg.seed)
                   for p in batch]
        sizes = np.bincount([len(p.dep) for p in puzzles], minlength=sim_cfg.n_vehicles + 1)
        for (label, options), frozen in itertools.product(OPTIONS.items(), (False, True)):
            rows.append({"actor": actor or "fresh", "options": label, **options,
                         "lf_neighbours": "frozen" if frozen else "absent",
                         "puzzles": len(puzzles), "dep_sizes": sizes.tolist(),
                         **measure(puzzles, sim_cfg, options, frozen, exp.t_max,
                                   exp.repeats)})
    print(table(rows))
    return {"rows": rows, "t_max": exp.t_max, "num_envs": exp.num_envs, "cycles": exp.cycles}


def table(rows: list[dict]) -> str:
    header = ["actor", "search", "neighbours", "puzzles", "success", "LF steps",
              "LF steps (solved)", "ms / puzzle"]
    fmt = lambda x, spec: "-" if x is None else format(x, spec)
    return markdown_table(header, [
        [Path(r["actor"]).parent.name or r["actor"], r["options"], r["lf_neighbours"],
         str(r["puzzles"]), f"{r['success_rate']:.1%}", f"{r['lf_steps']:.1f}",
         fmt(r["lf_steps_solved"], ".1f"), f"{r['ms_per_puzzle']:.3f}"] for r in rows])
