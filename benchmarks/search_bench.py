"""Milliseconds per puzzle of the batched search (`solve_many`) on real crash puzzles, beside
the generator search it replaced and the one-by-one `solve`, in one run.

    python -m benchmarks.search_bench                       # capture E = 256, 1 cycle, then time
    python -m benchmarks.search_bench --save /tmp/p.npz     # ... and keep the puzzles
    python -m benchmarks.search_bench --puzzles /tmp/p.npz  # time saved puzzles
    python -m benchmarks.search_bench --quick               # 400 puzzles, 1 round

Puzzles are every crash of `--cycles` mfs cycles of the paper preset with E environments and
a fresh actor (`experiments.crash_puzzles.capture`, the puzzles MFS searches while training;
E = 256 for one cycle gives ~1,500, mostly of 2 vehicles). Each is searched at t_multi 2,
t_max 100 under the default options (the paper's) and the authors' (n_actions 3, drop_undo),
the other vehicles absent or frozen (fixed obstacles). Engines, interleaved within each
round so other load on the machine hurts them alike:

- solve_many: the vectorised frontier (`mfsjax.puzzle.frontier`) over the whole set;
- generators: `search._solve_generators` over the whole set, the lockstep generator search
  that was solve_many before the frontier (record=True's path now);
- solve alone: `solve` per puzzle on the first `--alone` puzzles.

Reported: the best round's wall and CPU ms per puzzle, puzzles per second, the speed-up of
solve_many over the others, and whether all three gave the same plans (success, LF steps,
nodes, depth, actions). Prints a table and writes JSON (default
benchmarks/results/search_bench.json).
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

from benchmarks.sim_bench import write_report
from experiments.tables import markdown_table
from mfsjax.puzzle.search import SearchConfig, _parse, _solve_generators, solve, solve_many
from mfsjax.sim import SimConfig

DEFAULT_OUT = Path(__file__).parent / "results" / "search_bench.json"
OPTIONS = {"default": {}, "authors": {"n_actions": 3, "drop_undo": True}}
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


def capture_puzzles(num_envs: int, cycles: int, seed: int) -> list:
    from experiments.crash_puzzles import capture  # the trainer, only when capturing
    return [(p.pose, p.target, np.reshape(p.others, (-1, 2)))
            for p in capture(SimConfig(), "", num_envs, cycles, seed)]


def _key(plan) -> tuple:
    return plan.success, plan.lf_steps, plan.nodes, plan.depth, plan.actions.tobytes()


def measure(puzzles: list, options: dict, frozen: bool, rounds: int, alone: int) -> dict:
    lf = SimConfig().lf()
    tasks = [(pose, target, others if frozen else None) for pose, target, others in puzzles]
    search = SearchConfig(t_multi=T_MULTI, t_max=T_MAX, **options)
    engines = {
        "solve_many": (len(tasks), lambda: solve_many(tasks, lf, T_MULTI, T_MAX, **options)),
        "generators": (len(tasks), lambda: _solve_generators(
            [_parse(i, t) for i, t in enumerate(tasks)], lf, search)),
        "solve alone": (min(alone, len(tasks)), lambda: [
            solve(pose, target, lf.replace(n_vehicles=len(pose)), T_MULTI, T_MAX,
                  obstacles=fixed, **options) for pose, target, fixed in tasks[:alone]]),
    }
    wall = {name: [] for name in engines}
    cpu = {name: [] for name in engines}
    plans = {}
    loads = [os.getloadavg()[0]]
    for _ in range(rounds):
        for name, (count, run) in engines.items():
            started, started_cpu = time.perf_counter(), time.process_time()
            plans[name] = run()
            wall[name].append((time.perf_counter() - started) / count)
            cpu[name].append((time.process_time() - started_cpu) / count)
        loads.append(os.getloadavg()[0])
    reference = [_key(plan) for plan in plans["solve_many"]]
    same = all([_key(plan) for plan in plans[name]] == reference[:engines[name][0]]
               for name in engines)
    row = {"options": options, "neighbours": "frozen" if frozen else "absent",
           "puzzles": len(tasks), "alone_puzzles": engines["solve alone"][0],
           "success_rate": float(np.mean([plan.success for plan in plans["solve_many"]])),
           "same_plans": same, "load_average": [min(loads), max(loads)]}
    for name in engines:
        row[name] = {"ms_per_puzzle": 1e3 * min(wall[name]),
                     "cpu_ms_per_puzzle": 1e3 * min(cpu[name]),
                     "puzzles_per_s": 1 / min(wall[name]),
                     "rounds_ms_per_puzzle": [1e3 * t for t in wall[name]]}
    return row


def table(rows: list[dict]) -> str:
    header = ["options", "neighbours", "puzzles", "success", "solve_many ms", "(cpu)",
              "puzzles/s", "generators ms", "(cpu)", "solve alone ms", "(cpu)",
              "vs generators", "vs alone", "same plans", "load"]
    lines = []
    for r in rows:
        ours, gen, alone = r["solve_many"], r["generators"], r["solve alone"]
        label = next(k for k, v in OPTIONS.items() if v == r["options"])
        lines.append([label, r["neighbours"], str(r["puzzles"]), f"{r['success_rate']:.1%}",
                      f"{ours['ms_per_puzzle']:.3f}", f"{ours['cpu_ms_per_puzzle']:.3f}",
                      f"{ours['puzzles_per_s']:.0f}", f"{gen['ms_per_puzzle']:.3f}",
                      f"{gen['cpu_ms_per_puzzle']:.3f}", f"{alone['ms_per_puzzle']:.3f}",
                      f"{alone['cpu_ms_per_puzzle']:.3f}",
                      f"{gen['ms_per_puzzle'] / ours['ms_per_puzzle']:.1f}x",
                      f"{alone['ms_per_puzzle'] / ours['ms_per_puzzle']:.1f}x",
                      "yes" if r["same_plans"] else "NO",
                      "{:.1f}-{:.1f}".format(*r["load_average"])])
    return markdown_table(header, lines)


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, cwd=Path(__file__).parent).stdout.strip()
    except OSError:
        return ""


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
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    if args.quick:
        args.limit, args.alone, args.rounds = 400, 100, 1
    if args.puzzles is not None:
        puzzles, source = load_puzzles(args.puzzles)
    else:
        started = time.perf_counter()
        puzzles = capture_puzzles(args.envs, args.cycles, args.seed)
        source = {"num_envs": args.envs, "cycles": args.cycles, "seeds": [args.seed],
                  "capture_s": time.perf_counter() - started}
        if args.save is not None:
            save_puzzles(args.save, puzzles, source)
    puzzles = puzzles[:args.limit]
    sizes = np.bincount([len(p[0]) for p in puzzles]).tolist()
    print(f"{len(puzzles)} puzzles (vehicles: {sizes}), {source}, load {os.getloadavg()}")
    rows = [measure(puzzles, options, frozen, args.rounds, args.alone)
            for options in OPTIONS.values() for frozen in (False, True)]
    print(table(rows))
    result = {"meta": {"commit": _commit(), "cpu_count": os.cpu_count(),
                       "machine": platform.machine(), "processor": platform.processor(),
                       "load_average": os.getloadavg(), "puzzles": source,
                       "vehicles_per_puzzle": sizes, "t_multi": T_MULTI, "t_max": T_MAX,
                       "args": {k: str(v) for k, v in vars(args).items()}},
              "rows": rows}
    write_report(args.out, result)
    return result


if __name__ == "__main__":
    main()
