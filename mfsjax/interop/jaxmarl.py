"""NavigationEnv behind JaxMARL's `MultiAgentEnv` interface (jaxmarl >= 0.2).

Agents are `vehicle_0` ... `vehicle_{n-1}`; observations, actions and rewards are our arrays'
rows keyed by agent. `step_env` is one `NavigationEnv.step` with the same key, so a rollout
through the adapter equals one through our API; the base class's `step` splits its key into
(step key, reset key) and, at the time limit, swaps in `reset(reset key)`.

Semantics that differ from ours: JaxMARL has one `dones` per agent, where we keep
`terminated` (never, in this task) apart from `truncated` (the time limit). `dones` is their
union, so a learner that reads it as terminal cuts the return at the time limit; the split is
kept in `info["terminated"]` and `info["truncated"]`, and with `full_info=True` the
observation before the auto-reset (the one to bootstrap from) is in `info["next_obs"]`.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from jaxmarl.environments.multi_agent_env import MultiAgentEnv
from jaxmarl.environments.spaces import Box

from mfsjax import sim
from mfsjax.env import EnvState, NavigationEnv
from mfsjax.sim import SimConfig

ROUNDING = 1e-6  # relative margin under the laser block's 0, for float32 rounding


def observation_bounds(cfg: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of one agent's observation (2 + obs_laser_dim,), from laser.observe.

    The laser block is [0, 1] as proximity or [0, laser_range] in metres, its low bound
    lowered by ROUNDING: compiled, 1 - range / laser_range may read -3e-8 where a ray sees
    nothing (a fused multiply-add), which Box.contains would reject. The target's two
    inputs are bounded only with walls (vehicles and targets then stay in the arena: at most
    its diagonal 2 sqrt(2) a, or sqrt(2) divided by the side 2a); without walls a vehicle may
    drive out of the arena, so they are unbounded (-inf, inf).
    """
    metres = cfg.observation == "range"
    top = cfg.laser_range if metres else 1.0
    reach = np.sqrt(2.0) * (2 * cfg.arena_half_size if metres else 1.0) if cfg.walls else np.inf
    width = cfg.obs_laser_dim
    low = np.concatenate([[-reach, -reach], np.full(width, -ROUNDING * top)])
    high = np.concatenate([[reach, reach], np.full(width, top)])
    return low.astype(np.float32), high.astype(np.float32)


class JaxMARLNavigation(MultiAgentEnv):
    """Multi-vehicle navigation as a JaxMARL environment; the state is our `EnvState`.

    info holds per-agent (n,) arrays, as JaxMARL's baselines reshape every info leaf to
    (num_actors,): "crashed", "arrived", "shaping", "terminated", "truncated"; `full_info`
    adds "pose" (n, 3) and "next_obs" (n, obs_dim), the observation before any auto-reset.
    """

    def __init__(self, cfg: SimConfig = SimConfig(), full_info: bool = False):
        super().__init__(num_agents=cfg.n_vehicles)
        self.cfg = cfg
        self.full_info = full_info
        self.env = NavigationEnv(cfg)
        self.agents = [f"vehicle_{i}" for i in range(cfg.n_vehicles)]
        low, high = observation_bounds(cfg)
        self.observation_spaces = {a: Box(low, high, (self.env.obs_dim,)) for a in self.agents}
        self.action_spaces = {a: Box(-1.0, 1.0, (self.env.action_dim,)) for a in self.agents}

    def _split(self, rows) -> dict:
        """Our (n, ...) array -> {agent: row}."""
        return {a: rows[i] for i, a in enumerate(self.agents)}

    @partial(jax.jit, static_argnums=(0,))
    def reset(self, key):
        """-> obs dict, state: `NavigationEnv.reset(key)`, a random scene at t = 0."""
        obs, state = self.env.reset(key)
        return self._split(obs), state

    def step_env(self, key, state: EnvState, actions: dict):
        """-> obs, state, rewards, dones (with "__all__"), info: `NavigationEnv.step(key, ...)`
        with the actions stacked in agent order; no auto-reset (the base class's `step` does it)."""
        action = jnp.stack([actions[a] for a in self.agents])
        obs, state, reward, terminated, truncated, info = self.env.step(key, state, action)
        done = terminated | truncated
        dones = {**self._split(done), "__all__": jnp.all(done)}
        out = {k: info[k] for k in ("crashed", "arrived", "shaping")}
        out["terminated"] = terminated
        out["truncated"] = jnp.broadcast_to(truncated, terminated.shape)
        if self.full_info:
            out["pose"], out["next_obs"] = info["pose"], obs
        return self._split(obs), state, self._split(reward), dones, out

    def get_obs(self, state: EnvState) -> dict:
        """Observations of a state (the base class's `step` uses it with a given reset_state)."""
        return self._split(sim.observe(state.sim, self.cfg))

    @property
    def name(self) -> str:
        return "MFSNavigation"

    @property
    def agent_classes(self) -> dict:
        """One class: every vehicle shares the same observation, action and reward design."""
        return {"vehicle": list(self.agents)}
