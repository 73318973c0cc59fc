"""Pictures of frames with the true path overlaid, drawn with numpy alone (uint8 RGB)."""

from __future__ import annotations

import numpy as np

from .validation import real_array

__all__ = ["frame_picture"]

_MIN_ROWS = 64


def frame_picture(frame, positions=None, saturation: float | None = None) -> np.ndarray:
    """An (h, w, 3) uint8 picture of ``frame`` (H, W) with the path ``positions`` (Ne, 2) in red:
    the env's ``render()``. A picture with an estimate beside the truth, a legend and a
    caption is :func:`blur_env.video.video_frame`'s.

    A row sensor is stretched to 64 rows and its path drawn with time running down the
    picture, so the streak's history reads at a glance; a 2-D frame gets the path points.

    Returns:
        The (h, w, 3) uint8 picture, ``h = H`` stretched to at least 64 rows.

    Raises:
        InvalidInputError: ``frame`` or ``positions`` hold something not real.
        ValueError: ``frame`` is not 2-D or not finite, ``positions`` not finite (Ne, 2).
    """
    Y = real_array("frame_picture: frame", frame)
    if Y.ndim != 2 or Y.size == 0:
        raise ValueError(f"frame_picture: frame must be a non-empty (H, W) array, got shape {Y.shape}")
    H, W = Y.shape
    lo = float(np.min(Y))
    hi = float(np.max(Y)) if saturation is None else float(min(np.max(Y), saturation))
    grey = np.clip((Y - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.zeros_like(Y)
    reps = max(1, -(-_MIN_ROWS // H))
    grey = np.repeat(grey, reps, axis=0)
    rgb = np.repeat((grey * 255).astype(np.uint8)[:, :, None], 3, axis=2)
    _draw(rgb, positions, "positions", (255, 40, 40), H, W, reps)
    return rgb


def _draw(rgb: np.ndarray, positions, name: str, color: tuple, H: int, W: int, reps: int) -> None:
    """Paint the path ``positions`` (Ne, 2) into ``rgb`` in ``color`` (nothing for None)."""
    if positions is None or len(positions) == 0:
        return
    pos = real_array(f"frame_picture: {name}", positions)
    if pos.ndim != 2 or pos.shape[1] != 2:
        raise ValueError(f"frame_picture: {name} must be (Ne, 2), got shape {pos.shape}")
    # clipped before the cast: a far-off point must not overflow int64 (it is dropped below)
    cols = np.rint(np.clip(pos[:, 0], -1, W)).astype(np.int64)
    if H == 1:
        rows = (np.arange(len(pos)) * rgb.shape[0]) // len(pos)
    else:
        rows = np.rint(np.clip(pos[:, 1], -1, H)).astype(np.int64) * reps + reps // 2
    keep = (cols >= 0) & (cols < W) & (rows >= 0) & (rows < rgb.shape[0])
    rgb[rows[keep], cols[keep]] = color
