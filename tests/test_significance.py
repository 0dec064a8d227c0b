"""The permutation test of an HF saving and the SAC-against-itself placebo (`mfsjax.savings`),
and the significance command that pools and prints them."""

import json

import numpy as np
import pytest

from experiments import significance
from mfsjax.savings import permutation_test, placebo

EPOCHS = 10
HF = np.arange(1, EPOCHS + 1, dtype=float) * 1000  # HF samples by the end of each epoch


def group(curves):
    """(epochs, seeds) scores and the matching HF samples."""
    scores = np.stack([np.asarray(c, float) for c in curves], axis=1)
    return scores, np.repeat(HF[:, None], scores.shape[1], axis=1)


def ramps(reach_epoch, n, rng):
    """n noisy ramps that reach 100 at `reach_epoch` (1-based), then stay on a plateau."""
    base = np.minimum(np.arange(1, EPOCHS + 1) / reach_epoch, 1.0) * 100
    return [base + rng.normal(0, 1, EPOCHS) for _ in range(n)]


def test_identical_seeds_save_nothing_and_p_is_one():
    """Every seed the same: every shuffle saves exactly 0, as observed, so p = 1."""
    scores, hf = group([np.linspace(0, 100, EPOCHS)] * 6)
    t = permutation_test(scores[:, :3], hf[:, :3], scores[:, 3:], hf[:, 3:], 0.5, draws=200)
    assert t["saving"] == 0.0 and t["p_value"] == 1.0
    assert t["null_low"] == t["null_high"] == 0.0


def test_a_faster_method_is_significant_and_its_shuffles_are_not():
    """The method reaches the plateau at epoch 5, sac at epoch 10: at 45% of sac's final
    score (epoch 3 against 5) it saves 40%. Of the C(8, 4) = 70 ways to split the 8 seeds,
    only the observed split saves as much, so p is near 1/70."""
    rng = np.random.default_rng(0)
    sac, sac_hf = group(ramps(10, 4, rng))
    fast, fast_hf = group(ramps(5, 4, rng))
    t = permutation_test(sac, sac_hf, fast, fast_hf, 0.45, draws=4000)
    assert t["saving"] == pytest.approx(0.4)
    assert t["p_value"] == pytest.approx(1 / 70, abs=0.01)
    assert t["null_high"] < t["saving"]


def test_placebo_is_centred_on_zero_and_counts_large_savings():
    """Sac seeds from one distribution: the placebo's median is 0 and its range holds both
    signs; with a quarter of the seeds twice as fast, some splits save >= 23%."""
    rng = np.random.default_rng(1)
    scores, hf = group(ramps(8, 12, rng))
    p = placebo(scores, hf, 4, 0.5, draws=2000)
    assert p["median"] == 0.0 and p["share_at_least"] == 0.0
    mixed, mixed_hf = group(ramps(8, 9, rng) + ramps(4, 3, rng))
    q = placebo(mixed, mixed_hf, 4, 0.5, draws=2000)
    assert q["low"] < 0 < q["high"] and 0 < q["share_at_least"] < 0.5


def test_placebo_groups_must_be_disjoint():
    scores, hf = group([np.linspace(0, 100, EPOCHS)] * 5)
    with pytest.raises(ValueError, match="group 3 is invalid: allowed 1 to 2"):
        placebo(scores, hf, 3, 1.0, draws=10)


def results_file(path, methods):
    """A minimal data_cost results.json: per method its scores and HF by epoch."""
    path.write_text(json.dumps({"methods": {
        name: {"scores": s.tolist(), "hf_samples_by_epoch": h.tolist(),
               "final_score_by_seed": s[-1].tolist()} for name, (s, h) in methods.items()}}))
    return path


def test_command_pools_each_sac_once_and_writes_its_analysis(tmp_path, capsys):
    """Two variants judged against one sac run and a run with its own sac: 8 + 4 sac seeds
    are pooled, not 8 + 8 + 4; the table and the JSON hold every run's tests."""
    rng = np.random.default_rng(2)
    sac, other_sac = group(ramps(10, 8, rng)), group(ramps(10, 4, rng))
    a = results_file(tmp_path / "a.json", {"sac": sac, "mfs": group(ramps(5, 8, rng))})
    b = results_file(tmp_path / "b.json", {"sac": sac, "mfs": group(ramps(10, 8, rng))})
    c = results_file(tmp_path / "c.json", {"sac": other_sac, "mfs": group(ramps(9, 4, rng))})
    out = tmp_path / "sig.json"
    significance.main([str(a), str(b), str(c), "--fractions", "0.5", "--draws", "300",
                       "--out", str(out)])
    printed = capsys.readouterr().out
    analysis = json.loads(out.read_text())
    assert analysis["pooled_sac_seeds"] == 12 and analysis["placebo"][0]["group"] == 4
    assert set(analysis["permutation"]) == {"a", "b", "c"}
    assert analysis["permutation"]["a"]["mfs"][0]["p_value"] < 0.05
    assert "(4 seeds each, 12 pooled)" in printed
    assert analysis["command"].endswith("--out " + str(out))
    significance.main([str(a), str(b), "--fractions", "0.5", "--draws", "50"])
    assert "(4 seeds each, 8 pooled)" in capsys.readouterr().out  # one sac run: halves


def test_command_rejects_bad_input_with_the_field_named(tmp_path, capsys):
    scores, hf = group([np.linspace(0, 100, EPOCHS)] * 4)
    only_mfs = results_file(tmp_path / "m.json", {"mfs": (scores, hf)})
    run = results_file(tmp_path / "r.json", {"sac": (scores, hf), "mfs": (scores, hf)})
    cases = [([str(only_mfs)], "['m'] is invalid: allowed results that hold a sac run"),
             ([str(run), "--fractions", "0"], "--fractions [0.0] is invalid"),
             ([str(run), "--draws", "0"], "--draws 0 is invalid: allowed >= 1"),
             ([str(run), "--group", "3"], "group 3 is invalid: allowed 1 to 2"),
             ([str(tmp_path / "none.json")], "none.json is invalid")]
    for argv, message in cases:
        with pytest.raises(SystemExit):
            significance.main(argv)
        assert message in capsys.readouterr().err


def test_pool_joins_each_methods_distinct_seeds(tmp_path, capsys):
    """Two replicates of one variant, the second listed twice: sac 4 + 3 seeds, mfs 4 + 3,
    and the pooled test is the test of the joined arrays."""
    rng = np.random.default_rng(3)
    first = {"sac": group(ramps(10, 4, rng)), "mfs": group(ramps(6, 4, rng))}
    second = {"sac": group(ramps(10, 3, rng)), "mfs": group(ramps(6, 3, rng))}
    paths = [results_file(tmp_path / "r1.json", first), results_file(tmp_path / "r2.json", second),
             results_file(tmp_path / "r2.json", second)]
    out = tmp_path / "pooled.json"
    significance.main([*map(str, paths), "--pool", "--fractions", "0.5", "--draws", "200",
                       "--out", str(out), "--plot", str(tmp_path / "pooled.png")])
    assert (tmp_path / "pooled.png").stat().st_size > 0
    analysis = json.loads(out.read_text())
    assert analysis["pooled_sac_seeds"] == 7 and analysis["placebo"][0]["group"] == 3
    join = lambda m, i: np.concatenate([first[m][i], second[m][i]], axis=1)
    expected = permutation_test(join("sac", 0), join("sac", 1), join("mfs", 0), join("mfs", 1),
                                0.5, draws=200)
    assert analysis["permutation"]["pooled"]["mfs"][0] == expected
    assert "pooled" in capsys.readouterr().out


def test_runs_of_one_file_name_are_told_apart_by_their_paths(tmp_path, capsys):
    """A sweep's runs are all called results.json: each is still tested, under its path."""
    rng = np.random.default_rng(4)
    paths = []
    for job in ("0", "1"):
        (tmp_path / job).mkdir()
        methods = {"sac": group(ramps(10, 3, rng)), "mfs": group(ramps(6, 3, rng))}
        paths.append(results_file(tmp_path / job / "results.json", methods))
    out = tmp_path / "sig.json"
    significance.main([*map(str, paths), "--fractions", "0.5", "--draws", "50", "--out", str(out)])
    assert set(json.loads(out.read_text())["permutation"]) == set(map(str, paths))
    assert json.loads(out.read_text())["pooled_sac_seeds"] == 6
