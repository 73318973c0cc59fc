"""An episode as a video: one video frame per camera frame, the true exposure path (a solid
red line) and an estimator's a posteriori path (a dashed cyan line, drawn over the truth,
which shows through its gaps) over each frame, with a legend, the frame's exposure times
and the estimate's error (:func:`blur_env.video.video_frame`).

GIF needs Pillow (matplotlib's dependency); MP4 needs ``imageio`` with ``imageio-ffmpeg``.
On the default row sensor a video frame is 1600 x 128 pixels; 30 camera frames make a GIF
of about 1.2 MB, an MP4 of about 0.1 MB (measured). The file is written atomically. For videos of an env
that an agent steps, :class:`blur_env.video.RecordCameraVideo`.
"""

from __future__ import annotations

import io
import os

import numpy as np

from blur_env.files import atomic_write_bytes
from blur_env.timing import Timing
from blur_env.validation import number
from blur_env.video import video_frame

from .episode import Episode, estimator_model, simulate
from .runner import ESTIMATORS, check_names

__all__ = ["VIDEO_SUFFIXES", "episode_pictures", "episode_video"]

VIDEO_SUFFIXES = (".gif", ".mp4")


def episode_pictures(episode: Episode, estimator: str = "ibe") -> list[np.ndarray]:
    """One (h, w, 3) uint8 video frame per camera frame: the frame, its true and estimated
    paths, a legend naming both, and a caption with the frame's exposure and the estimate's
    RMS error over it (px)."""
    return _pictures(episode, estimator)[0]


def _pictures(episode: Episode, estimator: str) -> tuple[list[np.ndarray], Timing]:
    """The episode's video frames (:func:`episode_pictures`) and its timing."""
    (estimator,) = check_names([estimator], ESTIMATORS, "estimator")
    spec = ESTIMATORS[estimator]
    model = estimator_model(episode.env_kwargs)
    est = spec.build(model)
    result = est.run(episode.frames, episode.inputs, x0=None if spec.cold_start else episode.guess)
    lifted, cam, t = est.lifted, est.camera, est.timing
    N = episode.inputs.shape[1]
    true_pos = cam.positions(lifted.exposure_outputs(episode.states[::N][: episode.n_frames], episode.inputs))
    est_pos = cam.positions(lifted.exposure_outputs(result.x_post, episode.inputs))
    pictures = []
    for j, frame in enumerate(episode.frames):
        t0 = t.frame_start(j) * t.tf
        rms = float(np.sqrt(np.mean(np.sum((est_pos[j] - true_pos[j]) ** 2, axis=1))))
        caption = (f"frame {j + 1} of {episode.n_frames} | exposed {t0:.3f}-{t0 + t.exposure_steps * t.tf:.3f} s | "
                   f"{spec.label} error {rms:.2f} px RMS over the exposure")
        pictures.append(video_frame(frame, true_pos[j], saturation=cam.saturation, estimated=est_pos[j],
                                    estimate_label=f"{spec.label} estimate (a posteriori)", caption=caption))
    return pictures, t


def _encode(pictures: list[np.ndarray], suffix: str, fps: float) -> bytes:
    if suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(p) for p in pictures]
        buf = io.BytesIO()
        images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0)
        return buf.getvalue()
    try:
        import imageio.v3 as iio
    except ImportError:
        raise ImportError("an MP4 needs imageio and imageio-ffmpeg: pip install imageio imageio-ffmpeg "
                          "(or write a .gif)") from None
    return iio.imwrite("<bytes>", np.stack(pictures), extension=".mp4", fps=fps)


def episode_video(path: str, env_kwargs: dict, seed: int = 0, estimator: str = "ibe",
                  fps: float | None = None, start: str = "paper") -> int:
    """Simulate one episode and write its video to ``path`` (``.gif`` or ``.mp4``).

    Args:
        path: the video file; its suffix picks the format.
        env_kwargs: the env's arguments (the world), as for :func:`.episode.simulate`.
        seed: the episode's seed.
        start: the episode's start, as for :func:`.episode.simulate` (``"env"``: the
            episode ``blur-env simulate`` draws for the same world and seed).
        estimator: a key of :data:`~.runner.ESTIMATORS`, whose path is drawn.
        fps: video frames per second (None: the camera's real rate ``1 / (N Tf)``, 2.5
            for N = 400 at 1 ms).

    Returns:
        The number of video frames (one per camera frame).

    Raises:
        ValueError: another suffix, an unknown estimator, ``fps`` not > 0.
        ImportError: the encoder for the suffix is missing.
        OSError: the file cannot be written.
    """
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"video {path!r}: the suffix must be one of {', '.join(VIDEO_SUFFIXES)}")
    if fps is not None:
        fps = number("episode_video: fps", fps, positive=True)
    pictures, t = _pictures(simulate(env_kwargs, seed, start=start), estimator)
    if fps is None:
        fps = 1.0 / (t.frame_steps * t.tf)
    atomic_write_bytes(path, _encode(pictures, suffix, fps))
    return len(pictures)
