"""benchmarks/mfs_bench.py: its whole-run mode end to end at E = 1 (slow: it builds the paper
preset's sac and mfs trainers), and how its sac epochs cover the measured cycles."""

import json

import pytest

from benchmarks import mfs_bench


@pytest.mark.slow
def test_whole_run_fades_the_gate_over_its_own_cycles_from_a_fresh_carry(tmp_path):
    """A steep gate over a 10-cycle run searches nothing after cycle 0 (p = exp(-20) at cycle
    1); over the default 1000 cycles it would still search most crashes (p = exp(-0.2))."""
    out = tmp_path / "mfs_bench.json"
    mfs_bench.main(["--quick", "--whole-run", "--search-decay", "200", "--warmup", "1",
                    "--quiet", "--out", str(out)])
    result = json.loads(out.read_text())
    (case,) = result["cases"]
    assert case["num_envs"] == 1 and case["whole_run_cycles"] == 10
    assert case["search_decay"] == 200
    (row,) = result["rows"]
    assert row["whole_run"] and len(row["per_cycle"]) == len(row["sac_cycles_s"]) == 10
    # sac as train runs it: one device epoch of the 10 cycles, beside its pieces one by one
    assert row["epoch_cycles"] == 10 and len(set(row["sac_cycles_s"])) == 1
    assert len(set(row["sac_loop_cycles_s"])) == 10
    assert [c["puzzles_found"] for c in row["per_cycle"][1:]] == [0] * 9
    # the carries were initialised again after the warm-up, so the measured cycle 0 is the
    # run's first episode, not one the warm-up already finished
    assert min(c["hf_samples"] for c in row["per_cycle"]) >= 100
    assert case["ratio"] == pytest.approx(case["mfs_s"] / case["sac_s"])
    assert case["ratio_vs_loop"] == pytest.approx(case["mfs_s"] / case["sac_loop_s"])


@pytest.mark.parametrize("cycles, length", [(20, 10), (100, 10), (4, 4), (3, 3), (15, 5),
                                            (13, 1)])
def test_epoch_length_covers_the_measured_cycles_with_epochs_up_to_trains(cycles, length):
    assert mfs_bench.epoch_length(cycles) == length
