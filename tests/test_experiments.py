"""The fidelity_cost and data_cost experiments end to end at a tiny size through the runner,
and the bootstrap of the HF saving on curves whose answer is known (the runs are slow).

The two runs are subprocesses of the runner sharing a fresh persistent JAX compilation cache:
their trainers compile the same functions (data_cost's sac is fidelity_cost's 8-ray level),
and compiling is most of their time.
"""

import contextlib
import io
import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hydra import compose, initialize

from experiments import data_cost, run as runner
from experiments.conf import register
from mfsjax import savings

ROOT = Path(__file__).resolve().parents[1]
TINY = ["sim.n_vehicles=2", "sim.n_laser=8", "sim.max_steps=10", "agent.hidden=[16]",
        "agent.layer_norm=false", "agent.batch_size=16", "agent.buffer_size=400",
        "agent.warmup_steps=10", "train.eval_every=2", "train.steps_per_cycle=10",
        "train.updates_per_cycle=2", "train.eval_episodes=2", "train.checkpoint_every=0",
        "mfs.workers=0"]  # small networks compile faster


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """{experiment: (results, run directory, printed output)} of the two tiny runs."""
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "JAX_COMPILATION_CACHE_DIR": str(tmp_path_factory.mktemp("jax_cache")),
           "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0"}

    def run(experiment, *overrides):
        run_dir = tmp_path_factory.mktemp(experiment)
        done = subprocess.run(
            [sys.executable, "-m", "experiments.run", f"experiment={experiment}", *TINY,
             *overrides, f"hydra.run.dir={run_dir}"], cwd=ROOT, env=env, capture_output=True,
            text=True, timeout=600)
        assert done.returncode == 0, done.stderr[-4000:]
        return json.loads((run_dir / "results.json").read_text()), run_dir, done.stdout

    return {
        "fidelity_cost": run("fidelity_cost", "experiment.seeds=2", "experiment.cycles=2",
                             "experiment.levels=[0,8]", "experiment.eval_n_laser=8",
                             "experiment.episodes=2", "experiment.numpy_episodes=1",
                             "experiment.repeats=1"),
        "data_cost": run("data_cost", "experiment.seeds=2", "experiment.cycles=4",
                         "experiment.resamples=50"),
    }


@pytest.mark.slow  # the runs fixture: two runner subprocesses
def test_fidelity_cost_small_run(runs):
    results, run_dir, printed = runs["fidelity_cost"]
    cost = {(c["n_laser"], c["substeps"]): c for c in results["cost"]}
    assert set(cost) == {(0, 10), (8, 10), (0, 1)}  # the levels, and LF
    assert cost[(0, 10)]["jax_over_no_rays"] == 1.0
    assert cost[(8, 10)]["paper_over_no_rays"] == pytest.approx(36 / 7)
    assert all(c["jax_us_per_transition"] > 0 and c["numpy_us_per_transition"] > 0
               for c in cost.values())
    levels = {lv["n_laser"]: lv for lv in results["levels"]}
    assert set(levels) == {0, 8}
    assert levels[8]["gap_to_hf_trained"] == 0.0
    assert levels[0]["gap_to_hf_trained"] == pytest.approx(
        levels[0]["score_at_hf"] - levels[8]["score_at_hf"])
    # trained and evaluated at 8 rays: the evaluation at HF is the run's own final evaluation
    assert levels[8]["score_at_hf"] == pytest.approx(levels[8]["score_own_level"], abs=1e-4)
    assert len(levels[0]["score_at_hf_by_seed"]) == 2
    assert all((run_dir / name).stat().st_size > 0 for name in (
        "fidelity_cost.png", "fidelity_cost_curves.png"))
    assert "score at 8" in printed and "paper / 0 rays" in printed


@pytest.mark.slow  # the runs fixture: two runner subprocesses
def test_data_cost_small_run(runs):
    results, run_dir, printed = runs["data_cost"]
    methods = results["methods"]
    assert list(methods) == ["sac", "mfs", "expert"]
    for m in methods.values():
        assert np.asarray(m["scores"]).shape == (2, 2)  # epochs x seeds
        assert m["hf_samples"] >= m["hf_samples_stored"] == 4 * 10
    assert methods["sac"]["hf_samples"] == 40 and methods["sac"]["lf_samples"] == 0
    assert methods["expert"]["lf_samples"] == 0  # the expert replaces the search
    assert methods["mfs"]["puzzles_found"] >= methods["mfs"]["puzzles_solved"]
    # the expert is the mfs seed with the best final score
    mfs_final = methods["mfs"]["final_score_by_seed"]
    assert methods["mfs"]["actor"]["seed"] == int(np.argmax(mfs_final))
    assert set(results["savings"]) == {"mfs", "expert"}
    for kind in ("score", "score_unshaped", "score, stored samples"):
        assert [r["fraction"] for r in results["savings"]["mfs"][kind]] == [1.0, 0.9]
    assert results["paper"]["sac_final_score"] == 224.3
    assert all((run_dir / name).stat().st_size > 0 for name in (
        "data_cost.png", "data_cost_hf.png"))
    assert (run_dir / "mfs" / "actor.msgpack").is_file()
    assert "saving [95% CI]" in printed


@pytest.mark.slow  # the runs fixture: two runner subprocesses
def test_data_cost_resummarised_from_its_results_json(runs, capsys):
    """Savings recomputed from results.json alone: the run's own at its fractions, new rows
    at others (the command line prints them)."""
    results, run_dir, _ = runs["data_cost"]
    saved = json.loads((run_dir / "results.json").read_text())
    again = savings.resummarise(saved, [1.0, 0.9], resamples=50)
    assert again["savings"] == results["savings"]
    data_cost.main([str(run_dir / "results.json"), "--fractions", "0.5", "--resamples", "50"])
    rows = [line for line in capsys.readouterr().out.splitlines() if " 50% " in line]
    assert len(rows) == 6  # mfs and expert x 3 kinds at the one fraction asked for
    with pytest.raises(SystemExit):
        data_cost.main([str(run_dir / "results.json"), "--fractions", "1.5"])
    assert "--fractions [1.5] is invalid: allowed numbers in (0, 1]" in capsys.readouterr().err


@pytest.mark.slow  # the runs fixture: two runner subprocesses
def test_data_cost_combines_a_variant_with_the_sac_of_another_run(runs, tmp_path, capsys):
    """A run split in two (sac alone, mfs and expert alone) and combined again has the
    savings of the whole run; runs of other protocols are refused."""
    results, run_dir, _ = runs["data_cost"]
    saved = json.loads((run_dir / "results.json").read_text())
    part = lambda names: {**saved, "methods": {m: saved["methods"][m] for m in names},
                          "savings": {}}
    (tmp_path / "sac.json").write_text(json.dumps(part(["sac"])))
    (tmp_path / "mfs.json").write_text(json.dumps(part(["mfs", "expert"])))
    out = tmp_path / "combined.json"
    data_cost.main([str(tmp_path / "mfs.json"), "--with", str(tmp_path / "sac.json"),
                    "--fractions", "1.0", "0.9", "--resamples", "50", "--out", str(out)])
    combined = json.loads(out.read_text())
    assert list(combined["methods"]) == ["sac", "mfs", "expert"]
    assert combined["savings"] == results["savings"]
    other = {**part(["sac"]), "protocol": {**saved["protocol"], "cycles": 8}}
    (tmp_path / "other.json").write_text(json.dumps(other))
    with pytest.raises(SystemExit):
        data_cost.main([str(tmp_path / "mfs.json"), "--with", str(tmp_path / "other.json")])
    assert "differs" in capsys.readouterr().err


def test_console_is_quiet_and_run_log_keeps_everything(tmp_path, monkeypatch):
    """Handlers as Hydra sets them up (console and run.log at INFO): after quiet_console the
    console shows warnings only, run.log also the INFO logging and what the experiment prints."""
    root = logging.getLogger()
    console_text, printed = io.StringIO(), io.StringIO()
    console, file = logging.StreamHandler(console_text), logging.FileHandler(tmp_path / "run.log")
    monkeypatch.setattr(root, "handlers", [console, file])
    level = root.level
    root.setLevel(logging.INFO)
    try:
        runner.quiet_console()
        logging.getLogger("absl").info("orbax saves a checkpoint")
        logging.getLogger("jax._src.xla_bridge").info("no TPU backend")
        logging.getLogger("absl").warning("a real problem")
        with contextlib.redirect_stdout(runner._LogLines(printed)):
            print("| method | score |")
            print("results in", tmp_path)
    finally:
        logging.captureWarnings(False)
        root.setLevel(level)
        file.close()
    assert console_text.getvalue().splitlines() == ["a real problem"]
    assert printed.getvalue() == f"| method | score |\nresults in {tmp_path}\n"
    log = (tmp_path / "run.log").read_text().splitlines()
    assert log == ["orbax saves a checkpoint", "no TPU backend", "a real problem",
                   "| method | score |", f"results in {tmp_path}"]


def compose_run(experiment, overrides):
    register()
    with initialize(version_base=None, config_path=None):
        return compose(config_name="run", overrides=[f"experiment={experiment}", *overrides])


def test_data_cost_rejects_bad_settings(tmp_path):
    with pytest.raises(ValueError, match="experiment.methods"):
        data_cost.run(compose_run("data_cost", ["experiment.methods=[sac,expert]"]), tmp_path)
    with pytest.raises(ValueError, match="experiment.fractions"):
        data_cost.run(compose_run("data_cost", ["experiment.fractions=[1.5]"]), tmp_path)


EPOCHS = 10
HF = np.arange(1, EPOCHS + 1)[:, None] * 1000.0  # HF samples by the end of each epoch


def seeds(curve, n=4):
    return np.repeat(np.asarray(curve, float)[:, None], n, axis=1)


def test_bootstrap_of_identical_seeds_is_the_known_saving():
    """SAC ramps to 100 at epoch 10; the method reaches 100 at epoch 8 and 90 at epoch 7 (SAC
    reaches 90 at epoch 10, its first >= 90): savings 20% and 30%, with no spread."""
    sac = np.linspace(0, 100, EPOCHS)  # 0, 11.1, ..., 88.9, 100
    method = [0, 10, 20, 30, 40, 50, 95, 100, 100, 100]
    full, ninety = (savings.bootstrap_saving(seeds(sac), seeds(HF[:, 0]), seeds(method),
                                             seeds(HF[:, 0]), f, resamples=200)
                    for f in (1.0, 0.9))
    assert (full["hf_sac"], full["hf_method"]) == (10_000, 8_000)
    assert full["saving"] == full["low"] == full["high"] == pytest.approx(0.2)
    assert (ninety["threshold"], ninety["hf_method"]) == (pytest.approx(90), 7_000)
    assert ninety["saving"] == pytest.approx(0.3) and ninety["reached_fraction"] == 1.0


def test_bootstrap_interval_covers_the_seed_spread():
    """Method seeds of two kinds, fast (0, 25, 50, 75, 100, ...) and flat (0): the mean of two
    of each reaches 50 at epoch 5, SAC at epoch 6, saving 1/6 at f = 0.5. A resample with k
    fast seeds of 4 (binomial) reaches it at epoch 5, 4, 3 for k = 2, 3, 4 (saving 1/6, 1/3,
    1/2) and never for k < 2 (probability 5/16)."""
    sac = seeds(np.linspace(0, 100, EPOCHS))
    fast = np.minimum(np.arange(EPOCHS) * 25.0, 100)
    method = np.stack([fast, fast, np.zeros(EPOCHS), np.zeros(EPOCHS)], axis=1)
    r = savings.bootstrap_saving(sac, seeds(HF[:, 0]), method, seeds(HF[:, 0]), 0.5,
                                 resamples=2000, seed=1)
    assert (r["hf_sac"], r["hf_method"]) == (6_000, 5_000)  # 55.6 >= 50 at epoch 6
    assert r["saving"] == pytest.approx(1 - 5 / 6)
    assert r["reached_fraction"] == pytest.approx(11 / 16, abs=0.03)
    assert r["low"] is None  # 5/16 of the resamples never reach it: the 2.5% bound is -inf
    assert r["high"] == pytest.approx(1 / 2)  # P(k = 4) = 1/16 > 2.5%


def test_saving_is_undefined_where_sac_never_reaches_its_threshold():
    """SAC climbs to a negative final score, -10: 90% of it, -9, is above the whole curve."""
    sac = seeds(np.linspace(-100, -10, EPOCHS))
    assert np.isnan(savings.saving(sac, seeds(HF[:, 0]), sac, seeds(HF[:, 0]), 0.9))


@pytest.mark.slow  # the runs fixture: two runner subprocesses
def test_ablation_table_has_each_runs_own_savings(runs, capsys, tmp_path):
    from experiments import ablation
    results, run_dir, _ = runs["data_cost"]
    ablation.main([str(run_dir / "results.json"), "--fractions", "1.0", "0.9",
                   "--resamples", "50", "--plot", str(tmp_path / "curves.png")])
    assert (tmp_path / "curves.png").stat().st_size > 0
    lines = capsys.readouterr().out.splitlines()
    rows = {line.split("|")[2].strip(): line for line in lines[2:]}
    assert set(rows) == {"sac", "mfs", "expert"}
    first = results["savings"]["mfs"]["score"][0]
    shown = "-" if first["saving"] is None else f"{first['saving']:.1%}"
    assert f" {shown} [" in rows["mfs"].split("|")[4]
