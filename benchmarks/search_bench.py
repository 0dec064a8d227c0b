"""Milliseconds per puzzle of the batched search (`solve_many`) on real crash puzzles, beside
the generator search it replaced and the one-by-one `solve`, in one run.

    python -m benchmarks.search_bench                       # capture E = 256, 1 cycle, then time
    python -m benchmarks.search_bench --save /tmp/p.npz     # ... and keep the puzzles
    python -m benchmarks.search_bench --puzzles /tmp/p.npz  # time saved puzzles
    python -m benchmarks.search_bench --quick               # 400 puzzles, 1 round
    python -m benchmarks.search_bench --envs 1024 --save /tmp/p1024.npz  # ~7,000 puzzles
    python -m benchmarks.search_bench --puzzles /tmp/p1024.npz --options mfs --before mfsjax_old

Puzzles are every crash of `--cycles` mfs cycles of the paper preset with E environments and
a fresh actor (`mfsjax.puzzle_capture.capture`, the puzzles MFS searches while training;
E = 256 for one cycle gives ~1,500, mostly of 2 vehicles). Each is searched at t_multi 2,
t_max 100 under the default options (the paper's), the authors' (n_actions 3, drop_undo) and
`MFSConfig`'s (`mfsjax.mfs.MFS_SEARCH`: drop_undo, prune_visited), the other vehicles absent or
frozen (fixed obstacles). Engines, interleaved within each
round so other load on the machine hurts them alike (the per-chunk ones take turns at every
chunk):

- solve_many: the vectorised frontier (`mfsjax.puzzle.vector_dfs`) over the whole set;
- generators: `search.solve_generators` over the whole set, the lockstep generator search
  that was solve_many before the frontier (record=True's path now);
- solve alone: `solve` per puzzle on the first `--alone` puzzles;
- with the capture's chunk batches (the solve calls of the rollout, ~165 puzzles each at
  E = 1024): solve_many and the generators per chunk batch, as training calls them, and
  with --before PKG the solve_many of PKG, an importable copy of an older mfsjax (every
  `mfsjax` in it renamed PKG).

Reported: the best round's wall and CPU ms per puzzle, puzzles per second, the speed-up of
solve_many over the others, and whether all engines gave the same plans (success, LF steps,
nodes, depth, actions). Prints a table and writes JSON (default
benchmarks/results/search_bench_e<E>.json, E the capture's; e.g. search_bench_e1024_before.json
with --before).
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import platform
import time
from pathlib import Path

import numpy as np

from benchmarks.report import case_path, git_commit, write_report
from mfsjax.mfs import MFS_SEARCH
from mfsjax.puzzle.search import SearchConfig, parse_puzzle, solve, solve_generators, solve_many
from mfsjax.sim import SimConfig
from mfsjax.tables import markdown_table

OPTIONS = {"default": {}, "authors": {"n_actions": 3, "drop_undo": True},
           "mfs": {f.name: getattr(MFS_SEARCH, f.name) for f in dataclasses.fields(MFS_SEARCH)
                   if getattr(MFS_SEARCH, f.name) != f.default}}
T_MULTI, T_MAX = 2, 100


def save_puzzles(path: Path, puzzles: list, meta: dict) -> None:
    """[(pose, target, others)] as one .npz of concatenated arrays, with meta."""
    poses, targets, others = zip(*puzzles)
    np.savez(path, sizes=[len(p) for p in poses], obstacle_sizes=[len(o) for o in others],
             pose=np.concatenate(poses), target=np.concatenate(targets),
             obstacles=np.concatenate(others), **{k: np.asarray(v) for k, v in meta.items()})


def load_puzzles(path: Path) -> tuple[list, dict]:
    """-> [(pose, target, others)], the saved meta (num_envs, cycles, seeds)."""
    data = np.load(path)
    cut = lambda a, sizes: np.split(a, np.cumsum(sizes)[:-1])
    puzzles = list(zip(cut(data["pose"], data["sizes"]), cut(data["target"], data["sizes"]),
                       cut(data["obstacles"], data["obstacle_sizes"])))
    meta = {k: data[k].tolist() for k in data.files
            if k not in ("sizes", "obstacle_sizes", "pose", "target", "obstacles")}
    return puzzles, meta


def capture_puzzles(num_envs: int, cycles: int, seed: int) -> tuple[list, list[int]]:
    """-> [(pose, target, others)] and the sizes of the batches the rollout's chunks handed
    to the solver, in order."""
    from mfsjax.puzzle_capture import capture  # the trainer, only when capturing

    batches = capture(SimConfig(), "", num_envs, cycles, seed)
    return ([(p.pose, p.target, np.reshape(p.others, (-1, 2))) for batch in batches
             for p in batch], [len(batch) for batch in batches])


def _key(plan) -> tuple:
    return plan.success, plan.lf_steps, plan.nodes, plan.depth, plan.actions.tobytes()


def engines(tasks: list, options: dict, batches: list[int], alone: int,
            before: str | None = None) -> tuple[dict, dict, list]:
    """The engines timed: name -> (puzzles timed, run() -> their plans in order) over the whole
    set; name -> solve(part) -> plans, timed per chunk batch; and the chunk batches. before:
    an older copy of mfsjax (importable under that name) whose solve_many is timed per chunk
    too."""
    lf = SimConfig().lf()
    search = SearchConfig(t_multi=T_MULTI, t_max=T_MAX, **options)
    cuts = np.cumsum([0] + list(batches))
    chunks = [tasks[a:b] for a, b in zip(cuts[:-1], cuts[1:])]
    frontier = lambda part: solve_many(part, lf, T_MULTI, T_MAX, **options)
    generators = lambda part: solve_generators([parse_puzzle(i, t) for i, t in enumerate(part)],
                                                lf, search)
    runs = {"solve_many": (len(tasks), lambda: frontier(tasks)),
            "generators": (len(tasks), lambda: generators(tasks)),
            "solve alone": (min(alone, len(tasks)), lambda: [
                solve(pose, target, lf.replace(n_vehicles=len(pose)), T_MULTI, T_MAX,
                      obstacles=fixed, **options) for pose, target, fixed in tasks[:alone]])}
    per_chunk = {}
    if chunks:
        per_chunk = {"solve_many per chunk": frontier, "generators per chunk": generators}
        if before:
            older = importlib.import_module(f"{before}.puzzle.search").solve_many
            per_chunk["before per chunk"] = lambda part: older(part, lf, T_MULTI, T_MAX,
                                                               **options)
    return runs, per_chunk, chunks


def _per_chunk_round(per_chunk: dict, chunks: list, turn: int) -> dict:
    """name -> (wall s, CPU s, plans) of one round of the per-chunk engines, which take turns
    at each chunk (their order rotating), so the machine's drift hurts them alike."""
    out = {name: [0.0, 0.0, []] for name in per_chunk}
    names = list(per_chunk)
    for c, part in enumerate(chunks):
        for k in range(len(names)):
            name = names[(k + c + turn) % len(names)]
            started, started_cpu = time.perf_counter(), time.process_time()
            plans = per_chunk[name](part)
            out[name][0] += time.perf_counter() - started
            out[name][1] += time.process_time() - started_cpu
            out[name][2] += plans
    return out


def measure(puzzles: list, options: dict, frozen: bool, rounds: int, alone: int,
            batches: list[int], before: str | None = None) -> dict:
    tasks = [(pose, target, others if frozen else None) for pose, target, others in puzzles]
    runs, per_chunk, chunks = engines(tasks, options, batches, alone, before)
    counts = {name: count for name, (count, _) in runs.items()} | dict.fromkeys(per_chunk,
                                                                                len(tasks))
    wall = {name: [] for name in counts}
    cpu = {name: [] for name in counts}
    plans = {}
    loads = [os.getloadavg()[0]]
    for turn in range(rounds):
        for name, (count, run) in runs.items():
            started, started_cpu = time.perf_counter(), time.process_time()
            plans[name] = run()
            wall[name].append((time.perf_counter() - started) / count)
            cpu[name].append((time.process_time() - started_cpu) / count)
        for name, (seconds, cpu_seconds, found) in _per_chunk_round(per_chunk, chunks,
                                                                    turn).items():
            plans[name] = found
            wall[name].append(seconds / len(tasks))
            cpu[name].append(cpu_seconds / len(tasks))
        loads.append(os.getloadavg()[0])
    reference = [_key(plan) for plan in plans["solve_many"]]
    same = all([_key(plan) for plan in plans[name]] == reference[:counts[name]]
               for name in counts)
    row = {"options": options, "neighbours": "frozen" if frozen else "absent",
           "puzzles": len(tasks), "alone_puzzles": counts["solve alone"],
           "success_rate": float(np.mean([plan.success for plan in plans["solve_many"]])),
           "same_plans": same, "load_average": [min(loads), max(loads)]}
    for name in counts:
        row[name] = {"ms_per_puzzle": 1e3 * min(wall[name]),
                     "cpu_ms_per_puzzle": 1e3 * min(cpu[name]),
                     "puzzles_per_s": 1 / min(wall[name]),
                     "rounds_ms_per_puzzle": [1e3 * t for t in wall[name]]}
    return row


def table(rows: list[dict]) -> str:
    """ms per puzzle, wall (CPU), of each engine; speed-ups of solve_many over the
    generators (per chunk where timed so) and over solve alone."""
    names = [name for name in rows[0] if isinstance(rows[0][name], dict)
             and "ms_per_puzzle" in rows[0][name]]
    header = ["options", "neighbours", "puzzles", "success"] + [
        f"{name} ms" for name in names] + (["vs before"] if "before per chunk" in names else [])
    header += ["vs generators", "vs alone", "same plans", "load"]
    lines = []
    for r in rows:
        label = next(k for k, v in OPTIONS.items() if v == r["options"])
        cells = [f"{r[n]['ms_per_puzzle']:.3f} ({r[n]['cpu_ms_per_puzzle']:.3f})"
                 for n in names]
        ours = "solve_many per chunk" if "solve_many per chunk" in r else "solve_many"
        theirs = "generators per chunk" if "generators per chunk" in r else "generators"
        ratio = lambda other: f"{r[other]['ms_per_puzzle'] / r[ours]['ms_per_puzzle']:.1f}x"
        lines.append([label, r["neighbours"], str(r["puzzles"]), f"{r['success_rate']:.1%}"]
                     + cells + ([ratio("before per chunk")] if "before per chunk" in r else [])
                     + [ratio(theirs), ratio("solve alone"),
                                "yes" if r["same_plans"] else "NO",
                                "{:.1f}-{:.1f}".format(*r["load_average"])])
    return markdown_table(header, lines)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--puzzles", type=Path, default=None,
                        help="an .npz written by --save (default: capture)")
    parser.add_argument("--save", type=Path, default=None, help="write the captured puzzles")
    parser.add_argument("--envs", type=int, default=256, help="E when capturing")
    parser.add_argument("--cycles", type=int, default=1, help="mfs cycles captured")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limit", type=int, default=None, help="time the first N puzzles")
    parser.add_argument("--alone", type=int, default=400,
                        help="puzzles timed one by one through solve")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="400 puzzles, 100 alone, 1 round")
    parser.add_argument("--options", nargs="+", choices=list(OPTIONS), default=list(OPTIONS),
                        help="the search options timed")
    parser.add_argument("--before", default=None,
                        help="an older copy of mfsjax to import (its solve_many per chunk)")
    parser.add_argument("--out", type=Path, default=None,
                        help="default benchmarks/results/search_bench_e<E>[_...].json: the "
                             "capture's E, then quick, the options timed, before")
    args = parser.parse_args(argv)
    commit = git_commit()
    if args.quick:
        args.limit, args.alone, args.rounds = 400, 100, 1
    if args.puzzles is not None:
        puzzles, source = load_puzzles(args.puzzles)
    else:
        started = time.perf_counter()
        puzzles, batches = capture_puzzles(args.envs, args.cycles, args.seed)
        source = {"num_envs": args.envs, "cycles": args.cycles, "seeds": [args.seed],
                  "batches": batches, "capture_s": time.perf_counter() - started}
        if args.save is not None:
            save_puzzles(args.save, puzzles, source)
    batches = list(source.get("batches", []))
    if args.limit is not None:
        puzzles = puzzles[:args.limit]
        cuts = np.cumsum([0] + batches)
        batches = [int(min(b, args.limit) - a) for a, b in zip(cuts[:-1], cuts[1:])
                   if a < args.limit]
    sizes = np.bincount([len(p[0]) for p in puzzles]).tolist()
    print(f"{len(puzzles)} puzzles (vehicles: {sizes}) in {len(batches) or 'no'} chunk batches "
          f"(mean {np.mean(batches or [0]):.0f}), load {os.getloadavg()}")
    rows = [measure(puzzles, OPTIONS[name], frozen, args.rounds, args.alone, batches,
                    args.before) for name in args.options for frozen in (False, True)]
    print(table(rows))
    if args.out is None:
        args.out = case_path("search_bench", [
            f"e{source.get('num_envs', 'x')}", "quick" if args.quick else "",
            "_".join(args.options) if args.options != list(OPTIONS) else "",
            "before" if args.before else ""])
    result = {"meta": {"commit": commit, "cpu_count": os.cpu_count(),
                       "machine": platform.machine(), "processor": platform.processor(),
                       "load_average": os.getloadavg(), "puzzles": source,
                       "vehicles_per_puzzle": sizes, "t_multi": T_MULTI, "t_max": T_MAX,
                       "args": {k: str(v) for k, v in vars(args).items()}},
              "rows": rows}
    write_report(args.out, result)
    return result


if __name__ == "__main__":
    main()
