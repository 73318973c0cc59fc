"""Stray-light patterns that are not one Gaussian (eq. 34 generalized), as (H, W) arrays.

Each helper returns a fresh float array of shape ``(H, W)`` in counts per frame, the unit of
:attr:`StrayLight.peak <blur_env.kernel.StrayLight>`: pass it as ``Camera(stray_light=...)``
and it is added to every frame. Pixel (row r, column c) has coordinate
``eta = (eta_x, eta_y) = (c, r)``, the convention of :mod:`blur_env.kernel`::

    ramp:  Y_d(eta) = low + (high - low) t / (n - 1)                  t the pixel index along axis
    ring:  Y_d(eta) = d exp(-1/2 ((|eta - eta_c| - R) / w)^2)          R radius, w width, d peak

Two or more Gaussian blobs need no helper: ``Camera(stray_light=[StrayLight(...), ...])``
adds their images.
"""

from __future__ import annotations

import numbers

import numpy as np

from .errors import InvalidInputError
from .kernel import _center
from .validation import MAX_PIXELS, number, real_array

__all__ = ["ramp", "ring"]


def _shape(owner: str, shape) -> tuple[int, int]:
    """``shape`` as a pair (H, W) of positive integers, or an error naming ``owner``."""
    try:
        H, W = shape
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{owner}: shape must be a pair (H, W), got {shape!r}") from exc
    if not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in (H, W)):
        raise InvalidInputError(f"{owner}: shape must be a pair of integers (H, W), got {shape!r}")
    if H < 1 or W < 1:
        raise ValueError(f"{owner}: shape must be a non-empty sensor (H, W >= 1), got {shape!r}")
    if H * W > MAX_PIXELS:
        raise ValueError(f"{owner}: shape must have at most 2^26 = {MAX_PIXELS} pixels, got {shape!r}")
    return int(H), int(W)


def ramp(shape: tuple[int, int], low: float, high: float, axis: int = 1) -> np.ndarray:
    """A linear ramp across the sensor, in counts per frame.

    ``Y_d[r, c] = low + (high - low) * t / (n - 1)`` with ``t`` the pixel index along
    ``axis`` (``t = c`` for ``axis=1``, ``t = r`` for ``axis=0``) and ``n = shape[axis]``:
    ``low`` at the first pixel centre, ``high`` at the last, constant across the other axis.
    With a single pixel along ``axis`` (``n = 1``) the ramp is ``low`` everywhere.

    Args:
        shape: sensor (H, W) in pixels.
        low: counts per frame at the first pixel along ``axis`` (>= 0).
        high: counts per frame at the last pixel along ``axis`` (>= 0; below ``low`` for a
            falling ramp).
        axis: 1 along eta_x (columns: the row sensor's direction), 0 along eta_y (rows).

    Returns:
        (H, W) float array.

    Raises:
        InvalidInputError: an argument of the wrong kind (a string, a bool, a float axis).
        ValueError: an empty or too large shape (at most 2^26 pixels), a negative or
            non-finite level, an axis other than 0 or 1.
    """
    H, W = _shape("ramp", shape)
    lo = number("ramp: low", low, nonnegative=True)
    hi = number("ramp: high", high, nonnegative=True)
    if isinstance(axis, bool) or not isinstance(axis, numbers.Integral):
        raise InvalidInputError(f"ramp: axis must be 0 (rows, eta_y) or 1 (columns, eta_x), got {axis!r}")
    if axis not in (0, 1):
        raise ValueError(f"ramp: axis must be 0 (rows, eta_y) or 1 (columns, eta_x), got {axis!r}")
    n = (H, W)[axis]
    t = np.arange(n, dtype=float) / (n - 1) if n > 1 else np.zeros(1)
    profile = lo + (hi - lo) * t
    line = profile[:, None] if axis == 0 else profile[None, :]
    return np.broadcast_to(line, (H, W)).astype(float)  # a fresh, writable copy


def ring(shape: tuple[int, int], center, radius: float, width: float, peak: float) -> np.ndarray:
    """A Gaussian ring (a halo, a ghost reflection), in counts per frame.

    ``Y_d(eta) = peak * exp(-1/2 ((|eta - center| - radius) / width)^2)``, evaluated at the
    pixel centres ``eta = (c, r)``. On a row sensor (H = 1) through the ring's centre it is
    two bumps at ``eta_x = center_x -+ radius``; ``radius = 0`` is a round Gaussian blob.

    Args:
        shape: sensor (H, W) in pixels.
        center: (eta_x, eta_y) of the ring's centre in pixel coordinates (may lie off the sensor).
        radius: R, the ring's radius in pixels (>= 0).
        width: w, the Gaussian standard deviation of the ring's cross-section in pixels (> 0).
        peak: d, the counts per frame on the ring's crest (> 0).

    Returns:
        (H, W) float array.

    Raises:
        InvalidInputError: an argument of the wrong kind (a string, a bool, a complex number).
        ValueError: an empty or too large shape (at most 2^26 pixels), a non-finite centre,
            a negative radius, a width or peak that is not positive and finite.
    """
    H, W = _shape("ring", shape)
    c = _center(real_array("ring: center", center, finite=False), "ring: center")
    R = number("ring: radius", radius, nonnegative=True)
    w = number("ring: width", width, positive=True)
    d = number("ring: peak", peak, positive=True)
    dx = np.arange(W, dtype=float) - c[0]
    dy = np.arange(H, dtype=float) - c[1]
    dist = np.hypot(dx[None, :], dy[:, None])
    with np.errstate(over="ignore", under="ignore"):  # a pixel far off the crest is exactly 0
        return d * np.exp(-0.5 * ((dist - R) / w) ** 2)
