"""The training loop of the paper's protocol for any registered method (`mfsjax.methods`:
sac, mfs, expert, or yours).

A cycle rolls out `steps_per_cycle` HF transitions in each of E environments, stores every
vehicle's transition in the replay buffer and runs `updates_per_cycle` SAC updates; an epoch is
`eval_every` cycles followed by an evaluation of the trained policy alone (its mean action) on a
fixed set of scenes. A whole set of seeds trains in one process: every device function is
vmapped over a leading seed axis, and seeds and environments are sharded over the local devices.

A run is one `RunSpec` (the protocol, simulator, SAC and MFS settings, checked together once).
The modules: `config` (the protocol's settings), `spec` (the run), `trainer` (the compiled
pieces), `loop` (`train`, the host loop between them), `checkpoints` (checkpoints and resume),
`reporting` (metrics records, results.json, plots).
"""

from mfsjax.train.checkpoints import CheckpointStore
from mfsjax.train.config import TrainConfig, level_config
from mfsjax.train.loop import (
    Levels,
    make_levels,
    raise_if_nonfinite_actions,
    raise_if_nonfinite_epoch,
    raise_if_nonfinite_updates,
    train,
)
from mfsjax.train.reporting import COUNTS, plot_scores, results, reward_settings
from mfsjax.train.spec import RunSpec
from mfsjax.train.trainer import (
    EVAL_SEED,
    CycleMetrics,
    EvalMetrics,
    EvalParams,
    Trainer,
    carry_sharding,
    eval_policy,
    make_evaluate,
    make_trainer,
    make_trainers,
    seed_keys,
)

__all__ = [
    "COUNTS", "EVAL_SEED", "CheckpointStore", "CycleMetrics", "EvalMetrics", "EvalParams",
    "Levels", "RunSpec", "TrainConfig", "Trainer", "carry_sharding", "eval_policy",
    "level_config", "make_evaluate", "make_levels",
    "make_trainer", "make_trainers", "plot_scores", "raise_if_nonfinite_actions",
    "raise_if_nonfinite_epoch", "raise_if_nonfinite_updates", "results", "reward_settings",
    "seed_keys", "train",
]
