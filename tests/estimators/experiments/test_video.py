"""Episode videos: one video frame per camera frame, the true and estimated paths drawn."""

import sys

import numpy as np
import pytest

import blur_env
from blur_env.picture import frame_picture
from estimators import cli
from estimators.experiments import paper_setup
from estimators.experiments.episode import simulate
from estimators.experiments.video import episode_pictures, episode_video

Image = pytest.importorskip("PIL.Image")


def test_the_env_picture_draws_the_true_path():
    frame = np.zeros((1, 50))
    true = np.column_stack([np.full(10, 10.0), np.zeros(10)])
    pic = frame_picture(frame, true)
    assert pic.shape == (64, 50, 3)
    assert tuple(pic[0, 10]) == (255, 40, 40) and tuple(pic[0, 30]) == (0, 0, 0)
    with pytest.raises(ValueError, match="positions must be"):
        frame_picture(frame, np.zeros(3))


def test_a_gif_has_one_video_frame_per_camera_frame(tmp_path):
    path = tmp_path / "episode.gif"
    assert episode_video(str(path), paper_setup(frames=3), seed=1) == 3
    with Image.open(path) as im:
        assert im.n_frames == 3 and im.size == (1600, 128)  # the frame's 64 rows, legend and scale
        assert im.info["duration"] == 400  # the camera's real rate, 2.5 frames/s


def test_the_frame_rate_follows_the_timing(tmp_path):
    path = tmp_path / "fast.gif"
    world = paper_setup(frames=2, timing=blur_env.Timing(frame_steps=200, exposure_steps=50))
    assert episode_video(str(path), world, seed=1) == 2
    with Image.open(path) as im:
        assert im.info["duration"] == 200  # 5 camera frames per second, not the default's 2.5
    assert episode_video(str(path), world, seed=1, fps=10) == 2
    with Image.open(path) as im:
        assert im.info["duration"] == 100
    with pytest.raises(ValueError, match="fps"):
        episode_video(str(path), world, fps=0)


def _rows(pic, colour):
    return np.flatnonzero(np.all(pic == colour, axis=2).any(axis=1))


@pytest.mark.parametrize("estimator", ["ibe", "mbe2"])
def test_every_video_frame_shows_the_estimate_and_a_legend(estimator):
    """The estimate was drawn under the truth and vanished (issue 21); now it is a dashed
    line drawn last, and a legend in every video frame says which line is which."""
    from blur_env.video import ESTIMATE_COLOUR, TRUE_COLOUR

    episode = simulate(paper_setup(frames=4), seed=1)
    pictures = episode_pictures(episode, estimator)
    assert len(pictures) == 4
    for pic in pictures:
        top = 36  # caption and legend lines above the frame's 64 rows
        for colour in (TRUE_COLOUR, ESTIMATE_COLOUR):
            rows = _rows(pic, colour)
            assert (rows < top).any()  # its sample in the legend
            assert ((rows >= top) & (rows < top + 64)).sum() > 10  # its line over the frame
    # the estimate lies on the truth for the IBE: still visible, over it
    if estimator == "ibe":
        region = pictures[-1][36:100]
        assert np.all(region == ESTIMATE_COLOUR, axis=2).sum() > 50


def test_an_mp4_without_its_encoder_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "imageio", None)
    monkeypatch.setitem(sys.modules, "imageio.v3", None)
    with pytest.raises(ImportError, match="imageio-ffmpeg"):
        episode_video(str(tmp_path / "e.mp4"), paper_setup(frames=1))
    with pytest.raises(SystemExit) as exc:
        cli.main(["simulate", "--frames", "1", "--out", "", "--video", str(tmp_path / "e.mp4")])
    assert exc.value.code == 2
    assert not (tmp_path / "e.mp4").exists()


def test_simulate_writes_the_video(tmp_path, capsys):
    path = tmp_path / "sim.gif"
    assert cli.main(["simulate", "--frames", "2", "--out", "", "--video", str(path), "--estimator", "mbe1"]) == 0
    assert "video            :" in capsys.readouterr().out
    with Image.open(path) as im:
        assert im.n_frames == 2


def test_render_fps_is_one_picture_per_step_in_real_time():
    assert blur_env.TipTiltMirrorEnv().metadata["render_fps"] == pytest.approx(1000.0)
    assert blur_env.TipTiltMirrorEnv(control_steps=40).metadata["render_fps"] == pytest.approx(25.0)
    assert blur_env.TipTiltMirrorEnv.metadata["render_fps"] == 1000  # the class's stays put


def test_simulates_video_is_the_episode_of_its_picture():
    """``simulate --video`` draws the episode the picture shows: the same world, seed,
    excitation and start (the env's own), frame for frame."""
    import argparse

    import gymnasium as gym

    from blur_env import cli as simulator_cli

    for axes in (1, 2):
        world = simulator_cli.simulate_kwargs(argparse.Namespace(axes=axes, frames=3), None)
        picture = simulator_cli.run_episode(gym.make("TipTiltMirror-v0", **world), 4)
        episode = simulate(world, 4, start="env")
        assert picture["n_frames"] == episode.n_frames == 3
        np.testing.assert_array_equal(episode.frames, picture["frames"])


def test_the_video_refuses_held_actions_before_the_run(tmp_path, capsys):
    cfg = tmp_path / "held.toml"
    cfg.write_text("[env]\ncontrol_steps = 10\n")
    with pytest.raises(SystemExit) as exc:
        cli.main(["simulate", "--config", str(cfg), "--out", "", "--video", str(tmp_path / "v.gif")])
    assert exc.value.code == 2 and "control_steps = 1" in capsys.readouterr().err
    with pytest.raises(ValueError, match="control_steps must be 1"):
        simulate({"control_steps": 10, "max_frames": 1}, 0)
    with pytest.raises(ValueError, match="start must be one of paper, env"):
        simulate({"max_frames": 1}, 0, start="lab")
