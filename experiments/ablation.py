"""One table over several data_cost runs: each run's non-sac methods against its sac.

    python -m experiments.ablation docs/results/*.json --fractions 1 0.9 0.75 0.5 0.25

A row per run and method: final score, the HF samples saved at each fraction of SAC's final
score (simulated, and stored, with 95% bootstrap intervals), LF samples (ours and counted as
the authors' code does), puzzles found / gated out / solved, and the evaluation's reaches
and crashes per vehicle-episode. The savings are recomputed from each results.json
(`mfsjax.savings.resummarise`), so the table is the runs' own. --plot draws each run's
non-sac mean score against its mean HF samples simulated, beside the first run's sac.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mfsjax.fidelity import COST_MODELS
from mfsjax.savings import check_arguments, label_score_axes, resummarise
from mfsjax.tables import markdown_table


def rows(path: Path, fractions, resamples: int, cost: str | None = None) -> list[list[str]]:
    """A line per non-sac method; cost: the saved data cost under that model (cost=paper, ...)
    in place of the simulated HF samples."""
    results = resummarise(json.loads(path.read_text()), fractions, resamples)
    fmt = lambda x, spec=".1%": "-" if x is None else format(x, spec)
    saved = lambda r: f"{fmt(r['saving'])} [{fmt(r['low'])}, {fmt(r['high'])}]"
    lines = []
    for method, m in results["methods"].items():
        kinds = results["savings"].get(method, {})
        simulated = kinds.get("score" if cost is None else f"score, cost={cost}", [])
        stored = kinds.get("score, stored samples", [])
        lines.append([
            path.stem, method, f"{m['final_score']:.1f} +- {m['final_score_std']:.1f}",
            *(f"{saved(a)} / {saved(b)}" for a, b in zip(simulated, stored)),
            *(["-"] * (len(fractions) - len(simulated))),
            f"{fmt(m['lf_samples'], '.0f')} / {fmt(m.get('lf_samples_as_authors'), '.0f')}",
            f"{fmt(m['puzzles_found'], '.0f')} / {fmt(m.get('puzzles_gated_out'), '.0f')} / "
            f"{fmt(m['puzzles_solved'], '.0f')}",
            f"{m['reaches_per_episode']:.2f} / {m['crashes_per_episode']:.2f}"])
    return lines


def plot(paths: list[Path], out: Path) -> None:
    """Mean score over seeds against mean HF samples simulated, a line per run and method."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    fig, ax = plt.subplots(figsize=(7, 4), layout="constrained")
    for i, path in enumerate(paths):
        for method, m in json.loads(path.read_text())["methods"].items():
            if method == "sac" and i > 0:
                continue
            label = method if method == "sac" else f"{path.stem} ({method})"
            ax.plot(np.mean(m["hf_samples_by_epoch"], axis=1), np.mean(m["scores"], axis=1),
                    label=label, lw=2.5 if method == "sac" else 1.2,
                    color="black" if method == "sac" else None)
    label_score_axes(ax)
    fig.savefig(out, dpi=120)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="one table over several data_cost runs")
    parser.add_argument("results", type=Path, nargs="+", help="data_cost results.json files")
    parser.add_argument("--fractions", type=float, nargs="+", default=[1.0, 0.9])
    parser.add_argument("--resamples", type=int, default=10_000)
    parser.add_argument("--plot", type=Path, default=None, help="a PNG of the curves")
    parser.add_argument("--cost", choices=COST_MODELS, default=None,
                        help="the data cost saved under this model instead of the HF samples "
                             "simulated (mfsjax.fidelity)")
    args = parser.parse_args(argv)
    check_arguments(parser, args.results, args.fractions)
    first = "simulated" if args.cost is None else f"cost={args.cost}"
    header = ["run", "method", "final score",
              *(f"saved at {f:.0%} ({first} / stored)" for f in args.fractions),
              "LF samples (ours / as authors)", "puzzles found / gated out / solved",
              "eval reaches / crashes"]
    print(markdown_table(header, [line for path in args.results
                                  for line in rows(path, args.fractions, args.resamples,
                                                   args.cost)]))
    if args.plot:
        plot(args.results, args.plot)


if __name__ == "__main__":
    main()
