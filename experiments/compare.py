"""The main job: a small mfs-vs-sac comparison that finishes in a few minutes on a CPU.

`data_cost` (paper Fig. 10) at a size that learns quickly: 3 vehicles, 8 rays in an 8-wide
observation block, 40-step episodes, 4 environments, 100 updates per cycle, 2 seeds, 80
cycles. These fields replace the run's `sim`, `train` and `agent` settings of the same
meaning (`experiment=data_cost` is the paper's protocol on the `sim` preset instead). Leaves
data_cost.png (score vs epoch, mean and std over seeds, with and without shaping),
data_cost_hf.png (score vs HF samples with the thresholds) and each method's run directory.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import OmegaConf

from experiments import data_cost


@dataclass
class Config(data_cost.Config):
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


def run(cfg, run_dir: Path) -> dict:
    exp = cfg.experiment
    small = OmegaConf.merge(cfg, {
        "sim": {"n_vehicles": exp.n_vehicles, "n_laser": exp.n_laser,
                "obs_laser_dim": max(exp.n_laser, 1), "max_steps": exp.max_steps},
        "train": {"steps_per_cycle": exp.max_steps, "num_envs": exp.num_envs,
                  "updates_per_cycle": exp.updates_per_cycle, "eval_every": exp.eval_every,
                  "eval_episodes": exp.eval_episodes},
        "agent": {"batch_size": exp.batch_size, "hidden": list(exp.hidden)}})
    return data_cost.run(small, run_dir)
