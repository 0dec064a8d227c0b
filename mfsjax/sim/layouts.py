"""The scenes' maps and where vehicles may spawn in them, built once on the host per setting.

A scene other than `open` is a pool of maps (one for the fixed scenes, `n_maps` random ones for
`obstacles` and `grid`), padded to common shapes, and for each map the free spawn points: the
points of a planning grid where a vehicle's disc clears every obstacle, kept to the largest
connected free region, so any start and any target are joined by a free path on that grid.
Points carry a region (a room of the bottleneck, an arm of the intersection) so that a vehicle's
target can be put in the region across from it. Device code draws from these arrays
(`mfsjax.sim.scenes`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy import ndimage

from mfsjax.sim.gridcells import GridCells, fits, grid_cells
from mfsjax.sim.gridmap import GridError, grid_segments, load_grid
from mfsjax.sim.obstacles import clearance, make_obstacles

SCENES = ("open", "obstacles", "grid", "bottleneck", "intersection", "map")
SPAWN_POINTS = 1024  # spawn points kept per map and region
MAX_TRIES = 20  # random maps drawn per map kept, before the setting is called impossible
REGION_COUNTS = {"one": 1, "halves": 2, "arms": 4}  # regions of each kind of layout


class SceneError(ValueError):
    """A scene setting that cannot hold its vehicles: (field, value, allowed)."""

    def __init__(self, field: str, value, allowed: str):
        self.field, self.value, self.allowed = field, value, allowed
        super().__init__(f"{field}={value!r} is invalid: allowed {allowed}")


@dataclass(frozen=True, eq=False)
class Layout:
    """A scene's pool of P maps and their spawn points, as host arrays."""

    segments: np.ndarray  # (P, M, 4)
    segment_mask: np.ndarray  # (P, M) bool
    discs: np.ndarray  # (P, K, 3)
    disc_mask: np.ndarray  # (P, K) bool
    spawn: np.ndarray  # (P, R, L, 2) free points of each map and region (padded)
    spawn_count: np.ndarray  # (P, R) int32: how many of the L are real
    jitter: float  # a spawn is a point moved by up to this much along each axis
    regions: str  # "one", "halves" (x < 0, x >= 0) or "arms" (east, north, west, south)
    given: np.ndarray | None = None  # (n, 2, 2): each vehicle's given start and target
    cells: GridCells | None = None  # (P, ...) a grid scene's maps packed, NumPy

    @property
    def n_regions(self) -> int:
        return REGION_COUNTS[self.regions]


def partner(region, n_regions: int):
    """The region a vehicle's target lies in, from its own: across the door (halves) or the
    opposite arm (arms); an involution, so it also gives a start's region from its target's."""
    return (region + n_regions // 2) % n_regions if n_regions > 1 else region * 0


def region_of(x, y, regions: str, xp=np):
    """Region index of points (x, y): 0 everywhere, x >= 0 for halves, or the arm (0 east,
    1 north, 2 west, 3 south) whose axis the point is nearest."""
    if regions == "one":
        return xp.zeros(xp.shape(x), dtype=np.int32)
    if regions == "halves":
        return (x >= 0).astype(np.int32)
    east_west = xp.abs(x) >= xp.abs(y)
    return xp.where(east_west, xp.where(x >= 0, 0, 2), xp.where(y >= 0, 1, 3)).astype(np.int32)


def scene_key(cfg) -> tuple:
    """The fields of a SimConfig that fix its scene's layout (not its fidelity)."""
    return (cfg.scene, cfg.n_vehicles, cfg.vehicle_radius, cfg.arena_half_size, cfg.door_width,
            cfg.obstacle_density, cfg.grid_size, cfg.grid_fill, cfg.map_path, cfg.n_maps,
            cfg.scene_seed, cfg.starts_path)


SCENE_FIELDS = {  # the SimConfig fields each scene reads, beyond the vehicles and the arena
    "open": ("walls",), "obstacles": ("walls", "obstacle_density", "n_maps", "scene_seed"),
    "grid": ("grid_size", "grid_fill", "n_maps", "scene_seed"),
    "bottleneck": ("door_width", "starts_path", "progress", "waypoint_lookahead"),
    "intersection": ("door_width", "starts_path", "progress", "waypoint_lookahead"),
    "map": ("map_path", "starts_path", "progress", "waypoint_lookahead")}


def scene_record(cfg) -> dict:
    """The scene and its parameters, for a results.json's protocol."""
    fields = ("vehicle_radius", "arena_half_size", "laser_range") + SCENE_FIELDS[cfg.scene]
    return {"scene": cfg.scene, "scene_params": {name: getattr(cfg, name) for name in fields}}


def layout(cfg) -> Layout | None:
    """The scene's layout, None for the open arena; SceneError if it cannot hold its vehicles."""
    return None if cfg.scene == "open" else build_layout(scene_key(cfg))


@functools.cache
def build_layout(key: tuple) -> Layout:
    """The layout of a `scene_key`, built once per key."""
    (scene, n, radius, half, door, density, grid_size, fill, map_path, n_maps,
     seed, starts_path) = key
    setting = dict(n=n, radius=radius, bounds=(half, half))
    regions = {"bottleneck": "halves", "intersection": "arms"}.get(scene, "one")
    rng = np.random.default_rng(seed)
    grids = [] if scene in ("grid", "map") else None
    if scene == "grid":
        setting["bounds"] = (grid_size / 2, grid_size / 2)
    if scene in ("bottleneck", "intersection", "map"):
        if scene == "map":
            try:
                grid = load_grid(map_path)
            except GridError as error:
                raise SceneError("map_path", map_path, error.allowed) from None
            (segments, discs), solid = _grid_map(grid), _in_grid_walls(grid)
            setting["bounds"] = (grid.shape[1] / 2, grid.shape[0] / 2)
            grids.append(grid)
            field, value = "map_path", map_path
        elif scene == "bottleneck":
            (segments, discs), solid = _bottleneck(half, door), None
            field, value = "door_width", door
        else:
            (segments, discs), solid = _intersection(half, door), _in_corners(door / 2)
            field, value = "door_width", door
        area = _free_area(segments, discs, solid, setting)
        spawn = None if area is None else _spawn_points(area, regions, setting, rng)
        if spawn is None:
            raise SceneError("n_vehicles", n, f"fewer vehicles: the free space of scene="
                             f"{scene!r} ({field}={value!r}) does not hold {n} spawn_gap apart "
                             f"in every region")
        maps = [(segments, discs, spawn)]
        given = _given(starts_path, area, setting) if starts_path else None
    else:
        maps = []
        for _ in range(MAX_TRIES * n_maps):
            if scene == "obstacles":
                segments, discs, boxes = _random_obstacles(rng, half, density)
                solid = _in_boxes(boxes)
            else:
                grid = random_grid(rng, grid_size, fill)
                (segments, discs), solid = _grid_map(grid), _in_grid_walls(grid)
            area = _free_area(segments, discs, solid, setting)
            spawn = None if area is None else _spawn_points(area, regions, setting, rng)
            if spawn is not None:
                maps.append((segments, discs, spawn))
                if grids is not None:
                    grids.append(grid)
            if len(maps) == n_maps:
                break
        else:
            field, value = (("obstacle_density", density) if scene == "obstacles"
                            else ("grid_fill", fill))
            raise SceneError(field, value, f"a sparser map: {MAX_TRIES * n_maps} random maps "
                             f"gave {len(maps)} of {n_maps} with room for {n} vehicles")
        given = None
    return _pad(maps, regions, _plan_step(max(setting["bounds"])) / 2, given, _cells(grids))


def _cells(grids) -> GridCells | None:
    """The maps of a grid scene packed, centred at the origin (None where there are none or
    they are too large to pack)."""
    if not grids or not fits(grids[0]):
        return None
    height, width = grids[0].shape
    return grid_cells(np.stack(grids), origin=(-width / 2, -height / 2), xp=np)


def _pad(maps, regions: str, jitter: float, given, cells) -> Layout:
    width = lambda rows: max(1, max(len(r) for r in rows))
    m, k = width([s for s, _, _ in maps]), width([d for _, d, _ in maps])
    n_regions = len(maps[0][2])
    length = max(len(points) for _, _, spawn in maps for points in spawn)
    p = len(maps)
    out = dict(segments=np.zeros((p, m, 4)), segment_mask=np.zeros((p, m), bool),
               discs=np.zeros((p, k, 3)), disc_mask=np.zeros((p, k), bool),
               spawn=np.zeros((p, n_regions, length, 2)),
               spawn_count=np.zeros((p, n_regions), np.int32))
    out["discs"][..., 2] = 1.0  # padding radii stay positive
    for i, (segments, discs, spawn) in enumerate(maps):
        out["segments"][i, :len(segments)], out["segment_mask"][i, :len(segments)] = segments, True
        out["discs"][i, :len(discs)], out["disc_mask"][i, :len(discs)] = discs, True
        for g, points in enumerate(spawn):
            out["spawn"][i, g, :len(points)], out["spawn_count"][i, g] = points, len(points)
    return Layout(jitter=jitter, regions=regions, given=given, cells=cells, **out)


def _plan_step(half: float) -> float:
    """Planning-grid step: fine in the paper's 4 m arena, coarser on large maps."""
    return 0.05 if half <= 3 else 0.1


class FreeArea(NamedTuple):
    """The planning grid of one map and its largest connected free region."""

    x: np.ndarray  # (rows, columns) planning points, rows = y
    y: np.ndarray
    keep: np.ndarray  # bool: free for a vehicle's disc (with the jitter's margin) and joined up
    step: float


def _free_area(segments, discs, solid, setting: dict) -> FreeArea | None:
    """The planning points where a vehicle's disc, moved by up to the jitter, clears every
    obstacle and no wall holds it, kept to the largest connected region (None: no free point).
    solid(x, y) -> bool marks the points inside walls (None: nowhere)."""
    (hx, hy), radius = setting["bounds"], setting["radius"]
    step = _plan_step(max(hx, hy))
    x, y = np.meshgrid(np.arange(-hx + radius + step / 2, hx - radius, step),
                       np.arange(-hy + radius + step / 2, hy - radius, step))  # rows = y
    obstacles = make_obstacles(segments, discs, xp=np)
    margin = step * math.sqrt(0.5) + 0.01  # a jittered point still clears by 0.01
    free = clearance(x.ravel(), y.ravel(), obstacles, np).reshape(x.shape) >= radius + margin
    if solid is not None:
        free &= ~solid(x, y)
    labels, count = ndimage.label(free)
    if count == 0:
        return None
    largest = 1 + np.argmax(ndimage.sum(free, labels, index=np.arange(1, count + 1)))
    return FreeArea(x, y, labels == largest, step)


def _spawn_points(area: FreeArea, regions: str, setting: dict, rng):
    """Per region, the free points of the largest connected free area (at most SPAWN_POINTS
    each), or None when some region cannot hold its vehicles spawn_gap apart."""
    radius, n = setting["radius"], setting["n"]
    px, py = area.x[area.keep], area.y[area.keep]
    region = region_of(px, py, regions)
    jitter = area.step / 2
    corners = [region_of(px + sx * jitter, py + sy * jitter, regions)
               for sx in (-1, 1) for sy in (-1, 1)]
    # a spawn stays in its point's region wherever the jitter moves it
    region = np.where(np.all([c == region for c in corners], axis=0), region, -1)
    n_regions = REGION_COUNTS[regions]
    slots = np.arange(n) % n_regions
    spawn = []
    for g in range(n_regions):
        points = np.stack([px[region == g], py[region == g]], axis=-1)
        points = points[rng.permutation(len(points))]
        need = max(np.sum(slots == g), np.sum(partner(slots, n_regions) == g))
        if _packs(points, need, 3 * radius) < need:
            return None
        spawn.append(points[:SPAWN_POINTS])
    return spawn


def _packs(points: np.ndarray, need: int, gap: float) -> int:
    """How many of `points` (in their order) a greedy pass keeps `gap` apart, up to `need`."""
    kept = np.zeros((0, 2))
    for point in points:
        if not len(kept) or np.min(np.sum((kept - point) ** 2, axis=1)) >= gap * gap:
            kept = np.vstack([kept, point])
            if len(kept) >= need:
                break
    return len(kept)


STARTS_ALLOWED = ("an existing .npy, .csv or .txt file of {n} rows x, y, target_x, target_y "
                  "(metres, the map centred at the origin; n_vehicles={n})")


def load_starts(path: str, n: int) -> np.ndarray:
    """Given starts and targets from a `.npy` array or a text file (commas or spaces) of n rows
    x, y, target_x, target_y: an (n, 2, 2) array, [i, 0] vehicle i's start, [i, 1] its target."""
    allowed = STARTS_ALLOWED.format(n=n)
    file = Path(path)
    if not file.is_file() or file.suffix not in (".npy", ".csv", ".txt"):
        raise SceneError("starts_path", path, allowed)
    try:
        rows = (np.load(file) if file.suffix == ".npy"
                else np.loadtxt(file, delimiter="," if file.suffix == ".csv" else None, ndmin=2))
        rows = np.asarray(rows, dtype=np.float64)
    except ValueError:
        raise SceneError("starts_path", path, allowed) from None
    if rows.shape != (n, 4) or not np.isfinite(rows).all():
        raise SceneError("starts_path", path, f"{allowed}: this one has shape {rows.shape}")
    return rows.reshape(n, 2, 2)


def _given(path: str, area: FreeArea, setting: dict) -> np.ndarray:
    """The given starts and targets, checked: each in the largest free area (so each start is
    joined to its target by a free path on the planning grid), starts and targets spawn_gap
    apart among themselves."""
    n, gap = setting["n"], 3 * setting["radius"]
    given = load_starts(path, n)
    rows, columns = area.keep.shape
    for i, kind in np.ndindex(n, 2):
        x, y = given[i, kind]
        column = int(round((x - area.x[0, 0]) / area.step))
        row = int(round((y - area.y[0, 0]) / area.step))
        inside = 0 <= row < rows and 0 <= column < columns and area.keep[row, column]
        if not inside:
            name = ("start", "target")[kind]
            raise SceneError("starts_path", path, f"points in the map's largest free area, "
                             f"clear of every wall by the vehicle's radius and joined to each "
                             f"other by a free path: vehicle {i}'s {name} ({x:g}, {y:g}) is not")
    for kind, name in enumerate(("starts", "targets")):
        points = given[:, kind]
        apart = np.hypot(*(points[:, None] - points[None]).transpose(2, 0, 1))
        apart[np.arange(n), np.arange(n)] = np.inf
        i, j = np.unravel_index(np.argmin(apart), apart.shape)
        if apart[i, j] < gap:
            raise SceneError("starts_path", path, f"{name} spawn_gap = {gap:g} m apart: "
                             f"vehicles {i} and {j} are {apart[i, j]:.3g} m apart")
    return given


def _box(x1, y1, x2, y2) -> list:
    return [(x1, y1, x2, y1), (x2, y1, x2, y2), (x2, y2, x1, y2), (x1, y2, x1, y1)]


def _bottleneck(half: float, door: float):
    """Two rooms, x < 0 and x > 0, joined by one door of width `door` centred at y = 0."""
    wall = [(0.0, -half, 0.0, -door / 2), (0.0, door / 2, 0.0, half)]
    return np.asarray(_box(-half, -half, half, half) + wall), np.zeros((0, 3))


def _intersection(half: float, width: float):
    """Four corridors of `width` meeting at the origin, closed at the arena's edge."""
    w = width / 2
    segments = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            segments += [(sx * w, sy * half, sx * w, sy * w), (sx * w, sy * w, sx * half, sy * w)]
    segments += [(-w, half, w, half), (-w, -half, w, -half), (half, -w, half, w),
                 (-half, -w, -half, w)]
    return np.asarray(segments), np.zeros((0, 3))


def _random_obstacles(rng, half: float, density: float):
    """Discs (radius 0.1-0.3 m) and axis-aligned boxes (sides 0.2-0.6 m), half of each, drawn
    until their areas add up to `density` of the arena's: segments, discs and the boxes
    (x1, y1, x2, y2)."""
    segments, discs, boxes, area = [], [], [], 0.0
    while area < density * (2 * half) ** 2:
        cx, cy = rng.uniform(-half, half, size=2)
        if rng.random() < 0.5:
            r = rng.uniform(0.1, 0.3)
            discs.append((cx, cy, r))
            area += math.pi * r * r
        else:
            wx, wy = rng.uniform(0.2, 0.6, size=2)
            boxes.append((cx - wx / 2, cy - wy / 2, cx + wx / 2, cy + wy / 2))
            segments += _box(*boxes[-1])
            area += wx * wy
    return (np.asarray(segments).reshape(-1, 4), np.asarray(discs).reshape(-1, 3),
            np.asarray(boxes).reshape(-1, 4))


def _in_boxes(boxes: np.ndarray):
    def solid(x, y):
        inside = [(x > x1) & (x < x2) & (y > y1) & (y < y2) for x1, y1, x2, y2 in boxes]
        return np.any(inside, axis=0) if inside else np.zeros(x.shape, bool)
    return solid


def _in_corners(w: float):
    """The intersection's four corner blocks, outside every corridor."""
    return lambda x, y: (np.abs(x) > w) & (np.abs(y) > w)


def _in_grid_walls(grid: np.ndarray):
    """Points inside a wall cell of a grid centred at the origin (1 m cells)."""
    rows, columns = grid.shape

    def solid(x, y):
        j = np.clip(np.floor(x + columns / 2).astype(int), 0, columns - 1)
        i = np.clip(np.floor(y + rows / 2).astype(int), 0, rows - 1)
        return grid[i, j] == 1
    return solid


def random_grid(rng, size: int, fill: float) -> np.ndarray:
    """A JaxNav-style random map: walls around the border, and inside a uniformly random number
    of wall cells below floor(fill * (size - 2)^2), at random cells."""
    grid = np.ones((size, size), np.int8)
    inner = (size - 2) ** 2
    clutter = int(np.floor(inner * fill))
    filled = np.zeros(inner, np.int8)
    filled[:rng.integers(0, max(clutter, 1))] = 1
    grid[1:-1, 1:-1] = rng.permutation(filled).reshape(size - 2, size - 2)
    return grid


def _grid_map(grid: np.ndarray):
    """A grid's segments with 1 m cells, its centre at the origin, and no discs."""
    rows, columns = grid.shape
    return grid_segments(grid, 1.0, origin=(-columns / 2, -rows / 2)), np.zeros((0, 3))
