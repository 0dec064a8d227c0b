"""Rendering: the artists on a figure match the scene, episodes become GIFs frame for frame."""

import jax
import numpy as np
import pytest
from PIL import Image

from mfsjax import sim
from mfsjax.sim import render
from mfsjax.sim.obstacles import with_obstacles


def two_vehicles(n_laser):
    cfg = sim.SimConfig(n_vehicles=2, n_laser=n_laser)
    return sim.to_numpy(sim.head_on_scene(cfg, half_gap=0.8)), cfg


def gids(fig, prefix):
    ax = fig.axes[0]
    artists = ax.patches + ax.lines + ax.collections
    return [a for a in artists if (a.get_gid() or "").startswith(prefix)]


def ray_segments(fig):
    (rays,) = gids(fig, "rays") or [None]
    return [] if rays is None else rays.get_segments()


@pytest.mark.parametrize("n_laser", [0, 8, 32])
def test_one_disc_and_heading_per_vehicle_and_n_laser_rays_each(n_laser):
    cfg = sim.SimConfig(n_vehicles=5, n_laser=n_laser)
    state = sim.to_numpy(sim.crossing_scene(jax.random.PRNGKey(7), cfg))
    fig = render.draw_state(state, cfg)
    assert len(gids(fig, "vehicle:active")) == 5
    assert len(gids(fig, "heading")) == 5
    assert len(gids(fig, "arena")) == 1
    assert len(ray_segments(fig)) == 5 * n_laser
    if n_laser == 0:
        assert not gids(fig, "rays")


def test_ray_ends_at_the_other_vehicles_disc():
    state, cfg = two_vehicles(8)
    segments = ray_segments(render.draw_state(state, cfg))
    # vehicle 0 at (-0.8, 0) faces +x; ray 0 hits vehicle 1's disc (centre 0.8, radius 0.2)
    np.testing.assert_allclose(segments[0], [[-0.8, 0.0], [0.6, 0.0]], atol=1e-6)
    # ray 2 points at +y and sees nothing: it reads laser_range
    np.testing.assert_allclose(segments[2][1], [-0.8, cfg.laser_range], atol=1e-6)


def test_inactive_vehicles_are_marked_and_cast_no_rays():
    state, cfg = two_vehicles(8)
    state = state.replace(active=np.array([True, False]))
    bare = render.draw_state(state, cfg)
    assert [p.get_gid() for p in gids(bare, "vehicle")] == ["vehicle:active", "vehicle:inactive"]
    assert len(ray_segments(bare)) == 8
    # the parked-away vehicle is invisible to the laser: ray 0 now runs to laser_range
    np.testing.assert_allclose(ray_segments(bare)[0][1], [-0.8 + cfg.laser_range, 0.0], atol=1e-6)
    crashed = render.draw_state(state, cfg, crashed=np.array([False, True]))
    (disc,) = gids(crashed, "vehicle:crashed")
    assert disc.get_hatch() and len(gids(crashed, "crash")) == 1
    parked = render.draw_state(state.replace(active=np.array([False, False])), cfg,
                               arrived=np.array([True, False]))
    assert [p.get_gid() for p in gids(parked, "vehicle")] == ["vehicle:arrived",
                                                               "vehicle:inactive"]
    assert not ray_segments(parked)


def test_draw_state_needs_one_scene():
    state, cfg = two_vehicles(0)
    batched = state.replace(pose=state.pose[None], target=state.target[None],
                            active=state.active[None])
    with pytest.raises(ValueError, match="one scene"):
        render.draw_state(batched, cfg)


def test_episode_flags_mark_events_of_earlier_steps():
    crashed = np.array([[0, 0], [1, 0], [0, 0], [0, 0]], dtype=bool)
    arrived = np.array([[0, 0], [0, 0], [0, 1], [0, 0]], dtype=bool)
    info = sim.StepInfo(reward=None, shaping=None, crashed=crashed, arrived=arrived, active=None)
    seen_crash, seen_arrival = render.episode_flags(info)
    np.testing.assert_array_equal(seen_crash[:, 0], [False, False, True, True])
    np.testing.assert_array_equal(seen_arrival[:, 1], [False, False, False, True])
    assert not seen_crash[:, 1].any() and not seen_arrival[:, 0].any()


def numpy_episode(cfg, state, steps):
    """States (T, n, ...) and StepInfos (T, n) as a scan of (state, info) would give them."""
    states, infos = [], []
    for _ in range(steps):
        next_state, info = sim.np_step(state, sim.np_naive_policy(state, cfg), cfg)
        states.append(state)
        infos.append(info)
        state = next_state
    stack = lambda *xs: np.stack(xs)
    return jax.tree.map(stack, *states), jax.tree.map(stack, *infos)


def test_gif_has_one_frame_per_state(tmp_path):
    state, cfg = two_vehicles(8)
    states, infos = numpy_episode(cfg, state, steps=6)
    assert infos.crashed.any(), "the head-on scene should crash within 6 steps"
    path = render.save_gif(states, cfg, tmp_path / "episode.gif", infos=infos, dpi=40)
    with Image.open(path) as gif:
        assert gif.format == "GIF" and gif.n_frames == 6


def test_episode_format_follows_the_suffix(tmp_path):
    state, cfg = two_vehicles(0)
    states, _ = numpy_episode(cfg, state, steps=2)
    with pytest.raises(ValueError, match="suffix"):
        render.save_episode(states, cfg, tmp_path / "episode.avi")
    if not render.mp4_available():
        with pytest.raises(RuntimeError, match="ffmpeg"):
            render.save_episode(states, cfg, tmp_path / "episode.mp4")
    else:
        assert render.save_episode(states, cfg, tmp_path / "episode.mp4", dpi=40).stat().st_size


def test_obstacles_are_drawn_and_rays_stop_at_them():
    cfg = sim.SimConfig(n_vehicles=1, n_laser=4)
    state = sim.make_state([[0.0, 0.0, 0.0]], [[1.0, 1.0]], cfg)
    state = with_obstacles(state, segments=[(0.5, -1, 0.5, 1)], discs=[(-1.0, 0.0, 0.2)])
    fig = render.draw_state(state, cfg)
    pillar, walls = gids(fig, "obstacles")  # patches come before collections
    assert len(walls.get_segments()) == 1 and pillar.radius == pytest.approx(0.2)
    (rays,) = gids(fig, "rays")
    assert np.allclose(rays.get_segments()[0][-1], [0.5, 0.0])  # the east ray ends at the wall
