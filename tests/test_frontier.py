"""The frontier's arithmetic on hand-made runs: cost to the threshold under each model, the
tuned SAC, the savings' direction, the goal's verdict, and older results files."""

import json

import numpy as np
import pytest

from experiments import frontier
from mfsjax.savings import cost_by_epoch, samples_by_level


def _run(scores, by_level, updates, fidelity=(), method="sac", hf_level="128x10"):
    """A data_cost results dict with one method: scores (epochs, seeds) and samples by level."""
    scores = np.asarray(scores, float)
    return {"protocol": {"n_laser": 128, "updates_per_cycle": updates, "fidelity": list(fidelity)},
            "methods": {method: {
                "scores": scores.tolist(), "hf_level": hf_level, "fidelity": list(fidelity),
                "samples_by_level": {k: np.asarray(v, float).tolist() for k, v in by_level.items()},
                "wall_time_by_epoch": [10.0 * (e + 1) for e in range(len(scores))]}}}


EPOCHS = np.arange(1, 5)[:, None] * np.ones((1, 4))  # (4 epochs, 4 seeds)
SAC20 = _run([[0] * 4, [50] * 4, [90] * 4, [100] * 4], {"128x10": 1000 * EPOCHS}, 20)
SAC40 = _run([[0] * 4, [100] * 4, [110] * 4, [120] * 4], {"128x10": 1000 * EPOCHS}, 40)
# 8 rays for two epochs, then 128: reaches 100 in epoch 3
SCHEDULE = _run([[0] * 4, [60] * 4, [105] * 4, [110] * 4],
                {"8x10": 1000 * np.minimum(EPOCHS, 2), "128x10": 1000 * np.maximum(EPOCHS - 2, 0),
                 "0x1": 10_000 * EPOCHS}, 40, fidelity=[[8, 10, 0.5], [128, 10, 1.0]])


@pytest.fixture(scope="module")
def analysis(tmp_path_factory):
    root = tmp_path_factory.mktemp("frontier")
    paths = []
    for name, run in (("sac", SAC20), ("sac40", SAC40), ("r8_r128", SCHEDULE)):
        paths.append(root / f"{name}.json")
        paths[-1].write_text(json.dumps(run))
    measured = root / "cost.json"
    measured.write_text(json.dumps({"cost": [
        {"n_laser": r, "substeps": s, "jax_us_per_transition": us}
        for r, s, us in ((0, 1, 1.0), (8, 10, 4.0), (128, 10, 8.0))]}))
    return frontier.analyse(paths, paths[0], measured, resamples=200, draws=200)


def test_cost_to_the_threshold_by_hand(analysis):
    by_name = {p["name"]: p for p in analysis["points"]}
    assert analysis["threshold"] == 100 and analysis["reference"] == "sac/sac"
    assert by_name["sac/sac"]["reach"]["cost"] == {"paper": 4000, "measured": 4000,
                                                   "samples": 4000}
    assert by_name["sac40/sac"]["reach"]["cost"]["paper"] == 2000
    reach = by_name["r8_r128/sac"]["reach"]
    assert reach["epoch_reached"] == 3 and reach["wall_s"] == 30.0
    # at epoch 3: 2000 at 8 rays, 1000 at 128, 30000 LF search steps
    assert reach["cost"]["paper"] == pytest.approx((2000 * 0.87 + 30_000 * 0.17) / 6.11 + 1000)
    assert reach["cost"]["measured"] == pytest.approx(2000 * 0.5 + 1000 + 30_000 / 8)
    assert reach["cost"]["samples"] == 33_000


def test_tuned_sac_and_the_savings(analysis):
    assert analysis["tuned"] == "sac40/sac"  # the cheapest single-fidelity sac to the threshold
    point = next(p for p in analysis["points"] if p["name"] == "r8_r128/sac")
    cost = point["reach"]["cost"]["paper"]
    assert point["vs_sac20"]["paper"]["saving"] == pytest.approx(1 - cost / 4000)
    assert point["vs_tuned"]["paper"]["saving"] == pytest.approx(1 - cost / 2000)
    assert point["vs_sac20"]["samples"]["saving"] < 0  # the LF steps count one each
    assert point["vs_sac20"]["paper"]["p_value"] < 0.05  # all 4 seeds identical, far apart
    goal = analysis["goal"]
    assert goal["best"] == "r8_r128/sac"
    assert goal["ratio_vs_sac20"] == pytest.approx(cost / 4000)
    assert goal["met"] == (cost / 4000 <= 0.15 and cost / 2000 <= 0.30)


def test_an_older_file_counts_its_hf_samples_at_128_rays():
    old = {"scores": [[1.0]], "hf_samples_by_epoch": [[500.0]]}
    by_level, hf_level = samples_by_level(old, 128)
    assert hf_level == "128x10" and by_level["128x10"].tolist() == [[500.0]]
    assert cost_by_epoch(old, 128, "paper").tolist() == [[500.0]]


def test_describe_schedules():
    assert frontier.describe([], "128x10") == "128"
    assert frontier.describe([[32, 10, 1.0]], "128x10") == "32"
    assert frontier.describe([[0, 1, 0.25], [8, 10, 0.5], [128, 10, 1.0]], "128x10") == (
        "LF>8>128 @0.25,0.5")


def test_a_level_the_measured_table_lacks_leaves_that_model_out(tmp_path):
    paths = [tmp_path / "sac.json", tmp_path / "r8_r128.json"]
    for path, run in zip(paths, (SAC20, SCHEDULE)):
        path.write_text(json.dumps(run))
    measured = tmp_path / "cost.json"  # no 8-ray row
    measured.write_text(json.dumps({"cost": [
        {"n_laser": r, "substeps": s, "jax_us_per_transition": us}
        for r, s, us in ((0, 1, 1.0), (128, 10, 8.0))]}))
    result = frontier.analyse(paths, paths[0], measured, resamples=50, draws=50)
    assert all(set(p["reach"]["cost"]) == {"paper", "samples"} for p in result["points"])
    assert "measured" not in frontier.table(result)
    assert "cost=measured: our simulator's microseconds per transition at each level" in (
        page := frontier.page(result, "cmd"))
    assert "left out: the table has no row for 8x10." in page
