"""MFS options against what the host saw: every rewind the rollout was told to make is recorded
(environment, episode, crash step t, t_start), and the counts and windows follow from it.

- run_ahead 0: each cycle stores exactly one episode of every environment, and the HF count is
  the stored steps + the rewound (re-simulated) ones, none run ahead into later episodes
  (test_mfs's run checks the count with run_ahead 2, where some are, at most two episodes
  ahead).
- search_once_per_window=False: crashes inside a rewound window (at steps <= the rewound
  crash's, in the same episode) start searches; with True none does, and the two runs are the
  same up to the first such crash, so it happens in the True run too.
"""

import jax
import numpy as np
import pytest

from mfsjax import mfs
from mfsjax.mfs import MFSConfig
from mfsjax.train import RunSpec, make_trainer, train
from tests import test_mfs
from tests.test_mfs import SAC_CFG, SIM

# test_mfs's shapes, so that its compiled evaluation serves these runs; no updates: the counts
# need no learning, and no update compiles
TRAIN = test_mfs.TRAIN.replace(cycles=8, eval_every=4, updates_per_cycle=0)
BASE = MFSConfig(search_decay=0.0, workers=0, run_ahead=0)  # every crash searched
CONFIGS = {"run_ahead=0": BASE, "no window": BASE.replace(search_once_per_window=False)}


class Run:
    def __init__(self, cfg: MFSConfig):
        # the SAC side is test_mfs's: reuse its compiled functions of the policy and trajectory
        like = test_mfs.mfs_trainer()
        trainer = make_trainer(RunSpec(TRAIN, SIM, SAC_CFG, cfg))._replace(
            evaluate=like.evaluate, cycle_metrics=like.cycle_metrics)
        self.trainer = trainer
        self.records = []  # per resolve: (episode, t, t_start, decided, rewound) (S, E) each
        resolve = trainer.exploration.resolve

        def recording(carry, decisions):
            state = carry.explore
            episode, t, t_start, paused = (np.asarray(x) for x in jax.device_get(
                (state.episode, state.puzzle.t, state.puzzle.t_start, state.paused)))
            decided = mfs.pending_mask(trainer.exploration, decisions.index)
            rewind = mfs.pending_mask(trainer.exploration,
                                      np.where(decisions.rewind, decisions.index,
                                                            TRAIN.num_envs))
            self.records.append((episode, t, t_start, decided & paused,
                                 rewind & decided & paused))
            return resolve(carry, decisions)

        trainer = trainer._replace(exploration=trainer.exploration._replace(resolve=recording))
        self.results, self.carry = train(RunSpec(TRAIN, SIM, SAC_CFG, cfg), progress=False,
                                         trainer=trainer)

    def rewound_steps(self) -> np.ndarray:
        """(S,) HF steps simulated and then rewound: t_start..t of every rewind."""
        return sum(((t - t_start + 1) * rewound).sum(axis=1)
                   for _, t, t_start, _, rewound in self.records)

    def window_searches(self) -> list:
        """(record index, seed, env) of the searches at a step <= an earlier rewound crash's
        in the same episode of the same environment."""
        window, found = {}, []
        for i, (episode, t, _, decided, rewound) in enumerate(self.records):
            for s, e in zip(*np.nonzero(decided)):
                key = (s, e, int(episode[s, e]))
                if key in window and t[s, e] <= window[key]:
                    found.append((i, int(s), int(e)))
                if rewound[s, e]:
                    window[key] = max(window.get(key, -1), int(t[s, e]))
        return found


@pytest.fixture(scope="module")
def runs():
    return {name: Run(cfg) for name, cfg in CONFIGS.items()}


@pytest.mark.parametrize("name", list(CONFIGS))
def test_each_cycle_stores_its_episodes_and_every_hf_step_is_counted(runs, name):
    run = runs[name]
    stored = TRAIN.cycles * TRAIN.num_envs * SIM.max_steps  # per seed
    assert np.asarray(run.carry.buffer.size).tolist() == [stored * SIM.n_vehicles] * TRAIN.seeds
    assert np.asarray(run.carry.env_steps).tolist() == [TRAIN.cycles * SIM.max_steps] * 2
    # every environment waits at the end of the last cycle's episode (cycles - 1): none ran
    # ahead
    assert (np.asarray(run.carry.explore.episode) == TRAIN.cycles - 1).all()
    assert (np.asarray(run.carry.env_state.t) == SIM.max_steps).all()
    rewound = run.rewound_steps()
    assert rewound.sum() > 0  # the run rewinds
    assert run.results["final_hf_samples_per_seed"] == (stored + rewound).tolist()
    assert run.results["hf_samples"][-1] == pytest.approx(np.mean(stored + rewound))


def test_without_the_window_crashes_inside_a_rewound_window_start_searches(runs):
    once, every = runs["run_ahead=0"], runs["no window"]
    assert once.window_searches() == []  # the window holds
    inside = every.window_searches()
    assert inside, "no crash inside a rewound window: make the run longer"
    # the runs are the same up to the first record with such a search: the True run met
    # that crash too, and let it stand
    first = inside[0][0]
    assert len(once.records) >= first
    for a, b in zip(once.records[:first], every.records[:first]):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)
    found = lambda run: sum(run.results["final_puzzles_found_per_seed"])
    assert found(every) > found(once)
