"""The demo draws the naive policy or a saved actor in any scene; a bad actor file is a
one-line error naming experiment.actor."""

import jax
import pytest
from hydra import compose, initialize

from experiments import demo
from experiments.conf import register
from mfsjax.actors import save_actors
from mfsjax.sac import SACConfig, make_sac
from mfsjax.validation import ConfigError

SMALL = ["sim.n_vehicles=2", "sim.n_laser=8", "sim.scene=bottleneck", "agent.hidden=[16]",
         "experiment.steps=5", "experiment.gif=false"]


def compose_demo(overrides):
    register()
    with initialize(version_base=None, config_path=None):
        return compose(config_name="run", overrides=["experiment=demo", *overrides])


def test_a_saved_actor_drives_the_demo_as_its_mean_action(tmp_path):
    sac = make_sac(SACConfig(hidden=(16,)), 2 + 128)
    params = jax.tree.map(lambda x: x[None], sac.init(jax.random.PRNGKey(3)).actor_params)
    saved = save_actors(tmp_path, 0, params, [1.0])["path"]
    results = demo.run(compose_demo([*SMALL, f"experiment.actor={saved}"]), tmp_path)
    assert results["policy"] == "trained actor" and results["steps"] == 5
    assert demo.run(compose_demo(SMALL), tmp_path)["policy"] == "naive policy"


def test_a_missing_or_foreign_actor_names_the_field(tmp_path):
    with pytest.raises(ConfigError, match="experiment.actor='/no/such.msgpack' is invalid"):
        demo.run(compose_demo([*SMALL, "experiment.actor=/no/such.msgpack"]), tmp_path)
    sac = make_sac(SACConfig(hidden=(32,)), 2 + 128)
    params = jax.tree.map(lambda x: x[None], sac.init(jax.random.PRNGKey(3)).actor_params)
    other = save_actors(tmp_path, 0, params, [1.0])["path"]
    with pytest.raises(ConfigError, match="experiment.actor=.* another network"):
        demo.run(compose_demo([*SMALL, f"experiment.actor={other}"]), tmp_path)


def test_respawn_drives_the_environments_task(tmp_path):
    """experiment.respawn=true: arrived vehicles get new targets, so one can arrive again; a
    small GIF without rays is written."""
    open_scene = ["sim.n_vehicles=2", "sim.n_laser=8", "experiment.steps=60",
                  "experiment.gif=false"]
    parked = demo.run(compose_demo(open_scene), tmp_path)
    moving = demo.run(compose_demo([*open_scene, "experiment.respawn=true"]), tmp_path)
    assert parked["respawn"] is False and parked["arrivals"] <= 2
    assert moving["respawn"] is True and moving["arrivals"] > 2
    small = demo.run(compose_demo(["sim.n_vehicles=2", "sim.n_laser=8", "experiment.steps=3",
                                   "experiment.respawn=true", "experiment.dpi=20",
                                   "experiment.rays=false"]), tmp_path)
    assert small["gif"].endswith("episode.gif")
    with pytest.raises(ConfigError, match="experiment.dpi=0 is invalid"):
        demo.run(compose_demo([*SMALL, "experiment.dpi=0"]), tmp_path)
