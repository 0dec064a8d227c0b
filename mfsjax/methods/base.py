"""What a method is to the training loop: `Method` (its hooks, each with the default a method
that only explores differently needs) and the `Explorer` it builds for one run."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

Array = Any


class Explorer(NamedTuple):
    """A method's exploration for one `train` call: init() before the run's first cycle (the
    expert loads its actor), run_cycle(carry, cycle, uniform, tally) -> (carry, Trajectory
    (S, T, E, ...), tally) rolls out training cycle `cycle` (uniform: () bool, the warm-up's
    random actions; tally: a `mfsjax.tally.Tally` the cycle's counts are added to), close()
    after the last cycle (a search pool's processes end).

    run_epoch, where the method's whole epoch runs on the device (sac; None where the cycles
    need the host, as mfs's searches do): run_epoch(carry, tally) -> (carry, tally,
    EpochOutputs) runs an epoch's cycles, each rolled out, stored and updated, as one compiled
    call without a host wait between them.

    stores: run_cycle has put the cycle's transitions in the replay buffer itself (in the
    compiled call that ends the cycle, so they are never copied out first), and its
    Trajectory leaves out what only storing needs (transitions.obs and next_obs, sim: None)."""

    init: Callable[[], None]
    run_cycle: Callable
    close: Callable[[], None]
    run_epoch: Callable | None = None
    stores: bool = False


class EpochOutputs(NamedTuple):
    """What a device epoch of C cycles reports to the host (leading (C, S) axes)."""

    finite: Array  # (C, S) bool: the cycle's actions were finite (else it was not stored)
    cycle_metrics: Any  # the trainer's CycleMetrics (C, S)
    warm: Array  # (C,) bool: the cycle ran its updates (the warm-up was over)
    update_metrics: Any  # UpdateMetrics (C, S, K), meaningful where warm; None without updates


class Method:
    """A training method. Subclass it, set `name`, override `explorer` (and the hooks your
    method needs), and `mfsjax.methods.register` an instance.

    The hooks get the run's `mfsjax.train.RunSpec` (spec.train, spec.sim, spec.sac, spec.mfs)
    and, for `build` and `explorer`, the pieces the trainer compiled. `settings_field` names
    the RunSpec field holding the method's own settings (mfs and expert: "mfs"), which runs
    record and a resumed run must share (but for its `speed_settings`)."""

    name: str = ""
    settings_field: str | None = None
    speed_settings: tuple[str, ...] = ()  # how the method runs, not what it computes

    def check(self, spec) -> None:
        """Raise a `mfsjax.validation.ConfigError` for settings that are valid alone but not
        together with this method."""

    def build(self, spec, env, sac, constrain: Callable) -> Any:
        """The method's compiled, seed-vmapped exploration pieces for the training level whose
        environment is `env` (constrain: carry -> carry held to the trainer's sharding), kept
        as `Trainer.exploration`; None: the method needs none."""
        return None

    def init_state(self, exploration, carry) -> Any:
        """One seed's `TrainCarry.explore` for a fresh carry (None: nothing)."""
        return None

    def state_sharding(self, exploration, state, mesh) -> Any:
        """The shardings of `TrainCarry.explore` (S, ...) on the trainer's (seed, env) mesh."""
        return None

    def resume_free(self, spec) -> tuple[str, ...]:
        """The TrainConfig fields a resumed run may change beyond checkpointing ones."""
        return ("cycles",)

    def explorer(self, trainer, spec) -> Explorer:
        """This method's Explorer for one `train` call of the run `spec` with `trainer`."""
        raise NotImplementedError(f"method {self.name!r} builds no Explorer")
