"""The two methods' `Explorer`s for the training loop: `mfs_explorer` (the DFS's plans) and
`expert_explorer` (a saved policy's actions)."""

from __future__ import annotations

from collections.abc import Callable

from mfsjax.actors import load_expert
from mfsjax.mfs.host import Solver, run_cycle
from mfsjax.mfs.rollout import MFS
from mfsjax.rollout import Explorer


def mfs_explorer(mfs: MFS, solver: Solver) -> Explorer:
    """Method mfs: every cycle is `run_cycle` with the solver's searches; close() ends the
    solver's pool."""
    stores = mfs.finish_stored is not None

    def run(carry, cycle, uniform, tally):
        return run_cycle(mfs, solver, carry, cycle, uniform, None, tally, store=stores)
    return Explorer(init=lambda: None, run_cycle=run, close=solver.close, stores=stores)


def expert_explorer(mfs: MFS, expert_path: str, template: Callable) -> Explorer:
    """Method expert: init() loads the actor at expert_path (checked against template(), this
    run's actor), and every cycle is `run_cycle` with its mean action for the dep vehicles."""
    expert = {}

    def init():
        expert["params"] = load_expert(expert_path, template())

    stores = mfs.finish_stored is not None

    def run(carry, cycle, uniform, tally):
        return run_cycle(mfs, None, carry, cycle, uniform, expert["params"], tally,
                         store=stores)
    return Explorer(init=init, run_cycle=run, close=lambda: None, stores=stores)
