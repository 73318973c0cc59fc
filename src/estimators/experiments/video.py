"""An episode as a video: one video frame per camera frame, the true path (red) and an
estimator's a posteriori path (cyan) over each frame.

GIF needs Pillow (matplotlib's dependency); MP4 needs ``imageio`` with ``imageio-ffmpeg``.
The file is written atomically.
"""

from __future__ import annotations

import io
import os

import numpy as np

from blur_env.files import atomic_write_bytes
from blur_env.picture import frame_picture

from .episode import Episode, estimator_model, simulate
from .runner import ESTIMATORS, check_names

__all__ = ["VIDEO_SUFFIXES", "episode_pictures", "episode_video"]

VIDEO_SUFFIXES = (".gif", ".mp4")


def episode_pictures(episode: Episode, estimator: str = "ibe") -> list[np.ndarray]:
    """One (h, w, 3) uint8 picture per frame: the frame, its true and estimated paths."""
    (estimator,) = check_names([estimator], ESTIMATORS, "estimator")
    model = estimator_model(episode.env_kwargs)
    est = ESTIMATORS[estimator].build(model)
    result = est.run(episode.frames, episode.inputs, x0=None if ESTIMATORS[estimator].cold_start else episode.guess)
    lifted, cam = est.lifted, est.camera
    N = episode.inputs.shape[1]
    true_pos = cam.positions(lifted.exposure_outputs(episode.states[::N][: episode.n_frames], episode.inputs))
    est_pos = cam.positions(lifted.exposure_outputs(result.x_post, episode.inputs))
    return [frame_picture(f, true_pos[j], cam.saturation, estimated=est_pos[j]) for j, f in enumerate(episode.frames)]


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


def episode_video(path: str, env_kwargs: dict, seed: int = 0, estimator: str = "ibe", fps: float = 2.5) -> int:
    """Simulate one episode and write its video to ``path`` (``.gif`` or ``.mp4``).

    ``fps`` defaults to the camera's real rate (2.5 frames/s for N = 400 at 1 ms).

    Returns:
        The number of video frames.

    Raises:
        ValueError: another suffix, or an unknown estimator.
        ImportError: the encoder for the suffix is missing.
        OSError: the file cannot be written.
    """
    suffix = os.path.splitext(path)[1].lower()
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"video {path!r}: the suffix must be one of {', '.join(VIDEO_SUFFIXES)}")
    pictures = episode_pictures(simulate(env_kwargs, seed), estimator)
    atomic_write_bytes(path, _encode(pictures, suffix, fps))
    return len(pictures)
