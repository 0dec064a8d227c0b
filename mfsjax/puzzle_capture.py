"""The crash puzzles an MFS rollout hands its solver, captured as they come: the real puzzles
that the `crash_puzzles` experiment and `benchmarks/search_bench.py` search, rather than Table
1's random scenes. In the library so that neither imports the other.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mfsjax import mfs
from mfsjax.actors import load_expert
from mfsjax.sac import SACConfig
from mfsjax.sim import SimConfig
from mfsjax.tally import Tally
from mfsjax.train import RunSpec, TrainConfig, make_trainer, seed_keys


class RecordingSolver(mfs.Solver):
    """A Solver that keeps every batch of puzzles it is given, in order."""

    def __init__(self, sim_cfg: SimConfig, mfs_cfg: mfs.MFSConfig):
        super().__init__(sim_cfg, mfs_cfg)
        self.batches = []

    def solve(self, puzzles) -> list:
        self.batches.append(list(puzzles))
        return super().solve(puzzles)


def capture(sim_cfg: SimConfig, actor: str, num_envs: int, cycles: int, seed: int) -> list:
    """The puzzles of `cycles` mfs cycles of E environments under `actor` (every crash
    searched with the paper's search, so the rollout is the one MFS trains on), as the
    batches the rollout's chunks handed to the solver."""
    mfs_cfg = mfs.MFSConfig(search_decay=0.0)
    sac_cfg = SACConfig(buffer_size=max(100_000, sim_cfg.max_steps * num_envs
                                        * sim_cfg.n_vehicles))
    train_cfg = TrainConfig(method="mfs", seed=seed, num_envs=num_envs,
                            steps_per_cycle=sim_cfg.max_steps)
    trainer = make_trainer(RunSpec(train_cfg, sim_cfg, sac_cfg, mfs_cfg))
    carry = trainer.init(seed_keys(train_cfg))
    if actor:
        one = jax.tree.map(lambda x: x[0], carry.agent.actor_params)
        params = jax.tree.map(lambda x: x[None], load_expert(actor, one))
        carry = carry.replace(agent=carry.agent.replace(actor_params=params))
    solver = RecordingSolver(sim_cfg, mfs_cfg)
    tally = Tally.zeros(1)
    try:
        for cycle in range(cycles):
            carry, _, tally = mfs.run_cycle(trainer.exploration, solver, carry, cycle,
                                            jnp.asarray(False), None, tally)
    finally:
        solver.close()
    return solver.batches
