"""A sampled PSF from the streaks themselves, and ``identify(..., kernel="sampled")``.

For fixed paths a frame is linear in the PSF's table. Frame ``j`` exposes the spot at the
positions ``p_jk = eta0 + y_jk`` of its ``Ne`` fast steps (eq. 10), so with the table ``T``
(h, w) of ``o`` samples per pixel, sample ``(my, mx)`` at the spot::

    Y_j = baseline + Tf sum_{k<Ne} A_y(p_jk) T A_x(p_jk)^T + noise,   Var = c0 + c1 E

``A_x(p)`` (W, w) the renderer's own cubic B-spline interpolant of each sample at the
pixels' offsets ``mx + o (c - p_x)`` from the spot (:func:`blur_env.kernel.spline_operator`,
point-sampled or integrated over the pixel as the camera samples), ``A_y`` the same along the
rows. Per frame the design ``X_j = Tf sum_k A_y(p_jk) (x) A_x(p_jk)`` is one batched product
over the steps, on the box of pixels the frame's streak can reach. The table is the same
regularized, noise-weighted least squares as :func:`estimators.calibrate_psf`'s (its solver,
prior and result: :mod:`estimators.core.calibration`)::

    min_T  sum_j || W_j^(1/2) (Y_j - baseline - X_j vec T) ||^2 + alpha sum_k N_kk (L vec T)_k^2

``N = sum_j X_j^T W_j X_j``, ``L`` the second differences, ``W_j`` the camera's inverse
pixel variances at the expected frame (first the camera's own kernel's, then the fitted
table's), saturated and non-finite pixels left out. The posterior ``C = (N + alpha
L^T diag(N_kk) L)^-1`` gives every sample's std, the flux's and the centroid's.

:func:`identify_sampled` alternates: :func:`~estimators.sysid.identify.identify` with
``kernel="scale"`` (the plant, every frame's x(j, 0), the kernel's brightness and width),
the table from the streaks at the identified paths (:func:`psf_from_streaks`), then the plant
and states refitted with that kernel held (``kernel=None`` on a camera carrying it). A second
round (the table at the refitted paths, the plant refitted at the first round's process
noise ``Q``) is kept when it lowers the refit's ``cost`` by more than :data:`ROUND_RTOL` of it;
the rounds stop at the first that does not. ``cost`` is half the weighted residual sum of
squares of the frames and the continuity residuals (``chi2 / 2``, at the same ``Q``), not the
full negative log-likelihood: it leaves out ``1/2 sum log Var``, whose pixel variances follow
each round's kernel, so the rule compares the rounds' fits to the frames, each weighted by its
own kernel's noise. The result keeps the first round's process-noise factor ``q``
(``Q = q Q_ibe``) and says how many rounds it kept (``rounds_kept``). On the diffraction
frames of benchmarks/identify_psf.py the second round was kept on 5 of 12 recordings.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable

import numpy as np

from blur_env.camera import Camera
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.kernel import MAX_OVERSAMPLING, spline_operator
from blur_env.noise import pixel_variance, variance_coefficients
from blur_env.rendering import render
from blur_env.validation import ModelWarning, integer, number, real_array

from ..core.calibration import (
    DEFAULT_MAX_PSF_UNKNOWNS,
    DEFAULT_PSF_REGULARIZATION,
    DEFAULT_PSF_THRESHOLD,
    MAX_DEFAULT_OVERSAMPLING,
    MAX_PSF_UNKNOWNS,
    PSF_MARGIN,
    PsfCalibration,
    PsfGrid,
    _phases_covered,
    _psf_result,
    _psf_solve,
    psf_size,
)
from ..core.lifting import lift
from ..core.streak import FAR_OFF_SENSOR
from ..recording.archive import Recording
from .result import Identification

__all__ = ["psf_from_streaks", "identify_sampled", "streak_positions", "STREAK_PSF_SIGMAS",
           "STREAK_SAMPLES_PER_SIGMA", "ROUND_RTOL", "MAX_ROUNDS"]

#: The default table's half-extent: this many of the camera kernel's standard deviations
#: (per axis) plus :data:`~estimators.core.calibration.PSF_MARGIN` pixels: an Airy pattern's
#: core and first rings (whose light, 10-20 % of a diffracted spot's, a Gaussian misses).
STREAK_PSF_SIGMAS = 8.0
#: The default table's samples per standard deviation of the camera's kernel (within 1 .. 4
#: per pixel): one sample per pixel for a spot of a pixel or wider. A finer table adds
#: unknowns that the streaks, blurred along their paths and over the pixels, barely show, and
#: its noise (and the threshold that clears it) makes the IBE track worse: on the obstructed
#: pupil of benchmarks/identify_psf.py (seed 1), 0.175 px at 1 sample per pixel, 0.24 at 2,
#: 0.28 at 3, 0.30 at 4 (the true PSF: 0.188); on the aberrated one (seed 0) 0.166, 0.197 and
#: 0.204 px at 1, 2, 3 (true: 0.185).
STREAK_SAMPLES_PER_SIGMA = 1.0
#: A later round of :func:`identify_sampled` is kept when it lowers the refit's cost by more
#: than this share of it.
ROUND_RTOL = 1e-4
#: The most rounds (table, then plant and states) :func:`identify_sampled` runs.
MAX_ROUNDS = 2
#: The design's entries built at once (frames x box rows x box columns x samples): a bound on
#: memory (32 MB a chunk, plus two copies of its size: the Gram's weighted one, the coverage's
#: square).
#: A frame whose box is larger is built in bands of its box's rows.
_CHUNK_ENTRIES = 4_000_000
#: A design of at most this many entries is built once and kept (128 MB).
_CACHE_ENTRIES = 16_000_000


class _StreakDesign:
    """The per-frame designs ``X_j`` (the module's equations), built in chunks on each frame's
    box of reachable pixels: several frames at once, or one frame's box in bands of rows, at
    most ``chunk`` entries each. The interface :func:`_psf_solve` takes (``shape``,
    ``normal``, ``coverage``, ``model``)."""

    def __init__(self, offsets: np.ndarray, anchor: np.ndarray, half: tuple[int, int], o: int, mode: str,
                 shape: tuple[int, int], chunk: int = _CHUNK_ENTRIES) -> None:
        J = offsets.shape[0]
        H, W = shape
        mx, my = half
        self.shape = (2 * my + 1, 2 * mx + 1)
        self.o, self.mode, self.half, self.frame_shape = o, mode, half, shape
        self.t0 = np.array([mx, my], dtype=float) - o * (anchor + offsets)  # (J, Ne, 2): + o c gives t
        # the cubic spline of n samples, zero coefficients beyond, is nonzero for t in (-2, n + 1)
        # (sample units), widened by half a pixel each side when integrated over the pixel
        self.pad = pad = 2.0 + (0.5 * o if mode == "integrated" else 0.0)
        lo = np.floor((np.min(-self.t0, axis=1) - pad) / o).astype(np.int64)  # (J, 2)
        size = np.array(self.shape[::-1], dtype=float)
        hi = np.ceil((np.max(-self.t0, axis=1) + size - 1 + pad) / o).astype(np.int64)
        lo, hi = np.maximum(lo, 0), np.minimum(hi, [W - 1, H - 1])
        self.box = (max(int(np.max(hi[:, 0] - lo[:, 0])) + 1, 1), max(int(np.max(hi[:, 1] - lo[:, 1])) + 1, 1))
        self.box = (min(self.box[0], W), min(self.box[1], H))
        self.start = np.stack([np.clip(lo[:, 0], 0, W - self.box[0]), np.clip(lo[:, 1], 0, H - self.box[1])], 1)
        n = self.shape[0] * self.shape[1]
        bx, by = self.box
        per_row = bx * n  # one box row of one frame
        operators = offsets.shape[1] * (bx * self.shape[1] + by * self.shape[0])  # A_x, A_y of a frame
        if by * per_row + operators <= chunk:  # whole frames, as many as fit
            step = max(1, chunk // (by * per_row + operators))
            self.chunks = [(slice(a, min(a + step, J)), slice(0, by)) for a in range(0, J, step)]
        else:  # one frame at a time, in bands of its box's rows
            rows = max(1, (chunk - operators) // per_row)
            self.chunks = [(slice(j, j + 1), slice(r, min(r + rows, by))) for j in range(J)
                           for r in range(0, by, rows)]
        self.cached = J * bx * by * n <= _CACHE_ENTRIES
        self._cache: dict = {}
        self._coverage: tuple[np.ndarray, np.ndarray] | None = None  # (ok, coverage) of the last normal()

    def _pixels(self, s: slice, r: slice) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(frames, rows, cols)`` index arrays of the boxes' rows ``r`` of frames ``s``,
        broadcast to (c, rows, Bx)."""
        bx, _ = self.box
        cols = self.start[s, 0, None] + np.arange(bx)  # (c, Bx)
        rows = self.start[s, 1, None] + np.arange(r.start, r.stop)  # (c, rows)
        frames = np.arange(s.start, s.stop)
        return frames[:, None, None], rows[:, :, None], cols[:, None, :]

    def _axis(self, s: slice, axis: int) -> np.ndarray:
        """(c, Ne, B, n): every step's interpolant along ``axis`` (0: x, the columns; 1: y,
        the rows) at the box's pixels, evaluated on the window of pixels its support
        reaches (:func:`blur_env.kernel.spline_operator`) and zero beyond."""
        o, n, B = self.o, self.shape[1 - axis], self.box[axis]
        t0 = self.t0[s, :, axis]  # (c, Ne): t = t0 + o * pixel
        c, Ne = t0.shape
        K = min(int(math.ceil((n - 1 + 2.0 * self.pad) / o)) + 2, B)  # pixels a step's support spans
        first = np.floor((-self.pad - t0) / o).astype(np.int64)
        rel = np.clip(first - self.start[s, axis, None], 0, B - K)  # (c, Ne): the window in the box
        cols = rel[:, :, None] + np.arange(K)  # (c, Ne, K)
        A = spline_operator(n, t0[:, :, None] + o * (self.start[s, axis, None, None] + cols), o, self.mode)
        out = np.zeros((c, Ne, B, n))
        out[np.arange(c)[:, None, None], np.arange(Ne)[None, :, None], cols] = A
        return out

    def _design(self, s: slice, r: slice) -> np.ndarray:
        """(c, rows Bx, h w): ``sum_k A_y (x) A_x`` of frames ``s`` on their boxes' rows ``r``
        (per unit Tf), kept when the whole design is small (:data:`_CACHE_ENTRIES`). Dense: a
        path that crosses the table's extent within an exposure lets every pixel of its box
        see most samples (70 % nonzero on the 2-D paper setup)."""
        key = (s.start, s.stop, r.start, r.stop)
        if key in self._cache:
            return self._cache[key]
        h, w = self.shape
        bx, by = self.box[0], r.stop - r.start
        Ax, Ay = self._axis(s, 0), self._axis(s, 1)[:, :, r]
        c, Ne = Ax.shape[:2]
        # sum over the steps: one (rows h, Ne) x (Ne, Bx w) product per frame
        X = np.matmul(Ay.reshape(c, Ne, by * h).transpose(0, 2, 1), Ax.reshape(c, Ne, bx * w))
        X = X.reshape(c, by, h, bx, w).transpose(0, 1, 3, 2, 4).reshape(c, by * bx, h * w)
        if self.cached:
            self._cache[key] = X
        return X

    def normal(self, w: np.ndarray, D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(N, b)``: ``sum_j X_j^T W_j X_j`` (n, n) and ``sum_j X_j^T W_j D_j`` (n,); in the
        same pass the coverage at ``w > 0`` (:meth:`coverage` returns it without a rebuild)."""
        n = self.shape[0] * self.shape[1]
        N, b, cov = np.zeros((n, n)), np.zeros(n), np.zeros(n)
        ok = w > 0
        for s, r in self.chunks:  # each one batched product
            X = self._design(s, r).reshape(-1, n)
            idx = self._pixels(s, r)  # fancy indexing broadcasts them to (c, rows, Bx)
            wi = w[idx].reshape(-1)
            Xs = X * np.sqrt(wi)[:, None]
            N += Xs.T @ Xs  # one operand: BLAS's symmetric rank-k update
            b += X.T @ (wi * D[idx].reshape(-1))
            cov += ok[idx].reshape(-1).astype(float) @ (X * X)
        self._coverage = (ok, cov)
        return N, b

    def coverage(self, ok: np.ndarray) -> np.ndarray:
        """(n,): each sample's information at unit weights on the usable pixels ``ok``."""
        if self._coverage is not None and np.array_equal(self._coverage[0], ok):
            return self._coverage[1].copy()
        n = self.shape[0] * self.shape[1]
        out = np.zeros(n)
        for s, r in self.chunks:
            X = self._design(s, r).reshape(-1, n)
            out += ok[self._pixels(s, r)].reshape(-1).astype(float) @ (X * X)
        return out

    def model(self, T: np.ndarray) -> np.ndarray:
        """(J, H, W): ``sum_k A_y T A_x^T`` of every frame (per unit Tf), 0 beyond its box."""
        J = self.t0.shape[0]
        out = np.zeros((J, *self.frame_shape))
        t = T.reshape(-1)
        for s, r in self.chunks:
            vals = (self._design(s, r) @ t).reshape(-1, r.stop - r.start, self.box[0])
            out[self._pixels(s, r)] = vals
        return out


def _streak_inputs(frames, positions, camera, tf) -> tuple[np.ndarray, np.ndarray, float]:
    """The checked ``(frames (J, H, W), positions (J, Ne, 2), tf)``."""
    if not isinstance(camera, Camera):
        raise InvalidInputError(f"psf_from_streaks: camera must be a blur_env.Camera, got {camera!r}", "camera")
    F = real_array("frames", frames, finite=False)  # NaN and inf pixels are left out, not refused
    if F.ndim != 3 or F.shape[1:] != camera.shape or F.shape[0] < 1:
        raise InvalidValueError(f"frames must be a stack (J, H, W) = (frames, {camera.shape[0]}, {camera.shape[1]}) "
                                f"of the camera's {camera.shape} frames, got shape {F.shape}", "frames")
    P = real_array("positions", positions)
    if P.ndim != 3 or P.shape[0] != F.shape[0] or P.shape[2] != 2 or P.shape[1] < 1:
        raise InvalidValueError(f"positions must have shape (J, Ne, 2) with J = {F.shape[0]} frames, got {P.shape}",
                                "positions")
    if not np.all(np.isfinite(P)):
        raise InvalidValueError("positions must be finite (a NaN or inf spot position was given)", "positions")
    tf = number("tf", tf, positive=True)
    return F, P, tf


def _streak_half(camera: Camera, size, o: int) -> tuple[int, int]:
    """The table's half-width in samples per axis (x, y): ``size / 2``, or the default
    (:data:`STREAK_PSF_SIGMAS` of the camera kernel's std plus the margin, at most
    ``DEFAULT_MAX_PSF_UNKNOWNS`` samples); one row on a row sensor."""
    H = camera.shape[0]
    half = (np.asarray(camera.kernel.std, dtype=float) * STREAK_PSF_SIGMAS + PSF_MARGIN) if size is None else (
        psf_size("size", size) / 2.0)
    m = [int(math.ceil(float(h) * o - 1e-9)) for h in half]
    if H == 1:
        m[1] = 0
    if size is None:
        while (2 * m[0] + 1) * (2 * m[1] + 1) > DEFAULT_MAX_PSF_UNKNOWNS:
            k = 0 if m[0] >= m[1] else 1
            m[k] -= 1
    if (2 * m[0] + 1) * (2 * m[1] + 1) > MAX_PSF_UNKNOWNS:
        raise InvalidValueError(f"size={size!r} at oversampling {o} asks for a table of {2 * m[1] + 1} x "
                                f"{2 * m[0] + 1} samples, more than {MAX_PSF_UNKNOWNS}: lower size or oversampling",
                                "size")
    if 2 * m[0] + 1 < 3 or (H > 1 and 2 * m[1] + 1 < 3):
        raise InvalidValueError(f"size={size!r} gives a table of fewer than 3 samples per axis", "size")
    return m[0], m[1]


def _streak_oversampling(oversampling, d: np.ndarray, H: int, std) -> int:
    """Samples per pixel: ``oversampling`` checked, or the largest up to
    ``MAX_DEFAULT_OVERSAMPLING`` and :data:`STREAK_SAMPLES_PER_SIGMA` samples per standard
    deviation ``std`` (the camera kernel's, the narrower axis's on a 2-D sensor) whose
    sub-pixel phases the steps' positions ``d`` (J Ne, 2) cover
    (:func:`~estimators.core.calibration._phases_covered`)."""
    if oversampling is None:
        o = max(1, min(MAX_DEFAULT_OVERSAMPLING, math.ceil(STREAK_SAMPLES_PER_SIGMA / float(std) - 1e-9)))
        while o > 1 and not _phases_covered(d, o, H):
            o -= 1
        return o
    o = integer("oversampling", oversampling, 1, MAX_OVERSAMPLING)
    if o > 1 and not _phases_covered(d, o, H):
        raise InvalidValueError(f"oversampling={o}: the streaks' positions do not cover its sub-pixel phases (a "
                                "spot that barely moves): lower oversampling", "oversampling")
    return o


def psf_from_streaks(
    frames,
    positions,
    camera: Camera,
    tf: float,
    *,
    oversampling: int | None = None,
    size=None,
    regularization: float | None = None,
    threshold: float = DEFAULT_PSF_THRESHOLD,
    rtol: float = 1e-3,
) -> PsfCalibration:
    """A :class:`~blur_env.kernel.SampledKernel` from streaks along known paths, with its uncertainty.

    The linear least squares of the module's equations, by :func:`estimators.calibrate_psf`'s
    solver: the frames are the camera's (background, stray light and noise model), the
    spot at ``positions`` at each of every frame's exposure steps, each step lasting ``tf``.

    Args:
        frames: (J, H, W) frames (counts) of the camera; NaN and inf pixels, and saturated
            ones with the camera's ADC, are left out.
        positions: (J, Ne, 2) the spot's positions ``eta0 + y`` (pixels) at every exposure
            step (``camera.positions`` of the exposed outputs).
        camera: the :class:`~blur_env.camera.Camera` that took the frames: its mode, noise
            model and baseline; its kernel gives the table's anchor (its centre: the table's
            middle sample at each position), the default extent (its std) and the first
            weights.
        tf: the fast step's duration (s).
        oversampling: samples per pixel; None: ``ceil(1 / sigma)`` for the camera
            kernel's std sigma (:data:`STREAK_SAMPLES_PER_SIGMA`), within 1 .. 4, lowered to
            what the positions' sub-pixel phases resolve.
        size: the table's extent in pixels (a number or a pair (x, y)); None:
            :data:`STREAK_PSF_SIGMAS` of the camera kernel's std plus 2 px each side (at most
            45 x 45 samples). One row on a row sensor.
        regularization: the smoothness prior's alpha >= 0; None: 3e-3 for pixel-integrated
            frames at oversampling above 1, else 1e-4 (as ``calibrate_psf``).
        threshold: the kernel's table keeps the samples above ``threshold`` std.
        rtol: the kernel's factorization accuracy, in (0, 1).

    Returns:
        The :class:`~estimators.core.calibration.PsfCalibration`: ``kernel`` (its centre at
        its table's centroid, so that it renders the fitted frames at its own centre plus the
        paths' outputs ``y = positions - camera.kernel.center``: a camera carrying it puts
        the same outputs where the fit put them), ``table``, ``std`` per sample, ``flux``
        and ``center`` with their std (conditional on ``positions``: the paths' own error
        is not in them), ``noise`` the camera's ``(c0, c1)``, ``chi2`` per degree of
        freedom. The kernel's table keeps the samples above ``threshold`` std that join the
        brightest one (gaps of a sample or two bridged): isolated noise samples in the dark
        wings are dropped.

    Raises:
        InvalidInputError: an argument of the wrong kind.
        InvalidValueError: frames not of the camera's shape, positions not (J, Ne, 2) or not
            finite, an oversampling the positions do not resolve, a table out of range.
        ValueError: the streaks do not determine the table (paths off the sensor or over no
            usable pixel, a table beyond what they sweep), or show no spot.
    """
    F, P, tf = _streak_inputs(frames, positions, camera, tf)
    J, H, W = F.shape
    P = np.clip(P, -FAR_OFF_SENSOR, max(H, W) + FAR_OFF_SENSOR)  # as the renderer's callers clip them
    anchor = np.asarray(camera.kernel.center, dtype=float)
    d = P - anchor
    sigma = np.asarray(camera.kernel.std, dtype=float)
    o = _streak_oversampling(oversampling, d.reshape(-1, 2), H, sigma[0] if H == 1 else sigma.min())
    half = _streak_half(camera, size, o)
    if regularization is None:
        regularization = DEFAULT_PSF_REGULARIZATION["integrated" if o > 1 and camera.mode == "integrated" else "other"]
    alpha = number("regularization", regularization, nonnegative=True)
    threshold = number("threshold", threshold, nonnegative=True)
    rtol = number("rtol", rtol)
    if not 0.0 < rtol < 1.0:
        raise InvalidValueError(f"rtol must be in (0, 1) (SampledKernel.rtol), got {rtol!r}", "rtol")
    ok = np.isfinite(F)
    if camera.bits is not None:
        ok &= ~(np.nan_to_num(F) >= camera.saturation)  # a saturated pixel says only "at least"
    baseline = camera.baseline
    D = np.where(ok, F - baseline, 0.0)
    design = _StreakDesign(d, anchor, half, o, camera.mode, (H, W))
    expected = render(P, camera.kernel, (H, W), tf, mode=camera.mode) + baseline
    for last in (False, True):  # weights at the camera kernel's frames, then at the fitted table's
        var = pixel_variance(expected, read_noise=camera.read_noise, gain=camera.gain, bits=camera.bits, floor=1e-12)
        w = np.where(ok, 1.0 / var, 0.0)
        try:
            fit = _psf_solve(design, D, w, tf, alpha, last)
        except ValueError:  # the only one it raises: a singular information matrix
            h, wd = design.shape
            raise ValueError(
                f"psf_from_streaks: the streaks do not determine the {h} x {wd} table (its information matrix is "
                "singular): the paths run off the sensor or over no usable pixel (NaN, inf or saturated), or "
                "the table reaches beyond what they sweep: lower oversampling or size, or raise regularization"
            ) from None
        expected = fit.model + baseline
    grid = PsfGrid(anchor, half, design.shape)
    coeffs = variance_coefficients(read_noise=camera.read_noise, gain=camera.gain, bits=camera.bits)
    try:
        return _psf_result(fit, design, grid, o, alpha, coeffs, J, rtol, threshold, connected=True)
    except ValueError as exc:  # no light: the reason without calibrate_psf's name
        reason = str(exc).removeprefix("calibrate_psf: ")
        raise ValueError(f"psf_from_streaks: {reason} along these paths (paths off the sensor or over no usable "
                         "pixel, or dark frames)") from None


def streak_positions(ident: Identification, inputs: np.ndarray) -> np.ndarray:
    """The spot's positions at every exposure step of the identified model: its plants from
    every frame's x(j, 0) with the recorded inputs, ``camera.positions(y)`` on its camera,
    clipped to :data:`~estimators.core.streak.FAR_OFF_SENSOR` beyond the sensor.

    Args:
        ident: an :class:`~estimators.sysid.result.Identification` (its plants, timing,
            axes, ``x0`` of its ``frames`` frames and camera).
        inputs: (J', N, axes) the recording's inputs, J' >= ``ident.frames`` (the first
            ``ident.frames`` are used).

    Returns:
        (J, Ne, 2) positions (pixels), J = ``ident.frames``.
    """
    lifted = lift(list(ident.plants), ident.timing, ident.axes)
    y = lifted.exposure_outputs(ident.x0, np.asarray(inputs, dtype=float)[: ident.frames])
    H, W = ident.camera.shape
    return np.clip(ident.camera.positions(y), -FAR_OFF_SENSOR, max(H, W) + FAR_OFF_SENSOR)


def identify_sampled(fit: Callable[..., Identification], recording: Recording, *, frames: int,
                     process_noise=None, x0=None, max_iter: int = 100, tol: float = 1e-10, rounds: int = MAX_ROUNDS,
                     **options) -> Identification:
    """``identify(recording, kernel="sampled")``: the alternation of the module docstring.

    Args:
        fit: :func:`~estimators.sysid.identify.identify`, which calls this function (and
            warns the result's problems itself).
        recording: as ``identify``.
        frames: the frames used (J, checked by ``identify``).
        process_noise: as ``identify`` (for the scale fit and the first refit; later rounds
            keep the first refit's ``Q``).
        x0: as ``identify`` (the scale fit's start).
        max_iter: as ``identify``.
        tol: as ``identify``.
        rounds: the most rounds (table, then plant and states), at least 1.
        options: the other keywords of ``identify`` (``plant``, ``lag``), passed on.

    Returns:
        The last kept refit's :class:`~estimators.sysid.result.Identification`: the plants'
        parameters with their Fisher covariance (the table held: its own uncertainty is not
        in ``cov``), the camera carrying the :class:`~blur_env.kernel.SampledKernel`, ``psf``
        its :class:`~estimators.core.calibration.PsfCalibration` (every sample's std, the
        flux's and the centre's, conditional on the paths), ``iterations`` the fits' total
        (the rejected round's too), ``process_noise`` the first refit's factor,
        ``rounds_kept`` the rounds kept.

    Raises:
        InvalidValueError: ``rounds`` out of range; as ``identify`` and
            :func:`psf_from_streaks`.
        ValueError: as :func:`psf_from_streaks` (the streaks at the identified paths do not
            determine the table, or show no spot).
    """
    rounds = integer("identify: rounds", rounds, 1, 100)
    with warnings.catch_warnings():  # the intermediate fits' problems are not the result's
        warnings.simplefilter("ignore", ModelWarning)
        ident = fit(recording, frames=frames, kernel="scale", process_noise=process_noise, x0=x0,
                    max_iter=max_iter, tol=tol, **options)
        iterations, best, Q, kept = ident.iterations, None, process_noise, 0
        for _ in range(rounds):
            psf = psf_from_streaks(recording.frames[:frames], streak_positions(ident, recording.inputs),
                                   ident.camera, recording.timing.tf)
            rec = dataclasses.replace(recording, plants=tuple(ident.plants),
                                      camera=dataclasses.replace(ident.camera, kernel=psf.kernel))
            refit = fit(rec, frames=frames, kernel=None, process_noise=Q, x0=ident.x0, max_iter=max_iter,
                        tol=tol, **options)
            iterations += refit.iterations
            if best is not None and not refit.cost < best.cost - ROUND_RTOL * abs(best.cost):
                break  # the cost stopped falling: keep the last round
            # a later round refits at the first's Q given as a matrix: its factor is the first's q
            q = refit.process_noise if best is None else best.process_noise
            kept += 1
            best = dataclasses.replace(refit, psf=psf, process_noise=q, rounds_kept=kept)
            ident, Q = refit, refit.Q
    return dataclasses.replace(best, iterations=iterations)
