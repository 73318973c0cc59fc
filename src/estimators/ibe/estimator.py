"""Image-blur-based estimator (IBE, eq. 32): fit the whole predicted streak to the frame.

The paper's IBE minimizes ``||Y_j - C_hat(x(j, 0))||^2`` over one frame. This one is a
maximum a posteriori (iterated Kalman) update whose measurement is the whole image, over
the joint state ``z = [theta, c]`` of the mirror and an unknown static background::

    z_opt = argmin_z  1/2 (z - z_prior)^T P_prior^-1 (z - z_prior)
                      + sum_m sum_eta rho( (Y_m - C_hat_m(theta) - b(c)) / sigma_m )

- ``theta = x(j-K+1, 0)``, the start of the oldest of the last ``horizon = K`` frames (the
  moving-horizon IBE the paper names as future work; ``K = 1``: one frame, the paper's);
- ``C_hat_m`` renders the predicted streak (eq. 10) plus the camera's known background;
- ``b(c)`` is the unknown background (stray light of any shape, a wrong dark level): a
  smooth spline (:mod:`estimators.ibe.background`) on by default whenever the camera model has
  no stray light. Light stays where it is while the streak moves, so ``c`` is carried from
  frame to frame (constant, with a small random-walk ``background_drift``) and identified
  across frames;
- ``sigma_m^2`` the camera's full pixel variance at the predicted image (read, shot and
  quantization noise, :func:`blur_env.noise.pixel_variance`): ``weighting="camera"``;
- ``rho`` Huber's loss (default on a camera with noise: outlier pixels such as hot pixels
  and cosmic-ray hits count linearly, not squared) or the l2 loss;
- the prior ``(z_prior, P_prior)`` propagates the last a posteriori estimate:
  ``x_prior = As x_post + Bs us``, ``P_prior = F P_post F^T + Q`` (``use_prior=False``:
  the state part is dropped, the frame alone decides, as in the paper).

Gauss-Newton with a backtracking line search (Sec. IX-A), analytic Jacobian through the
renderer; it stops once a step is below ``stat_tol`` standard deviations of the estimate.
``P_post`` is the inverse of the Gauss-Newton Hessian at the solution (the Laplace
approximation of the posterior), so with ``weighting="camera"`` it is the Cramer-Rao
covariance under the camera's real noise. Saturated and NaN pixels are left out.

Cold start (no prior): the background under the frame's light is guessed first
(:func:`~estimators.ibe.background.robust_baseline`); candidate states seeded from the lit
regions (:mod:`estimators.ibe.startup`) are ranked against the binned profile, the best few
and the best one's time reversal are refined coarsely, the best to the end, and the
distinct ones are kept as hypotheses until a two-frame fit picks one (a single frame
cannot tell a path from its reversal). A tracked fit is re-examined only when it is really
lost: when its estimate leaves the sensor (the start-up replaces it at once), or when its
cost exceeds ``reacquire`` times the track's reference on two frames in a row (the
reference is what the noise explains until a contest the track won makes it the track's
own cost); then the tracked state and fresh start-up fits compete on a two-frame fit, and
a candidate replaces the track only if it fits both frames better.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.linalg import block_diag

from blur_env.camera import Camera
from blur_env.kernel import sampled_central_moment
from blur_env.noise import pixel_variance
from blur_env.plant import Plant
from blur_env.timing import Timing
from blur_env.validation import integer, number

from ..core.base import Correction, Diagnostics, Estimator, choice, drive, flag
from ..core.streak import FAR_OFF_SENSOR, position_tangents, predict_frames, window_affine
from .background import SplineBackground, robust_baseline
from .startup import (
    BinnedProfile,
    bright_regions,
    distinct,
    mean_matched_states,
    mean_ridge,
    path_design,
    region_moments,
)

__all__ = ["IBE"]

#: Background knot spacing in kernel standard deviations (the largest of the two axes), and
#: the most functions per axis on a row sensor and on a 2-D one (whose tensor-product
#: background has the square of it: at most 10 x 10 functions, the solve's cost).
BACKGROUND_SPACING_SIGMAS = 4.0
BACKGROUND_MAX_PER_AXIS_1D = 40
BACKGROUND_MAX_PER_AXIS_2D = 10
#: Cold-start prior of the background: std of its level and of its second differences, in
#: units of one fast step's peak ``a Tf`` (weak: the start-up fit is rough under the streak).
BACKGROUND_LEVEL_STD = 10.0
BACKGROUND_ROUGHNESS_STD = 1.0
#: Stiffness of the start-up's first guess of the background under the streak, in pixels'
#: worth of data per unit second difference (:func:`~estimators.ibe.background.robust_baseline`).
BASELINE_STIFFNESS = 100.0
#: The noise sigma that guess assumes at least, in units of one fast step's peak ``a Tf``: a
#: noise-free camera's frame still has pixels "above the fit" (a hundredth of a step's light).
BASELINE_MIN_STD = 1e-2
#: Default background random walk per frame, in noise standard deviations.
BACKGROUND_DRIFT = 0.05
#: Variance floor relative to (a Tf)^2, one fast step's peak: a noise-free camera's weights.
VARIANCE_FLOOR = 1e-12
#: Start-up: candidate states refined on the first frame (the best by the binned profile) and
#: the most Gauss-Newton tries to get them with the spot on the sensor; candidates kept per
#: axis, and, on a 2-D sensor, the best of each axis whose combinations are tried (3 x 3).
STARTUP_REFINED = 2
STARTUP_TRIES = 2 * STARTUP_REFINED
STARTUP_PER_AXIS = 4
STARTUP_JOINT_PER_AXIS = 3
#: Lit regions of a profile that seed candidates, found at these thresholds (fractions of
#: the profile's peak: light the background guess missed merges with the streak at a low one,
#: the streak's bright turning points stand alone at a high one), and the means spread
#: evenly across each region that seed candidates besides the region's own mean.
STARTUP_REGIONS = 6
STARTUP_LEVELS = (0.05, 0.3, 0.6)
STARTUP_MEANS = 5
#: A lit region is above this many noise sigmas of the profile (the frame's noise summed
#: across the axis): the noise alone makes no region.
STARTUP_FLOOR_SIGMAS = 5.0
#: Runs of lit pixels closer than this many kernel sigmas are one region (light that close
#: overlaps under the kernel: one source), and a region's moments take in this many kernel
#: sigmas beyond its ends (the kernel's tails of its light: all but 3e-5 of it on each side).
STARTUP_REGION_GAP = 4.0
STARTUP_REGION_MARGIN = 4.0
#: A region's candidates spread about its mean over its RMS extent plus this many kernel
#: sigmas (a short path's extent is lost under the kernel's width: the spread never collapses).
STARTUP_SPREAD_PAD = 1.0
#: The profile model's bin width in kernel sigmas (:class:`~estimators.ibe.startup.BinnedProfile`):
#: about a spot width; coarser bins are cheaper and average more noise, finer ones resolve
#: little the kernel has not blurred away.
STARTUP_BIN_SIGMAS = 2.0
#: The finer candidate searches: about this many of the best, at these fractions of the
#: spread, each with 1 / ``STARTUP_REFINE_SPLIT`` of the design's states shared among them.
STARTUP_REFINE_SEEDS = 8
STARTUP_REFINE_SCALES = (0.15, 0.05)
STARTUP_REFINE_SPLIT = 2
#: Distinct candidates, paths apart by more than this many kernel sigmas (RMS): the seeds of
#: the finer searches, and the candidates kept per axis.
STARTUP_SEED_SEPARATION = 0.25
STARTUP_PICK_SEPARATION = 0.5
#: Distinct hypotheses: exposure paths apart by more than this fraction of the spot size (the
#: smaller kernel sigma; runs from different candidates stop a noise-level distance from the
#: same minimum).
HYPOTHESIS_SEPARATION = 0.05
#: Huber's loss: residuals beyond this many thresholds of a converged fit are gross outliers,
#: dropped when they are at most this fraction of the pixels.
HUBER_REJECT = 10.0
HUBER_REJECT_MAX = 0.01
#: A start-up fit holds tones that turn by less than ``SLOW_TONE`` radians over an exposure
#: to this fraction of their prior standard deviation.
HELD_FRACTION = 1e-3
SLOW_TONE = 1.0
#: A re-acquisition candidate must beat the track's two-frame cost by this fraction.
REACQUIRE_MARGIN = 0.02
#: Recent frames whose median cost is the track's reference.
COST_HISTORY = 8
#: Gauss-Newton (:class:`_GaussNewton`), step lengths in standard deviations of the estimate
#: (``sqrt(d^T H d)``): a step shorter than ``_NEAR`` ends near the minimum (the joint step
#: starts there; a coarse solve stops); one shorter than ``_TRUSTED`` is taken as it is, and so
#: is one within ``_NEAR`` that moves the path by at most ``_TRUSTED_SHIFT`` spot widths (the
#: streak is linear in the state to (shift / width)^2: the step lands closer than the noise
#: can tell).
_NEAR = 10.0
_TRUSTED = 3.0
_TRUSTED_SHIFT = 0.01
#: Line search: at most this many trial points, halving the step each time (down to 2^-11 of
#: a Gauss-Newton step), before the direction is given up (no descent along it: a minimum).
_BACKTRACKS = 12
#: A step turning back on the last one (cosine in the Hessian's metric below minus this: more
#: than 120 degrees, a curved valley) starts the line search at ``_TURN_BACK_ALPHA``.
_TURN_BACK_COS = 0.5
_TURN_BACK_ALPHA = 0.5
#: A line-search trial of a long step (beyond ``_NEAR``) at least this fraction of it is
#: rendered with its Jacobian (it is most likely kept: no second render).
_TRIAL_JACOBIAN = 0.5


#: Largest window, start-up hypotheses and candidates (each costs memory and time linearly).
MAX_HORIZON = 100
MAX_HYPOTHESES = 100
MAX_CANDIDATES = 100_000
#: Largest accepted values of the tuning arguments (sigmas, ratios, counts): far beyond any
#: use, and below where their squares overflow.
_ARGUMENT_LIMITS = {
    "huber_delta": 1e6, "xtol": 1.0, "ftol": 1.0, "stat_tol": 1e6, "reacquire": 1e12,
    "background_drift": 1e12,
}


@dataclass
class _Fit:
    """One Gauss-Newton solve over a window: its minimizer, Hessian and costs."""

    theta: np.ndarray  # x at the window's first frame start
    c: np.ndarray  # background coefficients
    hessian: np.ndarray | None  # Gauss-Newton Hessian (data + prior) over z = [theta, c]
    data_cost: float
    cost: float  # data + prior
    expected: float  # what the data cost is at the truth on average (half a unit per pixel)
    iterations: int
    converged: bool
    last_path: np.ndarray  # exposed outputs of the window's newest frame
    outliers: int = 0  # gross outlier pixels left out (Huber's loss)


class _SolveRequest(NamedTuple):
    """A fit an update asks for: :meth:`IBE._solve` of ``window`` from ``(theta0, c0)`` under
    the prior ``(zbar, info)`` of its first frame (an update's generator yields it, or a list
    of them, and is sent the fits: :func:`~estimators.core.base.drive`, or many estimators' at
    once, :func:`estimators.core.batch.update_many`)."""

    est: IBE
    window: list
    theta0: np.ndarray
    c0: np.ndarray
    zbar: np.ndarray | None
    info: np.ndarray | None
    coarse: bool = False

    def solve(self) -> _Fit:
        return self.est._solve(self.window, self.theta0, self.c0, self.zbar, self.info, coarse=self.coarse)


@dataclass
class _Entry:
    """A frame in the window, with the prior the filter had when it arrived (arrival cost)."""

    Y: np.ndarray
    us: np.ndarray
    zbar: np.ndarray | None
    info: np.ndarray | None  # prior information (nz, nz); None: no prior at all
    cold: bool = False  # its prior is the start-up's (:meth:`IBE._cold_info`)


class IBE(Estimator):
    """Image-blur-based estimator (see the module docstring).

    Args:
        plant, timing, camera, axes: the model (see :class:`~estimators.core.base.Estimator`).
        horizon: K >= 1 frames in the cost (default 1; the start-up always fits two).
        weighting: ``"camera"`` (default: each pixel's variance under the camera's noise
            model at the predicted image; ``"poisson"`` is the same), or ``"uniform"`` (one
            variance, the camera's at the background level).
        loss: ``"auto"`` (default: Huber's on a camera with noise, l2 on a noise-free one),
            ``"l2"`` or ``"huber"``; ``huber_delta`` in noise sigmas (default 3: pixels within
            three sigmas, nearly all of them on clean frames, count as in least squares, so
            it costs no efficiency there, and hot pixels or cosmic-ray hits count linearly).
        background: ``"auto"`` (default: the spline background when the camera model has no
            stray light), ``"spline"``, or None (the camera's background is exact).
        background_spacing: knot spacing of the background in pixels (default four kernel
            sigmas); ``background_drift``: its random walk per frame in counts (default a
            twentieth of the noise sigma at the background level).
        Q: (nx, nx) process noise per frame period (default ``1e-4 P0``, as MomentEKF's).
        P0: (nx, nx) covariance of ``reset(x0=...)`` without one (default
            :meth:`~estimators.core.base.Estimator.default_P0`).
        use_prior: combine each frame with the propagated prior (default); False: the frame
            alone (the paper's IBE; the background is still carried).
        max_iter, xtol, ftol, stat_tol: Gauss-Newton stopping (iterations; relative step;
            relative cost decrease; step in standard deviations of the estimate).
        hypotheses: start-up hypotheses kept for the second frame.
        candidates: states scored against the binned profile in a cold start.
        reacquire: the factor over the track's reference cost that, on two frames in a row,
            opens a re-acquisition contest (None: never, and an estimate off the sensor is
            only flagged).

    Attributes:
        x_prior, P_prior: a priori x(j+1, 0) and its covariance; x_post, P_post: a
            posteriori x(j, 0) and its covariance (``P`` is ``P_post``).
        background_image: the current estimate of the unknown background (H, W), or None.

    Raises:
        InvalidInputError: an option of the wrong type (a non-integer ``horizon``,
            ``max_iter``, ``hypotheses`` or ``candidates``, a non-real number, a ``use_prior``
            that is not a bool, a choice that is not a string), or a model that is not one
            (see :class:`~estimators.core.base.Estimator`).
        ValueError: an option out of range (``horizon``, ``max_iter``, ``hypotheses`` or
            ``candidates`` below 1, a ``huber_delta``, ``background_spacing`` or
            ``reacquire`` not positive, a tolerance or ``background_drift`` negative), an
            unknown ``weighting``, ``loss`` or ``background``, ``background_spacing`` without a
            background, or ``Q`` / ``P0`` not a finite symmetric positive semi-definite
            (nx, nx) matrix.
    """

    def __init__(
        self,
        plant: Plant | list | None = None,
        timing: Timing | None = None,
        camera: Camera | None = None,
        axes: int = 1,
        *,
        horizon: int = 1,
        weighting: str = "camera",
        loss: str = "auto",
        huber_delta: float = 3.0,
        background: str | None = "auto",
        background_spacing: float | None = None,
        background_drift: float | None = None,
        Q=None,
        P0=None,
        use_prior: bool = True,
        max_iter: int = 30,
        xtol: float = 1e-10,
        ftol: float = 1e-9,
        stat_tol: float = 0.1,
        hypotheses: int = 4,
        candidates: int = 500,
        reacquire: float | None = 5.0,
        disturbance=None,
    ):
        super().__init__(plant, timing, camera, axes, disturbance=disturbance)
        self.horizon = integer("horizon", horizon, 1)
        if self.horizon > MAX_HORIZON:
            raise ValueError(f"horizon must be <= {MAX_HORIZON}, got {horizon}")
        weighting = choice("weighting", weighting, ("camera", "poisson", "uniform"))
        weighting = "camera" if weighting == "poisson" else weighting
        loss = choice("loss", loss, ("auto", "l2", "huber"))
        if loss == "auto":  # Huber's threshold is in noise sigmas: a noise-free camera has none
            noisy = self.camera.read_noise > 0 or self.camera.gain is not None
            loss = "huber" if noisy else "l2"
        background = choice("background", background, ("auto", "spline", None))
        flag("use_prior", use_prior)
        self.weighting = weighting
        self.loss = loss
        self.huber_delta = number("huber_delta", huber_delta, positive=True)
        self.max_iter = integer("max_iter", max_iter, 1)
        self.xtol = number("xtol", xtol, nonnegative=True)
        self.ftol = number("ftol", ftol, nonnegative=True)
        self.stat_tol = number("stat_tol", stat_tol, nonnegative=True)
        self.n_hypotheses = integer("hypotheses", hypotheses, 1)
        self.n_candidates = integer("candidates", candidates, 1)
        for name, v, top in (("hypotheses", self.n_hypotheses, MAX_HYPOTHESES),
                             ("candidates", self.n_candidates, MAX_CANDIDATES)):
            if v > top:
                raise ValueError(f"{name} must be <= {top}, got {v}")
        self.reacquire = None if reacquire is None else number("reacquire", reacquire, positive=True)
        for name, limit in _ARGUMENT_LIMITS.items():  # beyond these the arithmetic overflows
            v = getattr(self, name, None)
            if v is not None and v > limit:
                raise ValueError(f"{name} must be <= {limit:g}, got {v!r}")
        self.use_prior = bool(use_prior)
        sigma0 = self.noise_std()
        self._step_peak = step_peak = self.camera.kernel.peak * self.timing.tf
        self._var_floor = VARIANCE_FLOOR * step_peak**2
        if background == "auto":
            background = "spline" if self.camera.stray_light is None else None
        self.background = background
        if background is None:
            self._bg = None
            if background_spacing is not None:
                raise ValueError("background_spacing needs background='spline' or 'auto'")
        else:
            default = BACKGROUND_SPACING_SIGMAS * float(np.max(self.camera.kernel.std))
            spacing = default if background_spacing is None else number(
                "background_spacing", background_spacing, positive=True
            )
            row = min(self.camera.shape) == 1
            per_axis = BACKGROUND_MAX_PER_AXIS_1D if row else BACKGROUND_MAX_PER_AXIS_2D
            self._bg = SplineBackground.shared(self.camera.shape, float(spacing), per_axis)
        self.nb = 0 if self._bg is None else self._bg.nb
        drift = BACKGROUND_DRIFT * sigma0 if background_drift is None else number(
            "background_drift", background_drift, nonnegative=True
        )
        if drift > _ARGUMENT_LIMITS["background_drift"]:
            raise ValueError(f"background_drift must be <= {_ARGUMENT_LIMITS['background_drift']:g}, got {drift!r}")
        self.background_drift = float(drift)
        self._P0 = self.default_P0() if P0 is None else self._cov("P0", P0)
        self.Q = self.default_Q(self._P0) if Q is None else self._cov("Q", Q)
        nz = self.nx + self.nb
        self._Qz = block_diag(self.Q, self.background_drift**2 * np.eye(self.nb)) if self.nb else self.Q
        self._F = block_diag(self.lifted.As, np.eye(self.nb)) if self.nb else self.lifted.As
        self._nz = nz
        # the background's cold-start prior information
        self._c_info0 = None if self._bg is None else self._bg.prior_information(
            BACKGROUND_LEVEL_STD * step_peak, BACKGROUND_ROUGHNESS_STD * step_peak
        )
        # the start-up's fixed candidate design and binned profile model, per axis
        # (over the states a start-up fit leaves free: the held ones stay zero)
        n = self.lifted.n
        self._free = np.setdiff1d(np.arange(n), self._held[: len(self._held) // self.axes] % n)
        # with free disturbance states a second family: the mirror's state alone (the
        # disturbance at its prior mean, zero). A streak the mirror's own ringing draws over
        # much of the sensor is near it, and the cloud over all the free states is too thin
        # there to seed the basin (the start-up then settles on wild tones)
        self._families = [self._free]
        if np.any(self._free >= self.plant_order):
            self._families.append(self._free[self._free < self.plant_order])
        self._ridge, self._design = [[] for _ in self._families], [[] for _ in self._families]
        for f, free in enumerate(self._families):
            for a in range(self.axes):
                O = self.lifted.O[a][:, a * n : (a + 1) * n][:, free]
                self._ridge[f].append(mean_ridge(O))
                design = np.zeros((self.n_candidates, n))
                design[:, free] = path_design(O, self.n_candidates)
                self._design[f].append(design)
        one = self.camera.expected(np.zeros((1, self.axes)), self.timing.tf) - self.camera.baseline
        light = float(np.sum(one))  # one step's light at rest
        basis = [None, None] if self._bg is None else [self._bg.Bx, self._bg.By]
        self._binned = [
            BinnedProfile(self.camera.shape[1 - a], STARTUP_BIN_SIGMAS * self.camera.kernel.std[a],
                          self.camera.kernel.std[a], light, background=basis[a])
            for a in range(self.axes)
        ]
        self.reset()

    def _repr_args(self) -> dict:
        return {"horizon": self.horizon, "background": self.background, "loss": self.loss,
                "use_prior": self.use_prior}

    # state ---------------------------------------------------------------------------------
    def reset(self, x0=None, P0=None) -> None:
        super().reset(x0, P0)
        self._c_prior: np.ndarray | None = None  # background prior mean (None: not yet seen)
        self._Pz_prior: np.ndarray | None = None  # joint prior covariance once c exists
        self._Pz_post: np.ndarray | None = None
        self._c_post: np.ndarray | None = None
        self._window: list[_Entry] = []
        self._theta: np.ndarray | None = None  # estimate of the window's first frame start
        self._hyps: list[_Fit] = []  # competing fits of the window's first frame
        self._contest: str | None = None  # "start-up" or "re-acquisition" while _hyps decide
        self._startup_fit: _Fit | None = None  # the fit _start made of this very frame
        self._costs: deque[float] = deque(maxlen=COST_HISTORY)
        self._high = 0  # frames in a row with a cost far above the track's
        self._contest_q = 1.0  # the track's cost on the frame its contest opened on

    @property
    def background_image(self) -> np.ndarray | None:
        """The estimated unknown background (H, W) in counts, beyond the camera's own."""
        c = self._c_post if self._c_post is not None else self._c_prior
        if self._bg is None or c is None:
            return None
        return self._bg.image(c)

    def _prior(self) -> tuple[np.ndarray, np.ndarray]:
        """The joint prior (mean, information) for the next frame."""
        nx = self.nx
        if self._Pz_prior is None:  # background not seen yet: the state prior, c's cold prior
            P = self.P_prior
            info_x = _inv_spd(P) if (self.use_prior and P is not None) else np.zeros((nx, nx))
            if not self.nb:
                return self.x_prior.copy(), info_x
            c0 = self._c_prior
            return np.concatenate([self.x_prior, c0]), block_diag(info_x, self._c_info0)
        zbar = np.concatenate([self.x_prior, self._c_prior]) if self.nb else self.x_prior.copy()
        return zbar, self._information(self._Pz_prior)

    def _information(self, P: np.ndarray) -> np.ndarray:
        """Prior information from a joint covariance; without ``use_prior`` the background's
        marginal alone (the state is left to the frame)."""
        if self.use_prior:
            return _inv_spd(P)
        info = np.zeros_like(P)
        if self.nb:
            info[self.nx :, self.nx :] = _inv_spd(P[self.nx :, self.nx :])
        return info

    def _trim_window(self) -> None:
        """Drop the oldest frames beyond the horizon; the window's start moves on with them."""
        while len(self._window) > self.horizon:
            self._theta = self.lifted.next_start(self._theta, self._window[0].us)
            self._window.pop(0)

    def _window_map(self, theta: np.ndarray, window: list[_Entry]) -> tuple[np.ndarray, np.ndarray]:
        """The newest frame's start from the window's first, and the joint map ``Fw`` of [x, c]."""
        x, Phi = theta, np.eye(self.nx)
        for e in window[:-1]:
            x = self.lifted.next_start(x, e.us)
            Phi = self.lifted.As @ Phi
        if not self.nb:
            return x, Phi
        Fw = np.eye(self.nx + self.nb)
        Fw[: self.nx, : self.nx] = Phi
        return x, Fw

    def _correct(self, Y, us):
        return drive(self._correction_steps(Y, us))

    def _correct_steps(self, Y, us):
        if type(self)._correct is not IBE._correct:  # a subclass's own correction runs as it is
            return self._correct(Y, us)
        return (yield from self._correction_steps(Y, us))

    def _correction_steps(self, Y, us):
        """The correction, a generator of its solves (:class:`_SolveRequest`), so many
        estimators' fits can run as one batch (:mod:`estimators.core.batch`)."""
        if self._startup_fit is not None:
            # _start fitted this very frame: its best hypothesis is the estimate
            fit, self._startup_fit = self._startup_fit, None
            zbar, info = self._cold_prior(self._c_prior)
            entry = _Entry(Y, us, zbar=zbar, info=info if info is not None else self._cold_info(), cold=True)
            self._window = [entry]
            diag = self._diag(fit, "start-up")
            return self._finish(fit, diag, [entry])
        if self.nb and self._c_prior is None:
            self._c_prior = self._baseline_fit(Y)
        zbar, info = self._prior()
        entry = _Entry(Y, us, zbar, info)
        if self._hyps:
            return (yield from self._decide(entry))
        self._window.append(entry)
        self._trim_window()
        first = self._window[0]
        if len(self._window) == 1:
            theta0, c0 = zbar[: self.nx], zbar[self.nx :]
        else:
            theta0, c0 = self._theta, self._c_post
        fit = yield _SolveRequest(self, list(self._window), theta0, c0, first.zbar, first.info)
        diag = self._diag(fit, "")
        lost = not self._path_on_sensor(fit.last_path)
        q = fit.data_cost / fit.expected
        # the track's reference cost: what the noise explains, until a contest the track won
        # set it to the track's own (light the model lacks then raises it for good)
        ref = max(float(np.median(self._costs)), 1.0) if self._costs else 1.0
        high = self.reacquire is not None and q > self.reacquire * ref
        self._high = self._high + 1 if high else 0
        if self._costs and not high:
            self._costs.append(q)
        if self.reacquire is not None and (lost or self._high >= 2):
            why = "off the sensor" if lost else f"cost {q:.3g} x the noise's, {q / ref:.3g} x the track's"
            fit = yield from self._open_contest(entry, fit, why, diag, lost)
        elif lost:
            diag.converged = False
            diag.reason = "the estimate puts the spot off the sensor (no light to fit there)"
        return self._finish(fit, diag, self._window)

    def _cold_info(self) -> np.ndarray:
        """Prior information with nothing known of the plant's state: the background's cold
        prior, and a disturbance model's prior (one frame cannot tell a bias or a slow tone
        from the mirror's own motion: the prior keeps them from absorbing it). Slow tones are
        held at zero (:attr:`_held`): over one exposure they and a bias are one constant
        input, and free they let a start-up fit trade the mirror's state for wild values."""
        state = np.zeros((self.nx, self.nx))
        if self.disturbance_model is not None:
            d = self.disturbance_index
            P0 = self._reset_P0 if self._reset_P0 is not None else self.default_P0()
            state[np.ix_(d, d)] = np.linalg.inv(P0[np.ix_(d, d)])
            h = self._held
            if len(h):
                state[h, :] = state[:, h] = 0.0
                state[h, h] = 1.0 / (HELD_FRACTION**2 * np.diag(P0)[h])
        if not self.nb:
            return state
        return block_diag(state, self._c_info0)

    @property
    def _held(self) -> np.ndarray:
        """States a start-up fit holds at their prior mean: the tones too slow to turn by
        ``SLOW_TONE`` radians over an exposure (on one frame they are a bias), per axis."""
        model = self.disturbance_model
        if model is None:
            return np.zeros(0, dtype=int)
        exposure = self.timing.exposure_steps * self.timing.tf
        held = [2 * i + q for i, f in enumerate(model.frequencies)
                if 2 * np.pi * f * exposure < SLOW_TONE for q in (0, 1)]
        return self.disturbance_index.reshape(self.axes, -1)[:, held].ravel()

    def _release(self, Pz: np.ndarray) -> np.ndarray:
        """``Pz`` of a fit that held :attr:`_held`: those states get their prior variance
        back, uncorrelated (the fit learnt nothing of them; the next frames do)."""
        h = self._held
        if not len(h):
            return Pz
        P0 = self._reset_P0 if self._reset_P0 is not None else self.default_P0()
        Pz = Pz.copy()
        Pz[h, :] = Pz[:, h] = 0.0
        Pz[h, h] = np.diag(P0)[h]
        return Pz

    def _cold_prior(self, c0) -> tuple[np.ndarray | None, np.ndarray | None]:
        """``(zbar, info)`` of a start-up fit: the prior mean zero with :meth:`_cold_info`
        (None, None: no prior at all, without a background or disturbance model)."""
        if not self.nb and self.disturbance_model is None:
            return None, None
        zbar = np.zeros(self.nx) if not self.nb else np.concatenate([np.zeros(self.nx), c0])
        return zbar, self._cold_info()

    def _open_contest(self, entry: _Entry, tracked: _Fit, why: str, diag: Diagnostics, lost: bool) -> _Fit:
        """The track may be lost: it and fresh start-up fits compete on this and the next frame.

        A track whose spot is off the sensor has no light to fit: the best fresh fit replaces
        it at once (the others still compete on the next frame). A generator of its solves;
        returns the fit to report.
        """
        # the tracked fit's background may have soaked up the streak: a fresh guess of it, and
        # the contest (and whatever wins it) starts from the background's cold prior
        c0 = self._baseline_fit(entry.Y) if self.nb else None
        fresh = [f for f in (yield from self._startup_fits(entry.Y, entry.us, c0))
                 if self._path_on_sensor(f.last_path)]
        now = self._at_window_end(tracked)  # the contest's window is this frame alone
        hyps = [] if lost else [now]
        sep = self._separation()
        for f in fresh:
            y = self.lifted.exposure_outputs(f.theta, entry.us)
            if all(self._path_distance(y, h.theta, entry.us) > sep for h in hyps):
                hyps.append(f)
        self._high = 0
        if not lost and len(hyps) <= 1:  # nothing to compete with: the track and its window go on
            diag.reason = f"track questioned ({why}); no other start-up fit"
            return tracked
        if lost and not hyps:
            diag.converged = False
            diag.reason = f"fit lost ({why}); no start-up fit on the sensor"
            return tracked
        self._costs.clear()
        self._contest_q = tracked.data_cost / tracked.expected
        cold = None if c0 is None else np.concatenate([np.zeros(self.nx), c0])
        self._window = [_Entry(entry.Y, entry.us, cold, self._cold_info(), cold=True)]
        report = hyps[0]
        if lost:
            diag.iterations, diag.cost, diag.converged = report.iterations, report.data_cost, report.converged
            diag.chi_square, diag.expected_chi_square = 2.0 * report.data_cost, 2.0 * report.expected
            diag.reason = f"re-acquired: the tracked fit was {why}"
            diag.extra["reacquired"] = True
        self._hyps = hyps[: self.n_hypotheses + 1] if len(hyps) > 1 else []
        self._contest = ("start-up" if lost else "re-acquisition") if self._hyps else None
        if not lost:
            diag.reason = f"track questioned ({why}); {len(self._hyps) - 1} start-up fits compete on the next frame"
        diag.extra["contest"] = True
        return report

    def _at_window_end(self, fit: _Fit) -> _Fit:
        """The fit of the window's first frame start moved to its newest frame's start."""
        if len(self._window) <= 1:
            return fit
        x, Fw = self._window_map(fit.theta, self._window)
        hessian = fit.hessian
        if hessian is not None:
            hessian = _inv_spd(Fw @ _inv_spd(hessian) @ Fw.T)
        return _Fit(**{**fit.__dict__, "theta": x, "hessian": hessian})

    def _decide(self, entry: _Entry):
        """The second frame of a contest: every hypothesis refitted on both frames (a
        generator of the solves)."""
        first = self._window[0]
        c_mean = entry.zbar[self.nx :] if self.nb else np.zeros(0)
        zbar = np.concatenate([np.zeros(self.nx), c_mean]) if first.zbar is None else first.zbar
        if first.zbar is None:
            first.zbar = zbar
        window = [first, entry]
        fits = yield [_SolveRequest(self, window, h.theta, h.c, zbar, first.info) for h in self._hyps]
        # a fit that leaves the sensor on either frame explains no light there
        off = [
            not (self._path_on_sensor(self.lifted.exposure_outputs(f.theta, first.us))
                 and self._path_on_sensor(f.last_path))
            for f in fits
        ]
        costs = np.array([np.inf if o and not all(off) else f.cost for f, o in zip(fits, off)])
        if self._contest == "re-acquisition" and np.isfinite(costs[0]):
            costs[0] -= REACQUIRE_MARGIN * abs(costs[0])  # the track keeps a tie
        costs = np.where(np.isnan(costs), np.inf, costs)
        best = int(np.argmin(costs))
        fit = fits[best]
        kind, self._contest = self._contest, None
        diag = self._diag(fit, "")
        diag.extra["hypotheses"] = len(self._hyps)
        if kind == "re-acquisition":
            diag.extra["reacquired"] = best != 0
            diag.reason = "re-acquired: a start-up fit beat the track on two frames" if best else (
                "the track held against the start-up fits on two frames"
            )
            self._costs.clear()
            if best == 0:  # the track's own cost: the lower of the contest's two fits of it
                self._costs.append(min(self._contest_q, fit.data_cost / fit.expected))
        # the arrival prior of the second frame: the winner's first-frame fit, propagated
        win = self._hyps[best]
        self._hyps = []
        if win.hessian is not None:
            P1 = self._F @ self._release(_inv_spd(win.hessian)) @ self._F.T + self._Qz
            entry.zbar = np.concatenate([self.lifted.next_start(win.theta, first.us), win.c])
            entry.info = self._information(P1)
        self._window = window
        out = self._finish(fit, diag, window)
        self._trim_window()
        return out

    def _finish(self, fit: _Fit, diag: Diagnostics, window: list[_Entry]):
        """Store the fit: the window start, background and a posteriori covariance."""
        self._theta = fit.theta
        K = len(window)
        x, Fw = self._window_map(fit.theta, window) if K > 1 else (fit.theta, None)
        Pz = None if fit.hessian is None else _inv_spd(fit.hessian)
        if Pz is not None and np.all(np.isfinite(Pz)):
            if window[0].cold:
                Pz = self._release(Pz)
            if K > 1:
                Pz = Fw @ Pz @ Fw.T
            self._Pz_post = 0.5 * (Pz + Pz.T)
        else:
            self._Pz_post = None
        self._c_post = fit.c.copy() if self.nb else None
        P_post = None if self._Pz_post is None else self._Pz_post[: self.nx, : self.nx].copy()
        diag.extra["horizon"] = K
        diag.extra.setdefault("hypotheses", 1)
        return Correction(x, P_post, diag, on_sensor=self._path_on_sensor(fit.last_path))

    def _diag(self, fit: _Fit, reason: str) -> Diagnostics:
        d = Diagnostics(iterations=fit.iterations, cost=fit.data_cost, converged=fit.converged, reason=reason,
                        chi_square=2.0 * fit.data_cost, expected_chi_square=2.0 * fit.expected)
        d.extra["prior_cost"] = fit.cost - fit.data_cost
        d.extra["outliers"] = fit.outliers
        return d

    def _skip(self, us) -> None:
        # a frame without a spot: no information, the prior carries on; the window breaks
        self._window, self._hyps, self._contest = [], [], None
        self._Pz_post = self._Pz_prior
        self._c_post = self._c_prior

    def _propagate_cov(self, P, us):
        """Propagate the a posteriori covariance (and background) to the next frame's prior."""
        if self._Pz_post is not None:
            Pz = self._F @ self._Pz_post @ self._F.T + self._Qz
            self._Pz_prior = 0.5 * (Pz + Pz.T)
            self._c_prior = None if not self.nb else self._c_post.copy()
            return self._Pz_prior[: self.nx, : self.nx].copy()
        self._Pz_prior = None  # the background not seen yet: the state alone
        return super()._propagate_cov(P, us)

    def _reinitialize(self) -> None:
        self._window, self._hyps, self._contest = [], [], None
        self._Pz_prior = self._Pz_post = None
        self._costs.clear()
        self._high = 0

    def _commit(self, us) -> None:
        if self._window:
            self._window[-1].us = us

    def _valid(self, frames: np.ndarray) -> np.ndarray:
        """Pixels in the cost: finite and below the ADC's full scale (NaN compares False)."""
        if self.camera.bits is not None:
            return frames < self.camera.saturation
        return np.isfinite(frames)

    def _variance(self, expected) -> np.ndarray:
        cam = self.camera
        return pixel_variance(expected, read_noise=cam.read_noise, gain=cam.gain, bits=cam.bits,
                              floor=self._var_floor)

    # the solve -----------------------------------------------------------------------------
    def _solve(self, window: list[_Entry], theta0, c0, zbar, info, coarse: bool = False) -> _Fit:
        """Gauss-Newton on the MAP cost over the window (module docstring; :class:`_GaussNewton`).

        ``(zbar, info)``: the prior on ``z = [theta, c]`` (None or zero: none). ``coarse``:
        stop as soon as the state is within ``_NEAR`` standard deviations of the minimum
        (enough for the start-up to rank and seed from).
        """
        problem = _MapProblem(self, window, zbar, info)
        solver = _GaussNewton(problem, theta0, c0, max_iter=self.max_iter, xtol=self.xtol, ftol=self.ftol,
                              stat_tol=self.stat_tol, coarse=coarse)
        return solver.run()

    # cold start ----------------------------------------------------------------------------
    def _baseline_fit(self, Y) -> np.ndarray:
        """The unknown background under a frame's light (the start-up's first guess of c)."""
        S = self.signal(Y)
        valid = self._valid(Y)
        var = self._variance(np.where(np.isfinite(Y), Y, 0.0))
        return robust_baseline(self._bg, S, var, valid, stiffness=BASELINE_STIFFNESS,
                               min_std=BASELINE_MIN_STD * self._step_peak)

    def _start(self, Y, us):
        return drive(self._startup_steps(Y, us))

    def _start_steps(self, Y, us):
        if type(self)._start is not IBE._start:  # a subclass's own start-up runs as it is
            return self._start(Y, us)
        return (yield from self._startup_steps(Y, us))

    def _startup_steps(self, Y, us):
        """Cold start: the background, candidates from path moments, refined hypotheses (a
        generator of its solves)."""
        c0 = None
        if self.nb:
            self._c_prior = c0 = self._baseline_fit(Y)
        fits = yield from self._startup_fits(Y, us, c0)
        sep = self._separation()
        keep: list[_Fit] = []
        for f in fits:
            if all(self._path_distance(self.lifted.exposure_outputs(f.theta, us), k.theta, us) > sep for k in keep):
                keep.append(f)
            if len(keep) >= self.n_hypotheses:
                break
        self._hyps = keep if len(keep) > 1 else []
        self._contest = "start-up" if self._hyps else None
        self._startup_fit = keep[0]
        return keep[0].theta.copy()

    def _separation(self) -> float:
        """The RMS distance (pixels) beyond which two exposure paths are distinct minima
        (``HYPOTHESIS_SEPARATION`` of the spot size)."""
        return HYPOTHESIS_SEPARATION * float(np.min(self.camera.kernel.std))

    def _path_distance(self, y, theta, us) -> float:
        """RMS distance (pixels) between the exposed outputs ``y`` and those of ``theta``."""
        return float(np.sqrt(np.mean((y - self.lifted.exposure_outputs(theta, us)) ** 2)))

    def _startup_fits(self, Y, us, c0):
        """Single-frame fits from moment-matched candidates, best first (on the sensor only);
        a generator of its solves."""
        raw = self.signal(Y)
        S = raw - self._bg.image(c0) if self.nb else raw
        H, W = S.shape
        # the marginal profile along each axis is the 1-D streak of that axis's path; the lit
        # regions come from it less the background guess, the scores from it as it is
        profiles = [((S.sum(axis=0), H) if a == 0 else (S.sum(axis=1), W),
                     raw.sum(axis=0) if a == 0 else raw.sum(axis=1)) for a in range(self.axes)]
        families = []
        for f in range(len(self._families)):
            per_axis = [self._axis_candidates(a, prof, summed, us, measured, family=f)
                        for a, ((prof, summed), measured) in enumerate(profiles)]
            families.append(self._joint(per_axis))
        joint = families[0]
        window = [_Entry(Y, us, None, None)]
        cc = np.zeros(0) if not self.nb else c0
        zbar, info = self._cold_prior(c0)
        # screen by one render each, refine the best few (more if those leave the sensor)
        if self.axes == 2:  # the axes' candidates combined: ranked by the frame itself
            joint = self._rank_by_frame(joint, Y, us, cc)
        fits, first = [], None
        # the first STARTUP_REFINED candidates are always refined, and the other family's best
        # (the mirror's state alone): asked for at once
        extra = [fam[0] for fam in families[1:] if fam]
        asked = [_SolveRequest(self, window, x, cc, zbar, info, coarse=True) for x in joint[:STARTUP_REFINED] + extra]
        solved = yield asked
        solved, alone = solved[: len(solved) - len(extra)], solved[len(solved) - len(extra) :]
        for k, x in enumerate(joint):
            f = solved[k] if k < len(solved) else (yield _SolveRequest(self, window, x, cc, zbar, info, coarse=True))
            first = first or f
            if self._path_on_sensor(f.last_path):
                fits.append(f)
            if len(fits) >= STARTUP_REFINED or k + 1 >= STARTUP_TRIES:
                break
        fits += [f for f in alone if self._path_on_sensor(f.last_path)]
        fits = fits or [first]
        fits.sort(key=lambda f: f.cost)
        # the best fit's reversal (every axis's path run backwards) is always a hypothesis
        # too: one frame cannot tell them apart, the next frame must be given the choice
        rev = self._reversed(fits[0].theta, us)
        if self._path_distance(self.lifted.exposure_outputs(rev, us), fits[0].theta, us) > self._separation():
            f = yield _SolveRequest(self, window, rev, cc, zbar, info, coarse=True)
            if self._path_on_sensor(f.last_path):
                fits.append(f)
                fits.sort(key=lambda f: f.cost)
        # the coarse fits ranked; the best is solved to the end (the frame's estimate), the
        # others are refined by the next frame's two-frame fit
        best = yield _SolveRequest(self, window, fits[0].theta, fits[0].c, zbar, info)
        if self._path_on_sensor(best.last_path) or not self._path_on_sensor(fits[0].last_path):
            fits[0] = best
        return fits

    def _joint(self, per_axis: list[list[np.ndarray]]) -> list[np.ndarray]:
        """Whole-state candidates from each axis's: one axis's as they are; two axes' combined
        (the best ``STARTUP_JOINT_PER_AXIS`` of each)."""
        if self.axes == 1:
            return list(per_axis[0])
        n = self.lifted.n
        joint = []
        for ca in per_axis[0][:STARTUP_JOINT_PER_AXIS]:
            for cb in per_axis[1][:STARTUP_JOINT_PER_AXIS]:
                x = ca.copy()
                x[n:] = cb[n:]
                joint.append(x)
        return joint

    def _reversed(self, x: np.ndarray, us) -> np.ndarray:
        """The state whose exposed path best runs that of ``x`` backwards (least squares)."""
        L = self.lifted
        y = L.exposure_outputs(x, us)[::-1] - L.input_outputs(us)  # (Ne, axes)
        out = np.zeros(self.nx)
        for a in range(self.axes):
            sl = slice(a * L.n, (a + 1) * L.n)
            out[sl] = np.linalg.lstsq(L.O[a][:, sl], y[:, a], rcond=None)[0]
        return out

    def _rank_by_frame(self, joint, Y, us, cc) -> list[np.ndarray]:
        """Candidates ordered by their frame residual (one render for all of them)."""
        X = np.stack(joint)
        y = self.lifted.exposure_outputs(X, us)  # (C, Ne, axes)
        pred = self.camera.expected(y, self.timing.tf)
        if self.nb:
            pred = pred + self._bg.image(cc)
        valid = self._valid(Y)
        r = np.where(valid, Y - pred, 0.0)
        w = 1.0 / self._variance(pred)
        score = 0.5 * np.sum(w * r * r, axis=(-2, -1))
        return [joint[i] for i in np.argsort(score)]

    def _axis_candidates(self, a: int, profile: np.ndarray, summed: int, us, measured=None,
                         family: int = 0) -> list[np.ndarray]:
        """States of axis ``a`` whose exposure path could have made the profile, best first.

        ``profile`` is the frame (background guess removed) summed over ``summed`` pixels
        across the axis, ``measured`` the same without the guess (what candidates are scored
        against); candidates from each lit region (:mod:`estimators.ibe.startup`), over the free
        states of ``family`` (``_families``: 0 all, 1 the mirror's alone).
        """
        L = self.lifted
        n = L.n
        sl = slice(a * n, (a + 1) * n)
        O = L.O[a][:, sl].copy()  # (Ne, n)
        O[:, np.setdiff1d(np.arange(n), self._families[family])] = 0.0  # held: zero in every candidate
        c = L.input_outputs(us)[:, a]  # the inputs' part of the path
        eta0 = float(self.camera.kernel.center[a])
        sigma_k = float(self.camera.kernel.std[a])
        # the kernel's variance along the axis as the camera samples it (integrated pixels add
        # the unit box's 1/12)
        order = (2, 0) if a == 0 else (0, 2)
        var_k = sampled_central_moment(self.camera.kernel, *order, mode=self.camera.mode)
        floor = STARTUP_FLOOR_SIGMAS * self.noise_std() * np.sqrt(summed)
        regions: list[tuple[int, int]] = []
        # lit regions at rising thresholds: light the background guess missed merges with the
        # streak at a low one; the streak's bright turning points stand alone at a high one
        for level in STARTUP_LEVELS:
            threshold = max(floor, level * float(profile.max()))
            for r in bright_regions(profile, threshold, gap=STARTUP_REGION_GAP * sigma_k):
                if r not in regions and len(regions) < STARTUP_REGIONS:
                    regions.append(r)
        # each region seeds states with its light's mean path and, in case other light biases
        # that mean, with means spread across the region
        seeds = []
        for lo, hi in regions:
            margin = STARTUP_REGION_MARGIN * sigma_k
            mean, var = region_moments(profile, lo - margin, hi + margin, eta0, var_k)
            spread = np.sqrt(var + mean**2) + STARTUP_SPREAD_PAD * sigma_k
            seeds.append((mean, spread))
            for m in np.linspace(lo, hi, STARTUP_MEANS) - eta0:
                seeds.append((float(m), spread))
        design = self._design[family][a]
        per = max(len(design) // len(seeds), 1)
        X = np.concatenate([
            mean_matched_states(O, c, m, sp, design[k * per % len(design):][:per], self._ridge[family][a])
            for k, (m, sp) in enumerate(seeds)
        ])
        binned = self._binned[a]
        target = binned.bin(profile if measured is None else measured)
        paths = X @ O.T + c  # (M, Ne)
        score = binned.scores(paths + eta0, target)
        # finer searches around the best few: the design's cloud shrunk about each of them
        for frac in STARTUP_REFINE_SCALES:
            best = distinct(paths, np.argsort(score), STARTUP_SEED_SEPARATION * sigma_k, STARTUP_REFINE_SEEDS)
            scale = frac * max(sp for _, sp in seeds)
            per = max(len(design) // (STARTUP_REFINE_SPLIT * max(len(best), 1)), 1)
            local = np.concatenate([X[i] + design[k * per % len(design):][:per] * scale for k, i in enumerate(best)])
            local_paths = local @ O.T + c
            X = np.concatenate([X, local])
            paths = np.concatenate([paths, local_paths])
            score = np.concatenate([score, binned.scores(local_paths + eta0, target)])
        picked = distinct(paths, np.argsort(score), STARTUP_PICK_SEPARATION * sigma_k, STARTUP_PER_AXIS)
        out = []
        for xa in (X[i] for i in picked):
            x = np.zeros(self.nx)
            x[sl] = xa
            out.append(x)
        return out


class _MapProblem:
    """The MAP cost of one window and its Gauss-Newton pieces (the module docstring's cost).

    Fixed over a solve: the window's frames ``Y`` (K, H, W) with their valid pixels (finite,
    below full scale; left-out pixels count zero), the affine map of the exposed outputs
    ``y = M theta + c_out`` (:func:`~estimators.core.streak.window_affine`) and its position
    tangents, the background basis ``b(c)``, and the prior ``(zbar, Lambda)`` on
    ``z = [theta, c]``. Huber's outlier rejection narrows the valid pixels (:meth:`drop`).
    """

    def __init__(self, est: IBE, window: list[_Entry], zbar, info):
        self.camera, self.tf = est.camera, est.timing.tf
        self.nx, self.nb, self.bg = est.nx, est.nb, est._bg
        self.weighting, self.loss, self.delta = est.weighting, est.loss, est.huber_delta
        self._variance = est._variance
        self.frames = np.stack([e.Y for e in window])
        self.valid = est._valid(self.frames)
        self.all_valid = bool(self.valid.all())
        self.Y = self.frames if self.all_valid else np.where(self.valid, self.frames, 0.0)
        self.K = len(self.Y)
        # one weight for every pixel: W is a scalar and the normal equations are plain products
        self.scalar_w = self.weighting == "uniform" and self.loss == "l2" and self.all_valid
        self.w_uniform = 1.0 / max(est.noise_std() ** 2, est._var_floor)
        self.M, self.c_out = window_affine(est.lifted, np.stack([e.us for e in window]))
        self.T = position_tangents(self.M)
        self.zbar, self.info = zbar, info
        self.has_prior = info is not None and np.any(info)
        # a prior on the state (not only on the background): the solve starts near
        self.tracked = bool(self.has_prior and np.any(info[: self.nx, : self.nx]))

    def evaluate(self, theta, c, jacobian: bool):
        """Residual ``r = Y - C_hat(theta) - b(c)`` (zero on left-out pixels), the prediction
        ``C_hat + b`` and, with ``jacobian``, ``J = d C_hat / d theta`` (K, nx, H, W) (else None)."""
        out = predict_frames(self.camera, self.tf, self.M, self.c_out, theta, jacobian=jacobian, T=self.T)
        pred, J = out if jacobian else (out, None)
        if self.nb:
            pred = pred + self.bg.image(c)[None]
        r = self.Y - pred
        if not self.all_valid:
            r[~self.valid] = 0.0
        return r, pred, J

    def base_weights(self, pred):
        """The pixels' inverse variances ``W0 = 1 / sigma^2``: the camera's noise at the
        prediction (``weighting="camera"``) or one for all (``"uniform"``, a scalar when
        every pixel is valid under the l2 loss); zero on left-out pixels."""
        if self.scalar_w:
            return self.w_uniform
        w = np.full(pred.shape, self.w_uniform) if self.weighting == "uniform" else 1.0 / self._variance(pred)
        return w if self.all_valid else np.where(self.valid, w, 0.0)

    def irls_weights(self, r, wb):
        """Iteratively reweighted least squares: ``W = W0 rho'(s) / s`` at the standardized
        residual ``s = |r| sqrt(W0)``: ``W0`` for l2; for Huber's loss ``W0`` within ``delta``
        and ``W0 delta / s`` beyond (an outlier's pull is bounded)."""
        if self.loss != "huber":
            return wb
        z = np.abs(r) * np.sqrt(wb)
        return wb * np.where(z > self.delta, self.delta / np.maximum(z, 1e-300), 1.0)

    def data_cost(self, r, wb) -> float:
        """``sum rho(s)``: ``s^2 / 2`` (l2), or Huber's ``s^2 / 2`` within ``delta`` and
        ``delta s - delta^2 / 2`` beyond; ``s = |r| sqrt(W0)``."""
        if self.loss == "huber":
            z = np.abs(r) * np.sqrt(wb)
            d = self.delta
            return float(np.sum(np.where(z <= d, 0.5 * z * z, d * z - 0.5 * d * d)))
        if self.scalar_w:
            rf = r.reshape(-1)
            return 0.5 * wb * float(rf @ rf)
        return float(0.5 * np.sum(wb * r * r))

    def prior_cost(self, theta, c) -> float:
        """``(z - zbar)^T Lambda (z - zbar) / 2`` (zero without a prior)."""
        if not self.has_prior:
            return 0.0
        d = np.concatenate([theta, c]) - self.zbar
        return 0.5 * float(d @ self.info @ d)

    def normal_equations(self, r, w, J, theta, c, joint: bool = True):
        """The Gauss-Newton system ``H d = g`` over ``z = [theta, c]``::

            H = J_z^T W J_z + Lambda,   g = J_z^T W r - Lambda (z - zbar)

        ``J_z = [J, Phi]`` (``Phi`` the background basis, ``d b / d c``); only theta's block
        (c held) unless ``joint`` or without a background.
        """
        nx, nb, K, bg = self.nx, self.nb, self.K, self.bg
        Jm = J[0].reshape(nx, -1) if K == 1 else np.moveaxis(J, 1, 0).reshape(nx, -1)
        rf = r.reshape(-1)
        if self.scalar_w:
            Hxx, gx = (Jm @ Jm.T) * w, (Jm @ rf) * w
        else:
            Jw = Jm * w.reshape(-1)
            Hxx, gx = Jw @ Jm.T, Jw @ rf
        if not nb or not joint:
            H, g = Hxx, gx
        else:
            # one projection for the state columns and the residual: Phi^T [W J; W r], the
            # frames' pixels summed (the background is the same in every frame)
            HW = r[0].size
            both = np.empty((nx + 1, K, HW))
            both[:nx] = (Jm if self.scalar_w else Jw).reshape(nx, K, HW)
            both[nx] = r.reshape(K, HW) if self.scalar_w else (w * r).reshape(K, HW)
            summed = both[:, 0] if K == 1 else both.sum(axis=1)
            both = bg.project(summed.reshape((nx + 1,) + r.shape[1:]))
            if self.scalar_w:
                both *= w
                Hcc = (w * K) * bg._gram_unit
            else:
                Hcc = bg.gram(w[0] if K == 1 else w.sum(axis=0))
            H = np.empty((nx + nb, nx + nb))
            H[:nx, :nx], H[:nx, nx:], H[nx:, :nx], H[nx:, nx:] = Hxx, both[:nx], both[:nx].T, Hcc
            g = np.concatenate([gx, both[nx]])
        if self.has_prior:
            k = len(g)
            H = H + self.info[:k, :k]
            g = g - (self.info @ (np.concatenate([theta, c]) - self.zbar))[:k]
        return H, g

    def path_shift(self, step) -> float:
        """The largest move of the exposed path (pixels) a step of the state makes."""
        return float(np.abs(self.M @ step[: self.nx]).max())

    def last_path(self, theta) -> np.ndarray:
        """The exposed outputs (Ne, axes) of the window's newest frame."""
        return self.M[-1] @ theta + self.c_out[-1]

    def gross_outliers(self, r, wb, threshold: float) -> np.ndarray:
        """Valid pixels whose standardized residual ``|r| sqrt(W0)`` exceeds ``threshold``."""
        return (np.abs(r) * np.sqrt(wb) > threshold) & self.valid

    def drop(self, pixels) -> None:
        """Leave ``pixels`` out of the cost from now on."""
        self.valid = self.valid & ~pixels
        self.all_valid, self.scalar_w = False, False
        self.Y = np.where(self.valid, self.frames, 0.0)

    @property
    def expected(self) -> float:
        """The data cost at the truth on average: half a unit per valid pixel."""
        n_valid = float(self.valid.size if self.all_valid else self.valid.sum())
        return 0.5 * max(n_valid, 1.0)


def _scaled_solve(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """``H^-1 g`` with Jacobi scaling ``D = sqrt(diag H)`` (least squares if singular)."""
    D = np.sqrt(np.diag(H))
    D[D == 0] = 1.0
    Hs = H / np.outer(D, D)
    try:
        return np.linalg.solve(Hs, g / D) / D
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(Hs, g / D, rcond=None)[0] / D


class _Trial(NamedTuple):
    """A point of the line search: the iterate, its residual, prediction, Jacobian (or
    None), base weights and costs."""

    theta: np.ndarray
    c: np.ndarray
    r: np.ndarray
    pred: np.ndarray
    J: np.ndarray | None
    wb: np.ndarray | float
    dcost: float
    cost: float


class _GaussNewton:
    """Gauss-Newton with a backtracking line search on a :class:`_MapProblem` (Sec. IX-A).

    Each iteration solves the normal equations ``(J^T W J + Lambda) d = J^T W r - Lambda
    (z - zbar)`` (:meth:`_MapProblem.normal_equations`) at the current linearization, the
    state alone while far from the minimum (the background would soak up the misfit), and
    measures the step in standard deviations of the estimate, ``m = sqrt(d^T H d)``. It
    stops when

    - ``m <= stat_tol``: the step is below the noise; it is taken and the solve ends;
    - ``m <= _TRUSTED``, or ``m <= _NEAR`` with a path move of at most ``_TRUSTED_SHIFT``
      spot widths (joint steps only): the streak is linear in the state to
      ``(shift / width)^2`` there, so the step is taken as it is (its cost not checked; the
      cost reported is that before it);
    - the line search (:meth:`_line_search`) finds no lower cost along ``d``: a minimum;
    - the accepted step is below ``xtol`` relative, the cost falls by less than ``ftol``
      relative or than the noise can tell (``stat_tol^2 / 2``), or the cost is zero;
    - near the minimum, a chord step (:meth:`_chord`) is below ``stat_tol``;
    - after ``max_iter`` iterations (not converged).

    Under Huber's loss a converged fit is searched for gross outliers once
    (:meth:`_reject_outliers`) and, when a few are dropped, polished by a second descent.
    ``coarse``: stop as soon as a step is within ``_NEAR`` standard deviations.
    """

    def __init__(self, problem: _MapProblem, theta0, c0, *, max_iter: int, xtol: float, ftol: float,
                 stat_tol: float, coarse: bool = False):
        self.p = problem
        self.max_iter, self.xtol, self.ftol, self.stat_tol = max_iter, xtol, ftol, stat_tol
        self.coarse = coarse
        self.shift_ok = _TRUSTED_SHIFT * float(np.min(problem.camera.kernel.std))
        nb = problem.nb
        # the iterate and its costs
        self.theta = np.asarray(theta0, dtype=float).copy()
        self.c = np.zeros(nb) if nb == 0 else np.asarray(c0, dtype=float).copy()
        self.dcost = self.cost = np.inf
        # the linearization: residual, prediction, Jacobian and weights where J was taken (the
        # iterate's own, but for the step that ends a solve: the last accepted one or one taken
        # unchecked; the covariance and the outlier test use the linearization)
        self.r = self.pred = self.J = self.wb = self.w = None
        self.hessian: np.ndarray | None = None  # of the last system solved
        self._prev_step: np.ndarray | None = None

    def run(self) -> _Fit:
        """Descend; under Huber's loss reject gross outliers once and polish.

        Returns:
            The fit: minimizer, joint Gauss-Newton Hessian, costs and iterations.
        """
        total_it, dropped = 0, 0
        for attempt in range(2):  # the second: the polish once gross outliers are dropped
            converged, it = self._descend()
            total_it += it
            if self.p.loss != "huber" or attempt or not converged:
                break
            dropped = self._reject_outliers()
            if not dropped:
                break
        p = self.p
        return _Fit(
            theta=self.theta, c=self.c, hessian=self.hessian, data_cost=self.dcost, cost=self.cost,
            expected=p.expected, iterations=total_it, converged=converged, last_path=p.last_path(self.theta),
            outliers=dropped,
        )

    def _descend(self) -> tuple[bool, int]:
        """One Gauss-Newton descent from the iterate (the stopping rules in the class
        docstring); leaves the joint Hessian at the end. Returns (converged, iterations)."""
        self._linearize_here()
        self.hessian = None
        self._prev_step = None
        converged, it = False, 0
        joint = False  # far from the minimum the state moves alone (a prior can be far off)
        for it in range(1, self.max_iter + 1):  # noqa: B007 (the count is reported)
            joint, converged = self._iteration(joint)
            if converged:
                break
        if self.hessian is None or len(self.hessian) != self.p.nx + self.p.nb:  # the covariance's
            self.hessian = self.p.normal_equations(self.r, self.w, self.J, self.theta, self.c)[0]
        return converged, it

    def _iteration(self, joint: bool) -> tuple[bool, bool]:
        """One Gauss-Newton iteration: ``(joint, whether the solve has converged)``."""
        step, m2, joint, near = self._direction(joint)
        if self.coarse and near:  # near the minimum: enough to rank and seed from
            return joint, True
        if self._take_as_is(m2, step, joint):
            self._move(step)
            return joint, True
        trial, alpha = self._line_search(step, m2, self._first_alpha(step))
        if trial is None:  # no descent along the Gauss-Newton direction: a minimum
            return joint, True
        if self._accept(trial, alpha * step):
            return joint, True
        return joint, trial.J is None and self._chord(trial, joint)

    def _linearize_here(self) -> None:
        """Residual, Jacobian, weights and costs at the iterate."""
        p = self.p
        self.r, self.pred, self.J = p.evaluate(self.theta, self.c, True)
        self.wb = p.base_weights(self.pred)
        self.w = p.irls_weights(self.r, self.wb)
        self.dcost = p.data_cost(self.r, self.wb)
        self.cost = self.dcost + p.prior_cost(self.theta, self.c)

    def _step(self, H, g, joint: bool) -> tuple[np.ndarray, float]:
        """The step (nx + nb,) of the joint system, or of the state alone (c held, zero
        padded), and its squared length ``d^T H d`` in standard deviations."""
        nx, nb = self.p.nx, self.p.nb
        k = len(g) if joint else nx
        Hk = H[:k, :k]
        with np.errstate(over="ignore", invalid="ignore"):  # a degenerate system is caught below
            step = _scaled_solve(Hk, g[:k])
            m2 = float(step @ Hk @ step)
        if not (np.isfinite(step).all() and np.isfinite(m2)):  # a degenerate system: stay put
            step, m2 = np.zeros(k), 0.0
        pad = nx + nb - k
        return (np.concatenate([step, np.zeros(pad)]) if pad else step), m2

    def _direction(self, joint: bool) -> tuple[np.ndarray, float, bool, bool]:
        """The Gauss-Newton step at the linearization: ``(step, m^2, joint, near)``.

        Until ``joint``, the state's step first (a tracked solve builds the joint system at
        once: it is near and will need it); once that step is within ``_NEAR`` standard
        deviations (``near``), the joint step (and ``joint`` from then on).
        """
        p = self.p
        nb = p.nb
        H, g = p.normal_equations(self.r, self.w, self.J, self.theta, self.c, joint or p.tracked)
        step, m2 = self._step(H, g, joint or not nb)
        near = m2 <= _NEAR**2
        if not (self.coarse and near) and not joint:
            joint = near or not nb
            if joint and nb:
                if len(H) != p.nx + nb:
                    H, g = p.normal_equations(self.r, self.w, self.J, self.theta, self.c)
                step, m2 = self._step(H, g, True)
        self.hessian = H
        return step, m2, joint, near

    def _take_as_is(self, m2: float, step, joint: bool) -> bool:
        """Whether the step is taken without a line search, ending the solve: below
        ``stat_tol`` standard deviations, or (joint) within ``_TRUSTED``, or within ``_NEAR``
        moving the path by at most ``_TRUSTED_SHIFT`` spot widths."""
        if m2 <= self.stat_tol**2:
            return True
        return joint and (m2 <= _TRUSTED**2 or (m2 <= _NEAR**2 and self.p.path_shift(step) <= self.shift_ok))

    def _move(self, step) -> None:
        """Take ``step`` whole (the linearization stays where it was)."""
        self.theta, self.c = self.theta + step[: self.p.nx], self.c + step[self.p.nx :]

    def _first_alpha(self, step) -> float:
        """The line search's first step length: 1, or ``_TURN_BACK_ALPHA`` for a step that
        turns back on the last one (a curved valley: cosine in the Hessian's metric below
        ``-_TURN_BACK_COS``)."""
        alpha = 1.0
        prev, H = self._prev_step, self.hessian
        if prev is not None:
            k = len(H)
            s_, p_ = step[:k], prev[:k]
            norms = float(s_ @ H @ s_) * float(p_ @ H @ p_)  # < 0 only for a numerically indefinite H
            if norms >= 0.0 and float(s_ @ H @ p_) < -_TURN_BACK_COS * np.sqrt(norms):
                alpha = _TURN_BACK_ALPHA
        self._prev_step = step
        return alpha

    def _line_search(self, step, m2: float, alpha: float):
        """Backtracking: ``z + alpha d`` for ``alpha`` halved up to ``_BACKTRACKS`` times until
        the cost does not rise. Returns ``(trial, alpha)`` of the first such point (its ``J``
        only for a long step at ``alpha >= _TRIAL_JACOBIAN``, else None), or ``(None, alpha)``."""
        p = self.p
        nx = p.nx
        for _ in range(_BACKTRACKS):
            theta, c = self.theta + alpha * step[:nx], self.c + alpha * step[nx:]
            # a trial that overflows, or takes the spot beyond where it images to zero (a flat
            # cost, where "no rise" means nothing), is shortened
            if not (np.isfinite(theta).all() and np.isfinite(c).all()) or not (
                np.abs(p.M @ theta + p.c_out).max() < FAR_OFF_SENSOR
            ):
                alpha *= 0.5
                continue
            # a long step taken whole or halved will most likely be kept: its Jacobian along
            r, pred, J = p.evaluate(theta, c, alpha >= _TRIAL_JACOBIAN and m2 > _NEAR**2)
            wb = p.base_weights(pred) if p.weighting == "camera" else self.wb
            dcost = p.data_cost(r, wb)
            cost = dcost + p.prior_cost(theta, c)
            if cost <= self.cost:
                return _Trial(theta, c, r, pred, J, wb, dcost, cost), alpha
            alpha *= 0.5
        return None, alpha

    def _accept(self, trial: _Trial, taken) -> bool:
        """Move the iterate to the trial point; whether the solve ends there: the step
        ``taken`` below ``xtol`` relative, or the cost falling by less than ``ftol``
        relative or than the noise can tell, or a zero cost. The linearization moves along
        only when it goes on (with a Jacobian of the trial's; else :meth:`_chord`)."""
        small = np.linalg.norm(taken[: self.p.nx]) <= self.xtol * (np.linalg.norm(self.theta) + 1e-300)
        flat = self.cost - trial.cost <= max(self.ftol * self.cost, 0.5 * self.stat_tol**2)
        self.theta, self.c, self.cost, self.dcost = trial.theta, trial.c, trial.cost, trial.dcost
        if small or flat or trial.cost == 0.0:
            return True
        if trial.J is not None:
            self.r, self.pred, self.J, self.wb = trial.r, trial.pred, trial.J, trial.wb
            self.w = self.p.irls_weights(trial.r, trial.wb)
        return False

    def _chord(self, trial: _Trial, joint: bool) -> bool:
        """Near the minimum: a chord step, the old Jacobian with the trial's residual
        (Gauss-Newton to first order). Below ``stat_tol`` it is taken and the solve ends
        (True); else the iterate is linearized afresh."""
        p = self.p
        r, wb = trial.r, trial.wb
        step, m2 = self._step(*p.normal_equations(r, p.irls_weights(r, wb), self.J, self.theta, self.c, joint),
                              joint)
        if m2 <= self.stat_tol**2:
            self._move(step)
            return True
        self.r, self.pred, self.J = p.evaluate(self.theta, self.c, True)
        self.wb = wb
        self.w = p.irls_weights(self.r, wb)
        return False

    def _reject_outliers(self) -> int:
        """Huber's loss bounds an outlier's pull but does not remove it: pixels beyond
        ``HUBER_REJECT`` thresholds of a converged fit (no Gaussian noise gets there) are
        gross outliers (hot pixels, cosmic rays); at most ``HUBER_REJECT_MAX`` of the pixels
        are dropped (many would mean a wrong fit, not outliers: then none). Returns how many."""
        p = self.p
        gross = p.gross_outliers(self.r, self.wb, HUBER_REJECT * p.delta)
        count = int(gross.sum())
        if count == 0 or count > HUBER_REJECT_MAX * p.valid.sum():
            return 0
        p.drop(gross)
        return count


def _inv_spd(M: np.ndarray) -> np.ndarray:
    """Inverse of a symmetric positive (semi-)definite matrix, symmetric (pinv if singular;
    NaN for a matrix that is not finite, which the callers treat as no covariance)."""
    if not np.isfinite(M).all():
        return np.full(M.shape, np.nan)
    with np.errstate(all="ignore"):  # a nearly singular M overflows: NaN, as above
        try:
            inv = np.linalg.inv(M)
        except np.linalg.LinAlgError:
            inv = np.linalg.pinv(M)
        return 0.5 * (inv + inv.T)

