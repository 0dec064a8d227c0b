"""Scene generators: random training scenes and crossing "puzzle" scenes (JAX, jit-able).

`cfg.scene` picks the world: the open arena, or a pool of maps (`mfsjax.sim.layouts`) from
which a scene draws one map and spawns vehicles and targets at its free points.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mfsjax.sim import layouts
from mfsjax.sim.config import SimConfig
from mfsjax.sim.obstacles import Obstacles
from mfsjax.sim.state import SimState

N_CANDIDATES = 32  # rejection-sampling candidates per placed point


def make_state(pose, target, cfg: SimConfig) -> SimState:
    """A state from explicit poses (n, 3) as x, y, theta and targets (n, 2); all active."""
    pose = jnp.asarray(pose, dtype=jnp.float32)
    target = jnp.asarray(target, dtype=jnp.float32)
    n = cfg.n_vehicles
    if pose.shape[-2:] != (n, 3):
        raise ValueError(f"pose has shape {pose.shape}: allowed (..., {n}, 3) for n_vehicles={n}")
    if target.shape[-2:] != (n, 2):
        raise ValueError(f"target has shape {target.shape}: allowed (..., {n}, 2)")
    return SimState(pose=pose, target=target, active=jnp.ones(pose.shape[:-1], dtype=bool))


def place_points(key, points, placed, min_dist, cfg: SimConfig, anchor=None, anchor_dist=0.0,
                 map_id=0):
    """Give every point with placed=False a random free position, one after another.

    A new point keeps min_dist from every placed point (including the ones placed before it in
    this call) and, when `anchor` (n, 2) is given, anchor_dist from its own anchor. The first
    of N_CANDIDATES candidates that fits is taken, else the one with the most room. Candidates
    are uniform in the open arena, else free points of map `map_id` of the scene, in the region
    across from the anchor (without one, point i's region is i modulo the regions). With given
    starts and targets (`cfg.starts_path`), point i's first candidate is its start, or with an
    anchor the one of its start and target farther from the anchor: reset puts each vehicle at
    its start with its target, an arrival sends it back, a crash puts it at the other end, and
    only a given point that another vehicle blocks falls back to a random one.
    Returns the (n, 2) positions.
    """
    n = points.shape[0]
    keys = jax.random.split(key, n)

    # a loop, not n unrolled searches: each copy takes XLA ~0.4 s to compile, and with a
    # constant `placed` (as in reset) XLA would fold the first search over all E scenes
    def place(i, carry):
        points, placed = carry
        others = placed & (jnp.arange(n) != i)
        spot = _free_spot(keys[i], points, others, min_dist, cfg,
                          None if anchor is None else anchor[i], anchor_dist, i, map_id)
        return points.at[i].set(jnp.where(placed[i], points[i], spot)), placed.at[i].set(True)

    return jax.lax.fori_loop(0, n, place, (points, placed))[0]


def place_points_many(keys, points, placed, min_dist, cfg: SimConfig, anchor=None,
                      anchor_dist=0.0, slots: int | None = None, map_id=None):
    """`place_points` for E scenes at once (keys (E,), points (E, n, 2), placed (E, n), anchor
    (E, n, 2), map_id (E,) or None for map 0): the same positions bit for bit, but candidates
    are drawn only for the points to place, not for all E n.

    Each pass places every scene's first unplaced point, up to `slots` of them (default
    E // 8, at least 1), so a scene's points still go in order; passes repeat until none is
    left. Cheap when few points move, as in a step's respawns.
    """
    num, n = placed.shape
    slots = min(num, max(1, num // 8) if slots is None else slots)
    map_id = jnp.zeros(num, jnp.int32) if map_id is None else map_id
    spot_for = jax.vmap(lambda key, i, points, others, anchor, map_id: _free_spot(
        jax.random.split(key, n)[i], points, others, min_dist, cfg, anchor, anchor_dist, i,
        map_id))

    def place_next(carry):
        points, placed = carry
        todo = ~placed
        first = todo & (jnp.cumsum(todo, axis=1) == 1)
        (rows,) = jnp.nonzero(first.reshape(-1), size=slots, fill_value=num * n)
        scene, i = rows // n, rows % n  # scene == num for unused slots: their writes drop
        others = placed[scene] & (jnp.arange(n) != i[:, None])
        spot = spot_for(keys[scene], i, points[scene], others,
                        None if anchor is None else anchor[scene, i], map_id[scene])
        return (points.at[scene, i].set(spot, mode="drop"),
                placed.at[scene, i].set(True, mode="drop"))

    points, _ = jax.lax.while_loop(lambda carry: jnp.any(~carry[1]), place_next,
                                   (points, placed))
    return points


def _free_spot(key, points, others, min_dist, cfg: SimConfig, anchor, anchor_dist, slot=0,
               map_id=0):
    """One point's position: the first of N_CANDIDATES candidates that keeps min_dist from the
    `others` (n,) of `points` and anchor_dist from `anchor` (None: no anchor), else the
    candidate with the most room. Coordinates are kept apart, candidates along the last axis,
    which XLA vectorises (a last axis of 2 coordinates it does not)."""
    layout = layouts.layout(cfg)
    if layout is None:
        low = cfg.arena_half_size - cfg.vehicle_radius
        candidates = jax.random.uniform(key, (N_CANDIDATES, 2), minval=-low, maxval=low)
    elif layout.given is None:
        region = (slot % layout.n_regions if anchor is None else layouts.partner(
            layouts.region_of(anchor[0], anchor[1], layout.regions, jnp), layout.n_regions))
        candidates = _spawn_candidates(key, layout, map_id, region)
    else:
        point = _given_point(layout.given, slot, anchor)
        region = layouts.region_of(point[0], point[1], layout.regions, jnp)
        candidates = _spawn_candidates(key, layout, map_id, region).at[0].set(point)
    cx, cy = candidates[:, 0], candidates[:, 1]
    distance = lambda x, y: jnp.sqrt((cx - x) ** 2 + (cy - y) ** 2)
    gap = distance(points[:, :1], points[:, 1:])  # (n, N_CANDIDATES)
    room = jnp.min(jnp.where(others[:, None], gap - min_dist, jnp.inf), axis=0)
    if anchor is not None:
        room = jnp.minimum(room, distance(anchor[0], anchor[1]) - anchor_dist)
    fits = room > 0
    return candidates[jnp.where(jnp.any(fits), jnp.argmax(fits), jnp.argmax(room))]


def _given_point(given, slot, anchor):
    """Vehicle `slot`'s given point: its start, or with an anchor whichever of its start and
    target lies farther from it, so that a vehicle shuttles between the two."""
    start, target = jnp.asarray(given, jnp.float32)[slot]
    if anchor is None:
        return start
    farther = jnp.sum((start - anchor) ** 2) >= jnp.sum((target - anchor) ** 2)
    return jnp.where(farther, start, target)


def _spawn_candidates(key, layout: layouts.Layout, map_id, region):
    """(N_CANDIDATES, 2) free points of one map and region, each moved by the layout's jitter."""
    k_index, k_jitter = jax.random.split(key)
    count = jnp.asarray(layout.spawn_count)[map_id, region]
    index = jnp.minimum((jax.random.uniform(k_index, (N_CANDIDATES,)) * count).astype(jnp.int32),
                        count - 1)
    points = jnp.asarray(layout.spawn, jnp.float32)[map_id, region, index]
    return points + jax.random.uniform(k_jitter, points.shape, minval=-layout.jitter,
                                       maxval=layout.jitter)


def scene_obstacles(map_id, cfg: SimConfig) -> Obstacles:
    """Map `map_id` (an int32 array) of the scene's pool as the state's obstacle set."""
    layout = layouts.layout(cfg)
    pick = lambda array, dtype: jnp.asarray(array, dtype)[map_id]
    cells = None if layout.cells is None else jax.tree.map(lambda a: jnp.asarray(a)[map_id],
                                                             layout.cells)
    return Obstacles(segments=pick(layout.segments, jnp.float32),
                     segment_mask=pick(layout.segment_mask, bool),
                     discs=pick(layout.discs, jnp.float32), disc_mask=pick(layout.disc_mask, bool),
                     map_id=jnp.asarray(map_id, jnp.int32), cells=cells)


def spawn_gap(cfg: SimConfig) -> float:
    """Distance kept between spawned vehicles (and between targets): 3 r, a margin over the
    crash distance 2 r."""
    return 3 * cfg.vehicle_radius


def random_heading(key, n):
    return jax.random.uniform(key, (n,), minval=-jnp.pi, maxval=jnp.pi)


def reset(key, cfg: SimConfig) -> SimState:
    """A random training scene: vehicles spawn_gap apart, targets as far apart and at least
    cfg.min_target_distance from their own vehicle; headings uniform. In a scene with maps,
    one map of the pool, and each target in the region across from its vehicle."""
    n = cfg.n_vehicles
    layout = layouts.layout(cfg)
    if layout is None:
        k_pos, k_theta, k_target = jax.random.split(key, 3)
        map_id, obstacles = 0, None
    else:
        k_pos, k_theta, k_target, k_map = jax.random.split(key, 4)
        map_id = jax.random.randint(k_map, (), 0, len(layout.segments))
        obstacles = scene_obstacles(map_id, cfg)
    gap = spawn_gap(cfg)
    none = jnp.zeros(n, dtype=bool)
    position = place_points(k_pos, jnp.zeros((n, 2)), none, gap, cfg, map_id=map_id)
    target = place_points(k_target, jnp.zeros((n, 2)), none, gap, cfg, anchor=position,
                          anchor_dist=cfg.min_target_distance, map_id=map_id)
    pose = jnp.concatenate([position, random_heading(k_theta, n)[:, None]], axis=-1)
    return make_state(pose, target, cfg).replace(obstacles=obstacles)


def crossing_scene(key, cfg: SimConfig, radius: float = 1.0, jitter: float = 0.3,
                   heading_noise: float = 0.3) -> SimState:
    """A puzzle: vehicles around a circle, each heading across it to a target near the
    opposite side, so their direct paths meet in the middle.

    Angles are evenly spread with `jitter` (fraction of the spacing) of noise, the target is
    the opposite point with the same jitter, headings point at the target +- heading_noise.
    """
    n = cfg.n_vehicles
    k_rot, k_start, k_end, k_head = jax.random.split(key, 4)
    spacing = 2 * jnp.pi / n
    base = jax.random.uniform(k_rot, (), maxval=2 * jnp.pi) + spacing * jnp.arange(n)
    start = base + jitter * spacing * jax.random.uniform(k_start, (n,), minval=-0.5, maxval=0.5)
    end = base + jnp.pi + jitter * spacing * jax.random.uniform(
        k_end, (n,), minval=-0.5, maxval=0.5)
    on_circle = lambda a: radius * jnp.stack([jnp.cos(a), jnp.sin(a)], axis=-1)
    position, target = on_circle(start), on_circle(end)
    aim = target - position
    heading = jnp.arctan2(aim[:, 1], aim[:, 0]) + heading_noise * jax.random.uniform(
        k_head, (n,), minval=-1.0, maxval=1.0)
    return make_state(jnp.concatenate([position, heading[:, None]], axis=-1), target, cfg)


def head_on_scene(cfg: SimConfig, half_gap: float = 0.8, offset: float = 0.0) -> SimState:
    """Two vehicles facing each other on the x axis, each with its target behind the other."""
    if cfg.n_vehicles != 2:
        raise ValueError(f"n_vehicles={cfg.n_vehicles}: head_on_scene needs n_vehicles=2")
    pose = jnp.array([[-half_gap, offset, 0.0], [half_gap, -offset, jnp.pi]])
    target = jnp.array([[half_gap, offset], [-half_gap, -offset]])
    return make_state(pose, target, cfg)
