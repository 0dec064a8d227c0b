"""The RL environment on the simulator, in the gymnax 1.0 calling convention.

A continuing task inside a time-limited episode, as in the authors' code: a vehicle that
reaches its target gets a new random target and carries on, a vehicle that crashes is put
back at a random free spot, and the episode ends only by time limit (`truncated`, never
`terminated`). Unlike gymnax, `step` does not reset on its own: the observation at the time
limit is the one a critic must bootstrap from, and the trainer's cycles are whole episodes.

`params` is the SimConfig: it fixes shapes, so it is static (leave it None to use the one the
environment was built with, or bind it with functools.partial before jit).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mfsjax import sim
from mfsjax.sim import SimConfig, SimState


@struct.dataclass
class EnvState:
    sim: SimState  # the vehicles, all active between steps
    t: jax.Array  # () int32 steps taken in this episode


class NavigationEnv:
    """Multi-vehicle navigation: observations (n, 2 + obs_laser_dim), actions (n, 2)."""

    def __init__(self, cfg: SimConfig = SimConfig()):
        self.cfg = cfg

    @property
    def default_params(self) -> SimConfig:
        return self.cfg

    @property
    def num_agents(self) -> int:
        return self.cfg.n_vehicles

    @property
    def obs_dim(self) -> int:
        return 2 + self.cfg.obs_laser_dim

    @property
    def action_dim(self) -> int:
        return 2

    def _config(self, params) -> SimConfig:
        if params is None:
            return self.cfg
        if not isinstance(params, SimConfig):
            raise ValueError(f"params={params!r} is invalid: allowed a SimConfig or None")
        return params

    def reset(self, key, params: SimConfig | None = None):
        """-> obs (n, obs_dim), state: a random scene at t = 0."""
        cfg = self._config(params)
        state = EnvState(sim=sim.reset(key, cfg), t=jnp.zeros((), jnp.int32))
        return sim.observe(state.sim, cfg), state

    def step(self, key, state: EnvState, action, params: SimConfig | None = None):
        """-> obs, state, reward (n,), terminated (n,), truncated (), info.

        info holds this step's per-vehicle events: "crashed", "arrived" (bool), "shaping"
        (the progress part of the reward) and "pose" (n, 3), where each vehicle ended the
        step before respawns and new targets, which `state` already has.
        """
        one = lambda tree: jax.tree.map(lambda x: x[None], tree)
        out = self.step_many(key[None], one(state), one(action), params)
        return jax.tree.map(lambda x: x[0], out)

    def step_many(self, keys, state: EnvState, action, params: SimConfig | None = None):
        """`step` for E environments (keys (E,), every leaf with a leading E axis): the same
        outputs as vmap(step), with the respawns' rejection sampling run only for the vehicles
        that crashed or arrived (most of a step's cost when run for all of them)."""
        cfg = self._config(params)
        moved, events = jax.vmap(lambda s, a: sim.step(s, a, cfg))(state.sim, action)
        next_sim = respawn_many(keys, moved, events.crashed, events.arrived, cfg)
        t = state.t + 1
        obs = jax.vmap(lambda s: sim.observe(s, cfg))(next_sim)
        info = {"crashed": events.crashed, "arrived": events.arrived, "shaping": events.shaping,
                "pose": moved.pose}
        terminated = jnp.zeros_like(events.crashed)
        return obs, EnvState(sim=next_sim, t=t), events.reward, terminated, t >= cfg.max_steps, info


def respawn_many(keys, state: SimState, crashed, arrived, cfg: SimConfig) -> SimState:
    """New targets for arrived vehicles, new free poses for crashed ones, in E environments
    (keys (E,), crashed and arrived (E, n)), by the scene's spawn rules on each environment's
    own map (a user's obstacle set, map_id -1, spawns as map 0); all active again."""
    k_target, k_position, k_heading = jnp.moveaxis(
        jax.vmap(lambda key: jax.random.split(key, 3))(keys), 1, 0)
    gap = sim.scenes.spawn_gap(cfg)
    position = state.pose[..., :2]
    map_id = None if state.obstacles is None else jnp.maximum(state.obstacles.map_id, 0)
    target = sim.place_points_many(k_target, state.target, ~arrived, gap, cfg, anchor=position,
                                   anchor_dist=cfg.min_target_distance, map_id=map_id)
    position = sim.place_points_many(k_position, position, ~crashed, gap, cfg, anchor=target,
                                     anchor_dist=cfg.min_target_distance, map_id=map_id)
    heading = jax.vmap(lambda key: sim.scenes.random_heading(key, cfg.n_vehicles))(k_heading)
    heading = jnp.where(crashed, heading, state.pose[..., 2])
    pose = jnp.concatenate([position, heading[..., None]], axis=-1)
    return state.replace(pose=pose, target=target, active=jnp.ones_like(state.active))
