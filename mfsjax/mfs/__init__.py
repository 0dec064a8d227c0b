"""MFS-MARL's exploration (paper Algorithm 1): HF rollouts under the mixed policy,
puzzles detected, environments rewound to t_start, puzzles solved by the DFS on LF on the host,
plans installed, rollouts continued; and the `expert` method, where a saved trained policy
replaces the DFS for the dep vehicles.

The device rolls out in chunks of at most `MFSConfig.chunk_length` HF steps (one compiled
`lax.while_loop` stepping E environments of every seed). An environment whose crash starts a
search pauses there; between chunks the host fetches the pause flags (and, only when some are
set, the paused environments' puzzles), solves the puzzles (in a process pool when a chunk has
many), and one compiled `resolve` rewinds the environments whose search succeeded and installs
their plans; the others carry on from the crash, which stands. Nothing recompiles between
chunks.

Counting: every HF step simulated is an HF sample (the ones a rewind discards included: they
cost simulator time too); every LF step a search spends, successful or not, is an LF sample.

The modules: `config` (the settings), `state` (what the rollout carries, what crosses to the
host), `stepping` (one HF step), `device` (a seed's device functions and the compiled,
seed-vmapped chunk), and `host` (the cycle's host loop and the searches).
The methods mfs and expert that train with it are `mfsjax.methods.mfs`.
"""

from mfsjax.mfs.config import (
    FAILED_SEARCH,
    LF_NEIGHBOURS,
    MFS_SEARCH,
    SEARCH_FADES,
    SEARCH_WINDOWS,
    MFSConfig,
    check_mfs,
)
from mfsjax.mfs.device import (
    MFS,
    REACHED_AVERAGE,
    SeedRollout,
    finish,
    init_state,
    make_mfs,
    make_seed_rollout,
    paused_puzzles,
    resolve,
)
from mfsjax.mfs.host import (
    Solver,
    compile_transfers,
    decide,
    fetch_paused,
    no_decisions,
    pending_mask,
    run_cycle,
)
from mfsjax.mfs.state import Decisions, Episodes, MFSState, Report, explore_sharding, rows_bucket
from mfsjax.mfs.stepping import (
    RolloutSpec,
    can_step,
    report,
    search_gate,
    search_probability,
    step,
)

__all__ = [
    "FAILED_SEARCH", "LF_NEIGHBOURS", "MFS", "MFS_SEARCH", "REACHED_AVERAGE", "SEARCH_FADES",
    "SEARCH_WINDOWS", "Decisions", "Episodes", "MFSConfig", "MFSState", "Report", "RolloutSpec",
    "SeedRollout", "Solver", "can_step", "check_mfs", "compile_transfers", "decide",
    "explore_sharding", "fetch_paused", "finish", "init_state", "make_mfs",
    "make_seed_rollout", "no_decisions", "paused_puzzles", "pending_mask",
    "report", "resolve", "rows_bucket", "run_cycle", "search_gate", "search_probability", "step",
]
