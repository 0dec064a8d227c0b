"""What a run reports: an epoch's metrics.jsonl record, results.json's summary and the plot of
the scores by epoch."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mfsjax import fidelity, sim
from mfsjax.actors import save_actors
from mfsjax.rollout import TrainCarry
from mfsjax.tally import level_history
from mfsjax.train.config import TrainConfig
from mfsjax.train.trainer import EvalMetrics, Trainer

COUNTS = ("hf_samples", "lf_samples", "lf_samples_as_authors", "puzzles_found",
          "puzzles_gated_out", "puzzles_solved", "rewinds", "retries", "plan_transitions",
          "data_cost_us", "data_cost_hf_ratio36", "lf_cost_share",
          "lf_cost_share_ratio36")  # per epoch in results.json (cumulative, mean over seeds)


def reward_settings(sim_cfg: sim.SimConfig) -> dict:
    return {"r_reach": sim_cfg.r_reach, "r_crash": sim_cfg.r_crash,
            "progress_coef": sim_cfg.progress_coef}


def epoch_record(epoch, carry, train_cfg, eval_metrics, cycle_metrics, update_metrics,
                 wall_time, counts: dict) -> dict:
    """One metrics.jsonl line; counts: the cumulative samples, puzzles and data cost."""
    score = np.asarray(eval_metrics.score).mean(axis=1)  # (S,)
    unshaped = np.asarray(eval_metrics.score_unshaped).mean(axis=1)
    reaches = np.asarray(eval_metrics.reaches).mean(axis=(1, 2))  # per vehicle per episode
    crashes = np.asarray(eval_metrics.crashes).mean(axis=(1, 2))
    env_steps = int(np.asarray(carry.env_steps)[0])
    mean_of = lambda records, name: float(np.mean([np.asarray(getattr(r, name))
                                                   for r in records]))
    return {
        "epoch": epoch, "cycles": epoch * train_cfg.eval_every,
        "stored_samples": env_steps * train_cfg.num_envs, **counts,
        "score_mean": float(score.mean()), "score_std": float(score.std()),
        "score": score.tolist(), "score_unshaped": unshaped.tolist(),
        "score_unshaped_mean": float(unshaped.mean()),
        "reaches_per_episode": reaches.tolist(), "crashes_per_episode": crashes.tolist(),
        "train_reward": mean_of(cycle_metrics, "reward"),
        "train_reaches_per_episode": mean_of(cycle_metrics, "reaches"),
        "train_crashes_per_episode": mean_of(cycle_metrics, "crashes"),
        **({name: mean_of(update_metrics, name) for name in
            ("critic_loss", "actor_loss", "temperature_loss", "temperature", "entropy", "q")}
           if update_metrics else {}),
        "updates": int(np.asarray(carry.agent.updates)[0]),
        "wall_time_s": wall_time,
    }


def summary(spec, trainer: Trainer, history: list[dict], final: EvalMetrics,
            naive: EvalMetrics, costs: dict, carry: TrainCarry, run_dir: Path | None) -> dict:
    """results.json's content for the run `spec` (a `mfsjax.train.RunSpec`); with run_dir the
    final actors are saved there too."""
    out = {**results(spec.train, spec.sim, history, final, naive), "costs": costs,
           "mesh": dict(trainer.mesh.shape)}
    if run_dir:
        score = np.asarray(final.score).mean(axis=1)  # (S,)
        out["actor"] = save_actors(run_dir, spec.train.seed, carry.agent.actor_params, score)
    return out


def results(train_cfg: TrainConfig, sim_cfg: sim.SimConfig, history: list[dict],
            final: EvalMetrics, naive: EvalMetrics) -> dict:
    """The run's summary (results.json): scores (epochs x seeds), samples, final evaluation."""
    score = np.asarray(final.score).mean(axis=1)  # (S,)
    per_vehicle = lambda x: np.asarray(x).mean(axis=(0, 1))  # (n,) over seeds and episodes
    return {
        "method": train_cfg.method,
        "seeds": list(range(train_cfg.seed, train_cfg.seed + train_cfg.seeds)),
        "epochs": [h["epoch"] for h in history],
        "final_score": float(score.mean()),
        "final_score_std": float(score.std()),
        "final_score_unshaped": float(np.asarray(final.score_unshaped).mean()),
        "scores": [h["score"] for h in history],
        "scores_unshaped": [h["score_unshaped"] for h in history],
        **{name: [h[name] for h in history] for name in COUNTS},
        **{f"final_{name}_per_seed": history[-1][f"{name}_per_seed"] if history else []
           for name in ("hf_samples", "lf_samples", "lf_samples_as_authors", "puzzles_found",
                        "puzzles_gated_out", "puzzles_solved")},
        "reaches_per_episode": float(per_vehicle(final.reaches).mean()),
        "crashes_per_episode": float(per_vehicle(final.crashes).mean()),
        "reaches_per_episode_by_vehicle": per_vehicle(final.reaches).tolist(),
        "crashes_per_episode_by_vehicle": per_vehicle(final.crashes).tolist(),
        "naive": {"score": float(np.mean(naive.score)),
                  "score_unshaped": float(np.mean(naive.score_unshaped)),
                  "reaches_per_episode": float(np.mean(naive.reaches)),
                  "crashes_per_episode": float(np.mean(naive.crashes))},
        "eval_episodes": train_cfg.eval_episodes,
        "wall_time_s": history[-1]["wall_time_s"] if history else 0.0,
        "wall_time_by_epoch": [h["wall_time_s"] for h in history],
        "reward": reward_settings(sim_cfg),
        "fidelity": [list(level) for level in train_cfg.schedule(sim_cfg)],
        "hf_level": fidelity.level_name(sim_cfg.n_laser, sim_cfg.substeps),
        "level_by_epoch": [h.get("level") for h in history],
        "samples_by_level": level_history(history, "samples_by_level_per_seed"),
        "stored_by_level": level_history(history, "stored_by_level_per_seed"),
    }


def plot_scores(runs: list[dict], path: Path, title: str = "") -> None:
    """Score per epoch (mean and std over seeds), with and without shaping, one line per run
    (results dicts); the naive policy's evaluation score is drawn dashed for reference."""
    from matplotlib.figure import Figure  # not pyplot: a notebook's backend stays as it is

    fig = Figure(figsize=(10, 3.8), layout="constrained")
    axes = fig.subplots(1, 2)
    for ax, key, label in ((axes[0], "scores", "score"),
                           (axes[1], "scores_unshaped", "score without shaping")):
        for run in runs:
            scores = np.asarray(run[key], dtype=float)  # (epochs, seeds)
            mean, std = scores.mean(axis=1), scores.std(axis=1)
            line, = ax.plot(run["epochs"], mean, label=f"{run['method']} ({scores.shape[1]} "
                            f"seed{'s' if scores.shape[1] > 1 else ''})")
            ax.fill_between(run["epochs"], mean - std, mean + std, alpha=0.2,
                            color=line.get_color())
        naive = runs[0]["naive"]["score" if key == "scores" else "score_unshaped"]
        ax.axhline(naive, color="gray", linestyle="--", label="naive policy")
        ax.set_xlabel("epoch")
        ax.set_ylabel(f"evaluation {label}")
        ax.grid(alpha=0.3)
    axes[0].legend()
    if title:
        fig.suptitle(title)
    fig.savefig(path, dpi=120)
