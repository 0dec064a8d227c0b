"""Train one method (sac, mfs or expert) with the paper's protocol: curves, checkpoints, actors.

`python -m experiments.run experiment=train [method=sac|mfs|expert] [seeds=N] [train.cycles=...]
[mfs.search.t_max=...]` leaves metrics.jsonl, results.json, scores.png, checkpoints/ and the final
actors (actor.msgpack: the best seed's) in the run directory; `resume=true` with the same
`hydra.run.dir=` continues an interrupted run. `method=expert mfs.expert_path=<a previous run
dir>/actor.msgpack` is the paper's well-trained expert policy method.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from experiments.conf import ExperimentConfig, run_logger, to_dataclass, train_config
from mfsjax.mfs import MFSConfig
from mfsjax.sac import SACConfig
from mfsjax.sim import SimConfig
from mfsjax.train import RunSpec, plot_scores, train


@dataclass
class Config(ExperimentConfig):
    name: str = "train"
    plot: bool = True


def run(cfg, run_dir: Path) -> dict:
    sim_cfg = to_dataclass(SimConfig, cfg.sim)
    sac_cfg = to_dataclass(SACConfig, cfg.agent)
    train_cfg = train_config(cfg)
    mfs_cfg = to_dataclass(MFSConfig, cfg.mfs)
    RunSpec(train_cfg, sim_cfg, sac_cfg, mfs_cfg)
    with run_logger(cfg, run_dir, train_cfg.method) as logger:
        results, _ = train(RunSpec(train_cfg, sim_cfg, sac_cfg, mfs_cfg), run_dir=run_dir,
                           resume=cfg.resume, logger=logger)
    if cfg.experiment.plot:
        plot_scores([results], run_dir / "scores.png",
                    title=f"{train_cfg.method}, {sim_cfg.n_vehicles} vehicles, "
                          f"{sim_cfg.n_laser} rays")
        results["plot"] = str(run_dir / "scores.png")
    print(summary(results))
    return results


def summary(results: dict) -> str:
    """A short table: score per epoch (mean over seeds) and the final evaluation."""
    lines = [f"{'epoch':>5} {'hf_samples':>10} {'lf_samples':>10} {'solved/found':>13} "
             f"{'score':>8} {'unshaped':>8}"]
    for epoch, hf, lf, solved, found, score, unshaped in zip(
            results["epochs"], results["hf_samples"], results["lf_samples"],
            results["puzzles_solved"], results["puzzles_found"], results["scores"],
            results["scores_unshaped"]):
        lines.append(f"{epoch:>5} {hf:>10.0f} {lf:>10.0f} {f'{solved:g}/{found:g}':>13} "
                     f"{sum(score) / len(score):>8.1f} {sum(unshaped) / len(unshaped):>8.1f}")
    naive = results["naive"]
    lines.append(
        f"final score {results['final_score']:.1f} +- {results['final_score_std']:.1f} "
        f"(naive policy {naive['score']:.1f}); reaches {results['reaches_per_episode']:.2f} and "
        f"crashes {results['crashes_per_episode']:.2f} per vehicle per episode (naive "
        f"{naive['reaches_per_episode']:.2f} / {naive['crashes_per_episode']:.2f}); "
        f"{results['wall_time_s']:.0f} s")
    return "\n".join(lines)
