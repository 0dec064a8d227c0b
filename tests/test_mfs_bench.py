"""benchmarks/mfs_bench.py's whole-run mode end to end at E = 1 (slow: it builds the paper
preset's sac and mfs trainers)."""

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
    assert [c["puzzles_found"] for c in row["per_cycle"][1:]] == [0] * 9
    # the carries were initialised again after the warm-up, so the measured cycle 0 is the
    # run's first episode, not one the warm-up already finished
    assert min(c["hf_samples"] for c in row["per_cycle"]) >= 100
    assert case["ratio"] == pytest.approx(case["mfs_s"] / case["sac_s"])
