"""The protocol's settings (`TrainConfig`, its fidelity schedule included)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from mfsjax import fidelity, methods, sim
from mfsjax.validation import checker, is_int, is_real

_check = checker("TrainConfig")


@dataclass(frozen=True)
class TrainConfig:
    """The protocol (paper V.D: 1000 cycles of 100 HF transitions and 20 updates, evaluated
    every 10 cycles) and how a run is laid out: seeds, environments, checkpoints."""

    method: str = "sac"  # a registered method (`mfsjax.methods`): sac, mfs, expert, or yours
    seed: int = 0  # the seeds trained together are seed, seed + 1, ..., seed + seeds - 1
    seeds: int = 1
    cycles: int = 1000
    steps_per_cycle: int = 100  # HF steps per environment per cycle
    updates_per_cycle: int = 20
    eval_every: int = 10  # cycles per epoch; cycles must be a multiple of it
    eval_episodes: int = 10  # evaluation scenes, each one episode of max_steps
    num_envs: int = 1  # E environments rolled out together
    checkpoint_every: int = 10  # epochs between checkpoints (0: none); the last is always saved
    keep_checkpoints: int = 2  # the previous one for when the newest is corrupt (~105 MB a seed)
    c_hf_us: float = 0.0  # C_H, microseconds per HF step for the data cost (0: measured)
    c_lf_us: float = 0.0  # C_L, microseconds per LF step (0: measured)
    # the levels training runs at, (rays, substeps, until) each (`mfsjax.fidelity`); empty:
    # the sim config's own level throughout. Evaluation is always on the sim config.
    fidelity: tuple = ()
    empty_buffer_at_switch: bool = False  # a level switch starts from an empty replay buffer
    # a run directory whose newest checkpoint's SAC agent this run starts from instead of a
    # fresh one (`checkpoints.load_agent`): a curriculum, e.g. two vehicles, then six
    init_agent: str = ""

    def __post_init__(self) -> None:
        _check(self.method in methods.names(), "method", self.method,
               f"one of {methods.names()}")
        positive = ("seeds", "cycles", "steps_per_cycle", "eval_every", "eval_episodes",
                    "num_envs", "keep_checkpoints")
        for name in positive + ("seed", "updates_per_cycle", "checkpoint_every"):
            value = getattr(self, name)
            _check(is_int(value), name, value, "an int")
        for name in positive:
            _check(getattr(self, name) >= 1, name, getattr(self, name), "an int >= 1")
        for name in ("seed", "updates_per_cycle", "checkpoint_every"):
            _check(getattr(self, name) >= 0, name, getattr(self, name), "an int >= 0")
        _check(self.cycles % self.eval_every == 0, "cycles", self.cycles,
               f"a multiple of eval_every ({self.eval_every})")
        for name in ("c_hf_us", "c_lf_us"):
            value = getattr(self, name)
            _check(is_real(value) and value >= 0, name, value,
                   "a finite number >= 0 (0: measured at start-up)")
        _check(isinstance(self.empty_buffer_at_switch, bool), "empty_buffer_at_switch",
               self.empty_buffer_at_switch, "True or False")
        _check(isinstance(self.init_agent, str), "init_agent", self.init_agent,
               "a str: '' or a previous run's directory (`checkpoints.load_agent`)")
        object.__setattr__(self, "fidelity", fidelity.parse_schedule(self.fidelity, self.cycles))

    @property
    def epochs(self) -> int:
        return self.cycles // self.eval_every

    def replace(self, **changes) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def schedule(self, sim_cfg: sim.SimConfig) -> tuple[fidelity.Level, ...]:
        """The levels this run trains at, the HF simulator sim_cfg's alone without fidelity."""
        return fidelity.schedule_of(self.fidelity, sim_cfg.n_laser, sim_cfg.substeps)


def level_config(sim_cfg: sim.SimConfig, level: fidelity.Level) -> sim.SimConfig:
    """The simulator a level trains on: sim_cfg at the level's rays and sub-steps."""
    return sim_cfg.replace(n_laser=level.rays, substeps=level.substeps)
