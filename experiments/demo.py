"""The simulator demo: the naive policy, or a trained actor (`experiment.actor=PATH`, a run's
actor.msgpack, with the run's `agent` settings), drives a random scene of the bare simulator
(arrived vehicles park, crashed ones stop), saved as a GIF with a summary."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np

from experiments.conf import ExperimentConfig, to_dataclass
from mfsjax import sim
from mfsjax.actors import load_expert
from mfsjax.sac import SACConfig, make_sac
from mfsjax.validation import require


@dataclass
class Config(ExperimentConfig):
    name: str = "demo"
    steps: int = 60
    gif: bool = True
    actor: str = ""  # a trained actor's msgpack (its mean action drives); "" for the naive policy


def run(cfg, run_dir: Path) -> dict:
    sim_cfg = to_dataclass(sim.SimConfig, cfg.sim)
    require(cfg.experiment.steps >= 1, "experiment", "steps", cfg.experiment.steps, ">= 1")
    policy, name = (lambda state: sim.naive_policy(state, sim_cfg)), "naive policy"
    if cfg.experiment.actor:
        sac = make_sac(to_dataclass(SACConfig, cfg.agent), 2 + sim_cfg.obs_laser_dim)
        params = load_expert(cfg.experiment.actor, sac.init(jax.random.PRNGKey(0)).actor_params,
                             "experiment", "actor")
        policy = lambda state: sac.act_mean(params, sim.observe(state, sim_cfg))
        name = "trained actor"

    @jax.jit
    def rollout(key):
        def body(state, _):
            next_state, info = sim.step(state, policy(state), sim_cfg)
            return next_state, (state, info)
        return jax.lax.scan(body, sim.reset(key, sim_cfg), None, length=cfg.experiment.steps)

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
        save_gif(states, sim_cfg, run_dir / "episode.gif", infos=infos)
        results["gif"] = str(run_dir / "episode.gif")
    results["policy"] = name
    print("{policy}: {arrivals} arrivals, {crashes} crashes of {vehicles} vehicles in "
          "{steps} steps, {vehicle_steps_per_s:.0f} vehicle-steps/s".format(**results))
    return results
