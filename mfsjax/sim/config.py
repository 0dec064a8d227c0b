"""Simulator configuration: one frozen, hashable dataclass that is a static argument everywhere."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from mfsjax.sim import geodesic, layouts
from mfsjax.validation import ConfigError, checker, is_real

OBSERVATIONS = ("proximity", "range")
PROGRESS = ("euclid", "geodesic")
ONE_MAP = ("bottleneck", "intersection", "map")  # scenes whose pool is one fixed map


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
    scene: str = "open"  # the paper's arena, or one of layouts.SCENES with its obstacles
    door_width: float = 0.8  # bottleneck: the door; intersection: the corridors' width
    obstacle_density: float = 0.05  # obstacles: the arena's share covered by discs and boxes
    grid_size: int = 11  # grid: a JaxNav-style map of grid_size^2 cells of 1 m
    grid_fill: float = 0.3  # grid: wall cells inside the border, at most this share
    map_path: str = ""  # map: an occupancy grid (.npy 0/1, or an image, dark = wall), 1 m cells
    starts_path: str = ""  # one-map scenes: given starts and targets (layouts.load_starts)
    n_maps: int = 64  # obstacles, grid: random maps in the scene's pool
    scene_seed: int = 0  # the maps' random seed (fixed: every run sees the same pool)
    progress: str = "euclid"  # shaping by straight-line distance, or "geodesic" (around walls)
    waypoint_lookahead: float = 0.0  # > 0: aim at the point this far along the way (metres)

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
        self._check_scene()

    def _check_scene(self) -> None:
        _check(self.scene in layouts.SCENES, "scene", self.scene, f"one of {layouts.SCENES}")
        for name in ("grid_size", "n_maps", "scene_seed"):
            value = getattr(self, name)
            _check(isinstance(value, int) and not isinstance(value, bool), name, value, "an int")
        _check(is_real(self.door_width) and self.door_width > 2 * self.vehicle_radius,
               "door_width", self.door_width,
               f"> 2 vehicle_radius = {2 * self.vehicle_radius} (wider than a vehicle)")
        _check(is_real(self.obstacle_density) and 0 <= self.obstacle_density <= 0.5,
               "obstacle_density", self.obstacle_density, "a share in [0, 0.5]")
        _check(self.grid_size >= 3, "grid_size", self.grid_size, ">= 3 (a border and a cell)")
        _check(is_real(self.grid_fill) and 0 <= self.grid_fill < 1, "grid_fill", self.grid_fill,
               "a share in [0, 1)")
        _check(self.n_maps >= 1, "n_maps", self.n_maps, ">= 1")
        if self.scene == "grid":
            _check(self.arena_half_size == self.grid_size / 2, "arena_half_size",
                   self.arena_half_size, f"grid_size / 2 = {self.grid_size / 2} for scene='grid'")
        if self.scene == "map":
            _check(bool(self.map_path), "map_path", self.map_path,
                   "a .npy or .png file for scene='map'")
        _check(isinstance(self.starts_path, str) and (not self.starts_path
                                                      or self.scene in ONE_MAP),
               "starts_path", self.starts_path, f"'' unless scene is one of {ONE_MAP}")
        _check(self.progress in PROGRESS, "progress", self.progress, f"one of {PROGRESS}")
        _check(is_real(self.waypoint_lookahead) and self.waypoint_lookahead >= 0,
               "waypoint_lookahead", self.waypoint_lookahead, "metres >= 0 (0: the target)")
        one_map = f"'euclid' unless scene is one of {ONE_MAP} (one fixed map)"
        _check(self.progress == "euclid" or self.scene in ONE_MAP, "progress", self.progress,
               one_map)
        _check(self.waypoint_lookahead == 0 or self.scene in ONE_MAP, "waypoint_lookahead",
               self.waypoint_lookahead, f"0 unless scene is one of {ONE_MAP} (one fixed map)")
        if self.progress == "geodesic" or self.waypoint_lookahead > 0:
            cells = geodesic.planning_cells(self)
            field = "progress" if self.progress == "geodesic" else "waypoint_lookahead"
            _check(cells <= geodesic.MAX_CELLS, field, getattr(self, field),
                   f"a map of at most {geodesic.MAX_CELLS} planning cells of "
                   f"{geodesic.PLAN_CELL} m (this one has {cells})")
        try:
            layout = layouts.layout(self)
        except layouts.SceneError as error:
            raise ConfigError("SimConfig", error.field, error.value, error.allowed) from None
        if layout is not None and layout.given is not None:
            way = [math.dist(*pair) for pair in layout.given]
            i = min(range(len(way)), key=way.__getitem__)
            _check(way[i] >= self.min_target_distance, "starts_path", self.starts_path,
                   f"each target min_target_distance = {self.min_target_distance} m or more "
                   f"from its start: vehicle {i}'s is {way[i]:.3g} m from it")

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
