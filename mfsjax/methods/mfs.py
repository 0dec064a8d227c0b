"""Methods mfs and expert (paper Algorithm 1): the chunked MFS rollout of `mfsjax.mfs`, the dep
vehicles of a solved puzzle following the DFS's plans (mfs) or a saved trained policy (expert).
Each cycle is one episode of every environment, its transitions stored as the cycle ends."""

from __future__ import annotations

from collections.abc import Callable

import jax

from mfsjax import mfs
from mfsjax.actors import load_expert
from mfsjax.methods.base import Explorer, Method
from mfsjax.rollout import explore_policy, store_seed


def mfs_explorer(rollout: mfs.MFS, solver: mfs.Solver | None = None,
                 load_expert_params: Callable | None = None) -> Explorer:
    """Every cycle is `mfsjax.mfs.run_cycle`: with the solver's searches (mfs; close() ends its
    pool), or with the mean action of the actor load_expert_params() gives at init() for the
    dep vehicles (expert)."""
    expert = {"params": None}

    def init():
        if load_expert_params is not None:
            expert["params"] = load_expert_params()

    stores = rollout.finish_stored is not None

    def run(carry, cycle, uniform, tally):
        return mfs.run_cycle(rollout, solver, carry, cycle, uniform, expert["params"], tally,
                             store=stores)
    return Explorer(init=init, run_cycle=run,
                    close=solver.close if solver is not None else lambda: None, stores=stores)


class MFS(Method):
    """Crashes detected in the HF rollout become puzzles, solved on LF by the DFS; a solved
    puzzle's environment is rewound and its dep vehicles follow the plans."""

    name = "mfs"
    settings_field = "mfs"
    speed_settings = ("workers", "parallel_min")  # how the searches run, not what they find
    expert = False

    def check(self, spec) -> None:
        mfs.check_mfs(self.name, spec.mfs, spec.train.steps_per_cycle, spec.sim.max_steps,
                      spec.sac.buffer_size, spec.train.num_envs, spec.sim.n_vehicles)

    def build(self, spec, env, sac, constrain: Callable) -> mfs.MFS:
        return mfs.make_mfs(env, explore_policy(sac), spec.mfs, spec.train.num_envs, sac,
                            expert=self.expert, cycles=spec.train.cycles, constrain=constrain,
                            store=store_seed)

    def init_state(self, exploration: mfs.MFS, carry) -> mfs.MFSState:
        return exploration.seed.init(carry)

    def state_sharding(self, exploration: mfs.MFS, state: mfs.MFSState, mesh) -> mfs.MFSState:
        return mfs.explore_sharding(state, mesh)

    def resume_free(self, spec) -> tuple[str, ...]:
        """The search gate fades over the run's cycles, so a gated run keeps them."""
        gated = spec.mfs.search_decay > 0 and spec.mfs.search_fade == "cycle"
        return () if gated else ("cycles",)

    def explorer(self, trainer, spec) -> Explorer:
        return mfs_explorer(trainer.exploration, mfs.Solver(spec.sim, spec.mfs))


class Expert(MFS):
    """MFS's rollout with a saved trained policy (MFSConfig.expert_path) in place of the DFS."""

    name = "expert"
    expert = True

    def explorer(self, trainer, spec) -> Explorer:
        """init() loads the actor at expert_path, checked against this run's actor."""
        template = trainer.sac.networks.actor_init(jax.random.PRNGKey(0))
        return mfs_explorer(trainer.exploration, load_expert_params=lambda: load_expert(
            spec.mfs.expert_path, template))

