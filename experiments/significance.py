"""Is an HF saving more than seed noise? A permutation test of the saving, and SAC against itself.

data_cost's bootstrap interval resamples each method's seeds with replacement. The saving is
read where a mean curve first crosses a threshold, so on a flat, noisy top that interval is
wide and ragged. The permutation test asks the question directly: shuffle the sac and method
labels over the pooled seeds (keeping both group sizes) and count how often the saving is at
least the observed one. That share is the one-sided p-value, with the +1 correction so that
it is never 0. The placebo splits SAC's own seeds into two disjoint groups of a run's size
and reports the savings SAC "makes" against itself. The seeds are pooled over the runs given,
with repeated runs dropped. This is the yardstick's noise floor. Both tests are
`mfsjax.savings`' (`permutation_test`, `placebo`); this command pools and prints them.

    python -m experiments.significance docs/results/authors16.json docs/results/authors.json \
        --fractions 1 0.9 0.75 0.5 0.25 --out docs/results/significance.json

--pool tests each method once on the seeds of all the runs given, side by side: pass runs of
one variant only (replicates with other seeds), as each method's seeds are joined by name.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mfsjax.fidelity import COST_MODELS
from mfsjax.savings import (
    check_arguments,
    cost_by_epoch,
    label_score_axes,
    measured_costs,
    permutation_test,
    placebo,
)
from mfsjax.tables import markdown_table


def pool(runs: list[dict]) -> dict:
    """method -> {scores, hf_samples_by_epoch, final_score_by_seed} with the seeds of every
    run that holds the method side by side, each distinct run once (the variants of an
    ablation share one sac run). The runs must share a protocol's epochs."""
    pooled, seen = {}, set()
    for results in runs:
        for method, m in results["methods"].items():
            key = (method, tuple(m["final_score_by_seed"]))
            if key in seen:
                continue
            seen.add(key)
            into = pooled.setdefault(method, {"scores": [], "hf_samples_by_epoch": []})
            into["scores"].append(np.asarray(m["scores"], float))
            into["hf_samples_by_epoch"].append(np.asarray(m["hf_samples_by_epoch"], float))
    if len({s.shape[0] for m in pooled.values() for s in m["scores"]}) != 1:
        raise ValueError("the runs have different numbers of epochs: pool one protocol")
    joined = {method: {key: np.concatenate(parts, axis=1) for key, parts in m.items()}
              for method, m in pooled.items()}
    return {method: {**m, "final_score_by_seed": m["scores"][-1]} for method, m in joined.items()}


def analyse(named_runs: dict[str, dict], fractions, draws: int, group: int | None,
            confidence: float = 0.95) -> dict:
    """name -> method -> [permutation_test at each fraction], and the placebo over the pooled
    sac seeds (group: the placebo's group size, by default the smallest run's sac, or half
    the pooled seeds where they are fewer)."""
    tests = {}
    for name, results in named_runs.items():
        sac = results["methods"]["sac"]
        tests[name] = {method: [permutation_test(sac["scores"], sac["hf_samples_by_epoch"],
                                                 m["scores"], m["hf_samples_by_epoch"], f,
                                                 draws, confidence) for f in fractions]
                       for method, m in results["methods"].items() if method != "sac"}
    sac = pool(list(named_runs.values()))["sac"]
    scores, hf = sac["scores"], sac["hf_samples_by_epoch"]
    if group is None:
        smallest = min(len(r["methods"]["sac"]["final_score_by_seed"])
                       for r in named_runs.values())
        group = min(smallest, scores.shape[1] // 2)
    return {"permutation": tests, "pooled_sac_seeds": scores.shape[1],
            "placebo": [placebo(scores, hf, group, f, draws, confidence) for f in fractions]}


def with_cost(results: dict, model: str) -> dict:
    """A data_cost results dict whose HF samples by epoch are each method's data cost under
    `model` (`mfsjax.savings.cost_by_epoch`), so that every test here reads the cost."""
    n_laser, measured = results["protocol"]["n_laser"], measured_costs()
    return {**results, "methods": {
        method: {**m, "hf_samples_by_epoch": cost_by_epoch(m, n_laser, model, measured).tolist()}
        for method, m in results["methods"].items()}}


def tables(analysis: dict, fractions) -> str:
    fmt = lambda x: "-" if x is None else f"{x:.1%}"
    lines = [[name, method, *(f"{fmt(t['saving'])} (p = {t['p_value']:.3g}; null "
                              f"[{fmt(t['null_low'])}, {fmt(t['null_high'])}])" for t in row)]
             for name, methods in analysis["permutation"].items()
             for method, row in methods.items()]
    first = markdown_table(["run", "method", *(f"saved at {f:.0%}" for f in fractions)], lines)
    rows = [[f"{p['fraction']:.0%}", fmt(p["median"]), f"[{fmt(p['low'])}, {fmt(p['high'])}]",
             f"{p['share_at_least']:.2%}"] for p in analysis["placebo"]]
    at_least = analysis["placebo"][0]["at_least"]
    second = markdown_table([f"sac vs sac ({analysis['placebo'][0]['group']} seeds each, "
                             f"{analysis['pooled_sac_seeds']} pooled)", "median saving",
                             "95% of draws", f"draws saving >= {at_least:.0%}"], rows)
    return f"{first}\n\n{second}"


def plot(named_runs: dict[str, dict], fractions, out: Path) -> None:
    """Each run's mean score (band: one standard deviation over seeds) against mean HF samples
    simulated, every method beside its sac, and the thresholds at `fractions` of SAC's final."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(named_runs), figsize=(7 * len(named_runs), 4), squeeze=False,
                             layout="constrained")
    for ax, (name, results) in zip(axes[0], named_runs.items()):
        for method, m in results["methods"].items():
            scores = np.asarray(m["scores"], float)
            hf = np.mean(m["hf_samples_by_epoch"], axis=1)
            mean, std = scores.mean(axis=1), scores.std(axis=1)
            line, = ax.plot(hf, mean, label=f"{method} ({scores.shape[1]} seeds)",
                            color="black" if method == "sac" else None)
            ax.fill_between(hf, mean - std, mean + std, color=line.get_color(), alpha=0.15)
        final = np.mean(results["methods"]["sac"]["scores"][-1])
        for f in fractions:
            ax.axhline(f * final, color="grey", lw=0.6, ls="--")
        label_score_axes(ax, name)
    fig.savefig(out, dpi=120)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="permutation tests of data_cost savings")
    parser.add_argument("results", type=Path, nargs="+", help="data_cost results.json files")
    parser.add_argument("--fractions", type=float, nargs="+", default=[1.0, 0.9])
    parser.add_argument("--draws", type=int, default=10_000, help="permutations per test")
    parser.add_argument("--group", type=int, default=None,
                        help="seeds per placebo group (default: the smallest run's sac, at most "
                        "half the pooled seeds)")
    parser.add_argument("--pool", action="store_true",
                        help="test each method on the seeds of all the runs together")
    parser.add_argument("--cost", choices=COST_MODELS, default=None,
                        help="test the data cost saved under this model (mfsjax.fidelity) "
                             "instead of the HF samples simulated")
    parser.add_argument("--out", type=Path, default=None, help="write the analysis as JSON")
    parser.add_argument("--plot", type=Path, default=None,
                        help="a PNG of each run's (or the pool's) curves and thresholds")
    args = parser.parse_args(argv)
    check_arguments(parser, args.results, args.fractions)
    if args.draws < 1:
        parser.error(f"--draws {args.draws} is invalid: allowed >= 1")
    stems = [path.stem for path in args.results]
    name = (lambda path: path.stem) if len(set(stems)) == len(set(args.results)) else str
    runs = {name(path): json.loads(path.read_text()) for path in args.results}
    if args.cost is not None:
        runs = {name: with_cost(r, args.cost) for name, r in runs.items()}
    missing = [name for name, r in runs.items() if "sac" not in r["methods"]]
    if missing:
        parser.error(f"{missing} is invalid: allowed results that hold a sac run")
    try:
        if args.pool:
            runs = {"pooled": {"methods": pool(list(runs.values()))}}
        analysis = analyse(runs, args.fractions, args.draws, args.group)
    except ValueError as error:
        parser.error(str(error))
    if args.out is not None:
        words = sys.argv[1:] if argv is None else argv
        command = " ".join(["python -m experiments.significance", *map(str, words)])
        args.out.write_text(json.dumps({"command": command, **analysis}, indent=2))
    if args.plot is not None:
        plot(runs, args.fractions, args.plot)
    print(tables(analysis, args.fractions))


if __name__ == "__main__":
    main()
