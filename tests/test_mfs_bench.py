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
                    "--rounds", "2", "--quiet", "--out", str(out)])
    result = json.loads(out.read_text())
    (case,) = result["cases"]
    assert case["num_envs"] == 1 and case["whole_run_cycles"] == 10
    assert case["search_decay"] == 200
    (row,) = result["rows"]
    assert row["whole_run"] and len(row["per_cycle"]) == len(row["sac_cycles_s"]) == 20
    # sac as train runs it: one device epoch of the 10 cycles a round, beside its pieces one
    # by one
    assert row["epoch_cycles"] == 10 and len(set(row["sac_cycles_s"])) == 2
    assert len(set(row["sac_loop_cycles_s"])) == 20
    # each round is the whole run again, from its first cycle: the same puzzles
    first, second = row["per_cycle"][:10], row["per_cycle"][10:]
    assert [c["round"] for c in row["per_cycle"]] == [0] * 10 + [1] * 10
    assert [c["puzzles_found"] for c in first] == [c["puzzles_found"] for c in second]
    assert [c["puzzles_found"] for c in first[1:]] == [0] * 9
    # the carries were initialised again after the warm-up, so the measured cycle 0 is the
    # run's first episode, not one the warm-up already finished
    assert min(c["hf_samples"] for c in row["per_cycle"]) >= 100
    # each round's ratio of means, and their median (of two: their mean)
    seconds = lambda name, r: sum(row[f"{name}_cycles_s"][10 * r:10 * (r + 1)])
    assert case["ratio_rounds"] == pytest.approx([seconds("mfs", r) / seconds("sac", r)
                                                  for r in (0, 1)])
    assert case["ratio"] == pytest.approx(sum(case["ratio_rounds"]) / 2)
    assert row["ratio_vs_loop"] == pytest.approx(sum(
        seconds("mfs", r) / seconds("sac_loop", r) for r in (0, 1)) / 2)


@pytest.mark.parametrize("cycles, length", [(20, 10), (100, 10), (4, 4), (3, 3), (15, 5),
                                            (13, 1)])
def test_epoch_length_covers_the_measured_cycles_with_epochs_up_to_trains(cycles, length):
    assert mfs_bench.epoch_length(cycles) == length
