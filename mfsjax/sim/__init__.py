"""The multi-vehicle simulator at switchable fidelity: pure functions on SimState.

Every function is jit-able with the config static (`jax.jit(step, static_argnames="cfg")`),
vmap-able over environments and scan-able over time. `numpy_sim` is the host twin.
"""

from mfsjax.sim.config import SimConfig
from mfsjax.sim.dynamics import collisions, step, wrap_angle
from mfsjax.sim.gridmap import grid_segments, load_grid
from mfsjax.sim.laser import lidar, observe, ray_angles
from mfsjax.sim.numpy_sim import (
    np_lidar,
    np_make_state,
    np_naive_policy,
    np_observe,
    np_step,
    to_numpy,
)
from mfsjax.sim.obstacles import Obstacles, grid_obstacles, with_grid, with_obstacles
from mfsjax.sim.policy import naive_policy, target_in_vehicle_frame
from mfsjax.sim.scenes import (
    crossing_scene,
    head_on_scene,
    make_state,
    place_points,
    place_points_many,
    reset,
)
from mfsjax.sim.state import SimState, StepInfo

__all__ = [
    "Obstacles", "SimConfig", "SimState", "StepInfo", "collisions", "crossing_scene",
    "grid_obstacles", "grid_segments", "head_on_scene", "lidar", "load_grid", "make_state",
    "naive_policy",
    "np_lidar", "np_make_state", "np_naive_policy", "np_observe", "np_step", "observe",
    "place_points", "place_points_many", "ray_angles", "reset", "step",
    "target_in_vehicle_frame", "to_numpy", "with_grid", "with_obstacles", "wrap_angle",
]
