"""Structured configs for the runner: groups `sim`, `agent` and `experiment` in a ConfigStore.

Each experiment is a module `experiments/<name>.py` with a dataclass `Config` (a subclass of
ExperimentConfig whose `name` is the module's) and `run(cfg, run_dir) -> dict`. Adding one is
adding its name to EXPERIMENTS.
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from mfsjax.sim import SimConfig

EXPERIMENTS = ("demo",)


@dataclass
class ExperimentConfig:
    name: str = MISSING


@dataclass
class RunConfig:
    defaults: list[Any] = field(default_factory=lambda: [
        "_self_", {"sim": "paper"}, {"experiment": "demo"}])
    sim: Any = MISSING
    experiment: Any = MISSING
    seed: int = 0


def _mutable(cls):
    """A plain (non-frozen) dataclass with cls's fields and defaults, for OmegaConf."""
    fields = [(f.name, f.type, field(default=f.default)) for f in dataclasses.fields(cls)]
    return dataclasses.make_dataclass(cls.__name__ + "Node", fields)


def register() -> ConfigStore:
    cs = ConfigStore.instance()
    cs.store(name="run", node=RunConfig)
    cs.store(group="sim", name="paper", node=_mutable(SimConfig))
    cs.store(group="sim", name="small", node=_mutable(SimConfig)(n_vehicles=2, n_laser=8))
    for name in EXPERIMENTS:
        module = importlib.import_module(f"experiments.{name}")
        cs.store(group="experiment", name=name, node=module.Config)
    return cs


def to_dataclass(cls, node: DictConfig):
    """Build (and so validate) one of the library's frozen configs from a config node."""
    return cls(**OmegaConf.to_container(node, resolve=True))
