"""Fidelity schedules and the data cost of what a run simulated at each level.

A schedule is a tuple of levels (rays, sub-steps, until): level i trains the cycles from the
previous level's end up to round(until_i * cycles), so the last `until` is 1. The run's
`sim` config is the HF simulator: evaluation always runs on it, whatever level trains, and
an empty schedule trains on it throughout. A level is named "<rays>x<sub-steps>" ("128x10")
wherever samples are counted by level; the search's LF steps count under the LF level's
name ("0x1").

A cost model gives each level a cost per simulated transition in HF-sample equivalents
(the run's HF level costs 1), so that a run trained on the HF simulator alone costs its HF
samples under every model:
- `paper`: the paper's Fig. 9 CPU seconds per 100 naive episodes, which depend on the rays
  alone (0 rays 0.17, 8 rays 0.87, 128 rays 6.11), linear in rays between those points (32
  rays: 1.92, which the paper did not measure) and beyond 128 along the 8-128 line;
- `measured`: our seconds per transition at each level (`experiment=fidelity_cost`'s cost
  part, a table passed in);
- `samples`: every simulated transition counts one, at any level, search steps included.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

from mfsjax.validation import ConfigError, is_int, is_real

COST_MODELS = ("paper", "measured", "samples")
PAPER_SECONDS = {0: 0.17, 8: 0.87, 128: 6.11}  # paper Fig. 9: CPU s per 100 naive episodes
PAPER_MODEL_NOTE = ("paper Fig. 9 seconds per 100 naive episodes by rays (0: 0.17, 8: 0.87, "
                    "128: 6.11), linear in rays between them; 32 rays (1.92) is interpolated, "
                    "the paper has no 32-ray figure")


class Level(NamedTuple):
    rays: int  # n_laser of the training simulator
    substeps: int  # its crash and reach checks per step
    until: float  # the fraction of the run's cycles by whose end this level stops training

    @property
    def name(self) -> str:
        return level_name(self.rays, self.substeps)


def level_name(rays: int, substeps: int) -> str:
    return f"{rays}x{substeps}"


def parse_level(value, index: int) -> Level:
    """One schedule entry, [rays, substeps, until] or {rays, substeps, until} -> Level."""
    field = f"fidelity[{index}]"
    if isinstance(value, Mapping):
        if set(value) != set(Level._fields):
            raise ConfigError("TrainConfig", field, dict(value),
                              "a mapping with exactly the keys rays, substeps, until")
        value = [value[name] for name in Level._fields]
    if isinstance(value, str) or not isinstance(value, Sequence) or len(value) != 3:
        raise ConfigError("TrainConfig", field, value, "[rays, substeps, until]")
    rays, substeps, until = value
    if not (is_int(rays) and rays >= 0):
        raise ConfigError("TrainConfig", f"{field}.rays", rays,
                          "an int >= 0, as SimConfig.n_laser allows")
    if not (is_int(substeps) and substeps >= 1):
        raise ConfigError("TrainConfig", f"{field}.substeps", substeps,
                          "an int >= 1, as SimConfig.substeps allows")
    if not (is_real(until) and 0 < until <= 1):
        raise ConfigError("TrainConfig", f"{field}.until", until,
                          "a fraction of the run's cycles in (0, 1]")
    return Level(int(rays), int(substeps), float(until))


def parse_schedule(fidelity, cycles: int) -> tuple[Level, ...]:
    """TrainConfig.fidelity as given -> a checked schedule (empty stays empty): fractions
    strictly increasing, the last 1, and every level training at least one of `cycles`."""
    levels = tuple(parse_level(value, i) for i, value in enumerate(fidelity))
    for i in range(1, len(levels)):
        if levels[i].until <= levels[i - 1].until:
            raise ConfigError("TrainConfig", f"fidelity[{i}].until", levels[i].until,
                              f"more than the previous level's ({levels[i - 1].until}): "
                              f"fractions in increasing order")
    if levels and levels[-1].until != 1:
        raise ConfigError("TrainConfig", f"fidelity[{len(levels) - 1}].until", levels[-1].until,
                          "1 for the last level (the schedule covers the whole run)")
    ends = level_ends(levels, cycles)
    for i, (start, end) in enumerate(zip((0,) + ends, ends)):
        if end <= start:
            raise ConfigError("TrainConfig", f"fidelity[{i}].until", levels[i].until,
                              f"a fraction that leaves this level at least one of the run's "
                              f"{cycles} cycles")
    return levels


def level_ends(levels: Sequence[Level], cycles: int) -> tuple[int, ...]:
    """The cycle (exclusive) at which each level stops training."""
    return tuple(math.floor(level.until * cycles + 0.5) for level in levels)  # half up


def schedule_of(levels: Sequence[Level], n_laser: int, substeps: int) -> tuple[Level, ...]:
    """The schedule a run follows: `levels`, or the HF simulator's level throughout."""
    return tuple(levels) or (Level(n_laser, substeps, 1.0),)


def level_index(levels: Sequence[Level], cycles: int, cycle: int) -> int:
    """Which level of the schedule trains cycle `cycle` (counted from 0)."""
    for i, end in enumerate(level_ends(levels, cycles)):
        if cycle < end:
            return i
    raise ValueError(f"cycle {cycle} is past the run's {cycles} cycles")


def paper_seconds(rays: int) -> float:
    """The paper model's seconds per 100 naive episodes at `rays` (module docstring)."""
    points = sorted(PAPER_SECONDS)
    if rays >= points[-1]:
        (r0, c0), (r1, c1) = ((r, PAPER_SECONDS[r]) for r in points[-2:])
        return c0 + (c1 - c0) * (rays - r0) / (r1 - r0)
    return float(np.interp(rays, points, [PAPER_SECONDS[r] for r in points]))


def parse_name(name: str) -> tuple[int, int]:
    rays, substeps = name.split("x")
    return int(rays), int(substeps)


def level_costs(model: str, names, hf: str, measured: Mapping[str, float] | None = None
                ) -> dict[str, float]:
    """name -> cost of one transition at that level in HF-sample equivalents (hf: the HF
    level's name); measured: name -> seconds per transition, for model `measured`."""
    if model not in COST_MODELS:
        raise ConfigError("", "cost", model, f"one of {COST_MODELS}")
    names = sorted(set(names) | {hf})
    if model == "samples":
        return {name: 1.0 for name in names}
    if model == "paper":
        seconds = {name: paper_seconds(parse_name(name)[0]) for name in names}
    else:
        missing = [name for name in names if name not in (measured or {})]
        if missing:
            raise ConfigError("", "cost", model, f"a measured cost for every level; none for "
                              f"{missing} (measured: {sorted(measured or {})})")
        seconds = {name: float(measured[name]) for name in names}
    return {name: seconds[name] / seconds[hf] for name in names}


def data_cost(samples_by_level: Mapping[str, Sequence], costs: Mapping[str, float]) -> np.ndarray:
    """sum over levels of samples x cost: arrays of any one shape (e.g. (epochs, seeds))."""
    return sum(np.asarray(samples, float) * costs[name]
               for name, samples in samples_by_level.items())
