"""`RunSpec`: the one frozen value a run is made of (protocol, simulator, SAC, MFS settings),
checked together once when it is built, and what a run records of it for resume."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

from mfsjax import methods
from mfsjax.methods import Method
from mfsjax.mfs import MFSConfig
from mfsjax.sac import SACConfig
from mfsjax.sim import SimConfig
from mfsjax.train.config import TrainConfig
from mfsjax.validation import ConfigError

# what a resumed run may change whatever the method: how long and how often to save
CHECKPOINT_FIELDS = ("checkpoint_every", "keep_checkpoints")


@dataclass(frozen=True)
class RunSpec:
    """A run: `train` (the protocol and the method's name), `sim` (the HF simulator, which
    evaluation runs on), `sac` (the agent) and `mfs` (the settings of methods mfs and expert;
    others ignore it). Settings valid alone but not together are refused here."""

    train: TrainConfig = field(default_factory=TrainConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    mfs: MFSConfig = field(default_factory=MFSConfig)

    def __post_init__(self) -> None:
        for name, kind in (("train", TrainConfig), ("sim", SimConfig), ("sac", SACConfig),
                           ("mfs", MFSConfig)):
            if not isinstance(getattr(self, name), kind):
                raise ConfigError("RunSpec", name, getattr(self, name), f"a {kind.__name__}")
        rows = self.train.steps_per_cycle * self.train.num_envs * self.sim.n_vehicles
        if self.sac.buffer_size < rows:
            raise ConfigError("SACConfig", "buffer_size", self.sac.buffer_size,
                              f">= the rows one cycle stores (steps_per_cycle * num_envs * "
                              f"n_vehicles = {rows})")
        self.method.check(self)

    @property
    def method(self) -> Method:
        return methods.get(self.train.method)

    def settings(self):
        """The method's own settings (the RunSpec field its `settings_field` names), or None."""
        field_name = self.method.settings_field
        return None if field_name is None else getattr(self, field_name)

    def record(self) -> dict:
        """The settings as a run records them (train, sim, agent and, for a method with its
        own, those under its settings_field), as they read back from a checkpoint's JSON."""
        record = {"train": dataclasses.asdict(self.train), "sim": dataclasses.asdict(self.sim),
                  "agent": dataclasses.asdict(self.sac)}
        if self.settings() is not None:
            record[self.method.settings_field] = dataclasses.asdict(self.settings())
        return json.loads(json.dumps(record))

    def resume_view(self, record: dict) -> dict:
        """A run's `record` (this spec's, or one read from a checkpoint) less what a resumed
        run of this spec may change: checkpointing, the method's `resume_free` fields (not the
        cycles of a fidelity schedule, whose levels end at fractions of them) and its speed
        settings."""
        free = CHECKPOINT_FIELDS + (() if self.train.fidelity else self.method.resume_free(self))
        view = {**record, "train": {k: v for k, v in record["train"].items() if k not in free}}
        field_name = self.method.settings_field
        if field_name in record:
            view[field_name] = {k: v for k, v in record[field_name].items()
                                if k not in self.method.speed_settings}
        return view
