"""Local puzzles (paper IV.A-C): detect them in HF rollouts, solve them by depth-first search on
the LF simulator, and mix the plans into the exploration policy."""

from mfsjax.puzzle.actions import (
    ACTIONS,
    INVERSE,
    CombinedOrder,
    action_index,
    combined_actions,
    combined_order,
    preference_queue,
    prior_action,
    target_in_frame,
)
from mfsjax.puzzle.detector import (
    T_H,
    History,
    Puzzle,
    PuzzleFlags,
    detect,
    extract_puzzles,
    init_history,
    record,
)
from mfsjax.puzzle.lf import Expansion, child_state, crashes, expand, expand_many
from mfsjax.puzzle.mixer import (
    PlanBuffer,
    following,
    init_plans,
    install_plans,
    mixed_action,
    step_plans,
)
from mfsjax.puzzle.search import Plan, SearchConfig, SearchEdge, solve, solve_many

__all__ = [
    "ACTIONS", "INVERSE", "T_H", "CombinedOrder", "Expansion", "History", "Plan", "PlanBuffer",
    "Puzzle", "PuzzleFlags", "SearchConfig", "SearchEdge", "action_index",
    "child_state", "combined_actions", "combined_order", "crashes", "detect", "expand",
    "expand_many",
    "extract_puzzles", "following", "init_history", "init_plans", "install_plans",
    "mixed_action", "preference_queue", "prior_action", "record", "solve", "solve_many",
    "step_plans", "target_in_frame",
]
