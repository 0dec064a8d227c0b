"""The host twin: the same step, lidar and observation on NumPy arrays, for the search.

It is the device code run with xp=numpy, so the two cannot drift apart; float64 on the host.
"""

from __future__ import annotations

import jax
import numpy as np

from mfsjax.sim import dynamics, laser, policy
from mfsjax.sim.config import SimConfig
from mfsjax.sim.state import SimState, StepInfo


def to_numpy(state: SimState) -> SimState:
    """The state on the host: float64 coordinates, obstacles included."""
    obstacles = None
    if state.obstacles is not None:
        obstacles = jax.tree.map(
            lambda a: np.asarray(a, np.float64 if np.issubdtype(a.dtype, np.floating)
                                 else a.dtype), state.obstacles)
    return SimState(pose=np.asarray(state.pose, dtype=np.float64),
                    target=np.asarray(state.target, dtype=np.float64),
                    active=np.asarray(state.active, dtype=bool), obstacles=obstacles)


def np_make_state(pose, target) -> SimState:
    pose = np.asarray(pose, dtype=np.float64)
    return SimState(pose=pose, target=np.asarray(target, dtype=np.float64),
                    active=np.ones(pose.shape[:-1], dtype=bool))


def np_step(state: SimState, action, cfg: SimConfig) -> tuple[SimState, StepInfo]:
    return dynamics.step(state, np.asarray(action), cfg, xp=np)


def np_lidar(state: SimState, cfg: SimConfig) -> np.ndarray:
    return laser.lidar(state, cfg, xp=np)


def np_observe(state: SimState, cfg: SimConfig) -> np.ndarray:
    return laser.observe(state, cfg, xp=np)


def np_naive_policy(state: SimState, cfg: SimConfig) -> np.ndarray:
    return policy.naive_policy(state, cfg, xp=np)
