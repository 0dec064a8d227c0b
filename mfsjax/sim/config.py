"""Simulator configuration: one frozen, hashable dataclass that is a static argument everywhere."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from mfsjax.validation import checker, is_real

OBSERVATIONS = ("proximity", "range")


_check = checker("SimConfig")


@dataclass(frozen=True)
class SimConfig:
    """Scene and fidelity settings of the multi-vehicle simulator.

    The defaults are the `paper` preset (values read from the authors' public code) at high
    fidelity. Fidelity is the pair (n_laser, substeps); `hf()` and `lf()` give the two levels of
    one scene setting. Lengths are metres, angles radians, times seconds.
    """

    n_vehicles: int = 6
    n_laser: int = 128  # rays evenly over 360 degrees; 0, 8, 32, 128 are the paper's levels
    laser_range: float = 3.0
    obs_laser_dim: int = 128  # width of the observation's laser block, whatever n_laser is
    vehicle_radius: float = 0.2  # disc footprint: a crash is two centres closer than 2 r
    reach_radius: float = 0.2
    dt: float = 1.0  # one MDP step
    substeps: int = 10  # crash and reach checks per step
    v_max: float = 0.18266
    max_steer: float = math.radians(17.10)
    wheelbase: float = 0.2
    arena_half_size: float = 2.0  # the arena is [-a, a]^2
    walls: bool = False  # walls stop lasers and crash vehicles whose disc crosses them
    max_steps: int = 100  # episode length of the RL environment
    r_reach: float = 10.0
    r_crash: float = -10.0
    progress_coef: float = 1.0  # potential shaping: coef * (previous - new distance to target)
    min_target_distance: float = 0.6  # scene generators keep each target this far from its vehicle
    observation: str = "proximity"  # or "range": target and ranges in metres (authors' code)

    def __post_init__(self) -> None:
        ints = ("n_vehicles", "n_laser", "obs_laser_dim", "substeps", "max_steps")
        for name in ints:
            value = getattr(self, name)
            _check(isinstance(value, int) and not isinstance(value, bool), name, value, "an int")
        _check(self.n_vehicles >= 1, "n_vehicles", self.n_vehicles, ">= 1")
        _check(self.n_laser >= 0, "n_laser", self.n_laser, ">= 0 (0, 8, 32, 128 in the paper)")
        _check(self.obs_laser_dim >= 1, "obs_laser_dim", self.obs_laser_dim, ">= 1")
        _check(self.substeps >= 1, "substeps", self.substeps, ">= 1")
        _check(self.max_steps >= 1, "max_steps", self.max_steps, ">= 1")
        _check(isinstance(self.walls, bool), "walls", self.walls, "True or False")
        _check(self.observation in OBSERVATIONS, "observation", self.observation,
                 f"one of {OBSERVATIONS}")
        positive = ("laser_range", "vehicle_radius", "reach_radius", "dt", "v_max", "wheelbase",
                    "arena_half_size")
        for name in positive:
            value = getattr(self, name)
            _check(is_real(value) and value > 0, name, value, "a finite number > 0")
        _check(is_real(self.max_steer) and 0 < self.max_steer < math.pi / 2, "max_steer",
                 self.max_steer, "radians in (0, pi/2)")
        for name in ("r_reach", "r_crash", "progress_coef", "min_target_distance"):
            value = getattr(self, name)
            _check(is_real(value), name, value, "a finite number")
        _check(self.min_target_distance >= 0, "min_target_distance", self.min_target_distance,
                 ">= 0")
        free = 2 * (self.arena_half_size - self.vehicle_radius)
        _check(free > 0, "arena_half_size", self.arena_half_size,
                 f"> vehicle_radius ({self.vehicle_radius}) so that a vehicle fits")

    @property
    def turning_radius(self) -> float:
        """Radius of the full-lock circle: wheelbase / tan(max_steer)."""
        return self.wheelbase / math.tan(self.max_steer)

    def replace(self, **changes) -> SimConfig:
        return dataclasses.replace(self, **changes)

    def hf(self) -> SimConfig:
        """The high-fidelity level of this scene setting: 128 rays, 10 sub-steps."""
        return self.replace(n_laser=128, substeps=10)

    def lf(self) -> SimConfig:
        """The low-fidelity level the search uses: no laser, one sub-step."""
        return self.replace(n_laser=0, substeps=1)
