"""The data-cost frontier: every training run a point, its final HF score against what it cost
to reach the threshold, beside single-fidelity SAC at its best update ratio.

    python -m experiments.frontier

reads the runs (data_cost results.json files, each method in one a point; default RUNS), and
writes docs/frontier.png, docs/frontier.md (the table and the goal's verdict) and
docs/results/frontier.json. The threshold is the 20-update SAC's final mean score (the
`--reference` file's sac); a run's cost to it is its data cost (`mfsjax.fidelity`, every cost
model) at the first epoch whose mean score over seeds reaches it, in HF-sample equivalents.
The tuned SAC is whichever single-fidelity sac run reaches it at the least paper cost. Each
run is compared with the 20-update SAC and with the tuned one: the saving 1 - cost / cost_ref,
its 95% bootstrap interval over seeds (`mfsjax.savings.bootstrap_saving`) and its
one-sided permutation p (`mfsjax.savings.permutation_test`), at that fixed
threshold. The second panel is wall-clock seconds to the threshold, simulation and learning
together, on the machine each run's provenance names; runs whose results.json has no
per-epoch wall time (the older ones) are read as spending it evenly over their epochs.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from mfsjax.fidelity import COST_MODELS, PAPER_MODEL_NOTE, data_cost, level_costs, level_name
from mfsjax.savings import (
    MEASURED,
    bootstrap_saving,
    cost_models,
    hf_to_reach,
    measured_costs,
    permutation_test,
    samples_by_level,
)
from mfsjax.tables import markdown_table

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "docs/results/sac.json"  # the 20-update SAC: the threshold and the yardstick
RUNS = [REFERENCE, ROOT / "docs/results/updates40.json",
        *sorted((ROOT / "docs/results/frontier").glob("*.json"))]
GOAL = {"sac20": 0.15, "tuned": 0.30, "p": 0.05}  # cost ratios at most, permutation p below


def describe(fidelity: list, hf_level: str) -> str:
    """A schedule in a few characters: "128", "32", "8>128 @0.5", "LF>8>128 @0.25,0.5"."""
    if not fidelity:
        return hf_level.split("x")[0]
    names = ["LF" if (rays, substeps) == (0, 1) else str(rays) for rays, substeps, _ in fidelity]
    ends = ",".join(f"{until:g}" for _, _, until in fidelity[:-1])
    return ">".join(names) + (f" @{ends}" if ends else "")


def points(paths) -> list[dict]:
    """One point per method of each results file: scores (epochs, seeds), samples by level
    (older files: their HF samples at the HF level), wall time by epoch, labels."""
    out = []
    for path in map(Path, paths):
        results = json.loads(path.read_text())
        protocol = results["protocol"]
        for method, m in results["methods"].items():
            scores = np.asarray(m["scores"], float)
            by_level, hf_level = samples_by_level(m, protocol["n_laser"])
            epochs = scores.shape[0]
            wall = m.get("wall_time_by_epoch") or list(
                np.arange(1, epochs + 1) * m["wall_time_s"] / epochs)
            fidelity = m.get("fidelity") or protocol.get("fidelity") or []
            if len(fidelity) == 1 and level_name(*fidelity[0][:2]) == hf_level:
                fidelity = []
            out.append({
                "run": path.stem, "method": method, "updates": protocol["updates_per_cycle"],
                "schedule": describe(fidelity, hf_level), "fidelity": fidelity,
                "hf_level": hf_level, "scores": scores,
                "samples_by_level": by_level,
                "lf_by_epoch_missing": method != "sac" and "samples_by_level" not in m,
                "wall_time_by_epoch": np.asarray(wall, float),
                "provenance": results.get("provenance")})
    return out


def costs(point: dict, model: str, measured) -> np.ndarray:
    """(epochs, seeds) cumulative data cost of a point under `model`."""
    return data_cost(point["samples_by_level"],
                     level_costs(model, point["samples_by_level"], point["hf_level"], measured))


def single_fidelity_sac(point: dict) -> bool:
    return point["method"] == "sac" and not point["fidelity"]


def reach(point: dict, threshold: float, measured) -> dict:
    """The point's final score and what it spent up to the threshold (None: never reached)."""
    curve = point["scores"].mean(axis=1)
    reached = np.flatnonzero(curve >= threshold)
    epoch = int(reached[0]) if reached.size else None
    finite = lambda x: float(x) if math.isfinite(x) else None
    final = point["scores"][-1]
    return {"final_score": float(final.mean()), "final_score_std": float(final.std()),
            "seeds": int(final.size), "epoch_reached": None if epoch is None else epoch + 1,
            "cost": {model: finite(hf_to_reach(point["scores"], costs(point, model, measured),
                                               threshold)) for model in cost_models(measured)},
            "total_cost": {model: float(costs(point, model, measured)[-1].mean())
                           for model in cost_models(measured)},
            "wall_s": None if epoch is None else float(point["wall_time_by_epoch"][epoch]),
            "wall_s_total": float(point["wall_time_by_epoch"][-1])}


def compare(point: dict, ref: dict, threshold: float, measured, resamples: int,
            draws: int) -> dict:
    """model -> the point's saving against ref at the fixed threshold: bootstrap interval and
    permutation p."""
    out = {}
    for model in cost_models(measured):
        args = (ref["scores"], costs(ref, model, measured), point["scores"],
                costs(point, model, measured), 1.0)
        boot = bootstrap_saving(*args, resamples, threshold=threshold)
        perm = permutation_test(*args, draws, threshold=threshold)
        out[model] = {"saving": boot["saving"], "low": boot["low"], "high": boot["high"],
                      "p_value": perm["p_value"]}
    return out


def analyse(paths, reference: Path = REFERENCE, measured_path: Path = MEASURED,
            resamples: int = 10_000, draws: int = 10_000) -> dict:
    """Every point's reach and comparisons, the tuned SAC, and the goal's verdict."""
    measured = measured_costs(measured_path)
    pts = points(paths)
    levels = {lv for p in pts for lv in p["samples_by_level"]}
    untimed = sorted(levels - set(measured or {}))
    if "measured" not in cost_models(measured, levels):
        measured = None  # a run at a level the table lacks: every point without that model
    ref = next(p for p in pts if p["run"] == Path(reference).stem and single_fidelity_sac(p))
    threshold = float(ref["scores"][-1].mean())
    for p in pts:
        p["reach"] = reach(p, threshold, measured)
    candidates = [p for p in pts if single_fidelity_sac(p) and p["reach"]["cost"]["paper"]]
    tuned = min(candidates, key=lambda p: p["reach"]["cost"]["paper"])
    for p in pts:
        p["vs_sac20"] = compare(p, ref, threshold, measured, resamples, draws)
        p["vs_tuned"] = compare(p, tuned, threshold, measured, resamples, draws)
    return {"threshold": threshold, "reference": _name(ref), "tuned": _name(tuned),
            "measured_us_per_transition": measured, "measured_untimed": untimed,
            "measured_table": _relative(measured_path),
            "paper_model": PAPER_MODEL_NOTE,
            "points": [_record(p) for p in pts], "goal": verdict(pts, ref, tuned)}


def _name(point: dict) -> str:
    return f"{point['run']}/{point['method']}"


def _record(point: dict) -> dict:
    keep = ("run", "method", "updates", "schedule", "fidelity", "hf_level", "reach",
            "vs_sac20", "vs_tuned", "lf_by_epoch_missing", "provenance")
    return {"name": _name(point), **{k: point[k] for k in keep}}


def verdict(pts: list[dict], ref: dict, tuned: dict) -> dict:
    """The best multi-fidelity method (a schedule or MFS, reaching the threshold at the least
    paper cost with a final score at least the 20-update SAC's) against the goal."""
    final_ref = ref["reach"]["final_score"]
    multi = [p for p in pts if not single_fidelity_sac(p) and p["reach"]["cost"]["paper"]
             and p["reach"]["final_score"] >= final_ref]
    if not multi:
        return {"met": False, "best": None, "why": "no multi-fidelity run reaches the threshold "
                "with a final score at least the 20-update SAC's"}
    best = min(multi, key=lambda p: p["reach"]["cost"]["paper"])
    ratio = lambda cmp: None if cmp["saving"] is None else 1 - cmp["saving"]
    checks = {
        "ratio_vs_sac20": ratio(best["vs_sac20"]["paper"]),
        "ratio_vs_tuned": ratio(best["vs_tuned"]["paper"]),
        "p_vs_sac20": best["vs_sac20"]["paper"]["p_value"],
        "p_vs_tuned": best["vs_tuned"]["paper"]["p_value"]}
    met = (checks["ratio_vs_sac20"] is not None and checks["ratio_vs_sac20"] <= GOAL["sac20"]
           and checks["ratio_vs_tuned"] is not None and checks["ratio_vs_tuned"] <= GOAL["tuned"]
           and checks["p_vs_sac20"] < GOAL["p"] and checks["p_vs_tuned"] < GOAL["p"])
    return {"met": bool(met), "best": _name(best), **checks, "goal": GOAL}


def table(analysis: dict) -> str:
    pct = lambda x: "-" if x is None else f"{x:.2f}"
    def versus(cmp: dict) -> str:
        if cmp["saving"] is None:
            return "not reached"
        interval = ("" if cmp["low"] is None or cmp["high"] is None
                    else f" [{1 - cmp['high']:.2f}, {1 - cmp['low']:.2f}]")
        return f"{1 - cmp['saving']:.2f}{interval} p={cmp['p_value']:.3g}"
    models = [m for m in COST_MODELS if m in analysis["points"][0]["reach"]["cost"]]
    lines = []
    for p in sorted(analysis["points"], key=lambda p: p["reach"]["cost"]["paper"] or math.inf):
        r = p["reach"]
        lines.append([
            p["name"], str(p["updates"]), p["schedule"],
            f"{r['final_score']:.1f} +- {r['final_score_std']:.1f} ({r['seeds']})",
            "-" if r["epoch_reached"] is None else str(r["epoch_reached"]),
            "-" if r["cost"]["paper"] is None else f"{r['cost']['paper'] / 1e3:.1f}k",
            versus(p["vs_sac20"]["paper"]), versus(p["vs_tuned"]["paper"]),
            *(pct(None if p["vs_sac20"][m]["saving"] is None else 1 - p["vs_sac20"][m]["saving"])
              for m in models if m != "paper"),
            "-" if r["wall_s"] is None else f"{r['wall_s']:.0f}", f"{r['wall_s_total']:.0f}"])
    header = ["run/method", "updates", "levels", "final HF score (seeds)", "epoch reached",
              "paper cost to it", "x sac20 (paper) [95%] p", "x tuned (paper) [95%] p",
              *(f"x sac20 ({m})" for m in models if m != "paper"), "wall s to it",
              "wall s total"]
    return markdown_table(header, lines)


def plot(analysis: dict, out: Path) -> None:
    """Final score (mean +- std over seeds) against paper cost to the threshold, and against
    wall-clock seconds to it; runs that never reach it are drawn hollow at their total, and a
    run far below the others at the axis' foot, its score in its label."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(13, 5))
    fig.subplots_adjust(left=0.06, right=0.99, bottom=0.1, top=0.93, wspace=0.15)
    reaches = [p["reach"] for p in analysis["points"]]
    near = [r for r in reaches if r["final_score"] >= 0.75 * analysis["threshold"]]
    floor = min(r["final_score"] - r["final_score_std"] for r in near) - 10
    for ax, key, label in ((axes[0], "paper", "data cost to the threshold, cost=paper "
                                             "(HF-sample equivalents)"),
                           (axes[1], "wall", "wall-clock seconds to the threshold "
                                             "(simulation + learning)")):
        ax.set_xscale("log")
        labels = []
        for p, r in zip(analysis["points"], reaches):
            x, reached = _plot_x(r, key)
            single = p["method"] == "sac" and not p["fidelity"]
            marker = "s" if single else ("D" if p["method"] != "sac" else "o")
            name = f"{p['method']} u{p['updates']} {p['schedule']}"
            y, yerr = r["final_score"], r["final_score_std"]
            if y < floor:  # off the scale: an arrow at the foot, its score written out
                name += f" (final {y:.0f} +- {yerr:.0f}, off the scale)"
                y, yerr, marker = floor + 4, None, "v"
            ax.errorbar(x, y, yerr=yerr, fmt=marker, mfc=None if reached else "none",
                        capsize=3, color="black" if single else None)
            labels.append((x, y, name))
        ax.axhline(analysis["threshold"], color="grey", ls="--", lw=0.8)
        ax.set(xlabel=label, ylabel="final HF score (mean +- std over seeds)", ylim=(floor, None))
        ax.grid(alpha=0.3, which="both")
        ax.autoscale_view()
        ax.set_xlim(ax.get_xlim()[0], ax.get_xlim()[1] * 2)  # room for the rightmost labels
        _place_labels(ax, labels)
    fig.suptitle(f"threshold {analysis['threshold']:.1f} (dashed; the 20-update SAC's final "
                 "mean); squares: single-fidelity SAC, diamonds: MFS, hollow: never reached",
                 fontsize=9)
    fig.savefig(out, dpi=120)


def _place_labels(ax, labels, fontsize: int = 7) -> None:
    """Each (x, y, text) written right of its point (shifted left where the axes end), moved
    up or down a line at a time until it overlaps no label placed before it (left to right);
    a moved label gets a leader."""
    to_points = 72 / ax.figure.dpi
    right_edge = ax.transAxes.transform((1, 0))[0] * to_points
    placed = []  # (left, bottom, right, top) in points
    for x, y, text in sorted(labels, key=lambda label: label[0]):
        px, py = ax.transData.transform((x, y)) * to_points
        width, height = 0.58 * fontsize * len(text), fontsize + 2
        dx = min(5, right_edge - 2 - width - px)  # shifted left as far as the axes end needs
        for dy in (0, *(sign * step * height for step in range(1, 8) for sign in (1, -1))):
            box = (px + dx, py + dy - height / 2, px + dx + width, py + dy + height / 2)
            if not any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3]
                       for b in placed):
                break
        placed.append(box)
        ax.annotate(text, (x, y), textcoords="offset points", xytext=(dx, dy - height / 2 + 1),
                    fontsize=fontsize, arrowprops=dict(arrowstyle="-", lw=0.4, color="grey")
                    if dy or dx < 5 else None)


def _plot_x(reach: dict, key: str) -> tuple[float, bool]:
    """A point's x in a panel (paper cost or wall seconds to the threshold; its total where it
    never got there) and whether it got there."""
    x = reach["cost"]["paper"] if key == "paper" else reach["wall_s"]
    if x is not None:
        return x, True
    return (reach["total_cost"]["paper"] if key == "paper" else reach["wall_s_total"]), False


def _relative(path: Path) -> str:
    """A path as the repository names it (absolute outside it)."""
    path = Path(path).resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def page(analysis: dict, command: str) -> str:
    """docs/frontier.md: what the figure shows, its table and the goal's verdict."""
    goal = analysis["goal"]
    fmt = lambda x: "-" if x is None else f"{x:.3g}"
    verdict_line = (f"The best multi-fidelity run, {goal['best']}, reaches the threshold at "
                    f"{fmt(goal.get('ratio_vs_sac20'))} of the 20-update SAC's paper cost "
                    f"(p = {fmt(goal.get('p_vs_sac20'))}) and {fmt(goal.get('ratio_vs_tuned'))} "
                    f"of the tuned SAC's (p = {fmt(goal.get('p_vs_tuned'))}); the goal (at most "
                    f"{GOAL['sac20']} and {GOAL['tuned']}, p < {GOAL['p']}, final score at least "
                    f"the 20-update SAC's) is {'met' if goal['met'] else 'not met'}."
                    if goal["best"] else goal["why"] + ".")
    return "\n".join([
        "# The data-cost frontier", "",
        "Every training run is a point: its final HF score (mean +- std over seeds) against what "
        "it cost to reach the threshold, the 20-update SAC's final mean score "
        f"({analysis['threshold']:.1f}). Regenerate the figure, this page and "
        f"results/frontier.json beside it with `{command}`.", "",
        "![the frontier](frontier.png)", "",
        f"- Threshold: {analysis['reference']}'s final mean. Tuned SAC: {analysis['tuned']} "
        "(the single-fidelity sac run that reaches it at the least paper cost).",
        f"- cost=paper: {analysis['paper_model']}. A search's LF steps cost the 0-ray figure.",
        "- cost=measured: our simulator's microseconds per transition at each level "
        f"({analysis['measured_table']}, `experiment=fidelity_cost experiment.train=false`); "
        + (", ".join(f"{name} {us:.1f} us" for name, us in
                     analysis["measured_us_per_transition"].items()) + "."
           if analysis["measured_us_per_transition"] else
           "left out: the table has no row for " + ", ".join(analysis["measured_untimed"]) + "."),
        "- cost=samples: every simulated transition counts one, LF search steps included.",
        *(f"- {p['name']}: its file keeps no LF steps by epoch, so its costs leave its searches "
          "out (at the paper's 36x, an MFS run's LF steps cost about 0.1% of its HF ones)."
          for p in analysis["points"] if p["lf_by_epoch_missing"]),
        "- Wall-clock seconds are each run's own, on the 2-core VM its provenance names, at the "
        "load it names (runs shared the machine with others at loads of about 2 to 6), so they "
        "compare within a factor of about 1.5; runs whose file has no wall time by epoch are "
        "read as spending it evenly.",
        "- Costs are in HF-sample equivalents (one 128-ray transition costs 1). \"x sac20\" is "
        "cost / the 20-update SAC's cost, with the 95% bootstrap interval over seeds and the "
        "one-sided permutation p of the saving.", "",
        verdict_line, "",
        table(analysis), ""])


def collect(run_dir: Path, name: str, provenance: dict, out: Path = ROOT / "docs/results/frontier"
            ) -> Path:
    """A finished data_cost run directory's results.json as docs/results/frontier/<name>.json,
    with each method's wall time by epoch (from its metrics.jsonl) and the run's provenance
    (command, commit, machine, load)."""
    results = json.loads((Path(run_dir) / "results.json").read_text())
    for method, m in results["methods"].items():
        lines = (Path(run_dir) / method / "metrics.jsonl").read_text().splitlines()
        m["wall_time_by_epoch"] = [json.loads(line)["wall_time_s"] for line in lines]
    results.pop("plots", None)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.json"
    path.write_text(json.dumps({**results, "provenance": provenance}, indent=2))
    return path


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description="the data-cost frontier of the training runs")
    parser.add_argument("results", type=Path, nargs="*", default=RUNS,
                        help="data_cost results.json files (default: the committed runs)")
    parser.add_argument("--reference", type=Path, default=REFERENCE,
                        help="the file whose sac sets the threshold")
    parser.add_argument("--measured", type=Path, default=MEASURED)
    parser.add_argument("--resamples", type=int, default=10_000)
    parser.add_argument("--draws", type=int, default=10_000)
    parser.add_argument("--out", type=Path, default=ROOT / "docs")
    args = parser.parse_args(argv)
    analysis = analyse(args.results, args.reference, args.measured, args.resamples, args.draws)
    given = sys.argv[1:] if argv is None else argv
    command = " ".join(["python -m experiments.frontier", *map(str, given)])
    (args.out / "results").mkdir(parents=True, exist_ok=True)
    (args.out / "results/frontier.json").write_text(json.dumps(analysis, indent=2))
    plot(analysis, args.out / "frontier.png")
    (args.out / "frontier.md").write_text(page(analysis, command))
    print(table(analysis))
    print(analysis["goal"])


if __name__ == "__main__":
    main()
