"""Paper Figure 9 (V.B): what each fidelity level costs and what training on it loses.

Cost: the paper-preset simulator under the naive policy, 100 episodes at E = 1, at n_laser 0,
8, 32, 128 (10 sub-steps) and LF (0 rays, 1 sub-step), timed by `mfsjax.sim.timing`: our
JAX simulator and its NumPy twin (a plain Python loop, the kind of simulator the paper timed).
Ratios are over n_laser = 0, as the paper's 36x and 7x are.

Loss: SAC trained with the paper's protocol at each n_laser (fewer rays are repeated to fill
the observation's 128-wide laser block, so one network fits every level), then its final mean
policy evaluated on the HF simulator (`eval_n_laser` = 128 rays) over the fixed evaluation
scenes; the gap is each level's score at 128 minus the 128-trained policy's.

`python -m experiments.run experiment=fidelity_cost` runs the paper's protocol (8 seeds, 1000
cycles, E = 1); `experiment.seeds`, `experiment.cycles` and `experiment.levels` shrink it (they
replace the top-level `seeds` and `train.cycles`); `experiment.train=false` times the simulator
alone. Timings suffer from other load on the machine: results.json records the load average.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from experiments.conf import ExperimentConfig, to_dataclass, train_config
from mfsjax.sac import SACConfig
from mfsjax.sim import SimConfig
from mfsjax.sim.layouts import scene_record
from mfsjax.sim.timing import HF_SUBSTEPS, LF, Fidelity, episode_costs
from mfsjax.tables import fmt, markdown_table
from mfsjax.train import RunSpec, make_trainer, plot_scores, train
from mfsjax.validation import require_all

PAPER = {"seconds_128": 6.11, "over_no_rays": {0: 1.0, 8: 36 / 7, 128: 36.0}}


@dataclass
class Config(ExperimentConfig):
    name: str = "fidelity_cost"
    levels: list[int] = field(default_factory=lambda: [0, 8, 32, 128])  # n_laser trained at
    eval_n_laser: int = 128  # the HF level every policy is evaluated at
    seeds: int = 8
    cycles: int = 1000
    episodes: int = 100  # naive episodes timed per fidelity (paper: 100)
    numpy_episodes: int = 100  # of them, how many the NumPy loop times (scaled to episodes)
    repeats: int = 11  # JAX timing: median of this many (one 100-episode pass is short)
    train: bool = True  # false: the cost part alone (e.g. again on a quiet machine)
    plot: bool = True


def _validate(exp) -> None:
    checks = [
        ("levels", list(exp.levels), len(exp.levels) > 0 and all(
            isinstance(k, int) and k >= 0 for k in exp.levels), "a non-empty list of ints >= 0"),
        ("eval_n_laser", exp.eval_n_laser, exp.eval_n_laser >= 1, ">= 1"),
        ("episodes", exp.episodes, exp.episodes >= 1, ">= 1"),
        ("numpy_episodes", exp.numpy_episodes, exp.numpy_episodes >= 0, ">= 0 (0: no NumPy)"),
        ("repeats", exp.repeats, exp.repeats >= 1, ">= 1"),
    ]
    require_all("experiment", checks)


def measure_cost(exp, base: SimConfig = SimConfig()) -> list[dict]:
    """The episode cost per fidelity of `base` (`episode_costs`: its scene and vehicles), with
    time per transition (one environment step of all vehicles) and ratios over n_laser = 0 at
    the same sub-steps."""
    costs = episode_costs(sorted(set(exp.levels) | {0}), exp.episodes, exp.repeats,
                          exp.numpy_episodes or None, base)
    no_rays = next(c for c in costs if (c["n_laser"], c["substeps"]) == (0, HF_SUBSTEPS))
    rows = []
    for c in costs:
        transitions = c["episodes"] * c["episode_steps"]
        per = lambda key: None if c[key] is None else 1e6 * c[key] / transitions
        over = lambda key: None if c[key] is None else c[key] / no_rays[key]
        lf = (c["n_laser"], c["substeps"]) == tuple(LF)
        rows.append({**c, "lf": lf, "jax_us_per_transition": per("jax_seconds"),
                     "numpy_us_per_transition": per("numpy_seconds"),
                     "jax_over_no_rays": over("jax_seconds"),
                     "numpy_over_no_rays": over("numpy_seconds"),
                     "paper_over_no_rays": None if lf else PAPER["over_no_rays"].get(c["n_laser"])})
    return rows


def run(cfg, run_dir: Path) -> dict:
    exp = cfg.experiment
    _validate(exp)
    sim_cfg = to_dataclass(SimConfig, cfg.sim)
    sac_cfg = to_dataclass(SACConfig, cfg.agent)
    train_cfg = train_config(cfg).replace(method="sac", seeds=exp.seeds, cycles=exp.cycles)
    hf_cfg = sim_cfg.replace(n_laser=exp.eval_n_laser)
    RunSpec(train_cfg, hf_cfg, sac_cfg)
    started = time.perf_counter()
    load = os.getloadavg()
    cost = measure_cost(exp, sim_cfg)
    cost_seconds = time.perf_counter() - started
    print(cost_table(cost))

    hf_trainer = make_trainer(RunSpec(train_cfg, hf_cfg, sac_cfg))
    levels, runs = [], []
    for n_laser in exp.levels if exp.train else []:
        level_cfg = sim_cfg.replace(n_laser=n_laser)
        result, carry = train(RunSpec(train_cfg, level_cfg, sac_cfg),
                              run_dir=run_dir / f"n_laser_{n_laser}",
                              trainer=hf_trainer if level_cfg == hf_cfg else None)
        at_hf = hf_trainer.evaluate(carry.agent.actor_params, False)
        score = np.asarray(at_hf.score).mean(axis=1)  # (S,)
        levels.append({
            "n_laser": n_laser, "score_at_hf": float(score.mean()),
            "score_at_hf_std": float(score.std()), "score_at_hf_by_seed": score.tolist(),
            "score_unshaped_at_hf": float(np.asarray(at_hf.score_unshaped).mean()),
            "reaches_per_episode_at_hf": float(np.asarray(at_hf.reaches).mean()),
            "crashes_per_episode_at_hf": float(np.asarray(at_hf.crashes).mean()),
            "score_own_level": result["final_score"],
            "score_own_level_std": result["final_score_std"],
            "wall_time_s": result["wall_time_s"]})
        runs.append({**result, "method": f"n_laser {n_laser}"})
    reference = next((lv["score_at_hf"] for lv in levels if lv["n_laser"] == exp.eval_n_laser),
                     None)
    for lv in levels:
        lv["gap_to_hf_trained"] = None if reference is None else lv["score_at_hf"] - reference

    results = {
        "cost": cost, "levels": levels, "naive_at_hf": runs[0]["naive"] if runs else None,
        "protocol": {"seeds": train_cfg.seeds, "cycles": train_cfg.cycles,
                     "num_envs": train_cfg.num_envs, "n_vehicles": sim_cfg.n_vehicles,
                     "eval_n_laser": exp.eval_n_laser, "eval_episodes": train_cfg.eval_episodes,
                     **scene_record(sim_cfg)},
        "paper": PAPER, "load_average_at_start": load, "cost_wall_time_s": cost_seconds,
        "wall_time_s": time.perf_counter() - started,
    }
    if exp.plot:
        results["plots"] = [str(plot_figure9(results, run_dir / "fidelity_cost.png"))]
        if runs:
            plot_scores(runs, run_dir / "fidelity_cost_curves.png",
                        title="SAC at each n_laser, evaluated at its own level")
            results["plots"].append(str(run_dir / "fidelity_cost_curves.png"))
    if levels:
        print(level_table(results))
    return results


def cost_table(cost: list[dict]) -> str:
    """Seconds for the naive episodes, time per transition and ratios over no rays, beside the
    paper's."""
    header = ["fidelity", "jax s", "jax us/tr", "jax / 0 rays", "numpy s", "numpy us/tr",
              "numpy / 0 rays", "paper s", "paper / 0 rays"]
    lines = [[Fidelity(c["n_laser"], c["substeps"]).label, fmt(c["jax_seconds"]),
              fmt(c["jax_us_per_transition"]), fmt(c["jax_over_no_rays"], ".2f"),
              fmt(c["numpy_seconds"]), fmt(c["numpy_us_per_transition"]),
              fmt(c["numpy_over_no_rays"], ".2f"), fmt(c["paper_seconds"]),
              fmt(c["paper_over_no_rays"], ".1f")] for c in cost]
    c = cost[0]
    return (f"{c['episodes']} naive episodes of {c['episode_steps']} steps, {c['n_vehicles']} "
            f"vehicles, E = 1\n" + markdown_table(header, lines))


def level_table(results: dict) -> str:
    p = results["protocol"]
    header = ["trained at n_laser", f"score at {p['eval_n_laser']}", "gap",
              "unshaped at HF", "score at own level", "train s"]
    lines = [[str(lv["n_laser"]), f"{lv['score_at_hf']:.1f} +- {lv['score_at_hf_std']:.1f}",
              fmt(lv["gap_to_hf_trained"], "+.1f"), f"{lv['score_unshaped_at_hf']:.1f}",
              f"{lv['score_own_level']:.1f} +- {lv['score_own_level_std']:.1f}",
              f"{lv['wall_time_s']:.0f}"] for lv in results["levels"]]
    return (f"SAC, {p['seeds']} seeds x {p['cycles']} cycles, E = {p['num_envs']}, "
            f"{p['n_vehicles']} vehicles; mean +- std over seeds of the final mean policy's "
            f"score on {p['eval_episodes']} evaluation episodes (naive policy at HF: "
            f"{results['naive_at_hf']['score']:.1f})\n" + markdown_table(header, lines))


def plot_figure9(results: dict, path: Path) -> Path:
    """Time per transition (gray, left) and the score at HF (blue, right) against n_laser."""
    from matplotlib.figure import Figure

    cost = {c["n_laser"]: c for c in results["cost"] if not c["lf"]}
    levels = results["levels"]
    ticks = sorted(set(cost) | {lv["n_laser"] for lv in levels})
    x = {k: i for i, k in enumerate(ticks)}
    fig = Figure(figsize=(6, 3.8), layout="constrained")
    ax = fig.subplots()
    for key, style, label in (("jax_us_per_transition", "-o", "JAX, E = 1"),
                              ("numpy_us_per_transition", "--s", "NumPy loop")):
        points = [(x[k], c[key]) for k, c in sorted(cost.items()) if c[key] is not None]
        if points:
            ax.plot(*zip(*points), style, color="gray", label=f"time per transition ({label})")
    ax.set_yscale("log")
    ax.set_ylabel("time per transition (us)", color="gray")
    ax.set_xticks(range(len(ticks)), [str(k) for k in ticks])
    ax.set_xlabel("n_laser (training level)")
    right = ax.twinx()
    right.errorbar([x[lv["n_laser"]] for lv in levels], [lv["score_at_hf"] for lv in levels],
                   yerr=[lv["score_at_hf_std"] for lv in levels], fmt="-o", color="tab:blue",
                   capsize=3, label="SAC score at HF")
    right.set_ylabel(f"score at n_laser = {results['protocol']['eval_n_laser']}",
                     color="tab:blue")
    handles = ax.get_legend_handles_labels()[0] + right.get_legend_handles_labels()[0]
    ax.legend(handles=handles, fontsize=8, loc="center left")
    p = results["protocol"]
    ax.set_title(f"cost and HF score per fidelity ({p['seeds']} seeds, {p['cycles']} cycles)",
                 fontsize=10)
    fig.savefig(path, dpi=120)
    return path
