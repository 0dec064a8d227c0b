"""SAC hyper-parameters: one frozen, validated dataclass whose defaults are the paper preset."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from mfsjax.validation import checker, is_int, is_real

_check = checker("SACConfig")


@dataclass(frozen=True)
class SACConfig:
    """Soft actor-critic settings; the defaults are the paper preset.

    Shapes and counts (hidden, batch_size, buffer_size) fix compiled shapes, so the config is a
    static argument. buffer_size counts per-vehicle transitions (one environment step of n
    vehicles stores n rows). warmup_steps are environment steps of uniform random actions
    before the actor acts and updates start; the trainer counts them in whole cycles.
    """

    hidden: tuple[int, ...] = (128, 128)  # widths of the actor's and each critic's MLP
    layer_norm: bool = True  # LayerNorm after every hidden Dense, before the ReLU
    gamma: float = 0.99
    tau: float = 0.005  # Polyak step of the target critics
    init_temperature: float = 0.2
    target_entropy: float = -2.0  # -dim(action)
    batch_size: int = 256
    buffer_size: int = 100_000
    actor_lr: float = 3e-3
    critic_lr: float = 3e-3
    temperature_lr: float = 3e-3
    warmup_steps: int = 100
    log_std_min: float = -20.0  # the actor's log standard deviation is clipped to this range
    log_std_max: float = 2.0

    def __post_init__(self) -> None:
        hidden = self.hidden
        _check(isinstance(hidden, (tuple, list)) and len(hidden) >= 1
                 and all(is_int(w) and w >= 1 for w in hidden), "hidden", hidden,
                 "a non-empty list of positive ints, e.g. [128, 128]")
        object.__setattr__(self, "hidden", tuple(hidden))  # a list from Hydra stays hashable
        _check(isinstance(self.layer_norm, bool), "layer_norm", self.layer_norm, "True or False")
        for name in ("batch_size", "buffer_size"):
            value = getattr(self, name)
            _check(is_int(value) and value >= 1, name, value, "an int >= 1")
        _check(is_int(self.warmup_steps) and self.warmup_steps >= 0, "warmup_steps",
                 self.warmup_steps, "an int >= 0")
        _check(is_real(self.gamma) and 0 <= self.gamma < 1, "gamma", self.gamma, "in [0, 1)")
        _check(is_real(self.tau) and 0 < self.tau <= 1, "tau", self.tau, "in (0, 1]")
        _check(is_real(self.init_temperature) and self.init_temperature > 0,
                 "init_temperature", self.init_temperature, "a finite number > 0")
        _check(is_real(self.target_entropy), "target_entropy", self.target_entropy,
                 "a finite number")
        for name in ("actor_lr", "critic_lr", "temperature_lr"):
            value = getattr(self, name)
            _check(is_real(value) and value > 0, name, value, "a finite number > 0")
        _check(is_real(self.log_std_min), "log_std_min", self.log_std_min, "a finite number")
        _check(is_real(self.log_std_max) and self.log_std_max > self.log_std_min,
                 "log_std_max", self.log_std_max, f"a finite number > log_std_min "
                 f"({self.log_std_min})")

    def replace(self, **changes) -> SACConfig:
        return dataclasses.replace(self, **changes)
