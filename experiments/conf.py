"""Structured configs for the runner: groups `sim`, `agent` and `experiment` in a ConfigStore.

Each experiment is a module `experiments/<name>.py` with a dataclass `Config` (a subclass of
ExperimentConfig whose `name` is the module's) and `run(cfg, run_dir) -> dict`. Adding one is
adding its name to EXPERIMENTS. A module may run several (`CONFIGS`: name -> Config, each
`name` in EXPERIMENTS mapping to the module): `compare` is `data_cost` at a small size.

Top-level fields shared by the training experiments: `imports` (modules imported before the
run, such as one that registers a method of your own: `imports=[mylab.methods] method=mine`),
`method`, `seed` (the first seed),
`seeds` (how many are trained together in one process), `resume`, `overwrite`, `logger`
(`none|tensorboard|wandb`: where each epoch goes besides metrics.jsonl), the `train` node (the
protocol: cycles, num_envs, eval_every, checkpoint_every, ...) and the `mfs` group (the
settings of methods mfs and expert, `mfsjax.mfs.MFSConfig`), whose presets are `mfs=paper`
(Algorithm 1 as the paper states it: every crash searched, a failed search's crash stands,
the search sees the dep vehicles only, six actions) and `mfs=authors` (what the authors' code
does beyond it: the fading search gate, windows from the last search's start, a failed
search retried one step back, the other vehicles frozen in the search, plans run open loop,
three actions and drop_undo); fields override either (`mfs=authors mfs.search_decay=0`), the
search's under `mfs.search` (`mfs.search.t_max=400`). The `fidelity` group's presets set
`train.fidelity`, the levels training runs at (`fidelity=r8_r128`: 8 rays for the first half of
the cycles, then 128; FIDELITY_PRESETS), which `train.fidelity=[[32,10,1]]` gives directly.
`-m` sweeps run in parallel
processes through the joblib launcher (`hydra/launcher=basic` runs them one after another).
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from mfsjax.loggers import Logger, make_logger
from mfsjax.mfs import MFSConfig
from mfsjax.sac import SACConfig
from mfsjax.sim import SimConfig
from mfsjax.train import TrainConfig
from mfsjax.validation import ConfigError

EXPERIMENTS = {"demo": "demo", "train": "train", "dfs_table": "dfs_table",  # name -> module
               "fidelity_cost": "fidelity_cost", "data_cost": "data_cost",
               "compare": "data_cost", "crash_puzzles": "crash_puzzles"}
MFS_PRESETS = {
    "paper": {"search_decay": 0.0, "search": {"drop_undo": False, "prune_visited": False}},
    "authors": {"search_decay": 11.513, "search_window": "start", "failed_search": "retry",
                "lf_neighbours": "frozen", "open_loop_plans": True,
                "search": {"n_actions": 3, "drop_undo": True, "prune_visited": False}},
}
# train.fidelity presets, [rays, substeps, until] levels (`mfsjax.fidelity`); hf: the sim
# config's own level throughout
FIDELITY_PRESETS = {
    "hf": [],
    "r32": [[32, 10, 1.0]],
    "r8_r128": [[8, 10, 0.5], [128, 10, 1.0]],
    "r32_r128": [[32, 10, 0.5], [128, 10, 1.0]],
    "lf_r8_r128": [[0, 1, 0.25], [8, 10, 0.5], [128, 10, 1.0]],
}
DEFAULT_MFS = "authors"  # the preset that saves more HF samples at SAC's final score
TOP_LEVEL_TRAIN_FIELDS = ("method", "seed", "seeds")  # TrainConfig fields set at the top level


@dataclass
class ExperimentConfig:
    name: str = MISSING


def _mutable(cls, exclude=()):
    """A plain (non-frozen) dataclass with cls's fields and defaults, for OmegaConf; a field
    whose default is a config (MFSConfig.search) becomes a nested node."""
    fields = []
    for f in dataclasses.fields(cls):
        if f.name in exclude:
            continue
        if dataclasses.is_dataclass(f.default):
            node = _mutable(type(f.default))
            fields.append((f.name, node, field(default_factory=node)))
        elif isinstance(f.default, tuple):  # a list on the command line (train.fidelity)
            fields.append((f.name, Any, field(default_factory=lambda d=f.default: list(d))))
        else:
            fields.append((f.name, f.type, field(default=f.default)))
    return dataclasses.make_dataclass(cls.__name__ + "Node", fields)


def _node(node_cls, values: dict):
    """node_cls(**values), nested mappings built as their fields' nodes."""
    types = {f.name: f.type for f in dataclasses.fields(node_cls)}
    return node_cls(**{name: _node(types[name], value) if isinstance(value, dict) else value
                       for name, value in values.items()})


TrainNode = _mutable(TrainConfig, exclude=TOP_LEVEL_TRAIN_FIELDS)
MFSNode = _mutable(MFSConfig)


@dataclass
class RunConfig:
    defaults: list[Any] = field(default_factory=lambda: [
        "_self_", {"sim": "paper"}, {"agent": "sac"}, {"mfs": DEFAULT_MFS}, {"fidelity": "hf"},
        {"experiment": "compare"},
        {"override hydra/launcher": "joblib"}])
    sim: Any = MISSING
    agent: Any = MISSING
    experiment: Any = MISSING
    seed: int = 0
    seeds: int = 2  # seeds trained together by experiment=train (SAC's spread is wide)
    method: str = "sac"
    imports: list[str] = field(default_factory=list)  # modules to import first (`import_all`)
    resume: bool = False  # continue the run in hydra.run.dir from its newest checkpoint
    overwrite: bool = False  # start over in a hydra.run.dir that holds a run (removing it)
    logger: str = "none"  # also log each epoch to none|tensorboard|wandb (`mfsjax.loggers`)
    train: Any = field(default_factory=TrainNode)
    mfs: Any = MISSING


def register() -> ConfigStore:
    cs = ConfigStore.instance()
    cs.store(name="run", node=RunConfig)
    cs.store(group="sim", name="paper", node=_mutable(SimConfig))
    cs.store(group="sim", name="small", node=_mutable(SimConfig)(n_vehicles=2, n_laser=8))
    cs.store(group="agent", name="sac", node=_mutable(SACConfig))
    for name, fields in MFS_PRESETS.items():
        cs.store(group="mfs", name=name, node=_node(MFSNode, fields))
    for name, levels in FIDELITY_PRESETS.items():
        cs.store(group="fidelity", name=name, node={"train": {"fidelity": levels}},
                 package="_global_")
    for name in EXPERIMENTS:
        module = experiment_module(name)
        cs.store(group="experiment", name=name,
                 node=getattr(module, "CONFIGS", {name: module.Config})[name])
    return cs


def experiment_module(name: str):
    """The module that runs experiment `name` (its `run`)."""
    return importlib.import_module(f"experiments.{EXPERIMENTS[name]}")


def import_all(names) -> None:
    """Import each module of `imports` (one that calls `mfsjax.methods.register` makes its
    method trainable by name); a module Python cannot find is a ConfigError."""
    for name in names:
        try:
            importlib.import_module(name)
        except ModuleNotFoundError as error:
            if not (error.name and (name == error.name or name.startswith(error.name + "."))):
                raise  # the module exists and itself imports something missing
            raise ConfigError("", "imports", list(names),
                              f"modules Python can import from here ({name!r} is not one)"
                              ) from None


def to_dataclass(cls, node: DictConfig):
    """Build (and so validate) one of the library's frozen configs from a config node."""
    return cls(**OmegaConf.to_container(node, resolve=True))


def run_logger(cfg: DictConfig, run_dir: Path, method: str) -> Logger:
    """The `cfg.logger` logger of one method's training in the runner's run_dir, with the
    resolved config (its method set to this one's) as the run's hyperparameters."""
    config = {**OmegaConf.to_container(cfg, resolve=True), "method": method}
    return make_logger(cfg.logger, run_dir, config, method)


def train_config(cfg: DictConfig) -> TrainConfig:
    """The TrainConfig of a run: the `train` node plus the top-level method, seed and seeds."""
    node = OmegaConf.to_container(cfg.train, resolve=True)
    return TrainConfig(**node, **{name: cfg[name] for name in TOP_LEVEL_TRAIN_FIELDS})
