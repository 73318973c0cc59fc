"""Tones from a recording: how many, their frequencies (with a standard error), amplitudes and phases.

The camera sees the mirror only inside each exposure (``Ne`` of every ``N`` fast steps), so a
tone far above the frame rate's Nyquist frequency ``1 / (2 Ts)`` is sampled in gapped
windows: the frames' centroids alone alias a tone at ``f`` onto ``|f - n / Ts|`` and lose
one at a multiple of ``1 / (Ne tf)`` (the exposure's average of a whole cycle is 0). What
separates the aliases is what each streak shows *inside* its exposure. This module reads
three moments of every frame along each axis (the centroid, the spread and the third
central moment, eq. 12 of the paper, over a window around the spot: :func:`frame_moments`)
and fits them with the path of the recording's plant::

    y(k) = C A^k x0 + y_u(k) + b + sum_m (c_m cos(2 pi f_m k tf) + s_m sin(2 pi f_m k tf))

``y_u`` the plant's response to the recorded inputs, ``x0`` the state at ``s0`` (the
mirror's own ringing), ``b`` an offset (a bias in the input through the DC gain), the
tones' steady responses in px (the transient of their onset is a free response, in
``x0``). The moments of frame ``j`` are those of the path over its exposed steps
``k = j N + i, i < Ne``, plus the kernel's centre and cumulants (eq. 14; cumulants of
independent sums add)::

    m1_j = eta0 + mean_i y(k)      V_j = mean_i d(k)^2 + kappa2      M3_j = mean_i d(k)^3 + kappa3

with ``d = y - mean_i y``, each weighted by its standard deviation propagated from the
camera's pixel variance (:func:`blur_env.noise.pixel_variance`). ``m1`` is linear in the
tones' amplitudes, ``V`` quadratic, ``M3`` cubic: a tone's spread against its centroid's
swing is the exposure's gain ``|K(f)| = |sin(pi f Ne tf) / (Ne sin(pi f tf))|``, which
differs between aliases, the cross terms with the ringing and the inputs carry the tone's
phase inside the exposure, and ``M3`` tells apart tones on multiples of the frame rate,
which have the same phase in every frame (with ``m1`` and ``V`` alone a 7.5 Hz tone fitted a
5 Hz one better than 5 Hz did). A plain estimator's fast-rate estimate cannot stand in for
the frames here: its path inside an exposure is its model's free response, which has no
room for a tone, so its residual spectrum is its model's error.

The search, one tone at a time (at most ``max_tones``):

1. A least-squares periodogram: at every frequency of a grid over ``[fmin, fmax]``
   (spacing ``1 / (OVERSAMPLING T)``, ``T`` the recording's span), the tone is added to the
   current model and all amplitudes, the ringing and the offset are fitted by a batched
   Levenberg-Marquardt; its power is the fall of the weighted residual ``chi2``.
2. The highest peak is a tone when its false-alarm probability is below ``false_alarm``:
   ``FAP = 1 - (1 - exp(-z / 2))^M`` with ``z`` the power over the new fit's
   ``max(1, chi2 / dof)`` (so a noise stated too small does not make tones) and
   ``M = (fmax - fmin) T`` independent frequencies (a tone adds two parameters per axis:
   ``chi2`` with 2 degrees of freedom).
3. Nonlinear least squares over all tones' frequencies, amplitudes, phases, the ringing and
   the offset together (:func:`scipy.optimize.least_squares`, analytic Jacobian); each
   tone's aliases ``+-f + n / Ts`` within the band are fitted too (from :data:`ALIAS_PHASES`
   starts each), the :data:`ALIAS_TRIES` best refined and the best kept.

After the search, tones the others make unnecessary are dropped (backward elimination at
the detection's power) and the aliases tried again, until neither changes the tones. The
frequencies' standard errors are from the final fit's covariance ``(J^T J)^-1`` times
``max(1, chi2 / dof)``. Amplitudes and phases are given in input units, through the plant's
disturbance response ``G(f) = C (e^{i w tf} I - Ad)^-1 Bwd``:
``w(k) = a sin(2 pi f k tf + phi)``, ``k`` from ``s0``.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.kernel import sampled_central_moment
from blur_env.noise import pixel_variance
from blur_env.plant import discretize
from blur_env.validation import integer, number

from ..core.disturbance_model import DisturbanceModel
from ..recording.archive import Recording

__all__ = ["ToneIdentification", "identify_tones", "frame_moments", "OVERSAMPLING", "FALSE_ALARM", "DETECTION_SIGMAS",
           "ALIAS_PHASES", "ALIAS_TRIES", "MOMENTS"]

#: Grid points per independent frequency ``1 / T`` of the periodogram.
OVERSAMPLING = 3
#: The default false-alarm probability of a tone.
FALSE_ALARM = 1e-3
#: A pixel whose smoothed profile is this many standard deviations above the background
#: belongs to the spot (the moments' window, widened by 5 kernel widths).
DETECTION_SIGMAS = 6.0
_WINDOW_WIDTHS = 5.0
#: The phases an alias of a tone is started from (besides the centroids' fit).
ALIAS_PHASES = 8
#: How many of a tone's aliases (those that fit best from their starts) are refined.
ALIAS_TRIES = 3
#: Rounds of pruning and alias moves after the search (until neither changes the tones).
_FINAL_ROUNDS = 3
_LM_ITERATIONS = 25
_CHUNK = 32
#: The moments of each frame fitted: the centroid, and the central moments of order 2 and 3.
MOMENTS = 3


@dataclass(frozen=True)
class ToneIdentification:
    """The tones found in a recording (:func:`identify_tones`).

    Attributes:
        frequencies: the tones in Hz, ascending (tones,).
        frequency_std: their standard errors in Hz (tones,).
        amplitudes: ``a`` of ``w(k) = a sin(2 pi f k tf + phi)`` in input units (tones, axes).
        phases: ``phi`` in radians at the recording's first step (tones, axes).
        false_alarm: each tone's false-alarm probability: that noise alone raises ``chi2`` by
            as much as removing the tone from the final fit does (tones,).
        alias_margin: how much ``chi2`` rises when the tone is moved to its best other alias
            ``+-f + n / Ts`` (the linear parameters refitted) (tones,). Below about 10 the
            frames hardly tell the aliases apart: a weak tone far above the frame rate looks
            nearly the same at ``f +- 1 / (Ne tf)`` (10 Hz on the paper's camera).
        bias: the constant input ``w`` that explains the offset, in input units (axes,).
        bias_std: its standard error (axes,).
        residual_std: the RMS of the centroids' residuals per axis, px: what the model leaves
            of the motion (with the centroids' own noise, ``centroid_noise``).
        centroid_noise: the centroids' RMS standard deviation from the pixel noise, px (axes,).
        chi2_dof: the final fit's weighted residual per degree of freedom (1 when the
            tones, the ringing and the offset explain the frames to their noise).
        periodogram: ``(frequencies, power)``: the grid (F,) in Hz and each search's power
            (searches, F), the fall of ``chi2`` with one more tone at each frequency; search
            ``i`` ran with the ``i`` tones found before it (the last found none above its
            threshold, unless ``max_tones`` stopped the search).
        threshold: each search's power a peak needed to be a tone (searches,).
        frames_used: the frames whose moments entered the fit (a frame off the sensor,
            clipped, saturated or with missing pixels is left out).
    """

    frequencies: tuple
    frequency_std: tuple
    amplitudes: np.ndarray
    phases: np.ndarray
    false_alarm: tuple
    alias_margin: tuple
    bias: np.ndarray
    bias_std: np.ndarray
    residual_std: np.ndarray
    centroid_noise: np.ndarray
    chi2_dof: float
    periodogram: tuple
    threshold: tuple
    frames_used: int

    @property
    def n_tones(self) -> int:
        """How many tones were found."""
        return len(self.frequencies)

    def model(self, *, bias: bool | None = None, std: float | None = None,
              frequency_std: float | None = None) -> DisturbanceModel:
        """The :class:`DisturbanceModel` of the tones found, for an estimator or a loop.

        Args:
            bias: add a bias state; None: when the fitted bias is more than 3 standard errors
                from 0 on some axis, or when no tone was found (a model needs a state).
            std: the disturbance states' prior standard deviation (None: the estimator's).
            frequency_std: the frequencies' prior standard deviation as a fraction of each
                (None: the largest relative standard error ``max_m frequency_std_m / f_m``
                of the identification; 0: exact frequencies).

        Returns:
            ``DisturbanceModel(frequencies=..., bias=..., std=..., frequency_std=...)``
            (``frequency_std`` where the model takes one).

        Raises:
            InvalidValueError: ``frequency_std`` negative or above 1 (the model's check).
        """
        if bias is None:
            bias = bool(np.any(np.abs(self.bias) > 3 * self.bias_std)) or not self.frequencies
        kwargs: dict = {"frequencies": self.frequencies, "bias": bool(bias), "std": std}
        if "frequency_std" in {f.name for f in dataclasses.fields(DisturbanceModel)} and self.frequencies:
            if frequency_std is None:
                frequency_std = max(s / f for s, f in zip(self.frequency_std, self.frequencies))
            kwargs["frequency_std"] = frequency_std
        return DisturbanceModel(**kwargs)

    def figure(self, path: str) -> str:
        """Draw each search's periodogram with its threshold and the tones found, and write
        it to ``path`` atomically (its suffix picks the format; matplotlib, the ``[plot]``
        extra, is needed).

        Returns:
            ``path``.
        """
        import io

        from matplotlib.figure import Figure

        from blur_env.files import atomic_write_bytes

        f, power = self.periodogram
        rows = max(len(power), 1)
        fig = Figure(figsize=(10, 1.2 + 2.4 * rows), layout="constrained")
        axes = fig.subplots(rows, 1, squeeze=False, sharex=True)[:, 0]
        for i, ax in enumerate(axes):
            if i < len(power):
                ax.semilogy(f, np.maximum(power[i], 1e-2), color="tab:blue", lw=0.8,
                            label="power: the fall of chi2 with one more tone at f")
                ax.axhline(self.threshold[i], color="tab:red", ls="--", lw=1,
                           label=f"threshold (false alarm {FALSE_ALARM:g} by default)" if i == 0 else "threshold")
            for k, (fk, sk) in enumerate(zip(self.frequencies, self.frequency_std)):
                ax.axvline(fk, color="tab:green", lw=1.2, alpha=0.6, label="tones found" if k == 0 else None)
                if i == 0:
                    ax.annotate(f"{fk:.5g} +- {sk:.2g} Hz", (fk, 1.0), xycoords=("data", "axes fraction"),
                                rotation=90, va="top", ha="right", fontsize=8, color="tab:green")
            ax.set_ylabel(f"search {i + 1}: power")
            ax.legend(loc="lower right", fontsize=7)
        axes[-1].set_xlabel("frequency (Hz)")
        axes[0].set_title(f"{self.n_tones} tone(s) from {self.frames_used} frames; chi2/dof {self.chi2_dof:.3g}")
        buf = io.BytesIO()
        fmt = os.path.splitext(path)[1].lstrip(".").lower() or "png"
        fig.savefig(buf, format=fmt, dpi=100)
        atomic_write_bytes(path, buf.getvalue())
        return path

    def to_dict(self) -> dict:
        """A JSON-ready dict of every field (arrays as nested lists)."""
        f, p = self.periodogram
        return {
            "frequencies": list(self.frequencies), "frequency_std": list(self.frequency_std),
            "amplitudes": self.amplitudes.tolist(), "phases": self.phases.tolist(),
            "false_alarm": list(self.false_alarm), "alias_margin": list(self.alias_margin),
            "bias": self.bias.tolist(), "bias_std": self.bias_std.tolist(),
            "residual_std": self.residual_std.tolist(), "centroid_noise": self.centroid_noise.tolist(),
            "chi2_dof": self.chi2_dof, "threshold": list(self.threshold), "frames_used": self.frames_used,
            "periodogram": {"frequencies": np.asarray(f).tolist(), "power": np.asarray(p).tolist()},
        }


# --------------------------------------------------------------------------------------
# the frames' moments


def frame_moments(recording: Recording) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each frame's centroid and central moments of order 2 and 3 along each axis, with their
    standard deviations.

    The frame less its baseline (background and stray light) is summed over the other axis
    into a profile ``P``; its window is where the profile, smoothed by the kernel's width, is
    ``DETECTION_SIGMAS`` above its noise, widened by 5 kernel widths. A frame is left out
    (``valid`` False) when no pixel is, the window reaches the sensor's edge, or a pixel in
    it is missing (NaN) or at the ADC's full scale.

    Returns:
        ``(moments, std, valid)``: (J, axes, 3) ``m1 = sum eta P / S``, ``V = sum (eta -
        m1)^2 P / S`` and ``M3 = sum (eta - m1)^3 P / S`` (``S = sum P``; px, px^2, px^3),
        their standard deviations from the pixel variance ``v`` by their derivatives
        (``s1^2 = sum (eta - m1)^2 v / S^2``, ``sV^2 = sum ((eta - m1)^2 - V)^2 v / S^2``,
        ``s3^2 = sum ((eta - m1)^3 - M3 - 3 V (eta - m1))^2 v / S^2``), and (J, axes)
        whether the frame is usable.
    """
    cam, timing = recording.camera, recording.timing
    J, axes = recording.n_frames, recording.axes
    frames = recording.frames
    Ne = timing.exposure_steps
    moments, std = np.full((J, axes, MOMENTS), np.nan), np.full((J, axes, MOMENTS), np.nan)
    valid = np.zeros((J, axes), bool)
    sigma = [math.sqrt(sampled_central_moment(cam.kernel, *((2, 0) if a == 0 else (0, 2)), cam.mode))
             for a in range(axes)]
    for j in range(J):  # one frame at a time: the windows differ; the work inside is vectorized
        base = cam.baseline if not cam.stray_changes else cam.background + cam.stray_frame(
            j, timing.frame_start(j), Ne)
        Y = frames[j]
        var = pixel_variance(np.where(np.isfinite(Y), Y, 0.0), read_noise=cam.read_noise, gain=cam.gain,
                             bits=cam.bits, floor=1e-12)
        bad = ~np.isfinite(Y) | (Y >= cam.saturation)
        for a in range(axes):
            out = _axis_moments(Y - base, var, bad, a, sigma[a])
            if out is not None:
                moments[j, a], std[j, a] = out
                valid[j, a] = True
    return moments, std, valid


def _axis_moments(signal: np.ndarray, var: np.ndarray, bad: np.ndarray, axis: int, sigma: float):
    """One frame's moments and their standard deviations along ``axis`` (0: columns, eta_x;
    1: rows), or None (:func:`frame_moments`)."""
    other = 0 if axis == 0 else 1  # the image is (H, W): axis 0 runs along W
    profile = np.sum(np.where(bad, 0.0, signal), axis=other)
    pvar = np.sum(var, axis=other)
    pbad = np.any(bad, axis=other)
    width = max(int(math.ceil(sigma)), 1)
    box = np.ones(2 * width + 1)
    smooth = np.convolve(profile, box, "same")
    noise = np.sqrt(np.convolve(pvar, box, "same"))
    hit = np.flatnonzero(smooth > DETECTION_SIGMAS * noise)
    if len(hit) == 0:
        return None
    pad = int(math.ceil(_WINDOW_WIDTHS * sigma)) + width
    lo, hi = hit[0] - pad, hit[-1] + pad + 1
    if lo < 0 or hi > len(profile) or np.any(pbad[lo:hi]):
        return None
    P, v = profile[lo:hi], pvar[lo:hi]
    S = P.sum()
    if not S > 0:
        return None
    eta = np.arange(lo, hi, dtype=float)
    m1 = float(eta @ P / S)
    d = eta - m1
    V = float(d**2 @ P / S)
    M3 = float(d**3 @ P / S)
    grads = np.stack([d, d**2 - V, d**3 - M3 - 3 * V * d]) / S  # d moment / d P
    return np.array([m1, V, M3]), np.sqrt(grads**2 @ v)


# --------------------------------------------------------------------------------------
# the path's design


@dataclass(frozen=True)
class _Problem:
    """What every fit of a recording shares: the moments, the fixed parts of the path."""

    obs: np.ndarray     # (J, axes, 3) the path's moments: centroid less the kernel's centre, V, M3
    sig: np.ndarray     # (J, axes, 3) their standard deviations (1 where left out)
    valid: np.ndarray   # (J, axes)
    t: np.ndarray       # (J, Ne) exposed times from s0, s
    free: np.ndarray    # (axes, J, Ne, n) C A^k
    yu: np.ndarray      # (axes, J, Ne) the inputs' response
    gains: tuple        # per axis: the discrete plant (A, Bw, C) for G(f)
    tf: float
    span: float         # T, s


def _problem(recording: Recording) -> _Problem:
    from scipy.signal import lfilter, ss2tf  # here, not at import: scipy.signal costs 0.75 s of start-up

    moments, std, valid = frame_moments(recording)
    cam, timing = recording.camera, recording.timing
    J, axes, N, Ne, tf = recording.n_frames, recording.axes, timing.frame_steps, timing.exposure_steps, timing.tf
    k = (np.arange(J)[:, None] * N + np.arange(Ne)[None, :])  # (J, Ne) fast steps from s0
    # the image's moments are the path's plus the kernel's: its centre, and its cumulants of
    # order 2 and 3 (cumulants of independent sums add; the central moments of order 2 and 3
    # are the cumulants)
    kernel = np.array([[cam.kernel.center[a]] + [sampled_central_moment(
        cam.kernel, *((r, 0) if a == 0 else (0, r)), cam.mode) for r in (2, 3)] for a in range(axes)])
    obs = moments - kernel[None]
    free, yu, gains = [], [], []
    for a, plant in enumerate(recording.plants):
        d = discretize(plant, tf)
        A, B, C, D, Bw = (np.asarray(m, float) for m in (d.A, d.B, d.C, d.D, d.Bw))
        n = A.shape[0]
        # C A^k for the exposed steps: A^(jN) per frame times A^i inside it
        inner = np.empty((Ne, n, n))
        inner[0] = np.eye(n)
        for i in range(1, Ne):
            inner[i] = inner[i - 1] @ A
        step = np.linalg.matrix_power(A, N)
        starts = np.empty((J, n, n))
        starts[0] = np.eye(n)
        for j in range(1, J):
            starts[j] = step @ starts[j - 1]
        free.append(np.einsum("r,iab,jbc->jic", C[0], inner, starts))
        u = recording.inputs[:, :, a].reshape(-1)
        num, den = ss2tf(A, B, C, D)
        # y(k) = C x(k) + D u(k), x(0) = 0: the transfer function delays by the state's step
        y = lfilter(num[0], den, u)
        yu.append(y.reshape(J, N)[:, :Ne])
        gains.append((A, Bw, C))
    valid = valid & np.all(np.isfinite(obs), axis=-1) & np.all(std > 0, axis=-1)
    keep = valid[..., None]
    return _Problem(obs=np.where(keep, obs, 0.0), sig=np.where(keep, std, 1.0), valid=valid, t=k * tf,
                    free=np.stack(free), yu=np.stack(yu),
                    gains=tuple(gains), tf=tf, span=J * N * tf)


def _tone_columns(freqs: np.ndarray, t: np.ndarray) -> np.ndarray:
    """cos and sin of each frequency at the exposed times, tone by tone: (..., J, Ne, 2 m) for
    freqs (..., m) (columns ``cos f_1, sin f_1, cos f_2, ...``)."""
    w = 2 * np.pi * np.asarray(freqs)[..., None, :]  # (..., 1, m)
    start, inner = w * t[:, :1], w * (t[0] - t[0, 0])[:, None]  # (..., J, m), (..., Ne, m)
    # cos(a + b) and sin(a + b) from the frames' starts and the exposure's offsets: 2 (J + Ne)
    # trigonometric calls per tone instead of 2 J Ne
    cs, ss = np.cos(start)[..., :, None, :], np.sin(start)[..., :, None, :]
    ci, si = np.cos(inner)[..., None, :, :], np.sin(inner)[..., None, :, :]
    out = np.stack([cs * ci - ss * si, ss * ci + cs * si], axis=-1)
    return out.reshape(out.shape[:-2] + (2 * out.shape[-2],))


def _design(problem: _Problem, axis: int, tones: np.ndarray) -> np.ndarray:
    """The path's columns (..., J, Ne, P + 1): free response, offset, each tone's cos and sin,
    and last the inputs' response (whose coefficient is 1)."""
    tones = np.asarray(tones, float)
    lead = tones.shape[:-1]
    J, Ne = problem.t.shape
    free = np.broadcast_to(problem.free[axis], lead + problem.free[axis].shape)
    ones = np.ones(lead + (J, Ne, 1))
    yu = np.broadcast_to(problem.yu[axis][..., None], lead + (J, Ne, 1))
    return np.concatenate([free, ones, _tone_columns(tones, problem.t), yu], axis=-1)


def _predict(p: np.ndarray, X: np.ndarray):
    """The path's moments over each exposure, and their Jacobian, for parameters ``p`` (..., P).

    Args:
        p: the linear parameters (the inputs' response's coefficient 1 is appended).
        X: the path's columns (..., J, Ne, P + 1) (:func:`_design`).

    Returns:
        ``(moments, jacobian)``: (..., J, 3) the mean ``mu``, ``V = mean d^2`` and ``M3 =
        mean d^3`` (``d = y - mu``), and (..., J, 3, P) their derivatives ``mean phi``,
        ``2 mean(d phi)`` and ``3 mean(d^2 phi) - 3 V mean(phi)``.
    """
    P = p.shape[-1]
    pt = np.concatenate([p, np.ones(p.shape[:-1] + (1,))], axis=-1)
    y = np.matmul(X, pt[..., None, :, None])[..., 0]  # (..., J, Ne)
    mu = y.mean(-1)
    d = y - mu[..., None]
    d2 = d * d
    V, M3 = d2.mean(-1), (d2 * d).mean(-1)
    return np.stack([mu, V, M3], -1), _chain(d, d2, V, X[..., :P])


def _chain(d: np.ndarray, d2: np.ndarray, V: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """The moments' derivatives (..., J, 3, K) along path derivatives ``dy`` (..., J, Ne, K):
    ``mean dy``, ``2 mean(d dy)`` and ``3 mean(d^2 dy) - 3 V mean(dy)``."""
    Ne = dy.shape[-2]
    mean = dy.mean(-2)
    dV = 2 * np.matmul(d[..., None, :], dy)[..., 0, :] / Ne
    dM3 = 3 * np.matmul(d2[..., None, :], dy)[..., 0, :] / Ne - 3 * V[..., None] * mean
    shape = np.broadcast_shapes(mean.shape, dV.shape)
    return np.stack([np.broadcast_to(mean, shape), dV, dM3], -2)


def _residuals(p, X, obs, sig, w):
    """Weighted residuals (..., 3 J) and their Jacobian (..., 3 J, P) (the module's model)."""
    model, jac = _predict(p, X)
    scale = (w[:, None] / sig)  # (J, 3)
    r = (obs - model) * scale
    J = jac * scale[..., None]
    return r.reshape(r.shape[:-2] + (-1,)), J.reshape(J.shape[:-3] + (-1, J.shape[-1]))


def _lm(p, X, obs, sig, w, iterations: int = _LM_ITERATIONS):
    """Levenberg-Marquardt from p (..., P), each problem of the batch on its own damping.

    Returns:
        ``(p, chi2)`` at the end.
    """
    r, J = _residuals(p, X, obs, sig, w)
    chi2 = np.sum(r**2, -1)
    lam = np.full(chi2.shape, 1e-3)
    P = p.shape[-1]
    eye = np.eye(P)
    stalled = 0
    for _ in range(iterations):
        Jt = np.swapaxes(J, -1, -2)
        H = Jt @ J
        g = (Jt @ r[..., None])[..., 0]
        d = np.diagonal(H, axis1=-2, axis2=-1)
        step = np.linalg.solve(H + lam[..., None, None] * (d[..., None, :] * eye + 1e-12 * eye), g[..., None])[..., 0]
        q = p + step
        nr, nJ = _residuals(q, X, obs, sig, w)
        nchi2 = np.sum(nr**2, -1)
        better = nchi2 < chi2
        # stop once no problem of the batch gains more than a part in 1e9 twice in a row
        stalled = 0 if np.any(chi2 - nchi2 > 1e-9 * chi2) else stalled + 1
        if stalled >= 2:
            break
        b = better[..., None]
        p = np.where(b, q, p)
        r = np.where(b, nr, r)
        J = np.where(b[..., None], nJ, J)
        chi2 = np.where(better, nchi2, chi2)
        lam = np.where(better, lam / 3, lam * 4)
    return p, chi2


def _axis_data(problem: _Problem, axis: int):
    """The axis' observed moments, their standard deviations and weights (frames left out weigh 0)."""
    return problem.obs[:, axis], problem.sig[:, axis], problem.valid[:, axis].astype(float)


def _n_linear(problem: _Problem, tones: int) -> int:
    """Linear parameters per axis: the free response, the offset and two per tone."""
    return problem.free.shape[-1] + 1 + 2 * tones


def _fit_fixed(problem: _Problem, freqs: np.ndarray, params: list[np.ndarray]) -> tuple[list[np.ndarray], float]:
    """The linear parameters of every axis at fixed frequencies (LM from ``params``), and the chi2."""
    out, total = [], 0.0
    for axis in range(problem.valid.shape[1]):
        p, chi2 = _lm(params[axis], _design(problem, axis, freqs), *_axis_data(problem, axis))
        out.append(p)
        total += float(chi2)
    return out, total


def _start(problem: _Problem, freqs: np.ndarray) -> list[np.ndarray]:
    """Linear parameters from the centroids alone (weighted least squares, a light ridge)."""
    out = []
    for axis in range(problem.valid.shape[1]):
        a = _design(problem, axis, freqs).mean(-2)
        obs, sig, w = _axis_data(problem, axis)
        X = a[:, :-1] * (w / sig[:, 0])[:, None]
        r = (obs[:, 0] - a[:, -1]) * w / sig[:, 0]
        H = X.T @ X
        out.append(np.linalg.solve(H + 1e-9 * np.trace(H) * np.eye(len(H)) + 1e-300, X.T @ r))
    return out


def _scan(problem: _Problem, freqs: np.ndarray, params: list[np.ndarray], grid: np.ndarray,
          phases: int = 0) -> tuple[np.ndarray, list]:
    """chi2 of the model with one more tone at each grid frequency, and its parameters.

    The new tone starts from the centroids' least squares and from the same phase scaled so
    its spread explains the mean excess spread; with ``phases`` also from that radius at
    ``phases`` phases evenly spaced (a tone on a multiple of the frame rate has the same
    phase in every frame: its centroids give its phase and the offset only together). Every
    linear parameter is free; the best start's fit is kept.

    Returns:
        ``(chi2, params)``: (F,) summed over the axes, and per axis (F, P) the parameters.
    """
    chi2 = np.zeros(len(grid))
    best = []
    m = len(freqs)
    for axis in range(problem.valid.shape[1]):
        obs, sig, w = _axis_data(problem, axis)
        base, _ = _predict(params[axis], _design(problem, axis, freqs))
        excess = np.sum(w * (obs[:, 1] - base[:, 1])) / max(np.sum(w), 1.0)
        res = (obs[:, 0] - base[:, 0]) * w / sig[:, 0]
        axis_p = np.empty((len(grid), len(params[axis]) + 2))
        for lo in range(0, len(grid), _CHUNK):
            f = grid[lo:lo + _CHUNK]
            ff = np.concatenate([np.broadcast_to(freqs, (len(f), m)), f[:, None]], axis=1)
            X = _design(problem, axis, ff)
            a = X.mean(-2)
            an = a[:, :, -3:-1] * (w / sig[:, 0])[None, :, None]  # the new tone's centroid columns
            H = np.einsum("fjp,fjq->fpq", an, an)
            alpha = np.linalg.solve(H + (1e-9 * np.trace(H, axis1=1, axis2=2) + 1e-300)[:, None, None] * np.eye(2),
                                    np.einsum("fjp,j->fp", an, res)[..., None])[..., 0]
            gain2 = np.clip(1 - np.mean(a[:, :, -3] ** 2 + a[:, :, -2] ** 2, axis=1), 1e-3, 1)  # 1 - |K|^2
            radius = np.sqrt(2 * max(excess, 0.0) / gain2)
            norm = np.hypot(alpha[:, 0], alpha[:, 1])
            scaled = alpha * (radius / np.where(norm > 0, norm, 1.0))[:, None]
            scaled[norm == 0] = np.stack([radius[norm == 0], np.zeros(np.sum(norm == 0))], -1)
            turns = 2 * np.pi * np.arange(phases) / max(phases, 1)
            ring = radius[None, :, None] * np.stack([np.cos(turns), np.sin(turns)], -1)[:, None, :]
            starts = np.concatenate([np.stack([alpha, scaled]), ring])  # (2 + phases, F, 2)
            p0 = np.concatenate([np.broadcast_to(params[axis], (len(starts), len(f), len(params[axis]))), starts],
                                axis=-1)
            p, c = _lm(p0, X[None], obs, sig, w)
            pick = np.argmin(c, axis=0)
            idx = np.arange(len(f))
            chi2[lo:lo + _CHUNK] += c[pick, idx]
            axis_p[lo:lo + _CHUNK] = p[pick, idx]
        best.append(axis_p)
    return chi2, best


def _pack(freqs: np.ndarray, params: list[np.ndarray]) -> np.ndarray:
    return np.concatenate([np.asarray(freqs, float), *params])


def _unpack(theta: np.ndarray, m: int, axes: int) -> tuple[np.ndarray, list[np.ndarray]]:
    freqs, rest = theta[:m], theta[m:]
    size = len(rest) // axes
    return freqs, [rest[i * size:(i + 1) * size] for i in range(axes)]


def _all_residuals(problem: _Problem, theta: np.ndarray, m: int) -> np.ndarray:
    axes = problem.valid.shape[1]
    freqs, params = _unpack(theta, m, axes)
    out = []
    for axis in range(axes):
        r, _ = _residuals(params[axis], _design(problem, axis, freqs), *_axis_data(problem, axis))
        out.append(r)
    return np.concatenate(out)


def _all_jacobian(problem: _Problem, theta: np.ndarray, m: int) -> np.ndarray:
    """The Jacobian of :func:`_all_residuals`: the linear parameters' from :func:`_predict`,
    each frequency's by ``dy/df_m = 2 pi t (s_m cos(2 pi f_m t) - c_m sin(2 pi f_m t))``."""
    axes = problem.valid.shape[1]
    freqs, params = _unpack(theta, m, axes)
    size = len(params[0])
    n = problem.free.shape[-1]
    rows = []
    for axis in range(axes):
        X = _design(problem, axis, freqs)
        obs, sig, w = _axis_data(problem, axis)
        p = params[axis]
        y = X @ np.append(p, 1.0)
        d = y - y.mean(-1, keepdims=True)
        d2 = d * d
        V = d2.mean(-1)
        tone = X[..., n + 1:n + 1 + 2 * m].reshape(X.shape[:-1] + (m, 2))  # cos, sin
        c, s = p[n + 1::2][:m], p[n + 2::2][:m]
        dy = 2 * np.pi * problem.t[..., None] * (s * tone[..., 0] - c * tone[..., 1])  # (J, Ne, m)
        scale = (w[:, None] / sig)[..., None]
        jf = -(_chain(d, d2, V, dy) * scale).reshape(-1, m)
        jp = -(_chain(d, d2, V, X[..., :size]) * scale).reshape(-1, size)
        block = np.zeros((jp.shape[0], m + axes * size))
        block[:, :m] = jf
        block[:, m + axis * size:m + (axis + 1) * size] = jp
        rows.append(block)
    return np.concatenate(rows)


def _refine(problem: _Problem, freqs: np.ndarray, params: list[np.ndarray], band: tuple[float, float]):
    """Nonlinear least squares over the frequencies and every linear parameter together.

    Returns:
        ``(freqs, params, chi2, covariance)`` (the covariance unscaled, ``(J^T J)^-1``).
    """
    m, axes = len(freqs), problem.valid.shape[1]
    theta0 = _pack(freqs, params)
    lower = np.full(theta0.shape, -np.inf)
    upper = np.full(theta0.shape, np.inf)
    lower[:m], upper[:m] = band
    theta0[:m] = np.clip(theta0[:m], band[0] + 1e-9, band[1] - 1e-9)
    fit = least_squares(lambda th: _all_residuals(problem, th, m), theta0, jac=lambda th: _all_jacobian(problem, th, m),
                        bounds=(lower, upper),
                        x_scale="jac", method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=200)
    Jac = fit.jac
    cov = np.linalg.pinv(Jac.T @ Jac)
    freqs, params = _unpack(fit.x, m, axes)
    return freqs, params, float(2 * fit.cost), cov


def _check(recording, max_tones, fmin, fmax, false_alarm) -> tuple[int, float, float, float]:
    if not isinstance(recording, Recording):
        raise InvalidInputError(f"identify_tones: recording must be a Recording, got {type(recording).__name__}")
    max_tones = integer("identify_tones: max_tones", max_tones, 0, 16)
    nyquist = 0.5 / recording.timing.tf
    fmin = number("identify_tones: fmin", fmin, positive=True)
    fmax = min(50.0, 0.45 / recording.timing.tf) if fmax is None else number("identify_tones: fmax", fmax,
                                                                              positive=True)
    if not fmin < fmax <= nyquist:
        raise InvalidValueError(f"identify_tones: need 0 < fmin < fmax <= the fast rate's Nyquist frequency "
                                f"{nyquist:g} Hz, got fmin={fmin:g}, fmax={fmax:g}", "identify_tones: fmax")
    false_alarm = number("identify_tones: false_alarm", false_alarm, positive=True)
    if not false_alarm < 1:
        raise InvalidValueError(f"identify_tones: false_alarm must be in (0, 1), got {false_alarm:g}",
                                "identify_tones: false_alarm")
    return max_tones, fmin, fmax, false_alarm


def identify_tones(recording: Recording, *, max_tones: int = 4, fmin: float = 1.0, fmax: float | None = None,
                   false_alarm: float = FALSE_ALARM) -> ToneIdentification:
    """The tones in a recording, their frequencies with standard errors, amplitudes and phases.

    The method is the module docstring's: the frames' centroids and spreads fitted with the
    plant's path under the tones, one tone at a time from a least-squares periodogram over
    ``[fmin, fmax]``, each peak kept while its false-alarm probability is below
    ``false_alarm``, then all tones refined together and their aliases ``+-f + n / Ts`` tried.

    Args:
        recording: the recording (its plants, timing and camera are the model; its inputs are
            known). Its truth, if any, is not read.
        max_tones: the most tones to look for (0 .. 16).
        fmin: the band's lower end in Hz (> 0).
        fmax: its upper end in Hz (None: 50 Hz, at most 0.45 of the fast rate); at most the
            fast rate's Nyquist frequency.
        false_alarm: the probability that noise alone makes a tone, in (0, 1).

    Returns:
        The :class:`ToneIdentification`.

    Raises:
        InvalidInputError: ``recording`` not a Recording, an argument of the wrong kind.
        InvalidValueError: an argument out of range, or fewer usable frames than the model
            has parameters.
    """
    max_tones, fmin, fmax, false_alarm = _check(recording, max_tones, fmin, fmax, false_alarm)
    problem = _problem(recording)
    axes = recording.axes
    n_obs = MOMENTS * int(problem.valid.sum())
    if n_obs <= axes * (_n_linear(problem, 0) + 3):
        raise InvalidValueError(f"identify_tones: {int(problem.valid.sum())} usable frame moments are too few "
                                "(a frame off the sensor, clipped, saturated or with missing pixels is left out)",
                                "identify_tones: recording")
    grid = np.arange(fmin, fmax, 1.0 / (OVERSAMPLING * problem.span))
    independent = max((fmax - fmin) * problem.span, 1.0)
    freqs = np.zeros(0)
    params, chi2 = _fit_fixed(problem, freqs, _start(problem, freqs))
    powers, thresholds = [], []
    band = (fmin, fmax)
    z_needed = _power_needed(false_alarm, independent)
    while len(freqs) < max_tones:
        scan, scan_p = _scan(problem, freqs, params, grid)
        power = chi2 - scan
        best = int(np.argmax(power))
        dof = n_obs - axes * _n_linear(problem, len(freqs) + 1) - len(freqs) - 1
        scale = max(scan[best] / dof, 1.0)
        powers.append(power)
        thresholds.append(z_needed * scale)
        if not _false_alarm(power[best] / scale, independent) < false_alarm:
            break
        freqs = np.append(freqs, grid[best])
        params = [p[best] for p in scan_p]
        freqs, params, chi2, _ = _refine(problem, freqs, params, band)
        freqs, params, chi2, _ = _resolve_aliases(problem, freqs, params, chi2, band)
    for _ in range(_FINAL_ROUNDS):
        # tones on aliases of one another can stand in for a tone together (a multiple of the
        # frame rate, 2.5 Hz here, has the same phase in every frame): drop those the others
        # make unnecessary, then try each remaining tone's aliases again
        freqs, params, chi2, faps = _prune(problem, freqs, params, chi2, band, z_needed, independent, n_obs)
        freqs, params, chi2, moved = _resolve_aliases(problem, freqs, params, chi2, band)
        if not moved:
            break
    else:
        freqs, params, chi2, faps = _prune(problem, freqs, params, chi2, band, z_needed, independent, n_obs)
    periodogram = (grid, np.array(powers).reshape(len(powers), len(grid)))
    return _result(recording, problem, freqs, params, chi2, faps, periodogram, tuple(thresholds), band)


def _power_needed(false_alarm: float, independent: float) -> float:
    """The power ``z`` whose false-alarm probability ``1 - (1 - exp(-z / 2))^M`` is ``false_alarm``."""
    return -2 * math.log(-math.expm1(math.log1p(-false_alarm) / independent))


def _false_alarm(z: float, independent: float) -> float:
    """``1 - (1 - exp(-z / 2))^M``: that noise alone gives some frequency a power ``z``."""
    return -math.expm1(independent * math.log1p(-math.exp(-z / 2))) if z < 1400 else 0.0


def _without(problem: _Problem, params: list[np.ndarray], i: int) -> list[np.ndarray]:
    """The linear parameters without tone ``i``'s two."""
    first = problem.free.shape[-1] + 1 + 2 * i
    return [np.delete(p, [first, first + 1]) for p in params]


def _prune(problem: _Problem, freqs, params, chi2, band, z_needed: float, independent: float, n_obs: int):
    """Backward elimination: the tone whose removal raises ``chi2`` least is dropped while that
    rise (over ``max(1, chi2 / dof)``) is below the detection's power ``z_needed`` (a tone
    found early can be made unnecessary by later ones, a close pair's second by the first's
    refinement).

    Returns:
        ``(freqs, params, chi2, false_alarm)``, the last each tone's false-alarm probability
        from its rise in the final fit.
    """
    axes = problem.valid.shape[1]
    while len(freqs):
        dof = max(n_obs - axes * _n_linear(problem, len(freqs)) - len(freqs), 1)
        scale = max(chi2 / dof, 1.0)
        fits = [_refine(problem, np.delete(freqs, i), _without(problem, params, i), band) if len(freqs) > 1
                else (np.zeros(0), _without(problem, params, i), None, None) for i in range(len(freqs))]
        if len(freqs) == 1:
            p0, c0 = _fit_fixed(problem, np.zeros(0), fits[0][1])
            fits = [(np.zeros(0), p0, c0, None)]
        rise = np.array([f[2] - chi2 for f in fits]) / scale
        weakest = int(np.argmin(rise))
        if rise[weakest] >= z_needed:
            return freqs, params, chi2, [_false_alarm(z, independent) for z in rise]
        freqs, params, chi2 = fits[weakest][0], fits[weakest][1], fits[weakest][2]
    return freqs, params, chi2, []


def _aliases(problem: _Problem, f: float, band: tuple[float, float]) -> np.ndarray:
    """A tone's aliases in the band: ``+-f + n / Ts`` at least a quarter of ``1 / Ts`` from ``f``."""
    fs = problem.valid.shape[0] / problem.span  # the frame rate 1 / Ts
    n = np.arange(-math.ceil(band[1] / fs) - 1, math.ceil(band[1] / fs) + 2)
    cand = np.concatenate([f + n * fs, -f + n * fs])
    return cand[(cand >= band[0]) & (cand <= band[1]) & (np.abs(cand - f) > 0.25 * fs)]


def _alias_margins(problem: _Problem, freqs: np.ndarray, params: list[np.ndarray], chi2: float,
                   band: tuple[float, float]) -> list[float]:
    """How much each tone's best other alias (the linear parameters refitted) raises ``chi2``."""
    out = []
    for i in range(len(freqs)):
        cand = _aliases(problem, freqs[i], band)
        if len(cand) == 0:
            out.append(float("inf"))
            continue
        scan, _ = _scan(problem, np.delete(freqs, i), _without(problem, params, i), cand, phases=ALIAS_PHASES)
        out.append(float(scan.min() - chi2))
    return out


def _resolve_aliases(problem: _Problem, freqs: np.ndarray, params: list[np.ndarray], chi2: float,
                     band: tuple[float, float]):
    """Each tone moved to each of its aliases ``+-f + n / Ts`` in the band (the others kept):
    the :data:`ALIAS_TRIES` best fits' refined, the best kept where it beats the current one.

    Returns:
        ``(freqs, params, chi2)`` and whether a tone moved.
    """
    moved = False
    for i in range(len(freqs)):
        cand = _aliases(problem, freqs[i], band)
        if len(cand) == 0:
            continue
        others = np.delete(freqs, i)
        scan, scan_p = _scan(problem, others, _without(problem, params, i), cand, phases=ALIAS_PHASES)
        for best in np.argsort(scan)[:ALIAS_TRIES]:
            if not scan[best] < chi2:
                break
            new_f, new_p, new_chi2, _ = _refine(problem, np.append(others, cand[best]),
                                                [p[best] for p in scan_p], band)
            if new_chi2 < chi2:
                order = np.r_[np.arange(i), len(others), np.arange(i, len(others))]
                freqs = new_f[order]
                nlin = problem.free.shape[-1] + 1
                params = [np.concatenate([p[:nlin], p[nlin:].reshape(-1, 2)[order].ravel()]) for p in new_p]
                chi2, moved = new_chi2, True
    return freqs, params, chi2, moved


def _gain(plant: tuple, f: float) -> complex:
    """``G(f) = C (e^{i 2 pi f tf} I - Ad)^-1 Bwd`` of a discretized axis (``tf`` folded in)."""
    A, Bw, C, z = plant
    return complex((C @ np.linalg.solve(z(f) * np.eye(len(A)) - A, Bw))[0, 0])


def _result(recording: Recording, problem: _Problem, freqs, params, chi2, faps, periodogram, threshold,
            band) -> ToneIdentification:
    """The :class:`ToneIdentification` of a fit (its covariance recomputed at the end)."""
    axes, m = recording.axes, len(freqs)
    if m:
        freqs, params, chi2, cov = _refine(problem, np.asarray(freqs), params, band)
        margins = _alias_margins(problem, freqs, params, chi2, band)
    else:
        margins = []
        theta = _pack(freqs, params)
        jac = np.empty((len(_all_residuals(problem, theta, 0)), len(theta)))
        for i in range(len(theta)):  # linear in the centroids, nearly so in the spreads: a central difference
            h = 1e-6 * max(abs(theta[i]), 1.0)
            e = np.zeros_like(theta)
            e[i] = h
            jac[:, i] = (_all_residuals(problem, theta + e, 0) - _all_residuals(problem, theta - e, 0)) / (2 * h)
        cov = np.linalg.pinv(jac.T @ jac)
    n_obs = MOMENTS * int(problem.valid.sum())
    dof = max(n_obs - len(_pack(freqs, params)), 1)
    scale = max(chi2 / dof, 1.0)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0) * scale)
    order = np.argsort(freqs)
    n = problem.free.shape[-1]
    size = _n_linear(problem, m)
    tf = problem.tf
    amps, phases = np.zeros((m, axes)), np.zeros((m, axes))
    bias, bias_std, resid, noise = (np.zeros(axes) for _ in range(4))
    for axis in range(axes):
        A, Bw, C = problem.gains[axis]
        plant = (A, Bw, C, lambda f: np.exp(2j * np.pi * f * tf))
        p = params[axis]
        for out_i, i in enumerate(order):
            c, s = p[n + 1 + 2 * i], p[n + 2 + 2 * i]
            g = _gain(plant, freqs[i])
            amps[out_i, axis] = math.hypot(c, s) / abs(g)
            phases[out_i, axis] = (math.atan2(c, s) - np.angle(g)) % (2 * np.pi)
        g0 = _gain(plant, 0.0).real
        bias[axis] = p[n] / g0
        bias_std[axis] = std[m + axis * size + n] / abs(g0)
        model, _ = _predict(p, _design(problem, axis, freqs))
        w = problem.valid[:, axis]
        r = (problem.obs[:, axis, 0] - model[:, 0])[w]
        resid[axis] = math.sqrt(float(np.mean(r**2))) if len(r) else float("nan")
        noise[axis] = math.sqrt(float(np.mean(problem.sig[w, axis, 0] ** 2))) if len(r) else float("nan")
    return ToneIdentification(
        frequencies=tuple(float(freqs[i]) for i in order), frequency_std=tuple(float(std[i]) for i in order),
        amplitudes=amps, phases=phases, false_alarm=tuple(float(faps[i]) for i in order),
        alias_margin=tuple(margins[i] for i in order), bias=bias,
        bias_std=bias_std, residual_std=resid, centroid_noise=noise, chi2_dof=float(chi2 / dof),
        periodogram=periodogram, threshold=tuple(float(x) for x in threshold),
        frames_used=int(np.all(problem.valid, axis=1).sum()),
    )
