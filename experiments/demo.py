"""The simulator demo: the naive policy, or a trained actor (`experiment.actor=PATH`, a run's
actor.msgpack, with the run's `agent` settings), drives a random scene of the bare simulator
(arrived vehicles park, crashed ones stop), saved as a GIF with a summary.

`experiment.respawn=true` drives the RL environment's task instead, the one training scores:
an arrived vehicle gets a new target and a crashed one is put back at a free spot, so an
episode of 100 or more steps keeps moving (the GIF then marks no parked or crashed vehicles:
they carry on). `experiment.dpi` and `experiment.rays=false` make a smaller GIF."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np

from experiments.conf import ExperimentConfig, to_dataclass
from mfsjax import sim
from mfsjax.actors import load_expert
from mfsjax.env import respawn_many
from mfsjax.sac import SACConfig, make_sac
from mfsjax.validation import require


@dataclass
class Config(ExperimentConfig):
    name: str = "demo"
    steps: int = 60
    gif: bool = True
    actor: str = ""  # a trained actor's msgpack (its mean action drives); "" for the naive policy
    respawn: bool = False  # new targets for arrived vehicles, crashed ones put back (env.py)
    dpi: int = 80  # the GIF's resolution (its frames are 4 x 4.2 inches)
    rays: bool = True  # draw the lidar rays in the GIF


def run(cfg, run_dir: Path) -> dict:
    sim_cfg = to_dataclass(sim.SimConfig, cfg.sim)
    require(cfg.experiment.steps >= 1, "experiment", "steps", cfg.experiment.steps, ">= 1")
    require(cfg.experiment.dpi >= 10, "experiment", "dpi", cfg.experiment.dpi, ">= 10")
    respawn = cfg.experiment.respawn
    policy, name = (lambda state: sim.naive_policy(state, sim_cfg)), "naive policy"
    if cfg.experiment.actor:
        sac = make_sac(to_dataclass(SACConfig, cfg.agent), 2 + sim_cfg.obs_laser_dim)
        params = load_expert(cfg.experiment.actor, sac.init(jax.random.PRNGKey(0)).actor_params,
                             "experiment", "actor")
        policy = lambda state: sac.act_mean(params, sim.observe(state, sim_cfg))
        name = "trained actor"

    @jax.jit
    def rollout(key):
        def body(state, step_key):
            next_state, info = sim.step(state, policy(state), sim_cfg)
            if respawn:  # the environment's respawns, for one environment
                one = lambda tree: jax.tree.map(lambda x: x[None], tree)
                next_state = jax.tree.map(lambda x: x[0], respawn_many(
                    step_key[None], one(next_state), info.crashed[None], info.arrived[None],
                    sim_cfg))
            return next_state, (state, info)
        step_keys = jax.random.split(jax.random.fold_in(key, 1), cfg.experiment.steps)
        return jax.lax.scan(body, sim.reset(key, sim_cfg), step_keys)

    key = jax.random.PRNGKey(cfg.seed)
    jax.block_until_ready(rollout(key))
    start = time.perf_counter()
    _, (states, infos) = jax.block_until_ready(rollout(key))
    seconds = time.perf_counter() - start
    results = {
        "arrivals": int(np.sum(infos.arrived)),
        "crashes": int(np.sum(infos.crashed)),
        "vehicles": sim_cfg.n_vehicles,
        "steps": cfg.experiment.steps,
        "vehicle_steps_per_s": sim_cfg.n_vehicles * cfg.experiment.steps / seconds,
    }
    if cfg.experiment.gif:
        from mfsjax.sim.render import save_gif
        save_gif(states, sim_cfg, run_dir / "episode.gif", infos=None if respawn else infos,
                 dpi=cfg.experiment.dpi, rays=cfg.experiment.rays)
        results["gif"] = str(run_dir / "episode.gif")
    results["policy"], results["respawn"] = name, respawn
    print("{policy}: {arrivals} arrivals, {crashes} crashes of {vehicles} vehicles in "
          "{steps} steps{task}, {vehicle_steps_per_s:.0f} vehicle-steps/s".format(
              **results, task=" (new targets on arrival)" if respawn else ""))
    return results
