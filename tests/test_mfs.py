"""Methods mfs and expert: a planted puzzle detected, rewound, solved and replayed; HF and LF counts
against counts derived from the puzzles the host saw and a second, serial search; evaluation
without plans against a plain stepping loop; the expert's actions; determinism; no recompiles."""

import functools
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import serialization, struct
from hydra import compose, initialize

from experiments import train as experiments_train
from experiments.conf import register
from mfsjax import mfs, sim
from mfsjax.actors import load_expert
from mfsjax.env import EnvState, NavigationEnv
from mfsjax.mfs import MFSConfig, Solver, make_mfs, run_cycle
from mfsjax.puzzle import Puzzle, SearchConfig, extract_puzzles, solve
from mfsjax.rollout import TrainCarry, explore_policy, store_seed
from mfsjax.sac import SACConfig, buffer_init, make_sac
from mfsjax.tally import Tally
from mfsjax.train import EVAL_SEED, RunSpec, TrainConfig, make_trainer, train
from tests import golden

ROOT = Path(__file__).resolve().parents[1]
SIM = sim.SimConfig(n_vehicles=3, n_laser=8, substeps=2, max_steps=20)
SAC_CFG = SACConfig(hidden=(16,), batch_size=32, buffer_size=2000, warmup_steps=20)
TRAIN = TrainConfig(method="mfs", seeds=2, cycles=4, eval_every=2, steps_per_cycle=20,
                    updates_per_cycle=4, eval_episodes=2, num_envs=3, checkpoint_every=0)
# every crash searched (no gate), environments up to two episodes ahead: the planted test
# covers the default, no overlap
MFS_CFG = MFSConfig(overlap_search=True, search_decay=0.0, run_ahead=2,
                    search=SearchConfig())  # paper's

# the planted puzzle: two vehicles whose straight paths cross the origin at the same time
T_PLANT = 40
HF = sim.SimConfig(n_vehicles=2, max_steps=T_PLANT)  # 128 rays, 10 sub-steps
PLANT = sim.make_state(jnp.array([[-1.8, 0.0, 0.0], [0.0, -1.8, np.pi / 2]]),
                       jnp.array([[1.0, 0.0], [0.0, 1.0]]), HF)


def to_first_target(params, obs, env_state, key):
    """The naive policy towards the planted targets; a vehicle stops once it has a new one."""
    first = jnp.all(jnp.abs(env_state.sim.target - PLANT.target) < 1e-6, axis=-1)
    return jnp.where(first[..., None], sim.naive_policy(env_state.sim, HF), 0.0)


def naive_hf_run(state, steps):
    """The bare HF simulator under the naive policy: states, and the first crash step."""
    states = [state]
    for t in range(steps):
        state, info = sim.step(state, sim.naive_policy(state, HF), HF)
        if bool(info.crashed.any()):
            return states, t
        states.append(state)
    return states, None


@struct.dataclass
class NoAgent:
    actor_params: jax.Array  # () unused: the planted rollout's policy has no parameters


@functools.cache
def planted_rollout(cfg: MFSConfig):
    """The MFS rollout of one environment of the planted scene under cfg, with one seed's
    storing as a cycle ends; cached, so that the planted cycles of a cfg share its programs."""
    return make_mfs(NavigationEnv(HF), to_first_target, cfg, num_envs=1, store=store_seed)


def planted_cycle(cfg: MFSConfig, store: bool = False, search: SearchConfig | None = None):
    """One cycle of one environment from the planted scene under cfg, with the naive policy
    towards the planted targets (with store, stored as the cycle ends; search: the host's
    search instead of cfg.search, whose horizon sizes the rollout's plans). -> carry, the
    cycle's trajectory (seed axis dropped), tally."""
    env, rollout = NavigationEnv(HF), planted_rollout(cfg)
    batch = lambda x: jnp.asarray(x)[None, None]
    carry = TrainCarry(  # one seed, one environment; t int32 as the rollout returns it
        agent=NoAgent(jnp.zeros(1)),
        buffer=jax.tree.map(lambda x: x[None], buffer_init(100, env.obs_dim, 2)),
        env_state=EnvState(sim=jax.tree.map(batch, PLANT), t=jnp.zeros((1, 1), jnp.int32)),
        obs=batch(sim.observe(PLANT, HF)), key=jax.random.PRNGKey(0)[None],
        env_steps=jnp.zeros(1, jnp.int32))
    carry = carry.replace(explore=rollout.init(carry))
    solver = Solver(HF, cfg if search is None else cfg.replace(search=search))
    carry, chunk, tally = run_cycle(rollout, solver, carry, 0, jnp.asarray(False), None,
                                    Tally.zeros(1), store=store)
    return carry, jax.tree.map(lambda x: np.asarray(x)[0], chunk), tally


PLANTED_CFG = MFSConfig(keep_crash_transitions=True, overlap_search=False,
                        search=SearchConfig(), search_decay=0.0)


@pytest.fixture(scope="module")
def planted():
    """One cycle of the planted scene, crash transitions kept, each chunk's puzzles decided
    before the next chunk (the other tests overlap the two)."""
    carry, chunk, tally = planted_cycle(PLANTED_CFG)
    return carry, carry.explore, chunk, tally


def test_a_cycle_stored_as_it_ends_stores_what_its_trajectory_would(planted):
    """finish_stored leaves the buffer as storing finish's Trajectory does (after the kept
    crash transitions) and returns that Trajectory less obs, next_obs and sim."""
    carry, _, chunk, _ = planted
    seed = lambda tree: jax.tree.map(lambda x: x[0], tree)
    expected = store_seed(seed(carry), jax.tree.map(jnp.asarray, chunk)).buffer
    stored, slim, _ = planted_cycle(PLANTED_CFG, store=True)
    jax.tree.map(np.testing.assert_array_equal, seed(stored.buffer), expected)
    assert int(expected.size) > int(seed(carry.buffer).size) > 0
    assert slim.transitions.obs is None and slim.transitions.next_obs is None
    assert slim.sim is None
    np.testing.assert_array_equal(slim.transitions.reward, chunk.transitions.reward)


def test_a_planted_puzzle_is_detected_rewound_solved_and_both_vehicles_arrive(planted):
    carry, state, chunk, tally = planted
    states, crash = naive_hf_run(PLANT, T_PLANT)
    t_start = crash - 7
    assert crash == 8 and t_start == 1  # the puzzle starts after the episode's first step
    assert (tally.puzzles_found[0], tally.puzzles_solved[0], tally.rewinds[0]) == (1, 1, 1)
    # the episode stored: the naive steps before t_start, then the plan, no crash, both arrive
    np.testing.assert_allclose(chunk.sim.pose[:t_start + 1, 0], np.stack(
        [s.pose for s in states[:t_start + 1]]), atol=1e-5)
    assert not chunk.crashed.any()
    arrived = chunk.arrived[:, 0]  # (T, n)
    assert arrived.any(axis=0).all()
    plan = solve(states[t_start].pose, states[t_start].target, HF.lf(), 2, 100)
    assert plan.success
    np.testing.assert_allclose(chunk.transitions.action[t_start:t_start + 2, 0],
                               plan.actions[:2], atol=1e-6)
    assert int(tally.plan_transitions[0]) == int(np.asarray(state.episodes.from_plan).sum())


def test_hf_and_lf_counts_of_the_planted_puzzle_are_exact(planted):
    carry, _, _, tally = planted
    states, crash = naive_hf_run(PLANT, T_PLANT)
    t_start = crash - 7
    dropped = crash - t_start + 1  # steps t_start..crash, simulated then rewound
    assert int(tally.hf_samples[0]) == T_PLANT + dropped
    plan = solve(states[t_start].pose, states[t_start].target, HF.lf(), 2, 100)
    assert int(tally.lf_samples[0]) == plan.lf_steps
    # keep_crash_transitions: the dropped steps went to the replay buffer, the crash last
    buffer = jax.tree.map(lambda x: np.asarray(x)[0], carry.buffer)
    assert int(buffer.size) == dropped * HF.n_vehicles
    observed = np.stack([sim.observe(s, HF) for s in states[t_start:crash + 1]])
    np.testing.assert_allclose(buffer.data.obs[:buffer.size].reshape(observed.shape), observed,
                               atol=1e-5)
    rewards = buffer.data.reward[:buffer.size].reshape(dropped, HF.n_vehicles)
    assert (rewards[-1] < HF.r_crash + 1).all() and (rewards[:-1] > -1).all()


@functools.cache
def mfs_trainer():
    """The trainer of this module's run; cached, so that test_mfs_authors' and
    test_mfs_options' runs of these shapes share its compiled evaluation."""
    return make_trainer(RunSpec(TRAIN, SIM, SAC_CFG, MFS_CFG))


@pytest.fixture(scope="module")
def trainer():
    return mfs_trainer()


class Reference(NamedTuple):
    results: dict
    carry: object
    decisions: list  # per decide call: (decided (S, K), PuzzleFlags, Decisions)
    run_dir: Path
    chunks: list  # per chunk: (Report, can_step (S,)) as it ended


@pytest.fixture(scope="module")
def reference(trainer, tmp_path_factory):
    """The mfs run, with every host decision and every chunk's end recorded."""
    decisions, chunks = [], []

    def recording(rollout, solver, index, puzzle, horizon):
        answer, counts, last = decide(rollout, solver, index, puzzle, horizon)
        decisions.append((index < TRAIN.num_envs, puzzle, answer))
        return answer, counts, last

    def chunk_recording(carry, cycle, uniform, expert_params):
        carry, report = trainer.exploration.chunk(carry, cycle, uniform, expert_params)
        loop = (report.steps, carry.env_state, carry.obs, carry.key, carry.explore)
        can_step = jax.vmap(trainer.exploration.seed.can_step, in_axes=(0, None, None))(
            loop, cycle, cycle + MFS_CFG.run_ahead)
        chunks.append(jax.device_get((report, can_step)))
        return carry, report

    decide = mfs.decide
    run_dir = tmp_path_factory.mktemp("mfs")
    recorded = trainer._replace(exploration=trainer.exploration._replace(chunk=chunk_recording))
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(mfs.host, "decide", recording)  # where run_cycle looks it up
        results, carry = train(RunSpec(TRAIN, SIM, SAC_CFG, MFS_CFG), run_dir=run_dir,
                               progress=False, trainer=recorded)
    return Reference(results, carry, decisions, run_dir, chunks)


def test_counts_match_the_puzzles_the_host_saw_and_a_second_search(reference):
    results, carry, decisions, _, _ = reference
    stored = TRAIN.cycles * TRAIN.num_envs * SIM.max_steps
    hf, lf, found, solved = (np.zeros(TRAIN.seeds, int) for _ in range(4))
    search = MFS_CFG.search
    for paused, puzzle, answer in decisions:
        rewound = np.asarray(answer.rewind)
        hf += ((puzzle.t - puzzle.t_start + 1) * rewound).sum(axis=1)
        for s in range(TRAIN.seeds):
            flags = jax.tree.map(lambda x: x[s], puzzle)._replace(found=paused[s])
            for p in extract_puzzles(flags):
                plan = solve(p.pose, p.target, SIM.lf().replace(n_vehicles=len(p.dep)),
                             search.t_multi, search.t_max)
                found[s], solved[s], lf[s] = found[s] + 1, solved[s] + plan.success, \
                    lf[s] + plan.lf_steps
    assert found.sum() > 0 and solved.sum() > 0  # the run has puzzles to count
    # environments that ran ahead into later episodes (at most run_ahead): their steps so far
    episode, t = np.asarray(carry.explore.episode), np.asarray(carry.env_state.t)
    assert (episode <= TRAIN.cycles - 1 + MFS_CFG.run_ahead).all()
    ahead = np.where(episode >= TRAIN.cycles, (episode - TRAIN.cycles) * SIM.max_steps + t,
                     0).sum(axis=1)
    assert ahead.sum() > 0  # some environment ran ahead
    hf += ahead
    assert np.asarray(carry.env_steps).tolist() == [TRAIN.cycles * SIM.max_steps] * TRAIN.seeds
    assert results["final_hf_samples_per_seed"] == (stored + hf).tolist()
    assert results["hf_samples"][-1] == pytest.approx(np.mean(stored + hf))
    assert results["final_lf_samples_per_seed"] == lf.tolist()
    assert results["final_puzzles_found_per_seed"] == found.tolist()
    assert results["final_puzzles_solved_per_seed"] == solved.tolist()
    assert results["retries"][-1] == 0  # a failed search stands: nothing retried
    # a rewind drops what it re-simulates: every cycle stores exactly its episodes
    assert np.asarray(carry.buffer.size).tolist() == [stored * SIM.n_vehicles] * TRAIN.seeds
    costs = results["costs"]
    expected = (stored + hf) * costs["c_hf_us"] + lf * costs["c_lf_us"]
    assert results["data_cost_us"][-1] == pytest.approx(expected.mean())
    assert results["lf_cost_share_ratio36"][-1] == pytest.approx(
        np.mean(lf / (36.0 * (stored + hf))))


def test_a_chunk_ends_where_a_search_waits_or_where_its_seeds_cannot_go_on(reference):
    """A chunk runs on past every multiple of chunk_length steps at which nothing is paused:
    it ends at one with a paused environment, or where no seed can step (its cycle complete,
    or every environment paused or done)."""
    length = MFS_CFG.chunk_length(TRAIN.num_envs, SIM.max_steps)
    ends = {"paused": 0, "stuck": 0}
    for report, can_step in reference.chunks:
        if can_step.any():  # a seed could have gone on: a search waits at a chunk point
            assert report.paused.any() and report.steps.max() % length == 0, report
            ends["paused"] += 1
        else:
            ends["stuck"] += 1
    # both ends occur, and some chunk ran past a point (a stretch with nothing paused)
    assert ends["paused"] > 0 and ends["stuck"] > 0, ends
    assert max(int(report.steps.max()) for report, _ in reference.chunks) > length


def test_evaluation_never_uses_plans(reference, trainer):
    """The evaluation scores equal a plain loop of env.step under the mean action alone,
    although plans ran during training."""
    results, carry, _, _, _ = reference
    assert sum(results["plan_transitions"]) > 0
    env, sac = trainer.env, trainer.sac
    episodes = jax.random.split(jax.random.PRNGKey(EVAL_SEED), TRAIN.eval_episodes + 1)
    step_keys = jax.random.split(episodes[0], SIM.max_steps)  # the evaluation's respawn keys
    respawn = lambda t, j: jax.random.split(jax.random.split(step_keys[t], 3)[1],
                                            TRAIN.eval_episodes)[j]
    step = jax.jit(lambda actor, key, state, obs: env.step(key, state,
                                                           sac.act_mean(actor, obs))[:3])
    for s in range(TRAIN.seeds):
        # on the host: an actor on the trainer's mesh would put the first step's outputs there,
        # and the second step would compile again for them
        actor = jax.tree.map(lambda x: np.asarray(x)[s], carry.agent.actor_params)
        scores = []
        for j, key in enumerate(episodes[1:]):
            obs, state = env.reset(key)
            total = 0.0
            for t in range(SIM.max_steps):
                obs, state, reward = step(actor, respawn(t, j), state, obs)
                total += float(reward.sum())
            scores.append(total)
        assert results["scores"][-1][s] == pytest.approx(np.mean(scores), abs=1e-3)


def test_the_mfs_run_is_deterministic_for_a_seed(reference, trainer):
    results, carry, _, _, _ = reference
    again, carry_again = train(RunSpec(TRAIN, SIM, SAC_CFG, MFS_CFG), progress=False,
                               trainer=trainer)
    for key in ("scores", "hf_samples", "lf_samples", "puzzles_found", "puzzles_solved"):
        assert again[key] == results[key], key
    jax.tree.map(np.testing.assert_array_equal, carry_again, carry)
    other, _ = train(RunSpec(TRAIN.replace(seed=3), SIM, SAC_CFG, MFS_CFG), progress=False,
                     trainer=trainer)
    assert other["scores"] != results["scores"]


def test_an_interrupted_mfs_run_resumes_exactly(reference, trainer, tmp_path):
    results, carry, _, _, _ = reference
    train(RunSpec(TRAIN, SIM, SAC_CFG, MFS_CFG), run_dir=tmp_path, stop_after=1, progress=False,
          trainer=trainer)
    resumed, carry_resumed = train(RunSpec(TRAIN, SIM, SAC_CFG, MFS_CFG), run_dir=tmp_path,
                                   resume=True, progress=False, trainer=trainer)
    for key in ("scores", "hf_samples", "lf_samples", "puzzles_found", "final_hf_samples_per_seed"):
        assert resumed[key] == results[key], key
    jax.tree.map(np.testing.assert_array_equal, carry_resumed, carry)


def test_no_recompiles_across_chunks_cycles_and_runs(reference, trainer):
    _, _, decisions, _, _ = reference
    assert len(decisions) >= 2  # several chunks with puzzles, each followed by a resolve
    traces = trainer.exploration.traces  # after three runs of several cycles of several chunks each
    assert {"chunk", "finish"} <= set(traces) and any(k.startswith("resolve/") for k in traces)
    # each function once per transfer size (init: once per trainer.init call)
    assert {v for k, v in traces.items() if k != "init"} == {1}, traces


def test_expert_loads_the_saved_policy_and_its_dep_vehicles_follow_it(reference, trainer):
    results, carry, _, run_dir, _ = reference
    path = Path(results["actor"]["path"])
    assert path == run_dir / "actor.msgpack" and path.is_file()
    assert sorted(p.name for p in run_dir.glob("actor_seed*.msgpack")) == [
        "actor_seed0.msgpack", "actor_seed1.msgpack"]
    cfg = MFS_CFG.replace(expert_path=str(path))
    expert_params = load_expert(str(path), trainer.sac.networks.actor_init(
        jax.random.PRNGKey(1)))
    best = results["actor"]["seed"] - TRAIN.seed
    jax.tree.map(lambda a, b: np.testing.assert_array_equal(a, np.asarray(b)[best]),
                 expert_params, carry.agent.actor_params)
    rollout = make_mfs(trainer.env, explore_policy(trainer.sac), cfg, TRAIN.num_envs,
                       trainer.sac, expert=True)
    spec = RunSpec(TRAIN.replace(method="expert"), SIM, SAC_CFG, cfg)
    expert_trainer = trainer._replace(exploration=rollout, spec=spec)
    out, expert_carry = train(spec, progress=False, trainer=expert_trainer)
    assert sum(out["final_puzzles_found_per_seed"]) > 0
    assert out["lf_samples"][-1] == 0 and sum(out["final_puzzles_solved_per_seed"]) == 0
    # more cycles by hand: every planned action is the expert's mean action
    expert_carry = expert_carry.replace(explore=rollout.init(expert_carry))
    tally = Tally.zeros(TRAIN.seeds)
    for cycle in range(4):
        expert_carry, chunk, tally = run_cycle(rollout, None, expert_carry, cycle,
                                               jnp.asarray(False), expert_params, tally)
        row = cycle % (cfg.run_ahead + 1)
        planned = np.asarray(expert_carry.explore.episodes.from_plan[:, row])  # (S, T, E, n)
        obs = np.asarray(chunk.transitions.obs)[planned]
        np.testing.assert_allclose(np.asarray(chunk.transitions.action)[planned],
                                   trainer.sac.act_mean(expert_params, obs), atol=1e-5)
    assert tally.plan_transitions.sum() > 0 and tally.rewinds.sum() > 0


def test_expert_without_a_compatible_saved_policy_fails_naming_the_field(tmp_path):
    with pytest.raises(ValueError, match=r"MFSConfig.expert_path='' is invalid"):
        train(RunSpec(TRAIN.replace(method="expert"), SIM, SAC_CFG, MFS_CFG))
    other = make_sac(SACConfig(hidden=(4,)), 2 + SIM.obs_laser_dim)  # SAC_CFG: (16,)
    path = tmp_path / "small.msgpack"
    path.write_bytes(serialization.to_bytes(other.networks.actor_init(jax.random.PRNGKey(0))))
    template = make_sac(SAC_CFG, 2 + SIM.obs_laser_dim).networks.actor_init(
        jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match=r"expert_path=.*another network.*\(4, 2\)"):
        load_expert(str(path), template)


@pytest.mark.parametrize("make, message", [
    (lambda: MFSConfig(search={"t_max": 0}),
     "MFSConfig.search.t_max=0 is invalid: allowed an int >= 1"),
    (lambda: MFSConfig(search={"n_actions": 4}), "MFSConfig.search.n_actions=4 is invalid"),
    (lambda: MFSConfig(search={"horizon": None}), "MFSConfig.search.horizon=None is invalid"),
    (lambda: MFSConfig(chunk_steps=-1), "MFSConfig.chunk_steps=-1 is invalid"),
    (lambda: make_trainer(RunSpec(TRAIN.replace(steps_per_cycle=10, cycles=4), SIM, SAC_CFG)),
     "TrainConfig.steps_per_cycle=10 is invalid for method='mfs': allowed sim.max_steps"),
])
def test_bad_settings_fail_naming_field_value_and_allowed(make, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        make()


def test_a_process_pool_solves_as_this_process_does():
    cfg = sim.SimConfig(n_vehicles=3)
    keys = jax.random.split(jax.random.PRNGKey(3), 6)
    puzzles = [Puzzle(0, 0, 7, (0, 1, 2), np.asarray(s.pose), np.asarray(s.target),
                      np.zeros((0, 2)))
               for s in (sim.crossing_scene(k, cfg) for k in keys)]
    serial = Solver(cfg, MFSConfig(workers=0)).solve(puzzles)
    pool = Solver(cfg, MFSConfig(workers=2, parallel_min=1))
    try:
        pooled = pool.solve(puzzles)
    finally:
        pool.close()
    for a, b in zip(serial, pooled):
        assert (a.success, a.lf_steps, a.nodes) == (b.success, b.lf_steps, b.nodes)
        np.testing.assert_array_equal(a.actions, b.actions)


def test_the_runners_config_refuses_expert_without_a_saved_policy(tmp_path):
    """In this process, as the runner composes it (the runner itself: the slow test below)."""
    register()
    with initialize(version_base=None, config_path=None):
        cfg = compose(config_name="run", overrides=["experiment=train", "method=expert"])
    with pytest.raises(ValueError, match=r"MFSConfig.expert_path='' is invalid"):
        experiments_train.run(cfg, tmp_path)


@pytest.mark.slow
def test_runner_refuses_expert_without_a_saved_policy(tmp_path):
    out = subprocess.run([sys.executable, "-m", "experiments.run", "experiment=train",
                          "method=expert", f"hydra.run.dir={tmp_path}"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode != 0
    assert "MFSConfig.expert_path='' is invalid" in out.stderr, out.stderr[-2000:]


def test_compile_transfers_changes_nothing_and_leaves_nothing_to_compile(trainer):
    carry = trainer.init(jnp.stack([jax.random.PRNGKey(7 + s) for s in range(TRAIN.seeds)]))
    before = jax.device_get(carry)
    carry = mfs.compile_transfers(trainer.exploration, carry)
    jax.tree.map(np.testing.assert_array_equal, jax.device_get(carry), before)
    traces = trainer.exploration.traces
    for rows in (1, 2, 3):  # rows_bucket of 1..3 environments: 1, 2 and (capped at E) 3
        assert traces[f"resolve/{rows}"] == traces[f"paused_puzzles/{rows}"] == 1, traces


def test_golden_run(reference):
    golden.check("mfs", reference.results)
