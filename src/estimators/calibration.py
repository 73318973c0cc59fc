"""Kernel calibration (Sec. II-B): fit eq. 3 to still frames (y = 0).

The paper holds the mirror still and takes ``Psi = Y / Te``, averaging exposures to
reduce noise; the Gaussian (peak a, centre eta0, covariance Sigma) is the best fit.
Here: average the frames, subtract the background, divide by Te, and fit by
Gauss-Newton on (log a, eta0, the Cholesky factor of Sigma) from moment estimates.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from blur_env.errors import InvalidInputError
from blur_env.kernel import GaussianKernel
from blur_env.validation import number

from .base import _float_array

__all__ = ["calibrate_kernel"]


def calibrate_kernel(
    frames, exposure_time: float, background: float = 0.0, *, diagonal: bool = False
) -> GaussianKernel:
    """Fit a :class:`GaussianKernel` to still frames (F, H, W) or one frame (H, W).

    Args:
        frames: still frames of the spot at rest (counts).
        exposure_time: Te in seconds (``Ne * Tf``): the kernel peak is per second.
        background: the sensor's background level (counts), subtracted first.
        diagonal: fit a diagonal covariance only.

    Returns:
        The fitted kernel: centre, covariance and peak (counts per second).

    Raises:
        InvalidInputError: frames not real numbers, or a number argument of the wrong kind.
        ValueError: frames of the wrong shape, a non-positive exposure time, or no light.
    """
    F = _float_array("frames", frames)
    if F.ndim == 2:
        F = F[None]
    if F.ndim != 3 or F.shape[0] < 1:
        raise ValueError(f"frames must have shape (F, H, W) or (H, W), got {np.shape(frames)}")
    exposure_time = number("exposure_time", exposure_time, positive=True)
    background = number("background", background)
    if not isinstance(diagonal, (bool, np.bool_)):
        raise InvalidInputError(f"diagonal must be True or False, got {diagonal!r}")
    mean = np.nanmean(F, axis=0) - background
    psi = mean / exposure_time
    H, W = psi.shape
    rows, cols = np.mgrid[0:H, 0:W].astype(float)
    ok = np.isfinite(psi)
    w = np.where(ok, np.clip(psi, 0.0, None), 0.0)
    total = w.sum()
    if total <= 0:
        raise ValueError("frames hold no light above the background: nothing to calibrate")
    cx, cy = (w * cols).sum() / total, (w * rows).sum() / total
    sxx = max((w * (cols - cx) ** 2).sum() / total, 0.25)
    syy = max((w * (rows - cy) ** 2).sum() / total, 0.25) if H > 1 else 1.0
    peak0 = float(np.max(psi))
    one_row = H == 1

    def unpack(p):
        a, x0, y0, l11, l21, l22 = np.exp(p[0]), p[1], p[2], np.exp(p[3]), p[4], np.exp(p[5])
        if diagonal or one_row:
            l21 = 0.0
        Lc = np.array([[l11, 0.0], [l21, l22]])
        return a, x0, y0, Lc @ Lc.T

    def model(p):
        a, x0, y0, S = unpack(p)
        Si = np.linalg.inv(S)
        dx, dy = cols - x0, rows - y0
        q = Si[0, 0] * dx * dx + 2 * Si[0, 1] * dx * dy + Si[1, 1] * dy * dy
        return a * np.exp(-0.5 * q)

    def resid(p):
        return (model(p) - psi)[ok]

    p0 = np.array([np.log(peak0), cx, cy, 0.5 * np.log(sxx), 0.0, 0.5 * np.log(syy)])
    if one_row:
        # a row sensor sees the kernel's row through its centre: eta_y0 and sigma_y stay put
        fixed = p0.copy()

        def resid_row(q):
            p = fixed.copy()
            p[[0, 1, 3]] = q
            return resid(p)

        sol = least_squares(resid_row, p0[[0, 1, 3]], method="lm")
        p = fixed.copy()
        p[[0, 1, 3]] = sol.x
    else:
        sol = least_squares(resid, p0, method="lm")
        p = sol.x
    a, x0, y0, S = unpack(p)
    if one_row:
        return GaussianKernel(sigma=float(np.sqrt(S[0, 0])), peak=a, center=(x0, 0.0))
    if diagonal:
        return GaussianKernel(sigma=(float(np.sqrt(S[0, 0])), float(np.sqrt(S[1, 1]))), peak=a, center=(x0, y0))
    return GaussianKernel(sigma=S, peak=a, center=(x0, y0))
