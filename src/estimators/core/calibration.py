"""Kernel calibration (Sec. II-B): fit eq. 3 to still frames (y = 0).

The paper holds the mirror still and takes ``Psi = Y / Te``, averaging exposures to
reduce noise; the Gaussian (peak a, centre eta0, covariance Sigma) is the best fit.
Here: average the frames, subtract the background, divide by Te, and fit by
Levenberg-Marquardt on (log a, eta0, the Cholesky factor of Sigma) from moment estimates.

The fit runs on the frame scaled to a unit peak (the peak is scaled back at the end), so
that frames of any brightness fit alike; NaN and inf pixels are ignored, as the
estimators ignore them.

- :func:`calibrate_kernel`: that Gaussian fit.
- :func:`calibrate_psf`: a :class:`~blur_env.kernel.SampledKernel` (any PSF, e.g. a
  diffraction pattern) by regularized linear least squares on the simulator's own image
  model, super-resolved from frames at known sub-pixel offsets, with the posterior
  uncertainty of every sample, of the flux and of the centre (:class:`PsfCalibration`;
  docs/optics.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse
from scipy.linalg import cho_solve, lapack
from scipy.optimize import least_squares, nnls

from blur_env.camera import Camera
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.kernel import (
    MAX_OVERSAMPLING,
    SAMPLING_MODES,
    GaussianKernel,
    SampledKernel,
    spline_integrals,
    spline_operator,
)
from blur_env.noise import variance_coefficients
from blur_env.validation import integer, number, real_array, warn_model

from .base import _float_array

__all__ = ["PsfCalibration", "calibrate_kernel", "calibrate_psf"]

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


# --- sampled PSFs from still frames ---------------------------------------------------------------

#: The largest PSF table calibrate_psf solves for (samples): its normal equations are dense
#: (n x n), factored and inverted once; 65 x 65 samples take seconds and 140 MB. The default
#: table (``size=None``) stays within 45 x 45 (about a second).
MAX_PSF_UNKNOWNS = 65 * 65
DEFAULT_MAX_PSF_UNKNOWNS = 45 * 45
#: The default table's margin beyond the last pixel that stands out of the noise (pixels).
PSF_MARGIN = 2.0
#: A ring of pixels about the spot whose mean light stands out of the noise by this many of
#: its standard deviations belongs to the spot (what the default ``size`` covers).
PSF_SIGNAL_SIGMAS = 4.0
#: The default strength alpha of the smoothness prior (``regularization=None``), relative to
#: the data's information: pixel-integrated frames at known offsets (a super-resolved table,
#: whose finest sub-pixel frequencies pixel integration barely passes) take 3e-3; the rest
#: (point sampling, or one position at o = 1: well posed, the prior only damps the noise of
#: the dark wings, and a stronger one blunts a sharp, undersampled core) 1e-4.
DEFAULT_PSF_REGULARIZATION = {"integrated": 3e-3, "other": 1e-4}
#: The kernel's table keeps the samples above this many of their standard deviations (the
#: rest, noise in the dark wings, are 0). A trade: 1.5 keeps 7 % of the pure-noise samples,
#: a pedestal of 0.13 std each (clipping at 0 would leave 0.4: the kernel's second moments
#: inflate), but drops the faint wings too: 7 % of the light of docs/optics.md's obstructed,
#: aberrated pupil (1 drops 3 %, 0 adds 7 % of noise; 3 drops a tenth and doubles the error of
#: the frames it renders). ``PsfCalibration.flux`` is the light, not ``kernel.flux``.
DEFAULT_PSF_THRESHOLD = 1.5
#: The largest oversampling calibrate_psf picks by itself (``oversampling=None``).
MAX_DEFAULT_OVERSAMPLING = 4
#: Offsets resolve an oversampling when the smallest singular value of their sub-pixel phase
#: matrix (:func:`_phases_covered`) exceeds this share of its largest: only offsets that
#: exactly repeat or line up fail (16 random ones at o = 4: above 1e-5 in 999 draws of 1000).
PHASE_RANK_RTOL = 1e-6
#: A table sample whose geometric coverage (its information at unit weights) is below this
#: share of the median sample's is "unseen" (beyond the frames or under masked pixels) ...
PSF_SEEN_SHARE = 0.5
#: ... and its smoothness prior weighs at least this share of the least informed seen
#: sample's information, so that the prior, not round-off, decides it (its std says so).
PSF_PRIOR_FLOOR = 0.1
#: The squared residuals of pixels that keep less than this share of their noise variance
#: (high leverage: the table fits them almost exactly) are left out of the noise fit.
MIN_RESIDUAL_SHARE = 0.1
#: Iterations of the reweighted noise fit (``Var r^2 = 2 Var(r)^2``: weights from the last).
NOISE_FIT_ITERATIONS = 8


@dataclass(frozen=True, eq=False)
class PsfCalibration:
    """A PSF measured from still frames (:func:`calibrate_psf`) or from streaks along known
    paths (:func:`estimators.sysid.psf.psf_from_streaks`), with its uncertainty.

    Attributes:
        kernel: the :class:`~blur_env.kernel.SampledKernel` to give a Camera: ``table``
            with the samples below ``threshold`` standard deviations (noise in the dark
            wings) set to 0, its ``flux`` the integral of that table (so that the kernel is
            the spline through it: its core as fitted), its ``origin`` at that table's
            centroid and its ``center`` where the fit put it: the kernel renders the fitted
            frames and its centroid is its centre, the rest position as its own table
            measures it (within ``center_std`` of ``center``).
        table: (h, w) the estimated PSF at the table's samples, counts per second per
            pixel area (Psi at the sample points; not clipped: unbiased where the prior does
            not act).
        std: (h, w) the standard deviation of each sample of ``table`` (the posterior's,
            see :func:`calibrate_psf`).
        flux: the integral of the estimated PSF ``table`` (counts per second): the light on
            the table, unbiased (``kernel.flux`` leaves out the samples below the threshold).
        flux_std: its standard deviation.
        center: (2,) eta0, the measured rest position: the centroid of ``table``, pixels.
        center_std: (2,) its standard deviation.
        oversampling: samples per pixel.
        regularization: the smoothness prior's strength used.
        noise: ``(c0, c1)``: the pixel variance ``c0 + c1 E`` (counts^2, ``E`` the expected
            counts) the fit weighted by: the camera's, or estimated from the frames.
        chi2: the weighted residual sum of squares per degree of freedom (about 1 when the
            noise model and the PSF's table describe the frames).
        frames: how many frames were used.
    """

    kernel: SampledKernel
    table: np.ndarray
    std: np.ndarray
    flux: float
    flux_std: float
    center: np.ndarray
    center_std: np.ndarray
    oversampling: int
    regularization: float
    noise: tuple
    chi2: float
    frames: int


def _axis_operator(n: int, t: np.ndarray, oversampling: int, mode: str) -> np.ndarray:
    """``A`` (..., P, n): the value at points ``t`` (..., P) (sample units) of the cubic spline
    through ``n`` samples, per unit sample: ``spline(T)(t) = A @ T``.

    The renderer's own interpolant (:func:`blur_env.kernel.spline_operator`: B-spline
    coefficients ``c = P^-1 T`` with zero coefficients beyond the table, as
    :class:`~blur_env.kernel.SampledKernel` renders), point-sampled or, ``"integrated"``, the
    mean over the unit pixel centred at ``t``.
    """
    return spline_operator(n, t, oversampling, mode)


def _axis_integrals(n: int, oversampling: int) -> tuple[np.ndarray, np.ndarray]:
    """``(i0, i1)`` (n,): the integral over the line (pixels) of each sample's cardinal spline,
    and of its position in sample units (:func:`blur_env.kernel.spline_integrals`)."""
    return spline_integrals(n, oversampling)


def calibrate_psf(
    frames,
    exposure_time: float,
    background,
    *,
    offsets=None,
    oversampling: int | None = None,
    size=None,
    regularization: float | None = None,
    camera: Camera | None = None,
    mode: str | None = None,
    threshold: float = DEFAULT_PSF_THRESHOLD,
    rtol: float = 1e-3,
) -> PsfCalibration:
    """A :class:`~blur_env.kernel.SampledKernel` from still frames of the spot, with its uncertainty.

    The model is the simulator's own: frame ``j`` (the spot held still at ``rest + d_j``
    for the exposure ``Te``) is, at pixel (row r, column c)::

        Y_j[r, c] = background + Te (A_y(j) T A_x(j)^T)[r, c] + noise,   Var = c0 + c1 E

    ``T`` (h, w) the PSF at the table's samples (``oversampling`` o per pixel, counts per
    second per pixel area), ``A_x(j)`` (W, w) the renderer's interpolant of each sample
    (cubic B-spline through the samples, zero coefficients beyond the table, exactly as
    :class:`~blur_env.kernel.SampledKernel` renders it) at the pixels' offsets from the spot,
    point-sampled or integrated over the pixel as ``mode`` says, ``E`` the expected counts.
    ``T`` is the maximum a posteriori estimate under a Gaussian smoothness prior, a
    Tikhonov term on the table's second differences weighted by the noise model::

        min_T  sum_j || W_j^(1/2) (Y_j - background - Te A_y T A_x^T) ||^2
               + alpha sum_k N_kk (L vec(T))_k^2

    ``N = Te^2 sum_j (A_y (x) A_x)^T W_j (A_y (x) A_x)`` the data's information on the
    samples (``W_j`` the inverse pixel variances), ``L`` the second differences along x and
    along y, each weighted by the information on its middle sample ``k``: ``alpha`` is the
    prior's weight on a sample's curvature relative to the data's weight on the sample,
    whatever its brightness (the dark wings, whose samples are known to the read noise, are
    smoothed as much as the shot-noise-limited core, in units of their own noise).
    Constants and linear ramps are not penalized, so the prior keeps the flux and the
    centroid where the information is uniform. Why this one: pixel integration passes
    almost nothing of the finest frequencies of a super-resolved grid (at o = 2, none at
    one cycle per pixel), and offsets that miss some sub-pixel phases leave combinations
    of samples unobserved: a smoothness prior is the mildest that fills them in, and
    ``regularization=None`` takes 3e-3 for a super-resolved (o > 1) table of
    pixel-integrated frames. Point sampling at offsets, and o = 1 (one position: the table
    is the mean frame, or a mild deconvolution of it), are well posed where the offsets
    cover the phases and take 1e-4, which only damps the dark wings' noise (a stronger
    prior blunts a sharp, undersampled core: -4 % of an Airy core's flux at 3e-3). Samples
    the pixels do not see (under masked pixels) weigh their prior by a tenth of the least
    informed seen sample's information (:data:`PSF_PRIOR_FLOOR`): the prior decides them,
    and their ``std`` is large. The weights use the camera's noise model (``camera``) at the
    fitted expectation (refitted once), or, without a camera, an affine variance
    ``c0 + c1 E`` fitted to the residuals (two passes; it needs at least 2 frames): each
    squared residual divided by its own expected share of the noise, ``1 - 2 h_i + g_i``
    (``h_i`` the pixel's leverage ``w_i x_i^T C x_i``, ``g_i = w_i x_i^T C N C x_i``; ``1 - h_i``
    without a prior), since the table's unknowns sit over the spot and absorb its pixels'
    noise most, then ``(c0, c1) >= 0`` by non-negative least squares, reweighted by the
    variance (``Var r^2 = 2 Var^2``). Saturated (with the camera's ADC) and non-finite pixels
    are left out.

    Offsets resolve oversampling o when they separate its aliases (:func:`_phases_covered`):
    o distinct sub-pixel positions along a row, in 2-D o^2 or more that are not all on a
    line nor too few distinct ones. The default
    oversampling drops to what the offsets resolve, with a
    :class:`~blur_env.validation.ModelWarning` on ``offsets`` (all zero: o = 1); an
    explicit one they cannot resolve is refused.

    Uncertainty: the posterior covariance ``C = (N + alpha L^T diag(N_kk) L)^-1`` (``std``
    its diagonal's root); the flux ``F = i_y^T T i_x`` (the spline's integral) and the centroid
    are linear and ratio functions of ``T``, their variances ``g^T C g`` (the centroid's by
    the delta method). Where the data determine the table, ``C ~ N^-1``; where only the
    prior does, ``std`` is the prior's (large: honest, not a measurement).

    The kernel's centre: the table's centroid (the interpolant's first moments) is put at
    the measured rest position ``center``: ``origin`` is the centroid in sample units, so
    the kernel renders exactly the fitted frames and its centroid is the rest position.

    Args:
        frames: (J, H, W) or (H, W) still frames (counts): the spot at rest, or at
            ``offsets``; NaN and inf pixels are ignored.
        exposure_time: Te (s): the table is per second.
        background: counts subtracted: a number or an (H, W) array (stray light included).
        offsets: None (every frame at the rest position), or (J, 2) (or (J, 1), along
            eta_x) known offsets of each frame's spot from the rest position, pixels (the
            mirror stepped by known angles). A row sensor (H = 1) takes offsets along eta_x
            only.
        oversampling: samples per pixel; None: 1 without offsets, with them the largest o
            with ``o^2 <= J`` (2-D sensor) or ``o <= J`` (row sensor), at most 4, that the
            offsets resolve (a ModelWarning when they resolve less). Without offsets only 1
            (one position cannot resolve the pixel).
        size: the table's extent in pixels (a number, or a pair (x, y)), on the sensor
            (every sample inside some frame); None: out to the outermost one-pixel ring
            about the spot whose mean light stands out of its noise by 4 standard
            deviations, plus 2 pixels, within the frame (and at most 45 x 45 samples).
        regularization: alpha >= 0 (0: none, if the data determine every sample); None:
            3e-3 for pixel-integrated frames at oversampling above 1, else 1e-4
            (:data:`DEFAULT_PSF_REGULARIZATION`).
        camera: the :class:`~blur_env.camera.Camera` that took the frames (its ``mode``,
            ``read_noise``, ``gain`` and ``bits``; its kernel and background are not used).
        mode: ``"point"`` or ``"integrated"``; None: the camera's, else ``"point"``.
        threshold: the kernel's table keeps the samples of ``table`` above ``threshold``
            times their ``std`` (0: only the positive ones).
        rtol: the kernel's factorization accuracy (``SampledKernel.rtol``), in (0, 1).

    Returns:
        The :class:`PsfCalibration` (``.kernel`` for a Camera). On a row sensor the table
        has one row: the camera sees the PSF's row through the spot only, and the kernel's
        ``flux`` is that of its one-row table (the renderer's convention), not the light's.

    Raises:
        InvalidInputError: an argument of the wrong kind (named).
        InvalidValueError: an argument out of range (named), before any work: frames of the
            wrong shape, offsets of another length, y offsets on a row sensor, an
            oversampling above 1 without offsets or that the offsets do not resolve, a
            table of more than 65 x 65 samples or one that reaches beyond the frames
            (``size``), a mode other than the camera's, an rtol outside (0, 1).
        ValueError: no light above the background, no spot, frames that do not determine
            the table (lower ``oversampling`` or ``size``, or raise ``regularization``), or
            fewer than 2 frames to estimate the noise without a camera.
    """
    F = _frames(frames)
    te = number("exposure_time", exposure_time, positive=True)
    J, H, W = F.shape
    # every argument is checked before any work
    bg, mode = _psf_inputs(F, background, camera, mode)
    d, stepped = _psf_offsets(offsets, J, H)
    o = _psf_oversampling(oversampling, d, stepped, J, H)
    half = None if size is None else psf_size("size", size) / 2.0
    if regularization is None:
        regularization = DEFAULT_PSF_REGULARIZATION["integrated" if o > 1 and mode == "integrated" else "other"]
    alpha = number("regularization", regularization, nonnegative=True)
    threshold = number("threshold", threshold, nonnegative=True)
    rtol = number("rtol", rtol)
    if not 0.0 < rtol < 1.0:
        raise InvalidValueError(f"rtol must be in (0, 1) (SampledKernel.rtol), got {rtol!r}", "rtol")
    if camera is None and J < 2:
        raise InvalidValueError(
            "frames: one frame cannot tell the noise from the PSF: give camera= (its noise model) or more frames",
            "frames",
        )
    data = _psf_data(F, bg, camera, mode)
    grid = _psf_grid(data, d, o, half, size)
    design = _PsfDesign(grid, d, o, data.mode, (H, W))
    estimate = data.coeffs is None
    coeffs = (data.noise0**2, 0.0) if estimate else data.coeffs
    expected = np.maximum(data.D, 0.0) + data.background  # the first weights: the frames' own counts
    passes = 3 if estimate else 2
    for k in range(passes):  # reweighted at the fitted expectation (and refitted noise)
        last = k == passes - 1
        fit = _psf_solve(design, data.D, _psf_weights(data, coeffs, expected), te, alpha, last or estimate)
        if last:
            break
        expected = fit.model + data.background
        if estimate:
            coeffs = _psf_noise_fit(data, fit, expected, _residual_share(design, fit, te), coeffs)
    return _psf_result(fit, design, grid, o, alpha, coeffs, J, rtol, threshold)


@dataclass(frozen=True)
class _PsfData:
    D: np.ndarray  # (J, H, W) frames less the background, 0 where not ok
    ok: np.ndarray  # (J, H, W) usable pixels
    background: np.ndarray | float
    mode: str
    coeffs: tuple | None  # the camera's (c0, c1), None: estimate
    noise0: float  # a robust first guess of the dark pixels' noise (counts)


def _psf_inputs(F: np.ndarray, background, camera, mode) -> tuple[np.ndarray | float, str]:
    """``(background, mode)`` checked: a number or an (H, W) array, and the sampling mode
    (the camera's when None); ``camera`` None or a Camera."""
    J, H, W = F.shape
    if isinstance(background, (list, tuple, np.ndarray)) and np.ndim(background) == 2:
        bg = real_array("background", background)
        if bg.shape != (H, W):
            raise InvalidValueError(f"background must be a number or an (H, W) = {(H, W)} array, got shape "
                                    f"{bg.shape}", "background")
    else:
        bg = number("background", background)
    if camera is not None and not isinstance(camera, Camera):
        raise InvalidInputError(f"camera must be None or a blur_env.Camera, got {camera!r}", "camera")
    if mode is None:
        mode = "point" if camera is None else camera.mode
    if not isinstance(mode, str):
        raise InvalidInputError(f"mode must be None, 'point' or 'integrated', got {mode!r}", "mode")
    if mode not in SAMPLING_MODES:
        raise InvalidValueError(f"mode must be 'point' or 'integrated', got {mode!r}", "mode")
    if camera is not None and mode != camera.mode:
        raise InvalidValueError(f"mode={mode!r} differs from the camera's mode {camera.mode!r}", "mode")
    return bg, mode


def _psf_data(F: np.ndarray, bg: np.ndarray | float, camera, mode: str) -> _PsfData:
    """The frames less the background, the usable pixels, the sampling mode and noise model
    (the arguments checked by :func:`_psf_inputs`)."""
    J, H, W = F.shape
    ok = np.isfinite(F)
    coeffs = None
    if camera is not None:
        if camera.bits is not None:
            ok &= F < camera.saturation  # a saturated pixel says only "at least this much"
        coeffs = variance_coefficients(read_noise=camera.read_noise, gain=camera.gain, bits=camera.bits)
        if coeffs == (0.0, 0.0):  # a noise-free camera: the residuals set the weights' scale
            coeffs = None
    with np.errstate(over="ignore", invalid="ignore"):
        D = np.where(ok, F - bg, 0.0)
    if not np.all(np.isfinite(D)):
        raise ValueError(f"background={bg!r} puts frames - background beyond the float range")
    if not ok.any() or not float(np.max(D[ok])) > 0:
        raise ValueError("frames hold no light above the background: nothing to calibrate")
    mean = _mean_frame(np.where(ok, D, np.nan))
    good = np.isfinite(mean)
    top = float(np.max(mean[good]))
    _check_spot(np.where(good, mean, 0.0) / top, good, top)
    noise0 = _noise(np.where(good, mean, 0.0), good) * math.sqrt(J)
    return _PsfData(D, ok, bg, mode, coeffs, max(noise0, 1e-12 * top))


def _psf_offsets(offsets, J: int, H: int) -> tuple[np.ndarray, bool]:
    """``(d, stepped)``: the (J, 2) offsets (zeros for None) and whether any was given."""
    if offsets is None:
        return np.zeros((J, 2)), False
    d = real_array("offsets", offsets)
    if d.ndim != 2 or d.shape[0] != J or d.shape[1] not in (1, 2):
        raise InvalidValueError(f"offsets must have shape (J, 2) or (J, 1) with J = {J} frames, got {d.shape}",
                                "offsets")
    if d.shape[1] == 1:
        d = np.concatenate([d, np.zeros((J, 1))], axis=1)
    if H == 1 and np.any(d[:, 1] != 0):
        raise InvalidValueError("offsets must be along eta_x only on a row sensor (H = 1): its one row sees no "
                                f"other, got eta_y offsets {d[:, 1].tolist()}", "offsets")
    if np.max(np.abs(d)) > 1e6:
        raise InvalidValueError(f"offsets must be at most 1e6 pixels, got {float(np.max(np.abs(d)))!r}", "offsets")
    return d, True


def _phases_covered(d: np.ndarray, o: int, H: int) -> bool:
    """Whether frames at offsets ``d`` (J, 2) determine a table of ``o`` samples per pixel.

    Sampling at the pixels aliases the table's frequencies ``f + p`` (cycles per pixel,
    ``p = 0 .. o - 1`` per axis) onto ``f``; an offset ``d_j`` multiplies alias ``(p, q)``
    by ``z_j^p w_j^q`` (``z_j = exp(2 pi i d_jx)``, ``w_j = exp(2 pi i d_jy)``, a common
    factor aside). The frames separate the aliases when that (J, o^2) matrix (a row sensor:
    (J, o), x only) has full rank: o distinct sub-pixel phases along a row; in 2-D at least
    o^2 offsets that separate them (all zero, repeating too few positions, or stepping x and
    y together do not). Its smallest singular value relative to the largest must exceed
    :data:`PHASE_RANK_RTOL`.
    """
    p = np.arange(o, dtype=float)
    if H == 1:
        phase = d[:, :1] * p[None, :]
    else:
        P, Q = np.meshgrid(p, p, indexing="ij")
        phase = d[:, :1] * P.reshape(1, -1) + d[:, 1:] * Q.reshape(1, -1)
    V = np.exp(2j * np.pi * phase)
    if V.shape[0] < V.shape[1]:
        return False
    sv = np.linalg.svd(V, compute_uv=False)
    return bool(sv[-1] > PHASE_RANK_RTOL * sv[0])


def _psf_oversampling(oversampling, d: np.ndarray, stepped: bool, J: int, H: int) -> int:
    """The table's samples per pixel: checked (``oversampling``) or chosen (None), so that the
    offsets resolve it (:func:`_phases_covered`; a ModelWarning when they cap the choice)."""
    if oversampling is None:
        if not stepped:
            return 1
        top = max(1, min(MAX_DEFAULT_OVERSAMPLING, J if H == 1 else math.isqrt(J)))
        o = top
        while o > 1 and not _phases_covered(d, o, H):
            o -= 1
        if o < top and not np.any(d):
            warn_model("offsets", "are all zero: every frame is at the rest position, which cannot resolve the "
                       "pixel, so the table has oversampling 1 (offsets=None says so without this warning; "
                       "give the mirror's steps if the frames were taken at other positions)")
        elif o < top:
            warn_model("offsets", f"resolve only oversampling {o} (the {J} frames would give {top}): they miss "
                       f"sub-pixel phases (too few distinct sub-pixel positions{'' if H == 1 else ', or on a line'}"
                       "); step the mirror to other sub-pixel positions for a finer table")
        return o
    o = integer("oversampling", oversampling, 1, MAX_OVERSAMPLING)
    if o > 1 and not stepped:
        raise InvalidValueError(
            f"oversampling={o} needs offsets: frames at one position see the PSF only at the pixel grid",
            "oversampling",
        )
    if o > 1 and not _phases_covered(d, o, H):
        need = f"{o} distinct sub-pixel positions along the row" if H == 1 else (
            f"{o * o} offsets at distinct sub-pixel positions, not on a line")
        raise InvalidValueError(
            f"oversampling={o} needs offsets that cover its sub-pixel phases ({need}); the offsets given "
            f"{'are all zero' if not np.any(d) else 'do not'}: lower oversampling or step the mirror to other "
            "sub-pixel positions",
            "oversampling",
        )
    return o


@dataclass(frozen=True)
class PsfGrid:
    """Where a PSF table sits: shared by :func:`calibrate_psf` and the table from streaks
    (:func:`estimators.sysid.psf.psf_from_streaks`)."""

    anchor: np.ndarray  # (2,) pixels: where sample (mx, my) sits at offset 0
    half: tuple  # (mx, my): the middle sample's index per axis
    shape: tuple  # (h, w) samples


def _psf_grid(data: _PsfData, d: np.ndarray, o: int, half, size) -> PsfGrid:
    """The table's placement and extent (module constants); ``half`` the checked ``size / 2``
    (None: the default). Every sample lies on the sensor in some frame (an explicit ``size``
    that reaches beyond the frames is refused: no pixel would see its outer samples)."""
    J, H, W = data.D.shape
    # the rest position, to a pixel: each frame's brightest (3-pixel smoothed) pixel less its offset
    smooth = data.D.copy()
    for axis in (1, 2) if H > 1 else (2,):
        smooth = (np.roll(smooth, 1, axis) + smooth + np.roll(smooth, -1, axis)) / 3.0
    flat = np.argmax(smooth.reshape(J, -1), axis=1)
    rows, cols = np.divmod(flat, W)
    anchor = np.array([np.median(cols - d[:, 0]), np.median(rows - d[:, 1])])
    anchor = np.clip(np.rint(anchor), 0, [W - 1, H - 1])
    # how far the table may reach from the anchor and still lie on the sensor (its edges at
    # -1/2 and W - 1/2) in the frame that sees that side best
    reach = np.minimum(anchor + np.max(d, axis=0), np.array([W - 1, H - 1]) - anchor - np.min(d, axis=0)) + 0.5
    if half is None:
        room = np.array([min(anchor[0], W - 1 - anchor[0]), min(anchor[1], H - 1 - anchor[1])])
        half = _default_half(data, anchor) + np.max(np.abs(d), axis=0)
        half = np.minimum(half, np.minimum(room, reach))
    m = [int(math.ceil(h * o - 1e-9)) for h in half]
    if H == 1:
        m[1] = 0
    if size is None:
        while (2 * m[0] + 1) * (2 * m[1] + 1) > DEFAULT_MAX_PSF_UNKNOWNS:  # a second's solve
            k = 0 if m[0] >= m[1] else 1
            m[k] -= 1
    n = (2 * m[0] + 1) * (2 * m[1] + 1)
    if n > MAX_PSF_UNKNOWNS:
        raise InvalidValueError(
            f"size={size!r} at oversampling {o} asks for a table of {2 * m[1] + 1} x {2 * m[0] + 1} samples, "
            f"more than {MAX_PSF_UNKNOWNS}: lower size or oversampling", "size")
    if 2 * m[0] + 1 < 3 or (H > 1 and 2 * m[1] + 1 < 3):
        raise InvalidValueError(f"size={size!r} gives a table of fewer than 3 samples per axis", "size")
    beyond = np.array(m, dtype=float) / o > reach + 1e-9
    if H == 1:
        beyond[1] = False
    if size is not None and np.any(beyond):
        k = int(np.argmax(beyond))
        raise InvalidValueError(
            f"size={size!r} reaches {m[k] / o:g} px along {'xy'[k]} from the spot's rest position, near "
            f"({anchor[0]:g}, {anchor[1]:g}), beyond the frames ({'W' if k == 0 else 'H'} = {(W, H)[k]} pixels, "
            f"at the offsets given): no pixel sees the table's outer samples. Lower size to at most "
            f"{2 * float(reach[k]):g} along {'xy'[k]}, or use frames with the spot farther from the edge", "size")
    return PsfGrid(anchor, (m[0], m[1]), (2 * m[1] + 1, 2 * m[0] + 1))


def psf_size(name: str, value) -> np.ndarray:
    """A table's extent ``value`` (a number or a pair (x, y) of pixels) as (2,), checked
    (InvalidValueError naming ``name``); shared with :func:`estimators.sysid.psf.psf_from_streaks`."""
    s = real_array(name, value)
    if s.ndim == 0:
        s = np.array([float(s), float(s)])
    if s.shape != (2,) or not np.all(s > 0) or not np.all(s <= 1e4):
        raise InvalidValueError(f"{name} must be a number or a pair (x, y) in (0, 1e4] pixels, got {value!r}", name)
    return s


def _default_half(data: _PsfData, anchor: np.ndarray) -> np.ndarray:
    """Half-widths (x, y): the outermost one-pixel ring about the anchor whose mean light stands
    out of its noise (PSF_SIGNAL_SIGMAS of the ring's mean; a ring averages many pixels, so
    faint wings count and no single noisy pixel does), plus the margin."""
    J, H, W = data.D.shape
    count = data.ok.sum(axis=0)
    rows, cols = np.mgrid[0:H, 0:W]
    ring = np.floor(np.hypot(cols - anchor[0], rows - anchor[1]) + 0.5).astype(np.int64).ravel()
    light = np.bincount(ring, data.D.sum(axis=0).ravel())
    samples = np.bincount(ring, count.ravel().astype(float))
    with np.errstate(invalid="ignore", divide="ignore"):
        z = light / (data.noise0 * np.sqrt(samples))  # the ring's light over its noise (per frame)
    lit = np.nonzero(np.nan_to_num(z) > PSF_SIGNAL_SIGMAS)[0]
    radius = float(lit.max()) if lit.size else 0.0
    return np.array([radius, radius if H > 1 else 0.0]) + PSF_MARGIN


class _PsfDesign:
    """The per-axis operators of every frame: ``E_j = Te A_y(j) T A_x(j)^T``."""

    def __init__(self, grid: PsfGrid, d: np.ndarray, o: int, mode: str, shape: tuple) -> None:
        H, W = shape
        mx, my = grid.half
        h, w = grid.shape
        # each pixel's position in the table's sample units, per frame (the spot at anchor + d_j)
        tx = mx + o * (np.arange(W)[None, :] - grid.anchor[0] - d[:, :1])
        ty = my + o * (np.arange(H)[None, :] - grid.anchor[1] - d[:, 1:])
        self.Ax = _axis_operator(w, tx, o, mode)  # (J, W, w)
        self.Ay = _axis_operator(h, ty, o, mode)  # (J, H, h)
        self.shape = (h, w)
        self.columns = np.flatnonzero(np.any(self.Ax != 0.0, axis=(0, 2)))  # the pixels any frame's table reaches

    def model(self, T: np.ndarray) -> np.ndarray:
        """(J, H, W): ``A_y(j) T A_x(j)^T`` (per second)."""
        return self.Ay @ T @ np.swapaxes(self.Ax, -1, -2)

    def normal(self, w: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(N, b)``: ``sum_j (A_y (x) A_x)^T W_j (A_y (x) A_x)`` (n, n) and its product
        with the data (n,), from the per-axis operators (no n x pixels matrix)::

            N[(a, b), (a', b')] = sum_j sum_r A_y[r, a] A_y[r, a'] G_jr[b, b'],
            G_jr = A_x^T diag(W_j[r, :]) A_x        (one BLAS product per frame and row)
        """
        h, wd = self.shape
        J, H, _ = self.Ay.shape
        cols = self.columns
        N4 = np.zeros((h * h, wd * wd))
        for j in range(J):  # frames: the rows' (w, w) products, then one product over the rows
            Ax = self.Ax[j][cols]  # (W', w): the columns the table reaches
            G = np.matmul(np.swapaxes(Ax[None, :, :] * w[j][:, cols, None], -1, -2), Ax)  # (H, w, w)
            My = (self.Ay[j][:, :, None] * self.Ay[j][:, None, :]).reshape(H, h * h)
            N4 += My.T @ G.reshape(H, wd * wd)
        N = N4.reshape(h, h, wd, wd).transpose(0, 2, 1, 3).reshape(h * wd, h * wd)
        b = np.einsum("jra,jrc,jcb->ab", self.Ay, w * D, self.Ax).reshape(-1)
        return N, b

    def coverage(self, ok: np.ndarray) -> np.ndarray:
        """(n,): each sample's information at unit weights on the usable pixels ``ok``
        (J, H, W), ``sum_j sum_(r, c) ok A_y[r, a]^2 A_x[c, b]^2``: how well the pixels see
        it, whatever the noise (0 beyond the frames and under masked pixels)."""
        return np.einsum("jra,jrc,jcb->ab", self.Ay**2, ok.astype(float), self.Ax**2).reshape(-1)

    def leverage(self, w: np.ndarray, C: np.ndarray, scale: float) -> np.ndarray:
        """(J, H, W): each pixel's leverage ``h_i = scale w_i x_i^T C x_i`` (the diagonal of
        the hat matrix ``X C X^T W`` of the fit with covariance ``C``; ``x_i`` the pixel's
        row of ``A_y (x) A_x``), contracted through the per-axis operators: per frame one
        product ``A_y C`` (the rows the table reaches), then the rows' and columns' pairs."""
        h, wd = self.shape
        J, H, W = w.shape
        C4 = C.reshape(h, wd * h * wd)
        out = np.zeros((J, H, W))
        for j in range(J):  # frames: one (rows x n) x (n x n) product each
            rows = np.flatnonzero(np.any(self.Ay[j] != 0.0, axis=1))
            cols = np.flatnonzero(np.any(self.Ax[j] != 0.0, axis=1))
            Ay, Ax = self.Ay[j][rows], self.Ax[j][cols]  # (H', h), (W', w)
            Q = (Ay @ C4).reshape(len(rows), wd, h, wd)  # [r, b, a', b']
            G = np.einsum("rbad,ra->rbd", Q, Ay)  # (H', w, w): x_r^T C x_r per row, before the columns
            quad = np.einsum("cb,rbc->rc", Ax, G @ Ax.T)  # (H', W')
            out[j][np.ix_(rows, cols)] = quad
        return scale * w * out


def _smoothness(h: int, w: int, info: np.ndarray) -> sparse.csr_matrix:
    """``L^T diag(info at each difference's middle sample) L`` (n, n, sparse): the table's
    second differences along x and along y, each weighted by the data's information ``info``
    (n,) on its middle sample."""
    n = h * w
    idx = np.arange(n).reshape(h, w)
    rows, cols, vals, mids = [], [], [], []
    k = 0
    for mid, lo, hi in ((idx[:, 1:-1], idx[:, :-2], idx[:, 2:]), (idx[1:-1, :], idx[:-2, :], idx[2:, :])):
        m = mid.size
        if m == 0:
            continue
        r = k + np.arange(m)
        rows += [r, r, r]
        cols += [lo.ravel(), mid.ravel(), hi.ravel()]
        vals += [np.ones(m), -2.0 * np.ones(m), np.ones(m)]
        mids.append(mid.ravel())
        k += m
    if k == 0:
        return sparse.csr_matrix((n, n))
    L = sparse.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(k, n))
    Wd = sparse.diags(info[np.concatenate(mids)])
    return sparse.csr_matrix(L.T @ Wd @ L)


def _prior_information(info: np.ndarray, coverage: np.ndarray) -> np.ndarray:
    """The information each sample's smoothness prior is weighted by: the data's ``info``
    (n,), floored for the samples the pixels do not see (``coverage`` below
    :data:`PSF_SEEN_SHARE` of the median: beyond the frames, under masked pixels) at
    :data:`PSF_PRIOR_FLOOR` of the least informed seen sample's (a bright core's: the floor
    never binds on a seen sample), so that the prior decides them, with an honest, large
    std, rather than round-off."""
    seen = coverage >= PSF_SEEN_SHARE * float(np.median(coverage))
    top = float(np.max(info))
    least = float(np.min(info[seen])) if np.any(seen) else top
    return np.maximum(info, max(PSF_PRIOR_FLOOR * least, 1e-12 * top))


@dataclass(frozen=True)
class _PsfFit:
    T: np.ndarray  # (h, w) counts/s per pixel area
    C: np.ndarray | None  # (n, n) posterior covariance (None: not computed)
    NC: np.ndarray | None  # (n, n) N C, the data's share of the posterior precision times C (with C)
    model: np.ndarray  # (J, H, W) expected counts above the background
    w: np.ndarray  # (J, H, W) weights used
    prior: sparse.csr_matrix | None  # (n, n) the prior's precision alpha L^T diag L (None: alpha = 0)
    dof: float  # what the fit spends of the data: 2 tr(C N) - tr(C N C N) (tr(C N) = n without a prior)
    chi2: float  # weighted residual sum of squares per degree of freedom


def _psf_solve(design: _PsfDesign, D: np.ndarray, w: np.ndarray, te: float, alpha: float,
               covariance: bool) -> _PsfFit:
    """The MAP table under the weights ``w``; with ``covariance`` also its posterior covariance
    (the inverse from the Cholesky factor, LAPACK's potri), else ``C`` is None."""
    h, wd = design.shape
    N, b = design.normal(w, D)
    N *= te * te
    b *= te
    M = N.copy()
    prior = None
    if alpha > 0:
        prior = alpha * _smoothness(h, wd, _prior_information(np.diag(N), design.coverage(w > 0)))
        M += prior.toarray()
    factor, bad = lapack.dpotrf(M, lower=1)
    if bad != 0 or not np.all(np.isfinite(np.diag(factor))):
        raise ValueError(
            f"calibrate_psf: the frames do not determine the {h} x {wd} table (its information matrix is "
            "singular): lower oversampling or size, add frames at other offsets, or raise regularization"
        )
    T = cho_solve((factor, True), b, check_finite=False).reshape(h, wd)
    model = te * design.model(T)
    resid = (D - model) ** 2 * w
    used = float(np.count_nonzero(w))
    C, NC, dof = None, None, float(h * wd)
    if covariance:
        inv, _ = lapack.dpotri(factor, lower=1)  # the lower triangle of M^-1
        C = np.tril(inv) + np.tril(inv, -1).T
        # N C = I - P C (M C = I): a sparse product. What the fit spends of the data,
        # sum_i (1 - E r_i^2 / Var_i) = 2 tr(C N) - tr(C N C N) (tr(C N) without a prior)
        NC = np.eye(h * wd) if prior is None else np.eye(h * wd) - prior @ C
        dof = 2.0 * float(np.trace(NC)) - float(np.sum(NC * NC.T))
    chi2 = float(resid.sum()) / max(used - dof, 1.0)
    return _PsfFit(T, C, NC, model, w, prior, dof, chi2)


def _psf_weights(data: _PsfData, coeffs: tuple, expected: np.ndarray) -> np.ndarray:
    """Inverse pixel variances ``1 / (c0 + c1 max(E, 0))`` (0 for unusable pixels)."""
    c0, c1 = coeffs
    var = c0 + c1 * np.maximum(expected, 0.0)
    floor = 1e-300 if c0 > 0 else max(1e-12 * float(np.max(var)), 1e-300)
    return np.where(data.ok, 1.0 / np.maximum(var, floor), 0.0)


def _residual_share(design: _PsfDesign, fit: _PsfFit, te: float) -> np.ndarray:
    """(J, H, W): ``E r_i^2 / Var_i`` of every pixel's residual in ``fit`` (weights ``W``
    the inverse variances): ``1 - 2 h_i + g_i``, with the leverage ``h_i = w_i x_i^T C x_i``
    (the hat matrix ``X C X^T W``'s diagonal) and ``g_i = w_i x_i^T C N C x_i``, both through
    the per-axis operators (:meth:`_PsfDesign.leverage`). Without a prior ``C N C = C`` and
    the share is ``1 - h_i``; the prior (precision ``P``) makes it smaller, as
    ``C N C = C - C P C`` (``N C = I - P C``: a sparse product, then one dense one)."""
    h = design.leverage(fit.w, fit.C, te * te)
    if fit.prior is None:
        return 1.0 - h
    g = design.leverage(fit.w, fit.C @ fit.NC, te * te)
    return 1.0 - 2.0 * h + g


def _psf_noise_fit(data: _PsfData, fit: _PsfFit, expected: np.ndarray, share: np.ndarray,
                   start: tuple) -> tuple[float, float]:
    """``(c0, c1) >= 0`` of the pixel variance ``c0 + c1 E`` from the residuals of ``fit``.

    Each squared residual is corrected by its own share of the noise, ``r_i^2 / s_i`` with
    ``s_i = E r_i^2 / Var_i`` (:func:`_residual_share`: ``1 - h_ii`` for least squares,
    ``h_ii`` the leverage; the unknowns sit over the spot, so its pixels' residuals shrink
    most, the dark ones' barely: one global correction would put the core's missing
    variance into ``c0``), pixels with ``s_i`` below :data:`MIN_RESIDUAL_SHARE` left out.
    Then ``(c0, c1)`` by non-negative least squares of the corrected squares on ``(1, E)``
    (a negative ``c0`` is not clipped with ``c1`` kept, but refitted on the boundary),
    reweighted by ``1 / (c0 + c1 E)`` (the standard deviation of a squared Gaussian residual
    is ``sqrt(2)`` times its variance) from ``start``, at most :data:`NOISE_FIT_ITERATIONS`
    times.
    """
    keep = data.ok & (share > MIN_RESIDUAL_SHARE)
    r2 = ((data.D - fit.model) ** 2)[keep] / share[keep]
    E = np.maximum(expected, 0.0)[keep]
    X = np.stack([np.ones_like(E), E], axis=1)
    scale = max(float(np.mean(r2)), 1e-300)
    c = np.array([max(float(start[0]), 1e-12 * scale), max(float(start[1]), 0.0)])
    for _ in range(NOISE_FIT_ITERATIONS):
        var = np.maximum(X @ c, 1e-12 * scale)
        s = 1.0 / var
        c_new, _ = nnls(X * s[:, None], r2 * s)
        if np.allclose(c_new, c, rtol=1e-6, atol=0.0):
            c = c_new
            break
        c = c_new
    c0 = max(float(c[0]), 1e-12 * scale)
    return c0, float(c[1])


def _psf_result(fit: _PsfFit, design: _PsfDesign, grid: PsfGrid, o: int, alpha: float, coeffs: tuple,
                J: int, rtol: float, threshold: float, *, connected: bool = False) -> PsfCalibration:
    """The :class:`PsfCalibration` of ``fit``: the kernel's table keeps the samples above
    ``threshold`` std; with ``connected`` only those joined to the brightest kept one through
    kept samples with gaps of at most two samples between them (the kept mask grown by one
    sample along each axis, then its 4-connected component). An isolated noise sample in the dark wings
    (1.5 std keeps 7 % of them; a large default extent holds many) would widen the kernel:
    on a 2-D Gaussian of std 1.5 px, 29 x 29 samples, the kernel's std came out 3.1 px, and
    1.5-1.6 px with them dropped. A single sample below the threshold does not cut a ring
    or a wing off (on a row, without the bridge, one does: the IBE's error on the
    identified model of a 15 px Gaussian tripled)."""
    h, w = design.shape
    T, C = fit.T, fit.C
    ix, kx = _axis_integrals(w, o)
    iy, ky = _axis_integrals(h, o)
    g = np.kron(iy, ix)
    flux = float(g @ T.reshape(-1))
    if not flux > 0:
        raise ValueError(
            f"calibrate_psf: the fitted PSF has no positive flux ({flux:g}): the frames do not show a spot"
        )
    flux_std = math.sqrt(max(float(g @ C @ g), 0.0))
    # the centroid (sample units) of the unclipped table, and its variance by the delta method
    gx, gy = np.kron(iy, kx), np.kron(ky, ix)
    xs, ys = float(gx @ T.reshape(-1)) / flux, float(gy @ T.reshape(-1)) / flux
    jx, jy = (gx - xs * g) / flux, (gy - ys * g) / flux
    center_std = np.sqrt(np.maximum([float(jx @ C @ jx), float(jy @ C @ jy)], 0.0)) / o
    std = np.sqrt(np.maximum(np.diag(C), 0.0)).reshape(h, w)
    # the kernel's table: samples not significantly above 0 are noise (clipping only the
    # negative ones would leave a pedestal of 0.4 std per noise sample, dimming the core)
    keep = T > threshold * std
    if connected and np.any(keep):  # the component of the brightest kept sample, gaps of 1-2 samples bridged
        cross = ndimage.generate_binary_structure(2, 1)
        labels, _ = ndimage.label(ndimage.binary_dilation(keep, cross), structure=cross)
        keep &= labels == labels.flat[int(np.argmax(np.where(keep, T, -np.inf)))]
    psf = np.where(keep, T, 0.0)
    if not np.any(psf > 0):
        raise ValueError(
            "calibrate_psf: no sample of the fitted PSF stands above its noise: the frames do not show a spot"
        )
    mx, my = grid.half
    # the rest position: the fitted table's centroid (unbiased, its std above)
    center = np.array([grid.anchor[0] + (xs - mx) / o, grid.anchor[1] + (ys - my) / o])
    # the kernel's origin: its own table's centroid, so that its centroid is its centre (within
    # the noise of the samples the threshold drops, of center)
    cf = float(iy @ psf @ ix)
    origin = (float(iy @ psf @ kx) / cf, float(ky @ psf @ ix) / cf)
    at = (grid.anchor[0] + (origin[0] - mx) / o, grid.anchor[1] + (origin[1] - my) / o)
    if h == 1:  # a row sensor: the kernel's one row is the sensor's
        origin, at, center[1], center_std[1] = (origin[0], 0.0), (at[0], grid.anchor[1]), grid.anchor[1], 0.0
    # flux cf: the kernel is the spline through its table (the core's samples as fitted)
    kernel = SampledKernel(psf=psf, oversampling=o, flux=cf, center=at, origin=origin, rtol=rtol)
    for a in (T, std, center, center_std):
        a.setflags(write=False)
    return PsfCalibration(kernel=kernel, table=T, std=std, flux=flux, flux_std=flux_std, center=center,
                          center_std=center_std, oversampling=o, regularization=alpha,
                          noise=(float(coeffs[0]), float(coeffs[1])), chi2=fit.chi2, frames=J)
