"""benchmarks/sim_bench.py's JaxNav case at a tiny size (E = 2, a few steps): its report's rows
and meta, JaxNav's go-to-goal rollout, and the case without jaxmarl."""

import json

import jax
import numpy as np
import pytest

pytest.importorskip("jaxmarl.environments.jaxnav")

from benchmarks import sim_bench  # noqa: E402

TINY = ["--jaxnav", "--envs", "2", "--lasers", "8", "--steps", "3", "--repeats", "1",
        "--quiet", "--cpu-devices", str(jax.local_device_count())]


@pytest.mark.slow
def test_jaxnav_case_writes_positive_rates_their_ratio_and_the_machine(tmp_path):
    out = tmp_path / "jaxnav.json"
    sim_bench.main([*TINY, "--jaxnav-maps", "empty", "--out", str(out)])
    result = json.loads(out.read_text())
    (row,) = result["jaxnav"]
    assert (row["map"], row["n_laser"], row["n_envs"], row["steps"]) == ("empty", 8, 2, 3)
    ours, theirs = row["jax_vehicle_steps_per_s"], row["jaxnav_vehicle_steps_per_s"]
    assert ours > 0 and theirs > 0
    assert row["ours_over_jaxnav"] == pytest.approx(ours / theirs)
    assert row["no_rays_vehicle_steps_per_s"] > 0
    assert row["no_rays_over_jaxnav"] == pytest.approx(row["no_rays_vehicle_steps_per_s"] / theirs)
    meta = result["meta"]
    assert meta["jaxnav"].startswith("jaxmarl ") and meta["commit"]
    assert len(meta["load_average_at_start"]) == len(meta["load_average_at_end"]) == 3


def test_jaxnav_case_without_jaxmarl_times_ours_alone(monkeypatch, capsys):
    monkeypatch.setattr(sim_bench, "jaxnav_available", lambda: "jaxnav not installed (x)")
    results = sim_bench.run(sim_bench.parse_args([*TINY, "--jaxnav-maps", "default"]))
    (row,) = results["jaxnav"]
    assert row["jax_vehicle_steps_per_s"] > 0
    assert row["jaxnav_vehicle_steps_per_s"] is None and row["ours_over_jaxnav"] is None
    assert "JaxNav skipped: jaxnav not installed" in capsys.readouterr().err
    assert "| default |" in sim_bench.report(results)


@pytest.mark.slow
def test_jaxnav_maps_and_go_to_goal_rollout():
    """The empty map has only its border walls and the default one more; on the empty map the
    go-to-goal action brings the agents nearer their goals (observation [-3]: distance)."""
    cfg = sim_bench.bench_config(sim_bench.Fidelity(8, 1))
    walls = {}
    for name in sim_bench.JAXNAV_MAPS:
        env = sim_bench.jaxnav_env(8, name, cfg)
        obs, states = sim_bench.jaxnav_starts(env, 4)
        assert obs.shape == (4, cfg.n_vehicles, 8 + 5)
        walls[name] = np.asarray(states.map_data).sum(axis=(1, 2))
        if name == "empty":
            with sim_bench.jaxnav_quiet():
                last, _ = sim_bench.jaxnav_rollout(env, 20)(obs, states)
            assert np.mean(last[..., -3]) < np.mean(obs[..., -3]) - 0.05
    assert (walls["empty"] == 40).all()  # 11 x 11 cells: the border's 40
    assert (walls["default"] >= 40).all() and (walls["default"] > 40).any()
