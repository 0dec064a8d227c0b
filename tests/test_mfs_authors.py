"""What the authors' code does beyond Algorithm 1: the fading search gate, retry after a failed
search, frozen neighbours in the search, the presets; checked against exact counts of the
rollout, a replay of the plan in the NumPy simulator and the planted puzzle of test_mfs."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hydra import compose, initialize

from experiments.conf import MFS_PRESETS, register, to_dataclass
from mfsjax import mfs, sim
from mfsjax.mfs import MFSConfig, Solver, run_cycle
from mfsjax.puzzle import SearchConfig, solve
from mfsjax.tally import Tally
from mfsjax.train import RunSpec, TrainConfig, make_trainer, seed_keys, train
from tests.test_mfs import (
    HF,
    PLANT,
    SAC_CFG,
    SIM,
    T_PLANT,
    TRAIN,
    mfs_trainer,
    naive_hf_run,
    planted_cycle,
)

SIM2 = sim.SimConfig(n_vehicles=2, n_laser=8, substeps=2, max_steps=20,
                      arena_half_size=1.0)  # no walls, a small arena: crashes are frequent


def test_the_gate_fades_as_the_authors_schedule():
    p = lambda fraction: float(mfs.search_probability(11.513, fraction))
    assert p(0) == 1.0
    for fraction, expected in ((0.2, 0.1), (0.4, 0.01), (1.0, 1e-5)):
        assert p(fraction) == pytest.approx(expected, rel=1e-3)
    mean = np.mean([p(c / 1000) for c in range(1000)])
    assert mean == pytest.approx(0.087, abs=1e-3)


def test_the_gate_draws_are_seeded_and_pass_at_the_probability():
    key = jax.random.PRNGKey(5)
    probability = mfs.search_probability(11.513, 0.2)
    gate = mfs.search_gate(key, probability, 20_000)
    np.testing.assert_array_equal(gate, mfs.search_gate(key, probability, 20_000))
    draws = np.asarray(jax.random.uniform(key, (20_000,)))
    np.testing.assert_array_equal(gate, draws < np.exp(-11.513 * 0.2))
    passed = int(gate.sum())
    assert abs(passed - 2000) < 5 * np.sqrt(20_000 * 0.1 * 0.9)


def gate_cycles(cfg: MFSConfig, cycles: int, reached: float | None = None,
                run_cycles: int = 4):
    """The first `cycles` cycles of a run of run_cycles, uniform actions in 16 environments
    of 2 vehicles -> per cycle the tally's increments, the stored episode and
    MFSState.reached after it; reached, when given, is set before the first cycle."""
    train_cfg = TrainConfig(method="mfs", cycles=run_cycles, eval_every=2, steps_per_cycle=20,
                            num_envs=16, checkpoint_every=0)
    trainer = make_trainer(RunSpec(train_cfg, SIM2, SAC_CFG, cfg))
    carry = trainer.init(seed_keys(train_cfg))
    if reached is not None:
        carry = carry.replace(explore=carry.explore.replace(
            reached=jnp.full_like(carry.explore.reached, reached)))
    solver, tally, per_cycle = Solver(SIM2, cfg), Tally.zeros(1), []
    for cycle in range(cycles):
        before = tally
        carry, chunk, tally = run_cycle(trainer.exploration, solver, carry, cycle,
                                        jnp.asarray(True),
                                        None, tally)
        delta = {name: int(getattr(tally, name)[0] - getattr(before, name)[0])
                 for name in Tally._fields}
        per_cycle.append((delta, jax.tree.map(lambda x: np.asarray(x)[0], chunk),
                          float(carry.explore.reached[0])))
    return per_cycle


@pytest.fixture(scope="module")
def closed_gate():
    """The gate is open at cycle 0 and, with search_decay 50, closed from cycle 1
    (p < 4e-6); every vehicle counted as arrived before the first cycle, which the cycle fade
    ignores."""
    return gate_cycles(MFSConfig(search_decay=50.0, run_ahead=0, workers=0), 4, reached=1.0)


def test_a_closed_gate_stores_every_crash_and_counts_it_gated_out(closed_gate):
    first, _, _ = closed_gate[0]
    assert first["puzzles_gated_out"] == 0 and first["puzzles_found"] > 0  # p = 1
    gated = 0
    for delta, chunk, _ in closed_gate[1:]:
        crash_steps = int(chunk.crashed.any(axis=-1).sum())  # two vehicles: one puzzle each
        assert delta["puzzles_found"] == 0 and delta["rewinds"] == 0
        assert delta["puzzles_gated_out"] == crash_steps
        assert delta["hf_samples"] == SIM2.max_steps * 16  # nothing re-simulated
        crashed = chunk.crashed.any(axis=-1)
        assert (chunk.transitions.reward[crashed].min(axis=-1) <= SIM2.r_crash + 1).all()
        gated += crash_steps
    assert gated > 0


def test_reached_is_the_moving_share_of_vehicles_that_arrived(closed_gate):
    expected = 1.0  # as set before the first cycle
    for _, chunk, reached in closed_gate:
        expected = 0.9 * expected + 0.1 * chunk.arrived.any(axis=0).mean()
        assert reached == pytest.approx(expected, abs=1e-6)
    assert 0 < expected < 1


def test_the_reaches_gate_fades_with_arrivals_not_cycles():
    """Three cycles of a 1000-cycle run with every vehicle counted as arrived: the cycle
    fade's p would be >= 0.9 there (its gate ignores the arrivals: the closed gate's first
    cycle), the reaches fade's exp(-50 * reached) < 1e-19 gates out every crash."""
    cfg = MFSConfig(search_decay=50.0, search_fade="reaches", run_ahead=0, workers=0)
    cycles = gate_cycles(cfg, 3, reached=1.0, run_cycles=1000)
    found = sum(delta["puzzles_found"] for delta, _, _ in cycles)
    gated = sum(delta["puzzles_gated_out"] for delta, _, _ in cycles)
    crash_steps = sum(int(chunk.crashed.any(axis=-1).sum()) for _, chunk, _ in cycles)
    assert found == 0 and gated == crash_steps > 0


# the host's search for the failed-search tests: t_max 2, one child, no plan can reach the
# targets, so every search fails; their rollouts keep test_mfs's planted search (and so its
# plan buffer and compiled rollout)
FAILING = SearchConfig(t_max=2)


def test_retry_goes_one_step_back_and_its_mark_is_spent_once():
    cfg = MFSConfig(failed_search="retry", search=SearchConfig(), search_decay=0.0, workers=0)
    carry, chunk, tally = planted_cycle(cfg, search=FAILING)
    states, crash = naive_hf_run(PLANT, T_PLANT)
    assert crash == 8
    assert tally.puzzles_solved[0] == 0 and tally.rewinds[0] == 0
    assert tally.retries[0] == tally.puzzles_found[0] >= 1
    # each retry re-simulates one step; the deterministic policy crashes again and, the
    # vehicles being marked, that crash stands and is stored
    assert tally.hf_samples[0] == T_PLANT + tally.retries[0]
    assert chunk.crashed[crash, 0].all()
    np.testing.assert_allclose(chunk.sim.pose[crash, 0], states[crash].pose, atol=1e-5)
    assert (chunk.transitions.reward[crash, 0] <= HF.r_crash + 1).all()
    assert not np.asarray(carry.explore.marked).any()  # spent by that crash


def test_stand_keeps_the_failed_search_crash_without_a_step_back():
    cfg = MFSConfig(search=SearchConfig(), search_decay=0.0, workers=0)
    _, chunk, tally = planted_cycle(cfg, search=FAILING)
    assert tally.retries[0] == 0 and tally.hf_samples[0] == T_PLANT
    assert chunk.crashed[8, 0].all()


def replay(pose, target, actions, obstacle, cfg):
    """The plan of vehicle 0 in the NumPy simulator with a parked vehicle at `obstacle`:
    whether it crashes into it."""
    state = sim.np_make_state(np.array([pose, [*obstacle, 0.0]]),
                              np.array([target, [1.9, -1.9]]))
    for action in actions:
        state, events = sim.np_step(state, np.array([action[0], [0.0, 0.0]]), cfg)
        if events.crashed.any():
            return True
        if events.arrived[0]:
            return False
    return False


def test_frozen_neighbours_block_a_plan_through_them():
    lf = HF.replace(n_vehicles=1).lf()
    pose, target = np.array([-1.0, 0.0, 0.0]), np.array([1.0, 0.0])
    obstacle = np.array([0.0, 0.2])  # within 2 r of the straight path
    free = solve(pose[None], target[None], lf, 2, 400)
    blocked = solve(pose[None], target[None], lf, 2, 400, obstacles=obstacle[None])
    assert free.success and blocked.success
    two = HF.replace(n_vehicles=2).lf()
    assert replay(pose, target, free.actions, obstacle, two)  # straight through it
    assert not replay(pose, target, blocked.actions, obstacle, two)  # around it
    assert blocked.lf_steps > free.lf_steps


def test_the_solver_passes_the_other_vehicles_only_when_frozen():
    from mfsjax.puzzle import Puzzle
    pose, target = np.array([[-1.0, 0.0, 0.0]]), np.array([[1.0, 0.0]])
    puzzle = Puzzle(0, 0, 7, (0,), pose, target, np.array([[0.0, 0.2]]))
    search = SearchConfig(t_max=400)
    absent, frozen = (Solver(HF, MFSConfig(lf_neighbours=mode, workers=0, search=search))
                      .solve([puzzle])[0] for mode in ("absent", "frozen"))
    alone = solve(pose, target, HF.replace(n_vehicles=1).lf(), 2, 400)
    assert absent.lf_steps == alone.lf_steps and frozen.lf_steps > alone.lf_steps


# run_ahead as test_mfs's run (it is no authors' option): the carry has its shapes, so that
# its compiled SAC update serves this run
GATED = MFSConfig(search_decay=3.0, search_window="start", failed_search="retry",
                  lf_neighbours="frozen", open_loop_plans=True,
                  search=SearchConfig(n_actions=3, drop_undo=True),
                  workers=0, run_ahead=2)


@pytest.mark.slow
def test_a_gated_authors_run_resumes_exactly(tmp_path):
    """test_mfs's run (its SAC side from test_mfs's trainer) under the authors' options."""
    like = mfs_trainer()  # the SAC side is the same: reuse its compiled functions
    trainer = make_trainer(RunSpec(TRAIN, SIM, SAC_CFG, GATED))._replace(
        evaluate=like.evaluate, cycle_metrics=like.cycle_metrics, update_k=like.update_k)
    whole, carry = train(RunSpec(TRAIN, SIM, SAC_CFG, GATED), progress=False, trainer=trainer)
    assert whole["puzzles_gated_out"][-1] > 0 and whole["puzzles_found"][-1] > 0
    train(RunSpec(TRAIN, SIM, SAC_CFG, GATED), run_dir=tmp_path, stop_after=1, progress=False,
          trainer=trainer)
    resumed, carry_resumed = train(RunSpec(TRAIN, SIM, SAC_CFG, GATED), run_dir=tmp_path,
                                   resume=True, progress=False, trainer=trainer)
    for key in ("scores", "hf_samples", "lf_samples", "lf_samples_as_authors",
                "puzzles_found", "puzzles_gated_out", "retries"):
        assert resumed[key] == whole[key], key
    jax.tree.map(np.testing.assert_array_equal, carry_resumed, carry)
    assert whole["lf_samples_as_authors"][-1] <= whole["lf_samples"][-1]


def compose_mfs(overrides):
    register()
    with initialize(version_base=None, config_path=None):
        return to_dataclass(MFSConfig, compose(config_name="run", overrides=overrides).mfs)


def test_the_presets_compose_and_fields_override_them():
    assert compose_mfs(["mfs=paper"]) == MFSConfig(search_decay=0.0, search=SearchConfig())
    authors = compose_mfs(["mfs=authors"])
    assert authors == MFSConfig(**MFS_PRESETS["authors"])
    assert (authors.failed_search, authors.lf_neighbours, authors.search.n_actions) == (
        "retry", "frozen", 3)
    longer = compose_mfs(["mfs=authors", "mfs.search.t_max=400"])
    assert longer.search == dataclasses.replace(authors.search, t_max=400)
    assert compose_mfs(["mfs=authors", "mfs.search_decay=0"]) == authors.replace(
        search_decay=0.0)


@pytest.mark.parametrize("make, message", [
    (lambda: MFSConfig(search_decay=-1.0), "MFSConfig.search_decay=-1.0 is invalid"),
    (lambda: MFSConfig(failed_search="again"),
     "MFSConfig.failed_search='again' is invalid: allowed one of ('stand', 'retry')"),
    (lambda: MFSConfig(lf_neighbours="moving"), "MFSConfig.lf_neighbours='moving' is invalid"),
    (lambda: MFSConfig(search_window="end"), "MFSConfig.search_window='end' is invalid"),
    (lambda: MFSConfig(search_fade="crashes"), "MFSConfig.search_fade='crashes' is invalid"),
    (lambda: sim.SimConfig(observation="raw"), "SimConfig.observation='raw' is invalid"),
])
def test_bad_authors_settings_fail_naming_the_field(make, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        make()
