"""Kernel calibration (Sec. II-B): fit eq. 3 to still frames (y = 0).

The paper holds the mirror still and takes ``Psi = Y / Te``, averaging exposures to
reduce noise; the Gaussian (peak a, centre eta0, covariance Sigma) is the best fit.
Here: average the frames, subtract the background, divide by Te, and fit by
Levenberg-Marquardt on (log a, eta0, the Cholesky factor of Sigma) from moment estimates.

The fit runs on the frame scaled to a unit peak (the peak is scaled back at the end), so
that frames of any brightness fit alike; NaN and inf pixels are ignored, as the
estimators ignore them.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import least_squares

from blur_env.errors import InvalidInputError
from blur_env.kernel import GaussianKernel
from blur_env.validation import number

from .base import _float_array

__all__ = ["calibrate_kernel"]

#: Samples a Gaussian's centre and spread need along each axis of the sensor.
MIN_PIXELS_PER_AXIS = 3
#: A spot must stand out of the frame's noise by this many noise standard deviations
#: (plus ``sqrt(2 ln n)``, what the largest of ``n`` pixels of pure noise reaches).
SPOT_MARGIN = 3.0
_BAD_RESIDUAL = 1e100  # a residual that cannot be formed (an overflowing trial step): rejected


def _mean_frame(F: np.ndarray) -> np.ndarray:
    """The mean over frames of each pixel's finite values (NaN where it has none), without
    overflow: the frames are scaled to at most 1 before the sum."""
    finite = np.isfinite(F)
    count = finite.sum(axis=0)
    vals = np.where(finite, F, 0.0)
    scale = float(np.max(np.abs(vals), initial=0.0))
    if scale == 0.0:
        total = vals.sum(axis=0)
    else:
        total = (vals / scale).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count
    if scale:
        mean *= scale
    return np.where(count > 0, mean, np.nan)


def _noise(psi: np.ndarray, ok: np.ndarray) -> float:
    """The pixel noise's standard deviation, from the median absolute second difference of
    three neighbouring finite pixels along a row or column (``sqrt(6)`` noise standard
    deviations for white noise; a smooth spot, whose curvature is small, barely moves it)."""
    parts = []
    for a, m in ((psi, ok), (psi.T, ok.T)):
        if a.shape[1] >= 3:
            d2 = a[:, 2:] - 2.0 * a[:, 1:-1] + a[:, :-2]
            parts.append(np.abs(d2[m[:, 2:] & m[:, 1:-1] & m[:, :-2]]))
    d = np.concatenate(parts) if parts else np.zeros(0)
    if d.size == 0:
        return 0.0
    return float(1.4826 * np.median(d) / math.sqrt(6.0))


def calibrate_kernel(
    frames, exposure_time: float, background: float = 0.0, *, diagonal: bool = False
) -> GaussianKernel:
    """Fit a :class:`GaussianKernel` to still frames (F, H, W) or one frame (H, W).

    Args:
        frames: still frames of the spot at rest (counts); NaN and inf pixels are ignored
            (a pixel counts with the frames in which it is finite).
        exposure_time: Te in seconds (``Ne * Tf``): the kernel peak is per second.
        background: the sensor's background level (counts), subtracted first.
        diagonal: fit a diagonal covariance only.

    Returns:
        The fitted kernel: centre, covariance and peak (counts per second).

    Raises:
        InvalidInputError: frames not real numbers, or a number argument of the wrong kind.
        ValueError: frames of the wrong shape; too few pixels to fit (at least 3 along each
            axis of the sensor, ``W >= 3`` for a row sensor, and at least as many finite
            pixels as fitted parameters: 3 for a row sensor, 5 diagonal, 6 otherwise); a
            non-positive exposure time; ``background`` or ``exposure_time`` such that the
            rates ``(frames - background) / exposure_time`` leave the float range; no light
            above the background; no spot (no pixel stands out of the rest); or a fit that
            fails.
    """
    F = _frames(frames)
    exposure_time = number("exposure_time", exposure_time, positive=True)
    background = number("background", background)
    if not isinstance(diagonal, (bool, np.bool_)):
        raise InvalidInputError(f"diagonal must be True or False, got {diagonal!r}")
    one_row = F.shape[1] == 1
    # the fitted parameters of (log a, eta_x0, eta_y0, log l11, l21, log l22): a row sensor
    # sees the kernel's row through its centre, so eta_y0 and sigma_y stay put
    free = [0, 1, 3] if one_row else ([0, 1, 2, 3, 5] if diagonal else [0, 1, 2, 3, 4, 5])
    psi, ok, top = _relative_rates(F, background, len(free))
    rate = top / exposure_time  # counts per second of the brightest pixel
    if not math.isfinite(rate):
        raise ValueError(
            f"exposure_time={exposure_time!r} is too short: the peak rate (frames - background) / "
            f"exposure_time = {top:g} / {exposure_time:g} leaves the float range"
        )
    _check_spot(psi, ok, top)
    p = _fit(psi, ok, free, tied=diagonal or one_row)
    with np.errstate(over="ignore", invalid="ignore"):
        a, x0, y0, S = _unpack(p, tied=diagonal or one_row)
        peak = a * rate
    if not (np.isfinite(peak) and peak > 0 and np.all(np.isfinite(S)) and np.isfinite(x0) and np.isfinite(y0)):
        raise ValueError(
            f"calibrate_kernel: the Gaussian fit failed (peak {peak!r}, covariance {S.tolist()}): "
            "the frames do not look like one spot"
        )
    if one_row:
        return GaussianKernel(sigma=float(np.sqrt(S[0, 0])), peak=peak, center=(x0, 0.0))
    if diagonal:
        return GaussianKernel(sigma=(float(np.sqrt(S[0, 0])), float(np.sqrt(S[1, 1]))), peak=peak, center=(x0, y0))
    return GaussianKernel(sigma=S, peak=peak, center=(x0, y0))


def _frames(frames) -> np.ndarray:
    """The frames as a float (F, H, W) array with enough pixels along each axis to fit."""
    F = _float_array("frames", frames)
    if F.ndim == 2:
        F = F[None]
    if F.ndim != 3 or F.shape[0] < 1:
        raise ValueError(f"frames must have shape (F, H, W) or (H, W), got {np.shape(frames)}")
    _, H, W = F.shape
    if W < MIN_PIXELS_PER_AXIS or (H != 1 and H < MIN_PIXELS_PER_AXIS):
        raise ValueError(
            f"frames must have at least {MIN_PIXELS_PER_AXIS} pixels along each axis of the sensor "
            f"(a row sensor: W >= {MIN_PIXELS_PER_AXIS}) to fit a Gaussian's centre and spread, "
            f"got frames of shape {np.shape(frames)}"
        )
    return F


def _relative_rates(F: np.ndarray, background: float, n_free: int) -> tuple[np.ndarray, np.ndarray, float]:
    """``(psi, ok, top)``: the mean frame less the background relative to its brightest
    pixel (``psi <= 1``, zero where no frame has a finite value), which pixels have one
    (``ok``), and the brightest pixel's counts above the background (``top > 0``)."""
    with np.errstate(over="ignore", invalid="ignore"):
        mean = _mean_frame(F)
        ok = np.isfinite(mean)
        d = mean - background
    if int(ok.sum()) < n_free:
        raise ValueError(
            f"frames must have at least {n_free} finite pixels to fit the kernel's "
            f"{n_free} parameters, got {int(ok.sum())} (NaN and inf pixels are ignored)"
        )
    if not np.all(np.isfinite(d[ok])):
        raise ValueError(
            f"background={background!r} puts frames - background beyond the float range"
        )
    d = np.where(ok, d, 0.0)
    top = float(np.max(d[ok]))
    if not top > 0:
        raise ValueError("frames hold no light above the background: nothing to calibrate")
    return d / top, ok, top


def _check_spot(psi: np.ndarray, ok: np.ndarray, top: float) -> None:
    """A spot must stand out of the frame's noise (:data:`SPOT_MARGIN`), else ValueError."""
    rest = float(np.median(psi[ok]))
    noise = _noise(psi, ok)
    threshold = (SPOT_MARGIN + math.sqrt(2.0 * math.log(max(int(ok.sum()), 2)))) * noise
    if not 1.0 - rest > threshold:
        raise ValueError(
            "frames hold no spot: no pixel stands out of the rest (the brightest is "
            f"{(1.0 - rest) * top:g} counts above the median, the pixel noise {noise * top:g} counts)"
        )


def _cholesky_factor(p: np.ndarray, tied: bool) -> tuple:
    """``(a, x0, y0, l11, l21, l22)`` of parameters ``p``; ``tied``: no correlation (l21 0)."""
    a, x0, y0, l11, l21, l22 = np.exp(p[0]), p[1], p[2], np.exp(p[3]), p[4], np.exp(p[5])
    return a, x0, y0, l11, 0.0 if tied else l21, l22


def _unpack(p: np.ndarray, tied: bool) -> tuple:
    """``(a, x0, y0, Sigma)`` of parameters ``p`` (``Sigma = L L^T``)."""
    a, x0, y0, l11, l21, l22 = _cholesky_factor(p, tied)
    Lc = np.array([[l11, 0.0], [l21, l22]])
    return a, x0, y0, Lc @ Lc.T


def _fit(psi: np.ndarray, ok: np.ndarray, free: list, tied: bool) -> np.ndarray:
    """Levenberg-Marquardt on the ``free`` parameters from the frame's moments: all six
    parameters, the others at their moment estimates."""
    H, W = psi.shape
    rows, cols = np.mgrid[0:H, 0:W].astype(float)
    w = np.where(ok, np.clip(psi, 0.0, None), 0.0)
    total = w.sum()
    cx, cy = (w * cols).sum() / total, (w * rows).sum() / total
    sxx = max((w * (cols - cx) ** 2).sum() / total, 0.25)
    syy = max((w * (rows - cy) ** 2).sum() / total, 0.25) if H > 1 else 1.0
    rc, cc, target = rows[ok], cols[ok], psi[ok]
    p0 = np.array([0.0, cx, cy, 0.5 * np.log(sxx), 0.0, 0.5 * np.log(syy)])

    def resid(q):
        p = p0.copy()
        p[free] = q
        with np.errstate(over="ignore", invalid="ignore", divide="ignore", under="ignore"):
            a, x0, y0, l11, l21, l22 = _cholesky_factor(p, tied)
            # Sigma^-1 = L^-T L^-1 with L = [[l11, 0], [l21, l22]]: u = L^-1 (eta - eta0)
            dx, dy = cc - x0, rc - y0
            u = dx / l11
            v = (dy - l21 * u) / l22
            r = a * np.exp(-0.5 * (u * u + v * v)) - target
        r[~np.isfinite(r)] = _BAD_RESIDUAL
        return r

    try:
        sol = least_squares(resid, p0[free], method="lm")
    except (ValueError, np.linalg.LinAlgError) as exc:  # pragma: no cover - scipy's own checks
        raise ValueError(f"calibrate_kernel: the Gaussian fit failed ({exc})") from None
    p = p0.copy()
    p[free] = sol.x
    return p
