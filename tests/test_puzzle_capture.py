"""Puzzle capture: an mfs rollout's crash puzzles, recorded as its solver was handed them."""

import numpy as np
import pytest

from mfsjax.puzzle_capture import capture
from mfsjax.sim import SimConfig


@pytest.mark.slow
def test_capture_records_the_puzzles_the_rollouts_solver_was_handed():
    cfg = SimConfig(n_vehicles=3, n_laser=8, max_steps=20)
    batches = capture(cfg, "", num_envs=2, cycles=1, seed=0)
    assert batches and all(len(batch) > 0 for batch in batches)
    puzzle = batches[0][0]
    dep = len(puzzle.dep)  # the crashed vehicles the search plans for
    assert np.shape(puzzle.pose) == (dep, 3) and np.shape(puzzle.target) == (dep, 2)
