"""Simulator throughput at every fidelity: JAX (jit + vmap + scan) beside a Python loop over the
NumPy twin and, when installed, VMAS's navigation scenario on CPU.

    python -m benchmarks.sim_bench            # the full grid (a few minutes on 2 cores)
    python -m benchmarks.sim_bench --quick    # a small subset (seconds)
    PYTHONPATH=/tmp/bench python -m benchmarks.sim_bench --before mfsjax_old  # and an older copy
    python -m benchmarks.sim_bench --substeps 2   # our sub-steps at VMAS's count, not HF's 10
    python -m benchmarks.sim_bench --jaxnav   # beside JaxNav: E 1024, 4096; 8, 32, 128, 200 beams

Each rollout step is naive policy -> step -> observe for every environment. JAX times warm calls
of one jitted, vmapped, lax.scan-ned rollout, median of --repeats, with block_until_ready. JAX
starts the CPU as --cpu-devices devices (default one per core, `mfsjax.devices.use_cpu_cores`)
and the environments are split over them (`split_envs`); the same rollout on one of those
devices, where XLA splits each kernel over the cores instead, is timed in turn with it.
VMAS runs its own navigation scenario (holonomic agents, 2 physics sub-steps fixed by the
scenario, a lidar of the same rays, range and disc radius) with a naive go-to-goal action, on
--vmas-threads torch threads (default 1: on a shared 2-core machine torch's two OpenMP
threads were slower than one, and erratic; docs/performance.md). With --before PKG (an
importable copy of an older mfsjax, every `mfsjax` in it renamed PKG) that copy's rollout runs
too. Ours, the older copy's and VMAS's samples are taken in turn, so that the machine's drift
in speed slows them alike. NumPy then steps one environment at a time, as a plain Python
simulator runs; for large E it times --numpy-envs of them and scales (its rate per vehicle
does not depend on E). Other load on the machine slows every column: the output records the
load average.
With --jaxnav, ours is timed instead beside JaxNav (jaxmarl 0.2.0's `jaxmarl.environments.jaxnav`,
if importable; else its column reads '-' with the reason, and ours runs in the open arena): the
same agents and beams, a lidar range of laser_range (3 m), on --jaxnav-maps, `empty` (its
11 x 11 m grid with only the border walls) and `default` (its constructor's map,
Grid-Rand-Poly: up to 30% of the interior cells filled at random), both simulators on the same
maps from the same starts and goals: ours reads the occupancy arrays of JaxNav's resets as
segments and packed cells (`mfsjax.interop.jaxnav`), and its exact lidar and crash tests read
the grid lines (`mfsjax.sim.gridcells`). Its rollout is the same jitted, vmapped lax.scan of as
many steps, the environments split over the devices as ours, with a go-to-goal action (full
speed, turn rate the heading error clipped to max_w) read from the carried observation, and its
step returns every agent's observation. It runs `step_env`, not `step`: `step` computes a whole
reset (a new map and start/goal sampling in a while_loop) every step and selects it when the
episode ends, and ours' rollout resets nothing, so that would time a reset per step that ours
does not pay. Finished agents (crashed, arrived, time out) keep being computed and frozen by
selects in both simulators, so a step costs the same whatever is done; start states are made
before the clock.
Prints tables and writes JSON (default benchmarks/results/sim_bench_<case>.json, named for E
and the settings that change what is timed, e.g. sim_bench_e4096_0rays.json or
sim_bench_jaxnav_e1024_e4096.json)."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import functools
import importlib
import os
import platform
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp

from benchmarks.report import case_path, envs_part, git_commit, write_report
from mfsjax import sim
from mfsjax.devices import env_sharding, split_envs, use_cpu_cores
from mfsjax.sim.timing import (
    HF_SUBSTEPS,
    LF,
    PAPER_EPISODE_SECONDS,
    Fidelity,
    episode_costs,
    fidelities,
    initial_states,
    interleaved_median_seconds,
    make_naive_rollout,
    median_seconds,
    numpy_episode,
    unbatch,
)
from mfsjax.tables import fmt, markdown_table

N_VEHICLES = 4
LASER_LEVELS = (0, 8, 32, 128)
ENV_COUNTS = (1, 64, 1024, 4096)
JAXNAV_ENV_COUNTS, JAXNAV_LASER_LEVELS = (1024, 4096), (8, 32, 128, 200)  # --jaxnav's defaults
TARGET_VEHICLE_STEPS = 3_000_000  # the speed goal at E=4096, 4 vehicles, 128 rays
TARGET_SPEEDUP = 100


def bench_config(fidelity: Fidelity, n_vehicles: int = N_VEHICLES,
                 matched_obs: bool = False) -> sim.SimConfig:
    """The benchmark's simulator at a fidelity; matched_obs: a laser block of one slot per ray
    (at least one), as wide as VMAS's lidar observation, instead of the library's 128 slots
    at every level (which let one policy act at all of them)."""
    slots = max(1, fidelity.n_laser) if matched_obs else sim.SimConfig.obs_laser_dim
    return sim.SimConfig(n_vehicles=n_vehicles, n_laser=fidelity.n_laser,
                         substeps=fidelity.substeps, obs_laser_dim=slots)


def jax_run(cfg: sim.SimConfig, n_envs: int, steps: int, package: str = "mfsjax",
            split: bool = True) -> Callable[[], object]:
    """One blocking call of the naive rollout of cfg over n_envs environments, built from
    `package` (an older copy of mfsjax for --before) on the same scenes, split over the local
    devices (split) or on the first."""
    pkg_sim = importlib.import_module(f"{package}.sim")
    timing = importlib.import_module(f"{package}.sim.timing")
    cfg = pkg_sim.SimConfig(**dataclasses.asdict(cfg))
    rollout = timing.make_naive_rollout(cfg, steps)
    states = timing.initial_states(cfg, n_envs)
    states = split_envs(states) if split else jax.device_put(states, jax.local_devices()[0])
    return lambda: jax.block_until_ready(rollout(states))


def numpy_seconds(cfg: sim.SimConfig, n_envs: int, steps: int, repeats: int) -> float:
    """Seconds for a Python loop to step n_envs environments one after another."""
    envs = unbatch(sim.to_numpy(initial_states(cfg, n_envs, seed=1)))
    return median_seconds(lambda: [numpy_episode(env, cfg, steps) for env in envs], repeats)


def missing(modules: tuple[str, ...], what: str, install: str) -> str | None:
    """None when every module imports (an optional peer can run), else why not."""
    try:
        for module in modules:
            importlib.import_module(module)
    except ImportError as error:
        return f"{what} not installed ({error.name}); {install}"
    return None


def vmas_available() -> str | None:
    """None when VMAS can run, else why not."""
    return missing(("torch", "vmas"), "vmas", "pip install -e .[bench]")


def jaxnav_available() -> str | None:
    """None when JaxNav (jaxmarl) can run, else why not."""
    return missing(("jaxmarl.environments.jaxnav",), "jaxnav", "pip install jaxmarl==0.2.0")


def vmas_run(n_laser: int, n_envs: int, steps: int, cfg: sim.SimConfig, threads: int = 1
             ) -> Callable[[], None]:
    """`steps` steps of VMAS navigation with the same agents, rays and envs, on `threads`
    torch CPU threads."""
    import torch
    import vmas

    torch.set_num_threads(threads)
    env = vmas.make_env("navigation", num_envs=n_envs, device="cpu", continuous_actions=True,
                        seed=0, n_agents=cfg.n_vehicles, n_lidar_rays=n_laser,
                        lidar_range=cfg.laser_range, agent_radius=cfg.vehicle_radius,
                        world_spawning_x=cfg.arena_half_size,
                        world_spawning_y=cfg.arena_half_size)
    observations = env.reset()

    def run():
        nonlocal observations
        with torch.no_grad():
            for _ in range(steps):
                to_goal = [-obs[:, 4:6] for obs in observations]  # obs[4:6] is pos - goal
                actions = [v / torch.clamp(torch.linalg.vector_norm(v, dim=-1, keepdim=True),
                                           1e-6) for v in to_goal]
                observations, *_ = env.step(actions)

    run()  # VMAS allocates on its first steps
    return run


JAXNAV_MAPS = ("empty", "default")


@contextlib.contextmanager
def jaxnav_quiet():
    """JaxNav's warnings silenced while it is built and traced: its map's goal-distance clip
    and its lidar's int-to-bool scatter (JAX's FutureWarning), neither of which we can fix."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", (UserWarning, FutureWarning))
        yield


def jaxnav_env(n_beams: int, map_name: str, cfg: sim.SimConfig):
    """JaxNav with cfg's agents, n_beams lidar beams over 360 degrees and cfg's laser range, on
    its default map (Grid-Rand-Poly, 11 x 11 cells of 1 m, fill 0.3) or that map emptied (fill
    0: the border walls only); every other setting JaxNav's default."""
    from jaxmarl.environments.jaxnav import jaxnav_env as module

    maps = {"empty": {**module.MAP_PARAMS, "fill": 0.0}, "default": module.MAP_PARAMS}
    with jaxnav_quiet():
        return module.JaxNav(num_agents=cfg.n_vehicles, lidar_num_beams=n_beams,
                             lidar_max_range=cfg.laser_range, map_params=maps[map_name])


def jaxnav_rollout(env, steps: int) -> Callable:
    """A jitted rollout of `steps` go-to-goal steps of env's step_env (no auto-reset: the module
    docstring says why) from batched (observations (E, n, obs), states); returns the last
    observations and the summed rewards, as ours does."""
    key = jax.random.PRNGKey(0)  # step_env's key: JaxNav's step draws nothing from it

    def go_to_goal(obs):  # obs: (n, beams + 5); [-2] is the goal's bearing / pi
        turn = jnp.clip(obs[:, -2] * jnp.pi, -env.max_w, env.max_w)
        return jnp.stack([jnp.full_like(turn, env.max_v), turn], axis=-1)

    def one_env(obs, state):
        def body(carry, _):
            obs, state, total = carry
            actions = dict(zip(env.agents, go_to_goal(obs)))
            obs, state, reward, _, _ = env.step_env(key, state, actions)
            return (jnp.stack([obs[a] for a in env.agents]), state,
                    total + sum(reward.values())), None
        (obs, _, total), _ = jax.lax.scan(body, (obs, state, jnp.float32(0)), None,
                                          length=steps)
        return obs, total
    return jax.jit(jax.vmap(one_env))


def jaxnav_starts(env, n_envs: int, seed: int = 0) -> tuple:
    """(observations (E, n, obs), states) of n_envs JaxNav resets."""
    with jaxnav_quiet():
        obs, states = jax.jit(jax.vmap(env.reset))(
            jax.random.split(jax.random.PRNGKey(seed), n_envs))
    return jnp.stack([obs[a] for a in env.agents], axis=1), states


def jaxnav_run(n_beams: int, map_name: str, n_envs: int, steps: int, cfg: sim.SimConfig
               ) -> Callable[[], object]:
    """One blocking call of JaxNav's rollout over n_envs environments split over the local
    devices, as ours' are."""
    env = jaxnav_env(n_beams, map_name, cfg)
    starts = split_envs(jaxnav_starts(env, n_envs))
    with jaxnav_quiet():
        rollout = jaxnav_rollout(env, steps).lower(*starts).compile()
    return lambda: jax.block_until_ready(rollout(*starts))


def vehicle_rates(n_vehicles: int, seconds: float, n_envs: int, steps: int
                  ) -> tuple[float, float]:
    """(vehicle-steps per second, microseconds per environment step) of one timed rollout."""
    return n_vehicles * n_envs * steps / seconds, 1e6 * seconds / (n_envs * steps)


class JaxNavRow(NamedTuple):
    """Ours and JaxNav at one map, beam count and E, timed in turn."""

    map: str
    n_laser: int
    substeps: int  # ours'; JaxNav integrates one Euler step of 0.1 s
    n_envs: int
    steps: int
    jax_vehicle_steps_per_s: float
    jaxnav_vehicle_steps_per_s: float | None
    ours_over_jaxnav: float | None
    jax_devices: int
    # ours on the same maps and starts with no rays at all: what a free lidar would give
    no_rays_vehicle_steps_per_s: float | None = None
    no_rays_over_jaxnav: float | None = None


def jax_run_on_jaxnav_maps(n_laser: int, map_name: str, n_envs: int, steps: int,
                           cfg: sim.SimConfig) -> Callable[[], object]:
    """Ours' naive rollout from JaxNav's own starts, goals and maps (the occupancy arrays of
    its resets, as segments), split over the local devices."""
    from mfsjax.interop.jaxnav import states_from_jaxnav

    _, states = jaxnav_starts(jaxnav_env(n_laser, map_name, cfg), n_envs)
    ours = split_envs(states_from_jaxnav(states, cfg))
    rollout = make_naive_rollout(cfg, steps)
    return lambda: jax.block_until_ready(rollout(ours))


def jaxnav_row(n_laser: int, map_name: str, n_envs: int, args) -> JaxNavRow:
    """Ours and (when args.jaxnav_ok) JaxNav at the same agents, rays and E, on the same maps,
    sampled in turn; without JaxNav, ours in the open arena."""
    cfg = bench_config(Fidelity(n_laser, args.substeps), matched_obs=args.matched_obs)
    runs = [jax_run(cfg, n_envs, args.steps)]
    if args.jaxnav_ok:
        blind = cfg.replace(n_laser=0)
        runs = [jax_run_on_jaxnav_maps(n_laser, map_name, n_envs, args.steps, cfg),
                jaxnav_run(n_laser, map_name, n_envs, args.steps, cfg),
                jax_run_on_jaxnav_maps(n_laser, map_name, n_envs, args.steps, blind)]
    ours, *theirs = [vehicle_rates(cfg.n_vehicles, t, n_envs, args.steps)[0]
                     for t in interleaved_median_seconds(runs, args.repeats)]
    jaxnav, no_rays = theirs if theirs else (None, None)
    ratio = lambda rate: None if jaxnav is None else rate / jaxnav
    return JaxNavRow(map_name, n_laser, args.substeps, n_envs, args.steps, ours, jaxnav,
                     ratio(ours), env_sharding(n_envs).mesh.size, no_rays, ratio(no_rays))


class Row(NamedTuple):
    """One fidelity and E; us_per_transition is microseconds per environment step."""

    n_laser: int
    substeps: int
    n_envs: int
    steps: int
    jax_vehicle_steps_per_s: float
    jax_us_per_transition: float
    numpy_vehicle_steps_per_s: float | None
    numpy_us_per_transition: float | None
    numpy_envs_timed: int | None
    vmas_vehicle_steps_per_s: float | None
    vmas_us_per_transition: float | None
    before_vehicle_steps_per_s: float | None = None  # --before's copy, timed in turn with ours
    jax_devices: int = 1  # the devices ours ran split over
    one_device_vehicle_steps_per_s: float | None = None  # ours on one device, in turn with ours


def throughput_row(fidelity: Fidelity, n_envs: int, args) -> Row:
    """Ours, --before's copy and VMAS sampled in turn (so the ratios share the machine's
    drift); the NumPy loop, far slower, after them."""
    cfg = bench_config(fidelity, matched_obs=args.matched_obs)
    rates = functools.partial(vehicle_rates, cfg.n_vehicles)
    devices = env_sharding(n_envs).mesh.size
    runs = {"jax": jax_run(cfg, n_envs, args.steps)}
    if devices > 1:
        runs["one_device"] = jax_run(cfg, n_envs, args.steps, split=False)
    if args.before:
        runs["before"] = jax_run(cfg, n_envs, args.steps, args.before)
    if args.vmas and not fidelity.is_lf:
        runs["vmas"] = vmas_run(fidelity.n_laser, n_envs, args.vmas_steps, cfg,
                                args.vmas_threads)
    seconds = dict(zip(runs, interleaved_median_seconds(list(runs.values()), args.repeats)))
    jax_rate = rates(seconds["jax"], n_envs, args.steps)
    before_rate = rates(seconds["before"], n_envs, args.steps)[0] if args.before else None
    one_device_rate = rates(seconds.get("one_device", seconds["jax"]), n_envs, args.steps)[0]
    vmas_rate = rates(seconds["vmas"], n_envs, args.vmas_steps) if "vmas" in seconds else (
        None, None)
    numpy_rate, numpy_envs = (None, None), None
    if not args.no_numpy:
        numpy_envs = min(n_envs, args.numpy_envs)
        numpy_rate = rates(numpy_seconds(cfg, numpy_envs, args.numpy_steps, args.repeats),
                           numpy_envs, args.numpy_steps)
    return Row(fidelity.n_laser, fidelity.substeps, n_envs, args.steps, *jax_rate, *numpy_rate,
               numpy_envs, *vmas_rate, before_rate, devices, one_device_rate)


def cost_ratios(rows: list[Row]) -> list[dict]:
    """Per implementation and E: time per transition at each fidelity over LF and over no rays
    at the same sub-steps (the paper's ratio is 128 rays over none: 36)."""
    out = []
    for impl in ("jax", "numpy", "vmas"):
        for n_envs in sorted({r.n_envs for r in rows}):
            cost = {(r.n_laser, r.substeps): getattr(r, f"{impl}_us_per_transition")
                    for r in rows if r.n_envs == n_envs}
            for (k, sub), us in cost.items():
                if us is None or (k, sub) == tuple(LF):
                    continue
                lf, no_rays = cost.get(tuple(LF)), cost.get((0, sub))
                out.append({"impl": impl, "n_envs": n_envs, "n_laser": k, "substeps": sub,
                            "over_lf": us / lf if lf else None,
                            "over_no_rays": us / no_rays if no_rays else None})
    return out


def throughput_table(rows: list[Row]) -> str:
    header = ["fidelity", "E", "jax devices", "jax veh-steps/s", "jax us/transition",
              "jax 1 device", "numpy veh-steps/s", "numpy envs timed", "jax/numpy",
              "vmas veh-steps/s", "jax/vmas", "jax 1 device/vmas"]
    before = any(r.before_vehicle_steps_per_s is not None for r in rows)
    header += ["before veh-steps/s", "jax/before"] if before else []
    lines = []
    for r in rows:
        ratio = lambda other: None if other is None else r.jax_vehicle_steps_per_s / other
        vmas = r.vmas_vehicle_steps_per_s
        lines.append([Fidelity(r.n_laser, r.substeps).label, str(r.n_envs), str(r.jax_devices),
                      fmt(r.jax_vehicle_steps_per_s), fmt(r.jax_us_per_transition),
                      fmt(r.one_device_vehicle_steps_per_s),
                      fmt(r.numpy_vehicle_steps_per_s), fmt(r.numpy_envs_timed, "d"),
                      fmt(ratio(r.numpy_vehicle_steps_per_s), ".0f"), fmt(vmas),
                      fmt(ratio(vmas), ".1f"),
                      fmt(None if vmas is None else r.one_device_vehicle_steps_per_s / vmas,
                          ".1f")] + ([
                      fmt(r.before_vehicle_steps_per_s),
                      fmt(ratio(r.before_vehicle_steps_per_s), ".2f")] if before else []))
    return markdown_table(header, lines)


def ratio_table(ratios: list[dict]) -> str:
    """One line per implementation and E: cost over LF (over 0 rays) at each fidelity."""
    levels = sorted({(r["n_laser"], r["substeps"]) for r in ratios})
    groups = sorted({(r["impl"], r["n_envs"]) for r in ratios}, key=lambda g: (
        ("jax", "numpy", "vmas").index(g[0]), g[1]))
    header = ["impl", "E"] + [Fidelity(*level).label for level in levels]
    cell = {(r["impl"], r["n_envs"], r["n_laser"], r["substeps"]): r for r in ratios}
    lines = []
    for impl, n_envs in groups:
        found = [cell.get((impl, n_envs, *level)) for level in levels]
        lines.append([impl, str(n_envs)] + [
            "-" if r is None else f"{fmt(r['over_lf'], '.2f')} ({fmt(r['over_no_rays'], '.2f')})"
            for r in found])
    return markdown_table(header, lines)


def fidelity_cost_table(costs: list[dict]) -> str:
    """Seconds per fidelity, with each implementation's cost over LF and over 0 rays x10."""
    by_level = {(c["n_laser"], c["substeps"]): c for c in costs}
    lf, no_rays = by_level.get(tuple(LF)), by_level.get((0, HF_SUBSTEPS))
    over = lambda c, base, key: None if base is None or c[key] is None else c[key] / base[key]
    header = ["fidelity", "jax s", "jax / LF", "numpy s", "numpy / LF", "numpy / no rays",
              "paper s", "paper / no rays"]
    lines = [[Fidelity(c["n_laser"], c["substeps"]).label, fmt(c["jax_seconds"]),
              fmt(over(c, lf, "jax_seconds"), ".2f"), fmt(c["numpy_seconds"]),
              fmt(over(c, lf, "numpy_seconds"), ".2f"),
              fmt(over(c, no_rays, "numpy_seconds"), ".2f"), fmt(c["paper_seconds"]),
              fmt(None if c["paper_seconds"] is None else c["paper_seconds"]
                  / PAPER_EPISODE_SECONDS[0], ".1f")] for c in costs]
    return markdown_table(header, lines)


def target_check(rows: list[Row]) -> dict:
    """The speed goals (vehicle-steps/s, speed-up over the NumPy loop) at E=4096, 4 vehicles,
    128 rays, HF sub-steps."""
    (row,) = [r for r in rows if (r.n_envs, r.n_laser, r.substeps) == (4096, 128, HF_SUBSTEPS)
              ] or [None]
    if row is None:
        return {"measured": False}
    speedup = (None if row.numpy_vehicle_steps_per_s is None
               else row.jax_vehicle_steps_per_s / row.numpy_vehicle_steps_per_s)
    return {"measured": True, "jax_vehicle_steps_per_s": row.jax_vehicle_steps_per_s,
            "target_vehicle_steps_per_s": TARGET_VEHICLE_STEPS,
            "vehicle_steps_met": row.jax_vehicle_steps_per_s >= TARGET_VEHICLE_STEPS,
            "speedup_over_numpy": speedup, "target_speedup": TARGET_SPEEDUP,
            "speedup_met": None if speedup is None else speedup >= TARGET_SPEEDUP}


def run_meta(args) -> dict:
    """What a report records of the run: the machine, its load and the commit, read at the start
    (others may commit while it runs); the load at the end is added after."""
    return {"jax": jax.__version__, "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()], "cpu_count": os.cpu_count(),
            "machine": platform.processor() or platform.machine(),
            "load_average_at_start": os.getloadavg(), "n_vehicles": N_VEHICLES,
            "commit": git_commit(), "args": vars(args)}


def run(args) -> dict:
    """The whole benchmark for parsed arguments (the JaxNav case with --jaxnav); returns what
    is written as JSON."""
    meta = run_meta(args)
    results = run_jaxnav(args, meta) if args.jaxnav else run_grid(args, meta)
    results["meta"]["load_average_at_end"] = os.getloadavg()
    return results


def progress(args, line: str) -> None:
    """A progress line on stderr unless --quiet."""
    if not args.quiet:
        print(f"  measured {line}", file=sys.stderr, flush=True)


def run_grid(args, meta: dict) -> dict:
    """Ours beside the NumPy loop, VMAS and --before's copy at every fidelity and E."""
    vmas_reason = vmas_available() if not args.no_vmas else "disabled by --no-vmas"
    args.vmas = vmas_reason is None
    rows = []
    for fidelity in fidelities(args.lasers, args.substeps):
        for n_envs in args.envs:
            rows.append(throughput_row(fidelity, n_envs, args))
            progress(args, f"{fidelity.label}, E={n_envs}")
    meta.update(vmas=vmas_reason or _vmas_version(),
                method="naive policy -> step -> observe per step; jax: warm calls, median "
                       "of repeats, the environments split over the jax devices, sampled "
                       "in turn with the same on one device, --before's and vmas's; numpy: "
                       "envs one at a time, numpy_envs_timed of E timed and scaled; vmas: "
                       "navigation scenario on CPU, its 2 sub-steps, "
                       f"{args.vmas_threads} torch thread(s)")
    return {
        "meta": meta,
        "throughput": [r._asdict() for r in rows],
        "cost_ratios": cost_ratios(rows),
        "fidelity_cost": [] if args.no_fidelity_cost else episode_costs(
            args.lasers, args.episodes, args.repeats,
            None if args.no_numpy else args.numpy_episodes),
        "targets": target_check(rows),
    }


def run_jaxnav(args, meta: dict) -> dict:
    """Ours beside JaxNav at every map, beam count and E; ours alone where jaxmarl is missing
    (the reason printed and recorded)."""
    reason = jaxnav_available()
    args.jaxnav_ok = reason is None
    if reason:
        print(f"JaxNav skipped: {reason}", file=sys.stderr)
    rows = []
    for map_name in args.jaxnav_maps:
        for n_laser in args.lasers:
            for n_envs in args.envs:
                rows.append(jaxnav_row(n_laser, map_name, n_envs, args))
                progress(args, f"{map_name} map, {n_laser} rays, E={n_envs}")
    meta.update(jaxnav=reason or _jaxnav_version(),
                method="jitted, vmapped lax.scan rollouts of step + observe of every agent, "
                       "warm calls, median of repeats, ours and JaxNav's sampled in turn, "
                       "both split over the jax devices, on the same maps (JaxNav's resets' "
                       "occupancy arrays, ours as grid_obstacles) from the same starts and "
                       f"goals; ours: naive policy, {args.substeps} sub-steps, exact "
                       "lidar on the packed grid's lines; JaxNav: go-to-goal action, step_env (no "
                       "auto-reset), its defaults but agents, beams and lidar range")
    return {"meta": meta, "jaxnav": [r._asdict() for r in rows]}


def _jaxnav_version() -> str:
    import jaxmarl
    return f"jaxmarl {jaxmarl.__version__} JaxNav"


def _vmas_version() -> str:
    import torch
    import vmas
    return f"vmas {vmas.__version__}, torch {torch.__version__} on CPU"


def load_line(meta: dict) -> str:
    """The load averages a run recorded, and what they mean."""
    return ("load average (1, 5, 15 min) at start {}, at end {}: other work on the machine "
            "slows every column".format(*(tuple(round(x, 2) for x in meta[k]) for k in (
                "load_average_at_start", "load_average_at_end"))))


def jaxnav_table(rows: list[JaxNavRow]) -> str:
    header = ["map", "rays", "E", "jax devices", "ours veh-steps/s", "jaxnav veh-steps/s",
              "ours/jaxnav", "ours, no rays / jaxnav"]
    return markdown_table(header, [
        [r.map, str(r.n_laser), str(r.n_envs), str(r.jax_devices),
         fmt(r.jax_vehicle_steps_per_s), fmt(r.jaxnav_vehicle_steps_per_s),
         fmt(r.ours_over_jaxnav, ".1f"), fmt(r.no_rays_over_jaxnav, ".1f")] for r in rows])


def report(results: dict) -> str:
    """The printed tables of a run's results."""
    meta = results["meta"]
    head = (f"mfsjax simulator benchmark: {meta['n_vehicles']} vehicles, jax {meta['jax']} on "
            f"{meta['backend']} ({meta['cpu_count']} CPUs)")
    if "jaxnav" in results:
        return "\n".join([f"{head}; JaxNav: {meta['jaxnav']}",
                          f"rollouts of {meta['args']['steps']} steps; {meta['method']}",
                          load_line(meta), "",
                          jaxnav_table([JaxNavRow(**r) for r in results["jaxnav"]])])
    parts = [f"{head}; VMAS: {meta['vmas']}",
             f"rollout of {meta['args']['steps']} steps (numpy {meta['args']['numpy_steps']}, "
             f"vmas {meta['args']['vmas_steps']}); {meta['method']}", load_line(meta), "",
             throughput_table([Row(**r) for r in results["throughput"]]), "",
             "cost per transition over LF (0 rays, 1 sub-step), in brackets over 0 rays at the "
             "same sub-steps (paper: 128 rays / none = 36)", ratio_table(results["cost_ratios"])]
    if results["fidelity_cost"]:
        c = results["fidelity_cost"][0]
        parts += ["", f"fidelity cost: {c['episodes']} naive episodes of the paper preset "
                      f"({c['n_vehicles']} vehicles, {c['episode_steps']} steps), E=1 "
                      f"(numpy: {c['numpy_episodes_timed']} timed and scaled)",
                  fidelity_cost_table(results["fidelity_cost"])]
    t = results["targets"]
    if t["measured"]:
        parts += ["", f"target at E=4096, 128 rays: {t['jax_vehicle_steps_per_s']:.3g} "
                      f"vehicle-steps/s (>= {t['target_vehicle_steps_per_s']:.0e}: "
                      f"{_verdict(t['vehicle_steps_met'])}); "
                      f"{fmt(t['speedup_over_numpy'], '.0f')}x the NumPy loop (>= "
                      f"{t['target_speedup']}x: {_verdict(t['speedup_met'])})"]
    return "\n".join(parts)


def _verdict(met: bool | None) -> str:
    return "not measured" if met is None else "met" if met else "NOT met"


def make_parser() -> argparse.ArgumentParser:
    """The command line's options."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="a subset: E in {1, 64}, rays in {0, 128}, short rollouts")
    parser.add_argument("--matched-obs", action="store_true",
                        help="observations with one laser slot per ray, as wide as VMAS's")
    parser.add_argument("--envs", type=int, nargs="+", help=f"default {ENV_COUNTS}")
    parser.add_argument("--lasers", type=int, nargs="+", help=f"default {LASER_LEVELS}")
    parser.add_argument("--substeps", type=int, default=HF_SUBSTEPS,
                        help=f"our sub-steps at every laser level (default HF's {HF_SUBSTEPS}; "
                             "VMAS's navigation integrates 2)")
    parser.add_argument("--steps", type=int, help="steps per jax rollout (default 100)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--numpy-envs", type=int, help="envs the NumPy loop times (default 4)")
    parser.add_argument("--numpy-steps", type=int, help="steps per NumPy env (default 100)")
    parser.add_argument("--vmas-steps", type=int, help="steps per VMAS timing (default 10)")
    parser.add_argument("--vmas-threads", type=int, default=1, help="torch CPU threads")
    parser.add_argument("--cpu-devices", type=int, default=os.cpu_count() or 1,
                        help="JAX CPU devices to start (default one per core); ours runs "
                             "its environments split over them")
    parser.add_argument("--episodes", type=int, help="fidelity-cost episodes (default 100)")
    parser.add_argument("--numpy-episodes", type=int,
                        help="fidelity-cost episodes the NumPy loop times (default 100)")
    parser.add_argument("--no-numpy", action="store_true")
    parser.add_argument("--no-vmas", action="store_true")
    parser.add_argument("--no-fidelity-cost", action="store_true")
    parser.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    parser.add_argument("--before", default=None,
                        help="an older mfsjax, copied and renamed to this importable package, "
                             "timed in turn with ours")
    parser.add_argument("--jaxnav", action="store_true",
                        help="ours beside JaxNav (jaxmarl) instead: default E 1024 4096, rays "
                             "8 32 128, no NumPy, VMAS or fidelity cost")
    parser.add_argument("--jaxnav-maps", nargs="+", choices=JAXNAV_MAPS, default=list(JAXNAV_MAPS),
                        help="JaxNav's maps: empty (border walls only), default (its own)")
    parser.add_argument("--out", type=Path, default=None,
                        help="default benchmarks/results/sim_bench_<case>.json (report.case_path)")
    return parser


def default_out(args) -> Path:
    """The case's report path: named for E and each setting given that changes what is timed
    (read before the defaults fill the rest in)."""
    envs = args.envs or ((1, 64) if args.quick else JAXNAV_ENV_COUNTS if args.jaxnav
                         else ENV_COUNTS)
    shared = ["quick" if args.quick else "", envs_part(envs),
              "_".join(map(str, args.lasers)) + "rays" if args.lasers else "",
              f"substeps{args.substeps}" if args.substeps != HF_SUBSTEPS else "",
              "matched_obs" if args.matched_obs else ""]
    devices = f"cpu_devices{args.cpu_devices}" if args.cpu_devices != (os.cpu_count() or 1) else ""
    if args.jaxnav:
        maps = "_".join(args.jaxnav_maps) + "_map" if args.jaxnav_maps != list(JAXNAV_MAPS) else ""
        return case_path("sim_bench", ["jaxnav", *shared, maps, devices])
    return case_path("sim_bench", [
        *shared, f"vmas_threads{args.vmas_threads}" if args.vmas_threads != 1 else "", devices,
        "before" if args.before else ""])


def parse_args(argv=None) -> argparse.Namespace:
    """Parsed options, the unset ones at their defaults (--quick's and --jaxnav's their own)."""
    parser = make_parser()
    args = parser.parse_args(argv)
    if args.out is None:
        args.out = default_out(args)
    defaults = (dict(envs=[1, 64], lasers=[8, 128] if args.jaxnav else [0, 128], steps=20,
                     numpy_envs=2, numpy_steps=20, vmas_steps=3, episodes=5, numpy_episodes=2)
                if args.quick else
                dict(envs=list(JAXNAV_ENV_COUNTS if args.jaxnav else ENV_COUNTS),
                     lasers=list(JAXNAV_LASER_LEVELS if args.jaxnav else LASER_LEVELS),
                     steps=100, numpy_envs=4, numpy_steps=100, vmas_steps=10, episodes=100,
                     numpy_episodes=100))
    for name, value in defaults.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    for name in ("repeats", "vmas_threads", "cpu_devices", "substeps", "steps", "numpy_envs",
                 "numpy_steps", "vmas_steps", "episodes", "numpy_episodes"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')}={getattr(args, name)} must be >= 1")
    if args.jaxnav and min(args.lasers) < 1:
        parser.error(f"--jaxnav needs a beam: --lasers {args.lasers} must be >= 1")
    return args


def main(argv=None) -> dict:
    args = parse_args(argv)
    use_cpu_cores(args.cpu_devices)
    results = run(args)
    print(report(results))
    write_report(args.out, results)
    return results


if __name__ == "__main__":
    main()
