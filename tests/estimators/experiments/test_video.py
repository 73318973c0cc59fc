"""Episode videos: one video frame per camera frame, the true and estimated paths drawn."""

import sys

import numpy as np
import pytest

import blur_env
from blur_env.picture import frame_picture
from estimators import cli
from estimators.experiments import paper_setup
from estimators.experiments.video import episode_video

Image = pytest.importorskip("PIL.Image")


def test_the_picture_draws_both_paths():
    frame = np.zeros((1, 50))
    true = np.column_stack([np.full(10, 10.0), np.zeros(10)])
    est = np.column_stack([np.full(10, 30.0), np.zeros(10)])
    pic = frame_picture(frame, true, estimated=est)
    assert pic.shape == (64, 50, 3)
    assert tuple(pic[0, 10]) == (255, 40, 40) and tuple(pic[0, 30]) == (40, 220, 255)
    with pytest.raises(ValueError, match="estimated must be"):
        frame_picture(frame, true, estimated=np.zeros(3))


def test_a_gif_has_one_video_frame_per_camera_frame(tmp_path):
    path = tmp_path / "episode.gif"
    assert episode_video(str(path), paper_setup(frames=3), seed=1) == 3
    with Image.open(path) as im:
        assert im.n_frames == 3 and im.size == (1600, 64)
        assert im.info["duration"] == 400  # the camera's real rate, 2.5 frames/s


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
