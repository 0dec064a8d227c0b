"""Paper Figure 10 (V.D): score vs epoch for sac, mfs and expert, and the HF samples MFS saves.

Each method trains `seeds` seeds together with the paper's protocol (1000 cycles of 100 HF
transitions and 20 updates, evaluated every 10 cycles, E = 1). `expert` follows the paper: the
mfs seed with the highest final score gives the well-trained expert policy (its actor is saved
as expert_actor.msgpack), which then replaces the search for the dep vehicles.

Saving at a fraction f of SAC's final score (paper: 23.0% at f = 1, 22.1% at f = 0.9): the
threshold is f times the final mean score of SAC's seeds; each method needs the HF samples
simulated up to the first epoch at which its mean curve over seeds reaches it (a rewind's
discarded HF steps count), and saving = 1 - hf_method / hf_sac. The 95% interval resamples the
seeds of both methods with replacement (the threshold recomputed from the resampled SAC seeds);
a resample in which the method never reaches the threshold has saving -inf, so a low bound
of None means "does not reach it in at least 2.5% of resamples". The same is reported for the
score without the shaping term, and for the score with stored instead of simulated HF samples
(whole epochs: what the paper's "reduce the training process by 23.0%" counts). The savings
and their intervals are `mfsjax.savings`'.

`python -m experiments.run experiment=data_cost` runs the paper's protocol; `experiment.seeds`,
`experiment.cycles` and `experiment.methods` shrink it (they replace the top-level `seeds`,
`method` and `train.cycles`).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from omegaconf import OmegaConf

from experiments.conf import ExperimentConfig, run_logger, to_dataclass, train_config
from mfsjax.fidelity import PAPER_MODEL_NOTE
from mfsjax.mfs import MFSConfig
from mfsjax.sac import SACConfig
from mfsjax.savings import PAPER, check_arguments, measured_costs, resummarise, savings
from mfsjax.sim import SimConfig
from mfsjax.sim.layouts import scene_record
from mfsjax.tables import markdown_table
from mfsjax.train import RunSpec, plot_scores, train
from mfsjax.validation import require_all

METHODS = ("sac", "mfs", "expert")  # Figure 10's, in training order (expert needs mfs's actor)
PRINTED_KINDS = ("score", "score, stored samples", "score, cost=paper")



@dataclass
class Config(ExperimentConfig):
    name: str = "data_cost"
    methods: list[str] = field(default_factory=lambda: list(METHODS))
    seeds: int = 8
    cycles: int = 1000
    fractions: list[float] = field(default_factory=lambda: [1.0, 0.9])  # of SAC's final score
    resamples: int = 10_000  # bootstrap resamples of the seeds
    confidence: float = 0.95
    plot: bool = True


@dataclass
class CompareConfig(Config):
    """`experiment=compare`, the main job: this experiment at a size that learns quickly on a
    CPU (3 vehicles, 8 rays in an 8-wide observation block, 40-step episodes, 4 environments,
    100 updates per cycle, 2 seeds, 80 cycles). Its fields replace the run's `sim`, `train`
    and `agent` settings of the same meaning."""

    name: str = "compare"
    methods: list[str] = field(default_factory=lambda: ["sac", "mfs"])
    seeds: int = 2
    cycles: int = 80
    resamples: int = 2000
    n_vehicles: int = 3
    n_laser: int = 8  # also the observation's laser block width
    max_steps: int = 40  # the episode, and so the cycle
    num_envs: int = 4
    updates_per_cycle: int = 100
    eval_every: int = 5
    eval_episodes: int = 10
    batch_size: int = 128
    hidden: list[int] = field(default_factory=lambda: [64, 64])


CONFIGS = {"data_cost": Config, "compare": CompareConfig}  # the runner's experiments here


def _small(cfg):
    """The run's settings with compare's sizes in place of sim's, train's and agent's."""
    exp = cfg.experiment
    return OmegaConf.merge(cfg, {
        "sim": {"n_vehicles": exp.n_vehicles, "n_laser": exp.n_laser,
                "obs_laser_dim": max(exp.n_laser, 1), "max_steps": exp.max_steps},
        "train": {"steps_per_cycle": exp.max_steps, "num_envs": exp.num_envs,
                  "updates_per_cycle": exp.updates_per_cycle, "eval_every": exp.eval_every,
                  "eval_episodes": exp.eval_episodes},
        "agent": {"batch_size": exp.batch_size, "hidden": list(exp.hidden)}})


def _validate(exp) -> None:
    methods = list(exp.methods)
    checks = [
        ("methods", methods, len(methods) > 0 and set(methods) <= set(METHODS)
         and len(set(methods)) == len(methods), f"a non-empty list of distinct {METHODS}"),
        ("methods", methods, "expert" not in methods or "mfs" in methods,
         "expert only with mfs (its expert is the best mfs seed)"),
        ("fractions", list(exp.fractions), len(exp.fractions) > 0 and all(
            0 < f <= 1 for f in exp.fractions), "a non-empty list of numbers in (0, 1]"),
        ("resamples", exp.resamples, exp.resamples >= 1, ">= 1"),
        ("confidence", exp.confidence, 0 < exp.confidence < 1, "in (0, 1)"),
    ]
    require_all("experiment", checks)


def run(cfg, run_dir: Path) -> dict:
    if cfg.experiment.name == "compare":
        cfg = _small(cfg)
    exp = cfg.experiment
    _validate(exp)
    sim_cfg = to_dataclass(SimConfig, cfg.sim)
    sac_cfg = to_dataclass(SACConfig, cfg.agent)
    mfs_cfg = to_dataclass(MFSConfig, cfg.mfs)
    base = train_config(cfg).replace(seeds=exp.seeds, cycles=exp.cycles)
    for method in {{"expert": "mfs"}.get(m, m) for m in exp.methods}:  # expert's file: later
        RunSpec(base.replace(method=method), sim_cfg, sac_cfg, mfs_cfg)
    started = time.perf_counter()
    runs = {}
    for method in [m for m in METHODS if m in exp.methods]:
        method_cfg = mfs_cfg
        if method == "expert":  # the paper's expert: the mfs seed with the best final score
            method_cfg = mfs_cfg.replace(expert_path=runs["mfs"]["actor"]["path"])
        with run_logger(cfg, run_dir, method) as logger:
            spec = RunSpec(base.replace(method=method), sim_cfg, sac_cfg, method_cfg)
            runs[method], _ = train(spec, run_dir=run_dir / method, resume=cfg.resume,
                                    logger=logger)
        runs[method]["hf_samples_by_seed"] = per_seed_hf(run_dir / method)
    results = summarise(runs, exp, sim_cfg, base)
    results["wall_time_s"] = time.perf_counter() - started
    if exp.plot:
        results["plots"] = plot(results, runs, run_dir)
    print(tables(results))
    return results


def per_seed_hf(method_dir: Path) -> list[list[float]]:
    """(epochs, seeds) HF samples simulated by the end of each epoch, from metrics.jsonl."""
    lines = (method_dir / "metrics.jsonl").read_text().splitlines()
    return [json.loads(line)["hf_samples_per_seed"] for line in lines]


def summarise(runs: dict, exp, sim_cfg: SimConfig, base) -> dict:
    """Per method: final scores, samples, searches, cost shares; vs sac: the savings."""
    methods = {}
    for method, result in runs.items():
        hf = np.asarray(result["hf_samples_by_seed"], float)
        methods[method] = {
            "final_score": result["final_score"], "final_score_std": result["final_score_std"],
            "final_score_unshaped": result["final_score_unshaped"],
            "final_score_unshaped_std": float(np.std(result["scores_unshaped"][-1])),
            "final_score_by_seed": result["scores"][-1],
            "hf_samples": float(hf[-1].mean()),
            "hf_samples_stored": base.cycles * base.steps_per_cycle * base.num_envs,
            **{name: _final(result.get(name)) for name in (
                "lf_samples", "lf_samples_as_authors", "puzzles_found", "puzzles_gated_out",
                "puzzles_solved", "rewinds", "retries", "plan_transitions",
                "lf_cost_share", "lf_cost_share_ratio36", "data_cost_us",
                "data_cost_hf_ratio36")},
            "costs": result.get("costs"), "actor": result.get("actor"),
            "reaches_per_episode": result["reaches_per_episode"],
            "crashes_per_episode": result["crashes_per_episode"],
            "wall_time_s": result["wall_time_s"],
            "epochs": result["epochs"], "scores": result["scores"],
            "scores_unshaped": result["scores_unshaped"], "hf_samples_by_epoch": hf.tolist(),
            **{name: result[name] for name in ("fidelity", "hf_level", "level_by_epoch",
                                               "samples_by_level", "stored_by_level",
                                               "wall_time_by_epoch")}}
    per_epoch = base.eval_every * base.steps_per_cycle * base.num_envs
    first = next(iter(runs.values()))
    measured = measured_costs()
    return {"methods": methods,
            "savings": savings(runs, per_epoch, exp.fractions, exp.resamples, exp.confidence,
                               sim_cfg.n_laser, measured),
            "cost_models": {"paper": PAPER_MODEL_NOTE, "measured_us_per_transition": measured},
            "naive": first["naive"],
            "protocol": {"seeds": base.seeds, "cycles": base.cycles,
                         "steps_per_cycle": base.steps_per_cycle,
                         "updates_per_cycle": base.updates_per_cycle,
                         "eval_every": base.eval_every, "num_envs": base.num_envs,
                         "n_vehicles": sim_cfg.n_vehicles, "n_laser": sim_cfg.n_laser,
                         "fidelity": [list(level) for level in base.fidelity],
                         "empty_buffer_at_switch": base.empty_buffer_at_switch,
                         **scene_record(sim_cfg)},
            "paper": {**PAPER, "saving": {str(k): v for k, v in PAPER["saving"].items()}}}


def _final(value):
    """The last epoch's value of a per-epoch list, a number as it is."""
    return value[-1] if isinstance(value, list) else value


def tables(results: dict) -> str:
    p = results["protocol"]
    fmt = lambda x, spec=".1f": "-" if x is None else format(x, spec)
    header = ["method", "final score", "unshaped", "HF samples", "LF samples (as authors)",
              "puzzles found / gated out / solved", "eval reaches / crashes",
              "LF cost share (ours / ratio 36)", "train s"]
    lines = []
    for method, m in results["methods"].items():
        lines.append([method, f"{m['final_score']:.1f} +- {m['final_score_std']:.1f}",
                      f"{m['final_score_unshaped']:.1f}", f"{m['hf_samples']:.0f}",
                      f"{fmt(m['lf_samples'], '.0f')} "
                      f"({fmt(m.get('lf_samples_as_authors'), '.0f')})",
                      f"{fmt(m['puzzles_found'], '.0f')} / "
                      f"{fmt(m.get('puzzles_gated_out'), '.0f')} / "
                      f"{fmt(m['puzzles_solved'], '.0f')}",
                      f"{m['reaches_per_episode']:.2f} / {m['crashes_per_episode']:.2f}",
                      f"{fmt(m['lf_cost_share'], '.2e')} / "
                      f"{fmt(m['lf_cost_share_ratio36'], '.2e')}", f"{m['wall_time_s']:.0f}"])
    paper = results["paper"]
    lines.append(["paper sac / mfs", f"{paper['sac_final_score']}", "-",
                  f"{paper['hf_samples']}", f"- ({paper['lf_samples']:.0f})", "-", "-",
                  f"- / {paper['lf_cost_share_ratio36']:.1e}", "-"])
    parts = [f"{p['seeds']} seeds x {p['cycles']} cycles ({p['steps_per_cycle']} HF steps, "
             f"{p['updates_per_cycle']} updates each; E = {p['num_envs']}), {p['n_vehicles']} "
             f"vehicles, {p['n_laser']} rays; naive policy score {results['naive']['score']:.1f}",
             markdown_table(header, lines)]
    save_header = ["method", "score", "fraction", "threshold", "HF sac", "HF method",
                   "saving [95% CI]", "reached", "paper"]
    save_lines = []
    for method, kinds in results["savings"].items():
        for kind, rows in kinds.items():
            if kind not in PRINTED_KINDS:
                continue
            for r in rows:
                paper_saving = paper["saving"].get(str(r["fraction"])) if kind == "score" else None
                save_lines.append([
                    method, kind, f"{r['fraction']:.0%}", f"{r['threshold']:.1f}",
                    fmt(r["hf_sac"], ".0f"), fmt(r["hf_method"], ".0f"),
                    f"{fmt(r['saving'], '.1%')} [{fmt(r['low'], '.1%')}, "
                    f"{fmt(r['high'], '.1%')}]", fmt(r["reached_fraction"], ".0%"),
                    fmt(paper_saving, ".1%")])
    if save_lines:
        parts += ["HF samples saved vs sac (reached: share of resamples where the method "
                  "reaches the threshold; the other cost models are in results.json)",
                  markdown_table(save_header, save_lines), f"cost=paper: {PAPER_MODEL_NOTE}"]
    return "\n".join(parts)


def plot(results: dict, runs: dict, run_dir: Path) -> list[str]:
    """data_cost.png: Fig. 10 (score vs epoch, mean and std over seeds, with and without
    shaping); data_cost_hf.png: mean score vs HF samples with the saving thresholds."""
    from matplotlib.figure import Figure

    plot_scores(list(runs.values()), run_dir / "data_cost.png",
                title=f"score vs epoch ({results['protocol']['seeds']} seeds)")
    fig = Figure(figsize=(6, 3.8), layout="constrained")
    ax = fig.subplots()
    for method, m in results["methods"].items():
        ax.plot(np.mean(m["hf_samples_by_epoch"], axis=1), np.mean(m["scores"], axis=1),
                label=method)
    for r in results["savings"].get("mfs", {}).get("score", []):
        ax.axhline(r["threshold"], color="gray", linestyle=":", linewidth=1)
        ax.text(0, r["threshold"], f" {r['fraction']:.0%} of sac final", fontsize=7,
                va="bottom", color="gray")
    ax.set_xlabel("HF samples simulated (mean over seeds)")
    ax.set_ylabel("evaluation score (mean over seeds)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.savefig(run_dir / "data_cost_hf.png", dpi=120)
    return [str(run_dir / "data_cost.png"), str(run_dir / "data_cost_hf.png")]


def combine(results: dict, other: dict) -> dict:
    """results with the methods of another data_cost run of the same protocol added (a
    method in both keeps results'), e.g. an mfs variant's run and the sac run it is judged
    against: the seeds and the protocol must match, as the saving pairs them."""
    for key in ("protocol",):
        if results[key] != other[key]:
            raise ValueError(f"--with: its {key} {other[key]} differs from {results[key]}")
    seeds = {len(m["final_score_by_seed"]) for m in (*results["methods"].values(),
                                                      *other["methods"].values())}
    if len(seeds) != 1:
        raise ValueError(f"--with: the runs have different numbers of seeds {sorted(seeds)}")
    methods = {**other["methods"], **results["methods"]}
    order = [m for m in METHODS if m in methods]
    return {**results, "methods": {m: methods[m] for m in order}}


def main(argv=None) -> None:
    """python -m experiments.data_cost RESULTS.json --fractions 0.5 0.75: the savings of a
    finished run at other fractions of SAC's final score, printed; --with OTHER.json adds the
    methods of another run of the same protocol (the sac a variant is judged against) and
    --out writes the combined results."""
    parser = argparse.ArgumentParser(description=main.__doc__.split(":")[0])
    parser.add_argument("results", type=Path, help="a data_cost run's results.json")
    parser.add_argument("--fractions", type=float, nargs="+", default=Config().fractions)
    parser.add_argument("--resamples", type=int, default=Config.resamples)
    parser.add_argument("--with", dest="other", type=Path, help="another run's results.json")
    parser.add_argument("--out", type=Path, help="write the (combined) results here")
    args = parser.parse_args(argv)
    check_arguments(parser, (args.results, args.other), args.fractions)
    results = json.loads(args.results.read_text())
    if args.other is not None:
        try:
            results = combine(results, json.loads(args.other.read_text()))
        except ValueError as error:
            parser.error(str(error))
    results = resummarise(results, args.fractions, args.resamples)
    if args.out is not None:
        args.out.write_text(json.dumps(results, indent=2))
    print(tables(results))


if __name__ == "__main__":
    main()
