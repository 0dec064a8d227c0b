"""The HF samples (or data cost) a method saves against SAC, and whether that is more than seed
noise: the saving at a fraction of SAC's final score, its bootstrap interval over seeds, its
permutation test and SAC's placebo against itself, each method's data cost by epoch under the
cost models (`mfsjax.fidelity`), and the savings of a data_cost results.json recomputed.

One module for the analysis that the data_cost experiment and the commands that read its
results (significance, ablation, frontier) share, so that no experiment imports another.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from mfsjax.fidelity import COST_MODELS, PAPER_MODEL_NOTE, data_cost, level_costs, level_name

# the paper's figures (V.D, Fig. 10) the savings are set beside
PAPER = {"sac_final_score": 224.3, "saving": {1.0: 0.230, 0.9: 0.221}, "threshold_90": 201.9,
         "lf_samples": 1936.0, "hf_samples": 100_000, "lf_cost_share_ratio36": 5.4e-4}
# our simulator's cost per transition by level, as experiment=fidelity_cost committed it
MEASURED = Path(__file__).resolve().parents[1] / "docs/results/fidelity_cost.json"
SAVING_KINDS = {  # kind -> (the score in a run's results, the HF count: simulated or stored)
    "score": ("scores", "hf_samples_by_seed"),
    "score_unshaped": ("scores_unshaped", "hf_samples_by_seed"),
    "score, stored samples": ("scores", "stored_by_seed"),  # epochs, as the paper counts
}
CHUNK = 2000  # permutations evaluated together: (epochs, CHUNK, seeds) arrays


def _finite(x) -> float | None:
    return float(x) if math.isfinite(x) else None


def hf_to_reach(scores, hf, threshold):
    """HF samples (mean over seeds) at the first epoch whose mean score over seeds reaches the
    threshold, inf where none does. scores, hf: (epochs, ..., seeds); threshold: (...)."""
    curve = np.mean(scores, axis=-1)  # (epochs, ...)
    reached = curve >= threshold
    first = np.argmax(reached, axis=0)
    at_first = np.take_along_axis(np.mean(hf, axis=-1), first[None], axis=0)[0]
    return np.where(reached.any(axis=0), at_first, np.inf)


def saving(sac_scores, sac_hf, scores, hf, fraction, threshold=None):
    """1 - HF samples the method needs / SAC needs to reach fraction x SAC's final mean score
    (or a fixed `threshold` score): -inf where the method never reaches it, nan where SAC does
    not (a negative final score with fraction < 1). Arrays (epochs, ..., seeds); any other
    count of the same shape (a data cost) may stand for the HF samples."""
    if threshold is None:
        threshold = fraction * np.mean(np.asarray(sac_scores)[-1], axis=-1)
    hf_sac = hf_to_reach(sac_scores, sac_hf, threshold)
    with np.errstate(invalid="ignore"):
        ratio = hf_to_reach(scores, hf, threshold) / hf_sac
    return np.where(np.isfinite(hf_sac), 1.0 - ratio, np.nan)


def bootstrap_saving(sac_scores, sac_hf, scores, hf, fraction: float, resamples: int,
                     confidence: float = 0.95, seed: int = 0, threshold=None) -> dict:
    """The saving at `fraction` (or at a fixed `threshold` score) and its percentile interval
    over seed resamples (of those in which SAC reaches the threshold); None stands for -inf
    (not reached) or undefined.

    sac_scores, sac_hf: (epochs, seeds_sac); scores, hf: (epochs, seeds) of the method.
    """
    sac_scores, sac_hf, scores, hf = (np.asarray(a, float) for a in (sac_scores, sac_hf,
                                                                     scores, hf))
    rng = np.random.default_rng(seed)
    i = rng.integers(sac_scores.shape[1], size=(resamples, sac_scores.shape[1]))
    j = rng.integers(scores.shape[1], size=(resamples, scores.shape[1]))
    samples = saving(sac_scores[:, i], sac_hf[:, i], scores[:, j], hf[:, j], fraction,
                     threshold)
    defined = ~np.isnan(samples)
    tail = (1 - confidence) / 2
    low, high = (np.quantile(samples[defined], [tail, 1 - tail], method="inverted_cdf")
                 if defined.any() else (np.nan, np.nan))
    fixed = threshold
    threshold = fraction * sac_scores[-1].mean() if fixed is None else fixed
    return {"fraction": fraction, "threshold": float(threshold),
            "hf_sac": _finite(hf_to_reach(sac_scores, sac_hf, threshold)),
            "hf_method": _finite(hf_to_reach(scores, hf, threshold)),
            "saving": _finite(saving(sac_scores, sac_hf, scores, hf, fraction, fixed)),
            "low": _finite(low), "high": _finite(high),
            "reached_fraction": float(np.isfinite(samples[defined]).mean()) if defined.any()
            else None, "defined_fraction": float(defined.mean()), "resamples": resamples,
            "confidence": confidence}


def _savings(scores, hf, groups_a, groups_b, fraction: float, threshold=None) -> np.ndarray:
    """The saving of group b against group a (as sac) for each row of seed indices."""
    parts = [saving(scores[:, groups_a[k:k + CHUNK]], hf[:, groups_a[k:k + CHUNK]],
                    scores[:, groups_b[k:k + CHUNK]], hf[:, groups_b[k:k + CHUNK]], fraction,
                    threshold)
             for k in range(0, len(groups_a), CHUNK)]
    samples = np.concatenate(parts)
    return samples[~np.isnan(samples)]  # drop draws whose "sac" never reaches the threshold


def _shuffles(draws: int, seeds: int, seed: int) -> np.ndarray:
    """(draws, seeds): a random order of the seed indices per draw."""
    return np.argsort(np.random.default_rng(seed).random((draws, seeds)), axis=1)


def _null_range(samples: np.ndarray, confidence: float) -> tuple[float | None, float | None]:
    tail = (1 - confidence) / 2
    low, high = np.quantile(samples, [tail, 1 - tail], method="inverted_cdf")
    return _finite(low), _finite(high)


def permutation_test(sac_scores, sac_hf, scores, hf, fraction: float, draws: int = 10_000,
                     confidence: float = 0.95, seed: int = 0, threshold=None) -> dict:
    """The saving at `fraction` (or at a fixed `threshold` score), its one-sided permutation
    p-value and the central range of the savings under shuffled labels. Arrays (epochs,
    seeds); the groups may differ in size."""
    sac_scores, sac_hf, scores, hf = (np.asarray(a, float) for a in (sac_scores, sac_hf,
                                                                     scores, hf))
    n_sac = sac_scores.shape[1]
    pooled_scores = np.concatenate([sac_scores, scores], axis=1)
    pooled_hf = np.concatenate([sac_hf, hf], axis=1)
    order = _shuffles(draws, pooled_scores.shape[1], seed)
    null = _savings(pooled_scores, pooled_hf, order[:, :n_sac], order[:, n_sac:], fraction,
                    threshold)
    observed = float(saving(sac_scores, sac_hf, scores, hf, fraction, threshold))
    low, high = _null_range(null, confidence)
    return {"fraction": fraction, "saving": _finite(observed),
            "p_value": float((1 + np.sum(null >= observed)) / (1 + len(null))),
            "null_low": low, "null_high": high, "draws": len(null)}


def placebo(scores, hf, group: int, fraction: float, draws: int = 10_000,
            confidence: float = 0.95, at_least: float = PAPER["saving"][1.0],
            seed: int = 0) -> dict:
    """SAC against itself: the saving of one random group of `group` seeds against another,
    disjoint one, both drawn from scores, hf (epochs, seeds); its median, central range and
    the share of draws that save at least `at_least`."""
    scores, hf = np.asarray(scores, float), np.asarray(hf, float)
    if not 1 <= group <= scores.shape[1] // 2:
        raise ValueError(f"group {group} is invalid: allowed 1 to {scores.shape[1] // 2} "
                         f"(two disjoint groups of the {scores.shape[1]} pooled seeds)")
    order = _shuffles(draws, scores.shape[1], seed)
    null = _savings(scores, hf, order[:, :group], order[:, group:2 * group], fraction)
    low, high = _null_range(null, confidence)
    return {"fraction": fraction, "group": group,
            "median": _finite(np.quantile(null, 0.5, method="inverted_cdf")),
            "low": low, "high": high, "at_least": at_least,
            "share_at_least": float(np.mean(null >= at_least)), "draws": len(null)}


def measured_costs(path: Path = MEASURED) -> dict[str, float] | None:
    """level -> our simulator's microseconds per transition (fidelity_cost's cost part, as
    committed), for cost=measured; None where no such file is."""
    if not path.exists():
        return None
    rows = json.loads(path.read_text())["cost"]
    return {level_name(r["n_laser"], r["substeps"]): r["jax_us_per_transition"] for r in rows}


def cost_models(measured, levels=()) -> tuple[str, ...]:
    """The cost models that can be computed: measured only where its table has every one of
    `levels` (a run at an untimed level keeps its results, without the measured model)."""
    covered = measured is not None and all(level in measured for level in levels)
    return tuple(m for m in COST_MODELS if m != "measured" or covered)


def samples_by_level(run: dict, n_laser: int) -> tuple[dict, str]:
    """A method's (epochs, seeds) samples by level and its HF level's name; a run from before
    fidelity levels simulated its HF samples at n_laser x 10 (and its LF steps are not kept by
    epoch: they are left out)."""
    hf_level = run.get("hf_level", level_name(n_laser, 10))
    by_level = run.get("samples_by_level") or {
        hf_level: run.get("hf_samples_by_seed", run.get("hf_samples_by_epoch"))}
    return {name: np.asarray(v, float) for name, v in by_level.items()}, hf_level


def cost_by_epoch(run: dict, n_laser: int, model: str, measured=None) -> np.ndarray:
    """(epochs, seeds) a method's cumulative data cost under `model` (`mfsjax.fidelity`), in
    HF-sample equivalents."""
    by_level, hf_level = samples_by_level(run, n_laser)
    return data_cost(by_level, level_costs(model, by_level, hf_level, measured))


def savings(runs: dict, per_epoch: int, fractions, resamples: int, confidence: float,
            n_laser: int = 128, measured=None) -> dict:
    """method -> kind -> [bootstrap_saving vs sac at each fraction] for every method but sac
    (empty without sac). runs: method -> scores, scores_unshaped, hf_samples_by_seed and
    epochs, per epoch (and seed); per_epoch: HF samples stored per epoch. The kinds are
    SAVING_KINDS' and the data cost under each cost model ("score, cost=paper"; n_laser: the
    HF level's rays, measured: `measured_costs`)."""
    if "sac" not in runs:
        return {}
    stored = lambda run: np.outer(run["epochs"], np.ones(np.shape(run["scores"])[1])) * per_epoch
    models = cost_models(measured, {level for run in runs.values()
                                    for level in samples_by_level(run, n_laser)[0]})
    counted = {m: {**run, "stored_by_seed": stored(run),
                   **{f"cost={model}": cost_by_epoch(run, n_laser, model, measured)
                      for model in models}}
               for m, run in runs.items()}
    kinds = {**SAVING_KINDS, **{f"score, cost={model}": ("scores", f"cost={model}")
                                for model in models}}
    sac = counted["sac"]
    return {method: {kind: [bootstrap_saving(sac[key], sac[hf], run[key], run[hf], f, resamples,
                                             confidence) for f in fractions]
                     for kind, (key, hf) in kinds.items()}
            for method, run in counted.items() if method != "sac"}


def resummarise(results: dict, fractions, resamples: int = 10_000,
                confidence: float = 0.95) -> dict:
    """A data_cost results.json with its savings recomputed at other fractions (no training)."""
    p = results["protocol"]
    runs = {m: {**r, "hf_samples_by_seed": r["hf_samples_by_epoch"]}
            for m, r in results["methods"].items()}
    per_epoch = p["eval_every"] * p["steps_per_cycle"] * p["num_envs"]
    measured = measured_costs()
    return {**results, "savings": savings(runs, per_epoch, fractions, resamples, confidence,
                                          p["n_laser"], measured),
            "cost_models": {"paper": PAPER_MODEL_NOTE, "measured_us_per_transition": measured}}


def check_arguments(parser: argparse.ArgumentParser, paths, fractions) -> None:
    """Exit with the parser's one-line error on a results path that is not a file or a
    fraction outside (0, 1] (the commands that read data_cost results share these)."""
    for path in paths:
        if path is not None and not path.is_file():
            parser.error(f"{path} is invalid: allowed a data_cost run's results.json")
    bad = [f for f in fractions if not 0 < f <= 1]
    if bad:
        parser.error(f"--fractions {bad} is invalid: allowed numbers in (0, 1]")


def label_score_axes(ax, title: str | None = None) -> None:
    """The axes of a score against HF samples plot: labels, legend and grid."""
    ax.set(title=title, xlabel="HF samples simulated (mean over seeds)",
           ylabel="evaluation score (mean over seeds)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
