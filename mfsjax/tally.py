"""Counting what a run spends: HF and LF samples, puzzles, rewinds (`Tally`, cumulative per
seed, kept on the host) and the data cost n_HF C_H + n_LF C_L, with C_H and C_L given in the
TrainConfig or measured at start-up, and at the paper's ratio C_H : C_L = 36.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import numpy as np

from mfsjax import sim
from mfsjax.sim.timing import us_per_step

PAPER_COST_RATIO = 36.0  # C_H : C_L measured by the paper (128 rays vs none)


class Tally(NamedTuple):
    """Cumulative counts per seed (host side; the HF count comes from the device)."""

    hf_samples: np.ndarray  # (S,) HF steps simulated
    lf_samples: np.ndarray  # (S,) LF steps the searches spent
    lf_samples_as_authors: np.ndarray  # (S,) those of each cycle's last search only
    puzzles_found: np.ndarray  # (S,) puzzles that started a search (or the expert)
    puzzles_gated_out: np.ndarray  # (S,) puzzles whose crash the search gate let stand
    puzzles_solved: np.ndarray  # (S,) searches that found a plan
    rewinds: np.ndarray  # (S,) environment rewinds
    retries: np.ndarray  # (S,) environments sent one step back after a failed search
    plan_transitions: np.ndarray  # (S,) stored vehicle transitions whose action was planned

    @staticmethod
    def zeros(seeds: int) -> Tally:
        return Tally(*(np.zeros(seeds, np.int64) for _ in Tally._fields))

    @staticmethod
    def from_record(record: dict) -> Tally:
        return Tally(*(np.asarray(record[f"{name}_per_seed"], np.int64)
                       for name in Tally._fields))

    def add(self, **counts) -> Tally:
        return self._replace(**{name: getattr(self, name) + np.asarray(value, np.int64)
                                for name, value in counts.items()})


@functools.cache
def sample_costs(sim_cfg: sim.SimConfig, c_hf_us: float = 0.0, c_lf_us: float = 0.0) -> dict:
    """C_H and C_L, microseconds per HF and LF environment step at E = 1: the given ones, and
    each one given as 0 measured now on a naive-policy episode of sim_cfg.hf() or sim_cfg.lf()
    (`mfsjax.sim.timing.us_per_step`)."""
    given = {"c_hf_us": c_hf_us, "c_lf_us": c_lf_us}
    levels = {"c_hf_us": sim_cfg.hf(), "c_lf_us": sim_cfg.lf()}
    costs = {name: value or us_per_step(levels[name]) for name, value in given.items()}
    source = ("given" if all(given.values()) else "measured at startup" if not any(
        given.values()) else "C_H " + ("given" if c_hf_us else "measured") + ", C_L " + (
        "given" if c_lf_us else "measured"))
    return {**costs, "source": source, "n_vehicles": sim_cfg.n_vehicles}


def cost_record(tally: Tally, costs: dict) -> dict:
    """The data cost n_HF C_H + n_LF C_L (measured C, and at the paper's ratio 36, in HF
    samples), with the counts; means over seeds and per seed."""
    hf, lf = tally.hf_samples.astype(float), tally.lf_samples.astype(float)
    measured = hf * costs["c_hf_us"] + lf * costs["c_lf_us"]
    share = lambda c_lf, c_hf: np.divide(lf * c_lf, hf * c_hf, out=np.zeros_like(hf),
                                         where=hf > 0)
    record = {}
    for name in Tally._fields:
        values = getattr(tally, name)
        record[name] = _mean(values)
        record[f"{name}_per_seed"] = values.tolist()
    return {**record,
            "data_cost_us": float(measured.mean()),
            "data_cost_hf_ratio36": float((hf + lf / PAPER_COST_RATIO).mean()),
            "lf_cost_share": float(share(costs["c_lf_us"], costs["c_hf_us"]).mean()),
            "lf_cost_share_ratio36": float(share(1.0, PAPER_COST_RATIO).mean())}


def _mean(values: np.ndarray):
    """An int when every seed has the same count (as sac's), else the float mean."""
    return int(values[0]) if (values == values[0]).all() else float(values.mean())


class LevelCounts(NamedTuple):
    """Cumulative transitions per seed at each fidelity level ("<rays>x<substeps>", host side):
    simulated (every step taken, a search's LF steps under the LF level) and stored."""

    samples: dict  # level -> (S,) int64 simulated
    stored: dict  # level -> (S,) int64 put in the replay buffer

    @staticmethod
    def zeros() -> LevelCounts:
        return LevelCounts({}, {})

    @staticmethod
    def from_record(record: dict) -> LevelCounts:
        as_arrays = lambda counts: {name: np.asarray(v, np.int64) for name, v in counts.items()}
        return LevelCounts(as_arrays(record.get("samples_by_level_per_seed", {})),
                           as_arrays(record.get("stored_by_level_per_seed", {})))

    def add(self, level: str, samples=0, stored=0) -> LevelCounts:
        """Counts added at `level` (arrays (S,) or scalars); a zero count adds no level."""
        grown = lambda counts, value: counts if not np.any(value) else {
            **counts, level: counts.get(level, 0) + np.asarray(value, np.int64)}
        return LevelCounts(grown(self.samples, samples), grown(self.stored, stored))

    def record(self) -> dict:
        """The metrics.jsonl fields: per seed, and the simulated samples' mean over seeds."""
        per_seed = lambda counts: {name: np.asarray(v).tolist() for name, v in counts.items()}
        return {"samples_by_level": {name: _mean(np.asarray(v))
                                     for name, v in self.samples.items()},
                "samples_by_level_per_seed": per_seed(self.samples),
                "stored_by_level_per_seed": per_seed(self.stored)}


def level_history(history: list[dict], key: str) -> dict:
    """level -> (epochs, seeds) cumulative counts from the epochs' records' `key` (a
    LevelCounts record field), 0 before a level's first count."""
    names = sorted({name for record in history for name in record.get(key, {})})
    seeds = len(history[-1]["score"]) if history else 0
    return {name: [record.get(key, {}).get(name, [0] * seeds) for record in history]
            for name in names}
