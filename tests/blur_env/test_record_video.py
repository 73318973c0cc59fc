"""blur_env.video: the legend-bearing video frame and RecordCameraVideo, one video frame per
camera frame (not one per fast step)."""

from __future__ import annotations

import os
import stat
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import blur_env
from blur_env import Camera, GaussianKernel, InvalidInputError, Timing
from blur_env.video import _BAND, ESTIMATE_COLOUR, TRUE_COLOUR, RecordCameraVideo, video_frame

pytest.importorskip("PIL")
moviepy = pytest.importorskip("moviepy")
imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")


def _count(pic: np.ndarray, colour: tuple) -> int:
    return int(np.all(pic == colour, axis=2).sum())


def _split(pic: np.ndarray):
    """(legend band, frame region): the rows above the frame, and the frame's rows (those
    with hardly any band grey; text rows in the bands are still mostly band)."""
    frame_rows = np.flatnonzero(np.mean(np.all(pic == _BAND, axis=2), axis=1) < 0.1)
    return pic[: frame_rows[0]], pic[frame_rows[0] : frame_rows[-1] + 1]


def _video(path) -> tuple[int, float, tuple, list[np.ndarray]]:
    """Decode an MP4: (frames, fps, (width, height), the frames as (h, w, 3) arrays)."""
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    w, h = meta["size"]
    frames = [np.frombuffer(f, np.uint8).reshape(h, w, 3) for f in reader]
    return len(frames), meta["fps"], (w, h), frames


# --- video_frame -------------------------------------------------------------------------------


def test_the_estimate_is_drawn_over_the_truth_and_both_show():
    frame = np.zeros((1, 400))
    path = np.column_stack([np.linspace(100, 300, 100), np.zeros(100)])
    pic = video_frame(frame, path, estimated=path, caption="frame 3 | exposed 1.2-1.3 s")
    legend, region = _split(pic)
    # where they coincide the dashed estimate lies on top and the truth shows through its gaps
    assert _count(region, ESTIMATE_COLOUR) > 100 and _count(region, TRUE_COLOUR) > 100
    # a legend: a sample of each line, and text
    assert _count(legend, ESTIMATE_COLOUR) > 10 and _count(legend, TRUE_COLOUR) > 10
    assert (legend > 200).all(axis=2).sum() > 100  # the light text
    alone = video_frame(frame, path)
    assert _count(alone, ESTIMATE_COLOUR) == 0 and _count(_split(alone)[1], TRUE_COLOUR) > 200


def test_an_estimate_off_the_truth_is_its_own_dashed_line():
    frame = np.zeros((1, 400))
    true = np.column_stack([np.full(100, 100.0), np.zeros(100)])
    est = np.column_stack([np.full(100, 250.0), np.zeros(100)])
    region = _split(video_frame(frame, true, estimated=est))[1]
    cyan_cols = np.flatnonzero(np.all(region == ESTIMATE_COLOUR, axis=2).any(axis=0))
    red_cols = np.flatnonzero(np.all(region == TRUE_COLOUR, axis=2).any(axis=0))
    assert abs(cyan_cols.mean() - 250) < 2 and abs(red_cols.mean() - 100) < 2
    column = np.all(region[:, 250] == ESTIMATE_COLOUR, axis=1)
    assert 0.3 < column.mean() < 0.8  # dashed: on and off down the exposure
    assert np.all(region[:, 100] == TRUE_COLOUR, axis=1).mean() > 0.9  # solid


def test_the_row_sensor_picture_and_a_narrow_2d_one():
    pic = video_frame(np.zeros((1, 1600)), caption="x")
    assert pic.shape == (128, 1600, 3) and pic.dtype == np.uint8
    assert video_frame(np.zeros((1, 1600))).shape == (112, 1600, 3)
    small = video_frame(np.zeros((32, 32)), [[16.0, 16.0], [20.0, 10.0]], estimated=[[16.0, 16.0], [18.0, 12.0]],
                        caption="frame 1 of 6 | exposed 1.000-1.100 s | a long caption that has to wrap")
    assert small.shape[1] == 320 and small.shape[0] % 16 == 0  # scaled 10x so that the legend fits
    assert _count(small, TRUE_COLOUR) > 0 and _count(small, ESTIMATE_COLOUR) > 0


@settings(max_examples=25, deadline=None)
@given(
    shape=st.sampled_from([(1, 50), (1, 1600), (8, 8), (40, 70)]),
    points=st.lists(st.tuples(st.floats(-1e300, 1e300), st.floats(-1e300, 1e300)), min_size=1, max_size=12),
    estimate=st.booleans(),
)
def test_any_finite_path_gives_a_whole_picture(shape, points, estimate):
    pic = video_frame(np.ones(shape), points, estimated=points[::-1] if estimate else None, caption="c | d")
    assert pic.dtype == np.uint8 and pic.ndim == 3 and pic.shape[0] % 16 == 0 and pic.shape[1] % 16 == 0
    assert pic.shape[1] >= max(shape[1], 320)


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"true_path": np.zeros(3)}, ValueError, "true_path must be"),
        ({"estimated": [[1.0, 2.0, 3.0]]}, ValueError, "estimated must be"),
        ({"estimated": [[np.nan, 1.0]]}, ValueError, "estimated"),
        ({"estimated": [["a", 1.0]]}, InvalidInputError, "estimated"),
        ({"caption": 3}, InvalidInputError, "caption"),
        ({"estimate_label": None}, InvalidInputError, "estimate_label"),
    ],
)
def test_video_frame_bad_input(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        video_frame(np.zeros((1, 20)), **kwargs)


def test_video_frame_without_pillow_says_what_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "PIL", None)
    with pytest.raises(ImportError, match="pip install pillow"):
        video_frame(np.zeros((1, 20)))


# --- RecordCameraVideo ----------------------------------------------------------------------------


def _episode(env, action=0.0) -> int:
    env.reset(seed=1)
    steps = 0
    while True:
        *_, terminated, truncated, _ = env.step(np.full(env.action_space.shape, action, np.float32))
        steps += 1
        if terminated or truncated:
            return steps


def test_two_camera_frames_give_two_video_frames(tmp_path):
    # RecordVideo would take 800 pictures here (one per fast step: 352 MB in the issue)
    env = RecordCameraVideo(gym.make("TipTiltMirrorVibration-v0", max_frames=2), tmp_path / "videos")
    assert env.frames_per_sec == pytest.approx(2.5)  # the camera's rate: real time
    assert _episode(env) == 800
    path = tmp_path / "videos" / "camera-episode-0.mp4"
    assert env.videos == [str(path)] and sorted(os.listdir(tmp_path / "videos")) == [path.name]  # no temporary
    n, fps, size, frames = _video(path)
    assert n == 2 and fps == pytest.approx(2.5) and size == (1600, 128)
    assert path.stat().st_size < 50_000  # about 10 kB; RecordVideo's 800 pictures, MBs
    assert imageio_ffmpeg.count_frames_and_secs(str(path)) == (2, pytest.approx(0.8))
    # the second video frame shows frame 1 and its red path (H.264 shifts colours a little)
    region = frames[1][36:100].astype(int)
    red = (region[..., 0] > 180) & (region[..., 1] < 110) & (region[..., 2] < 110)
    assert red.sum() > 50
    env.close()


def test_one_video_frame_per_camera_frame_whatever_control_steps(tmp_path):
    env = RecordCameraVideo(gym.make("TipTiltMirror-v0", max_frames=3, control_steps=40), tmp_path,
                            name_prefix="held")
    assert _episode(env) == 30
    n, fps, _, _ = _video(tmp_path / "held-episode-0.mp4")
    assert n == 3 and fps == pytest.approx(2.5)


def test_every_m_agent_steps_plays_in_real_time(tmp_path):
    env = RecordCameraVideo(gym.make("TipTiltMirror-v0", max_frames=1, control_steps=4), tmp_path, every=25)
    assert env.frames_per_sec == pytest.approx(10.0)  # 1 / (25 * 4 * 1 ms)
    assert _episode(env) == 100
    n, fps, _, _ = _video(tmp_path / "camera-episode-0.mp4")
    assert n == 5 and fps == pytest.approx(10.0)  # at reset, then every 25 steps
    env.close()
    fixed = RecordCameraVideo(gym.make("TipTiltMirror-v0", max_frames=1), tmp_path / "f", fps=12)
    assert fixed.frames_per_sec == 12.0


def test_episodes_cut_short_or_left_open_are_written(tmp_path):
    env = RecordCameraVideo(gym.make("TipTiltMirror-v0", max_frames=5, timing=Timing(frame_steps=20, exposure_steps=5)),
                            tmp_path, episode_trigger=lambda i: i != 1)
    env.reset(seed=0)
    for _ in range(40):  # frames 0 and 1 (delivered on steps 5 and 25)
        env.step(np.zeros(1, np.float32))
    env.reset(seed=1)  # episode 0 cut short: written now; episode 1 not recorded
    assert [os.path.basename(p) for p in env.videos] == ["camera-episode-0.mp4"]
    assert _video(env.videos[0])[0] == 2
    _episode(env)  # episode 2 (reset inside), recorded in full
    env.reset(seed=3)  # episode 3
    for _ in range(25):
        env.step(np.zeros(1, np.float32))
    env.close()  # episode 3, in progress, written
    assert [os.path.basename(p) for p in env.videos] == ["camera-episode-0.mp4", "camera-episode-2.mp4",
                                                         "camera-episode-3.mp4"]
    assert [_video(p)[0] for p in env.videos[1:]] == [5, 2]
    assert not any(name.endswith(".tmp") for name in os.listdir(tmp_path))


def test_an_episode_without_a_frame_writes_no_video(tmp_path):
    env = RecordCameraVideo(gym.make("TipTiltMirror-v0"), tmp_path)
    env.reset(seed=0)
    env.step(np.zeros(1, np.float32))
    with pytest.warns(UserWarning, match="no picture"):
        env.close()
    assert env.videos == [] and os.listdir(tmp_path) == []


def test_the_two_axis_env_records_too(tmp_path):
    camera = Camera(shape=(64, 64), kernel=GaussianKernel(3.0, 30000.0, (32, 32)))
    env = RecordCameraVideo(gym.make("TipTiltMirror-v0", axes=2, camera=camera, max_frames=2), tmp_path)
    _episode(env)
    n, _, (w, h), _ = _video(env.videos[0])
    assert n == 2 and w == 320 and h % 16 == 0


def test_a_target_that_is_not_a_regular_file_is_refused(tmp_path):
    fifo = tmp_path / "camera-episode-0.mp4"
    os.mkfifo(fifo)
    env = RecordCameraVideo(gym.make("TipTiltMirror-v0", max_frames=1), tmp_path)
    with pytest.raises(FileExistsError, match="not a regular file"):
        env.reset(seed=0)
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    # through a symlink too
    (tmp_path / "links").mkdir()
    os.symlink(fifo, tmp_path / "links" / "camera-episode-0.mp4")
    env = RecordCameraVideo(gym.make("TipTiltMirror-v0", max_frames=1), tmp_path / "links")
    with pytest.raises(FileExistsError, match="not a regular file"):
        env.reset(seed=0)
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode) and os.path.islink(tmp_path / "links" / "camera-episode-0.mp4")


def test_without_moviepy_the_message_says_what_to_install(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "moviepy", None)
    monkeypatch.setitem(sys.modules, "moviepy.video.io.ffmpeg_writer", None)
    with pytest.raises(ImportError, match=r'pip install "blur-env\[video\]"'):
        RecordCameraVideo(gym.make("TipTiltMirror-v0"), tmp_path / "v")
    assert not (tmp_path / "v").exists()


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"every": "step"}, ValueError, "every must be 'frame'"),
        ({"every": 0}, ValueError, "every must be >= 1"),
        ({"every": True}, InvalidInputError, "every"),
        ({"every": 2.5}, InvalidInputError, "every"),
        ({"fps": 0}, ValueError, "fps"),
        ({"fps": "fast"}, InvalidInputError, "fps"),
        ({"name_prefix": "a/b"}, ValueError, "name_prefix"),
        ({"name_prefix": ".hidden"}, ValueError, "name_prefix"),
        ({"name_prefix": 3}, InvalidInputError, "name_prefix"),
        ({"episode_trigger": 5}, InvalidInputError, "episode_trigger"),
    ],
)
def test_bad_arguments_name_the_field(kwargs, exc, match, tmp_path):
    with pytest.raises(exc, match=match):
        RecordCameraVideo(gym.make("TipTiltMirror-v0"), tmp_path, **kwargs)


def test_bad_folder_or_env(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="not a directory"):
        RecordCameraVideo(gym.make("TipTiltMirror-v0"), tmp_path / "file")
    with pytest.raises(InvalidInputError, match="video_folder"):
        RecordCameraVideo(gym.make("TipTiltMirror-v0"), 3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        other = gym.make("CartPole-v1", render_mode="rgb_array")
    with pytest.raises(InvalidInputError, match="TipTiltMirrorEnv"):
        RecordCameraVideo(other, tmp_path)


def test_the_wrapper_is_exported_and_keeps_the_spec(tmp_path):
    assert blur_env.RecordCameraVideo is RecordCameraVideo and blur_env.video_frame is video_frame
    env = RecordCameraVideo(gym.make("TipTiltMirror-v0", control_steps=10), tmp_path)
    assert env.spec.max_episode_steps == 1200
    assert env.spec.additional_wrappers[-1].name == "RecordCameraVideo"


@pytest.mark.filterwarnings("ignore:.*gave no picture")  # the second and third stop before their first frame
def test_a_killed_runs_temporary_is_removed_and_a_live_writers_kept(tmp_path):
    """A temporary of a process that is gone is removed when that video is next written; a
    second wrapper on the same folder leaves the first one's recording alone."""
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True, check=True)
    stale = tmp_path / f".camera-episode-0.mp4.{int(dead.stdout)}-k2j4_xab.tmp"
    stale.write_bytes(b"cut")
    other = tmp_path / "camera-episode-0.mp4.notes"
    other.write_bytes(b"mine")
    timing = Timing(frame_steps=20, exposure_steps=5)
    first = RecordCameraVideo(gym.make("TipTiltMirror-v0", timing=timing, max_frames=4), tmp_path)
    first.reset(seed=0)
    for _ in range(30):
        first.step(np.zeros(1, np.float32))
    assert not stale.exists() and other.read_bytes() == b"mine"
    second = RecordCameraVideo(gym.make("TipTiltMirror-v0", timing=timing, max_frames=4), tmp_path,
                               name_prefix="second")
    second.reset(seed=1)
    second.step(np.zeros(1, np.float32))
    again = RecordCameraVideo(gym.make("TipTiltMirror-v0", timing=timing, max_frames=4), tmp_path)
    again.reset(seed=2)  # the same video name as the first's: its live temporary stays
    for env in (first, second, again):
        env.close()
    assert [os.path.basename(p) for p in first.videos] == ["camera-episode-0.mp4"]
    assert _video(first.videos[0])[0] >= 1
    assert not any(name.endswith(".tmp") for name in os.listdir(tmp_path))


def test_a_wrapper_dropped_mid_episode_leaves_no_temporary(tmp_path):
    import gc

    env = RecordCameraVideo(gym.make("TipTiltMirror-v0", timing=Timing(frame_steps=20, exposure_steps=5)), tmp_path)
    env.reset(seed=0)
    for _ in range(10):
        env.step(np.zeros(1, np.float32))
    assert len(os.listdir(tmp_path)) == 1  # the video being written, under its temporary name
    with pytest.warns(UserWarning, match="not saved"):
        del env
        gc.collect()
    assert os.listdir(tmp_path) == []
