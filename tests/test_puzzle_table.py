"""The dfs_table experiment end to end at a tiny size, through the Hydra runner's config."""

import json

import pytest
from hydra import compose, initialize

from experiments import dfs_table
from experiments.conf import register


def compose_run(overrides):
    register()
    with initialize(version_base=None, config_path=None):
        return compose(config_name="run", overrides=["experiment=dfs_table", *overrides])


def test_dfs_table_small_run(tmp_path):
    cfg = compose_run(["experiment.scenes=4", "experiment.vehicles=[2,3]",
                       "experiment.t_multi=[1,2]", "experiment.budgets=[100]",
                       "experiment.variants=[paper,visited]", "experiment.workers=1",
                       "experiment.timing_scenes=3"])
    results = dfs_table.run(cfg, tmp_path)
    json.dumps(results)  # the runner writes it as results.json
    assert len(results["cells"]) == 2 * 2 * 2
    cell = next(c for c in results["cells"] if (c["variant"], c["n_vehicles"], c["t_multi"]) ==
                ("paper", 3, 2))
    assert (cell["paper_rate"], cell["paper_steps"]) == (0.92, 37.0)
    assert 0 <= cell["rate"] <= 1 and cell["lf_steps_per_s"] > 0
    assert (tmp_path / "dfs_table_t100.png").stat().st_size > 0
    assert "ms_per_puzzle_3_vehicles" in results["speed"]


def test_dfs_table_rejects_bad_settings(tmp_path):
    with pytest.raises(ValueError, match="experiment.variants"):
        dfs_table.run(compose_run(["experiment.variants=[fast]"]), tmp_path)
    with pytest.raises(ValueError, match="t_multi"):
        dfs_table.run(compose_run(["experiment.t_multi=[0]"]), tmp_path)


def test_door_puzzles_are_searched_with_the_scenes_walls(tmp_path):
    """The bottleneck's scenes carry its walls into the search, and the results name the
    world they were drawn in (the search's own wall tests are in test_obstacles)."""
    cfg = compose_run(["sim.scene=bottleneck", "experiment.scenes=6", "experiment.vehicles=[2]",
                       "experiment.t_multi=[2]", "experiment.budgets=[10000]",
                       "experiment.variants=[paper]", "experiment.workers=1",
                       "experiment.timing_scenes=0", "experiment.plot=false"])
    results = dfs_table.run(cfg, tmp_path)
    assert results["world"]["scene"] == "bottleneck"
    pose, target, walls = dfs_table.make_scenes(
        dfs_table.sim.SimConfig(scene="bottleneck").lf(), "reset", 6, cfg.seed, 2)
    assert all(len(w[0]) == 6 for w in walls)  # the arena's four sides and the door's two
    assert 0 <= results["cells"][0]["rate"] <= 1
