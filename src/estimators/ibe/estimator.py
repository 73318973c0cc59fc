"""Image-blur-based estimator (IBE, eq. 32): fit the whole predicted streak to the frame.

The paper's IBE minimizes ``||Y_j - C_hat(x(j, 0))||^2`` over one frame. This one is a
maximum a posteriori (iterated Kalman) update whose measurement is the whole image, over
the joint state ``z = [theta, c, nu]`` of the mirror, an unknown static background and the
kernel's free brightness and width::

    z_opt = argmin_z  1/2 (z - z_prior)^T P_prior^-1 (z - z_prior)
                      + sum_m sum_eta rho( (Y_m - C_hat_m(theta; nu) - b(c)) / sigma_m )

- ``theta = x(j-K+1, 0)``, the start of the oldest of the last ``horizon = K`` frames (the
  moving-horizon IBE the paper names as future work; ``K = 1``: one frame, the paper's);
- ``C_hat_m`` renders the predicted streak (eq. 10) plus the camera's known background, with
  the camera's kernel scaled by the nuisance ``nu = [log f, log s]`` (brightness ``f``, one
  isotropic width scale ``s``; ``[log f, log sx, log sy]`` on a 2-D sensor with two axes):
  no lab knows its spot's brightness and width exactly, and a misfit of either put down to
  the path is a large error. ``nu`` has a Gaussian prior (default: 0.2 on ``log f``, 0.1 on
  each ``log s``, :class:`~estimators.ibe.settings.NuisanceSettings`) and is carried from
  frame to frame beside the state with a small random walk. A cold start (and the first
  frame after a reset) holds it at its carried estimate (one frame alone cannot tell a wider
  spot from a longer path), the state's covariance carrying its uncertainty (Schmidt's
  consider covariance); the start-up's two-frame contest frees it (unless the frame showed
  stray light, which would trade with the brightness and width: then it stays held for
  ``STRAY_SETTLE_FRAMES`` tracked frames, or the freed fit moves it beyond
  ``PLAUSIBLE_SIGMAS``), and so do the tracked frames; while the freed estimate stays
  within ``ANCHOR_SIGMAS`` of the model it is reported at the model, the state conditioned
  on it (its information accumulating in the covariance: a slow streak cannot afford the
  estimate's noise), beyond it free until a reset (``nuisance=None``: the kernel is exact,
  as before);
- ``b(c)`` is the unknown background (stray light of any shape, a wrong dark level): a
  smooth spline (:mod:`estimators.ibe.background`) on by default, beside whatever stray light
  the camera model knows (a known light is never exact: the spline takes up the difference).
  Light stays where it is while the streak moves, so ``c`` is carried from
  frame to frame (constant, with a small random-walk ``background_drift``) and identified
  across frames; light that changes while the camera runs (a reflection that drifts, a lamp
  switched) is found by a per-frame innovation test on the background's far pixels, which
  widens the background's prior by what they show and refits the frame
  (``background_test``, :meth:`IBE._follow_light`). Its cold prior (a start-up's) is loose
  (fixed in units of one fast step's peak) about the guess of the background under the frame's light; with the
  self-calibration on (``nuisance``), a cold start first fits its frame as a clean one, the
  background at zero under a prior of a twentieth of the noise sigma, and with the loose
  prior only if that fit leaves light unexplained (a clean first frame is not charged for
  stray light it does not have);
- ``sigma_m^2`` the camera's full pixel variance at the predicted image (read, shot and
  quantization noise, :func:`blur_env.noise.pixel_variance`): ``weighting="camera"``;
- ``rho`` Huber's loss (default on a camera with noise: outlier pixels such as hot pixels
  and cosmic-ray hits count linearly, not squared) or the l2 loss;
- the prior ``(z_prior, P_prior)`` propagates the last a posteriori estimate:
  ``x_next = As x_post + Bs us``, ``P_next = F P_post F^T + Q`` (``use_prior=False``:
  the state part is dropped, the frame alone decides, as in the paper); over a window of
  ``K > 1`` frames it is the window's first frame's *arrival* prior, handed on by the frame
  that left the window: that frame's MAP update linearized at the window's fit, propagated
  (``IBE._passed``: one chain of priors through all the frames).

Gauss-Newton with a backtracking line search (Sec. IX-A, :mod:`estimators.ibe.solver`, on
the cost of :mod:`estimators.ibe.problem`), analytic Jacobian through the renderer; it stops
once a step is below ``solver.stat_tol`` standard deviations of the estimate (the
estimator's :class:`~estimators.ibe.settings.GaussNewtonSettings`; the solver's module
docstring lists its other stopping rules). ``P_post`` is the
inverse of the Gauss-Newton Hessian at the solution (the Laplace approximation of the
posterior), so with ``weighting="camera"`` it is the Cramer-Rao covariance under the
camera's real noise. Saturated and NaN pixels are left out.

Cold start (no prior): the background under the frame's light is guessed first
(:func:`~estimators.ibe.background.robust_baseline`); candidate states seeded from the lit
regions (:mod:`estimators.ibe.startup`) are ranked against the binned profile, the best few
and the best one's time reversal are refined coarsely, the best to the end, and the
distinct ones are kept as hypotheses until a two-frame fit picks one (a single frame
cannot tell a path from its reversal); the two-frame fits are carried only until one wins
beyond doubt (:meth:`IBE._contest_fits`: a winner that explains both frames as the noise
does), and a clean prior that cannot explain the frame is given up after its coarse fits
(:data:`CLEAN_HOPELESS`). A tracked fit is re-examined only when it is really
lost: when its estimate leaves the sensor (the start-up replaces it at once), or when its
cost exceeds ``reacquire`` times the track's reference on two frames in a row (the
reference is what the noise explains until a contest the track won makes it the track's
own cost); then the tracked state and fresh start-up fits compete on a two-frame fit, and
a candidate replaces the track only if it fits both frames better
(:mod:`estimators.ibe.tracking`).
"""

from __future__ import annotations

import copy
from dataclasses import replace
from functools import cached_property

import numpy as np
from scipy import ndimage
from scipy.linalg import block_diag

from blur_env.camera import Camera
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.kernel import Kernel
from blur_env.plant import Plant
from blur_env.timing import Timing
from blur_env.validation import flag, integer, number, real_array

from ..core.base import Correction, Diagnostics, Estimator, choice, drive
from .background import SplineBackground, light_change, predict_light, robust_baseline
from .problem import Entry, MapModel, WindowProblem, nuisance_kernel
from .settings import GaussNewtonSettings, NuisanceSettings, StartupSettings
from .solver import Fit, SolveRequest
from .startup import SHELL_FIT_NEAR, SHELL_PICKS, CandidateSearch, fast_projector, prior_kept
from .static_light import MARGIN_SIGMAS, StaticLight, settled, streak_free_weights
from .tracking import CONTEST_ROUND, Contest, ContestKind, StartUp, Tracking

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
#: With the self-calibration (``nuisance`` on), a cold start first fits its frame as a
#: clean one, not charged for light it does not have: the unknown background at zero (the
#: camera's own) under a prior of ``CLEAN_BACKGROUND_SIGMAS`` noise sigmas on its level and
#: on its roughness (light that appears later is learnt at its random walk) ...
CLEAN_BACKGROUND_SIGMAS = 0.05
#: ... unless the best fit then leaves more than this many times what the noise explains
#: (stray light): then the frame is fitted again with the loose prior above, about the guess.
CLEAN_MISFIT = 2.0
#: ... and where the best coarse fit under the clean prior leaves more than this many times
#: what the noise explains, the clean search stops there (no reversal, no fit to the end): a
#: coarse fit is within ``near`` standard deviations of its minimum (a cost ``near^2 / 2``,
#: 50, above it) and the clean prior pins the background, so no fit of it gets within
#: ``CLEAN_MISFIT`` (measured, the robustness scenes' stray light: 5.3x-156x; clean frames
#: of the paper's mirror 0.98x-1.0x); a second-order plant only (a ringing plant's design
#: search may miss a streak its moment shell then finds).
CLEAN_HOPELESS = 10.0
#: A clean start-up fit that leaves more than this many standard deviations of the noise's
#: cost above what the noise explains (``expected + 3 sqrt(expected)``: the data cost of
#: ``2 expected`` pixels is half a chi-square, of variance ``expected``; 1.11x on the
#: paper's 1600-pixel row) may have missed the streak: its candidates
#: are made again scored on the frame as it is, nothing put down to a smooth background (a
#: streak drawn over most of the sensor is light a smooth background would explain, and
#: its candidates ranked after removing that lose the path: measured on the mirror behind
#: a 50 /s lag, a fit at 2x the noise's cost with the spot 670 px RMS off its path), and
#: the search is widened: ``WIDE_CANDIDATES`` times the design's states and
#: ``WIDE_REFINED`` times the refined ones (a stiff mirror behind a lag rings through the
#: exposure: the default design's cloud is too thin about its path, 1.15-1.6x the noise's
#: cost).
STREAK_SIGMAS = 3.0
WIDE_CANDIDATES = 8
WIDE_REFINED = 2
#: A cold start on a frame with stray light (the clean fit failed, the loose background
#: explained it) holds the nuisance on this many tracked frames after it, while the carried
#: background settles (free at once, the light would trade with the brightness and width).
STRAY_SETTLE_FRAMES = 6
#: A static map merged into the background (:meth:`IBE._merge_static`) holds the nuisance,
#: started again, on this many tracked frames after it.
MERGE_SETTLE_FRAMES = 0
#: A contest's fit that frees the nuisance and moves it beyond this many of its carried
#: standard deviations is refitted with it held (no lab's kernel is that far off its model).
PLAUSIBLE_SIGMAS = 3.0
#: A misfit the loose background does not explain either, above this many times what the
#: noise explains (a clean fit's is within a few hundredths of 1 on a sensor's pixels), is
#: at the streak's scale: the kernel's, and a contest frees the nuisance on the frame.
KERNEL_MISFIT = 1.3
#: A component of a freed nuisance whose estimate stays within this many of its posterior
#: standard deviations of the camera's model is reported at the model, the state, background
#: and other components conditioned on it (:meth:`IBE._anchored`): its information still
#: accumulates in the covariance, but a spot as modelled in that respect is not charged for
#: the estimate's noise (on a slow streak 0.1 % of width trades with 0.4 px^2 of the path's
#: spread). Beyond it (that part of the kernel really off) the component is free from then
#: on, until a reset.
ANCHOR_SIGMAS = 3.0
#: Default background random walk per frame, in noise standard deviations.
BACKGROUND_DRIFT = 0.05
#: Default false-alarm rate per frame of the innovation test on the background
#: (:func:`~estimators.ibe.background.light_change`): a frame whose far pixels say the light
#: changed widens the background's prior by what they show (``background_test``).
LIGHT_CHANGE_ALPHA = 1e-6
#: The test's far pixels: those farther than ``FAR_MARGIN_SIGMAS`` kernel sigmas, plus as
#: many standard deviations of the prior's path, from every pixel where the prior's streak
#: is above ``STREAK_WEAK_SIGMAS`` noise sigmas.
STREAK_WEAK_SIGMAS = 0.1
FAR_MARGIN_SIGMAS = 3.0
FIT_MARGIN_SIGMAS = 8.0
#: ... or, where the steady fit leaves more than this many times what the noise explains,
#: only those of the prior's streak (the fit may have gone to the new light).
LIGHT_MISFIT = 4.0
#: A light the test saw change within this many frames is carried with its motion
#: (:meth:`_carry_light`, :func:`~estimators.ibe.background.predict_light`).
LIGHT_MEMORY_FRAMES = 3
#: Variance floor relative to (a Tf)^2, one fast step's peak: a noise-free camera's weights.
VARIANCE_FLOOR = 1e-12
#: Largest window (each frame costs memory and time linearly).
MAX_HORIZON = 100
#: Largest accepted values of the robustness and background arguments: far beyond any use,
#: and below where their squares overflow.
MAX_HUBER_DELTA = 1e6
MAX_REACQUIRE = 1e12
MAX_BACKGROUND_DRIFT = 1e12


class IBE(Estimator):
    """Image-blur-based estimator (see the module docstring).

    The options come in three groups: the model a user chooses, the robustness to frames
    the model does not explain, and tuned internals (settings objects, rarely touched).

    Args:
        plant: the mirror's plant, one or one per axis (see :class:`~estimators.core.base.Estimator`).
        timing: the fast step, the frame period and the exposure.
        camera: the estimator's camera model (its stray light, if any, is known background).
        axes: 1 (tip) or 2 (tip and tilt).

        background: the unknown background: ``"auto"`` (default: the spline background,
            beside the camera model's own stray light where it has one; the same as
            ``"spline"``), ``"spline"``, or None (the camera's background is exact).
        background_spacing: knot spacing of the background in pixels (default four kernel
            sigmas).
        background_drift: its random walk per frame in counts (default a twentieth of the
            noise sigma at the background level).
        background_test: the false-alarm rate per frame of the innovation test on the
            background that lets it follow stray light that changes (default ``1e-6``; None:
            off, the background a constant with its random walk; :meth:`_follow_light`).
        disturbance: a :class:`~estimators.core.disturbance_model.DisturbanceModel` whose
            states augment the mirror's (tones, a bias), or None.
        horizon: K >= 1 frames in the cost (default 1; the start-up always fits two).
        Q: (nx, nx) process noise per frame period (default ``1e-4 P0``, as MomentEKF's).
        P0: (nx, nx) covariance of ``reset(x0=...)`` without one (default
            :meth:`~estimators.core.base.Estimator.default_P0`).
        use_prior: combine each frame with the propagated prior (default); False: the frame
            alone (the paper's IBE; the background is still carried).
        weighting: the pixels' noise: ``"camera"`` (default: each pixel's variance under the
            camera's noise model at the predicted image) or ``"uniform"`` (one variance, the
            camera's at the background level).

        loss: ``"auto"`` (default: Huber's on a camera with noise, l2 on a noise-free one),
            ``"l2"`` or ``"huber"``.
        huber_delta: Huber's threshold in noise sigmas (default 3: pixels within three
            sigmas, nearly all of them on clean frames, count as in least squares, so it
            costs no efficiency there, and hot pixels or cosmic-ray hits count linearly).
        reacquire: the factor over the track's reference cost that, on two frames in a row,
            opens a re-acquisition contest (default 5; None: never, and an estimate off the
            sensor is only flagged).

        solver: the Gauss-Newton solver's tolerances and step rules
            (:class:`~estimators.ibe.settings.GaussNewtonSettings`; None: its defaults).
        startup: the cold start's hypotheses, candidates and search constants
            (:class:`~estimators.ibe.settings.StartupSettings`; None: its defaults).
        nuisance: the kernel's free brightness and width: True (default) the defaults of
            :class:`~estimators.ibe.settings.NuisanceSettings`, a ``NuisanceSettings``, or
            None / False (off: the camera's kernel is exact).

    The correction and the start-up are generators of their solves (so that many
    estimators' fits run as one batch, :func:`estimators.core.batch.update_many`):
    :meth:`_correct_steps` and :meth:`_start_steps` are the hooks a subclass overrides
    (``yield from super()._correct_steps(Y, us, start)`` runs the IBE's own);
    :meth:`_correct` and :meth:`_start` only drive them, and a subclass that overrides
    either of those is refused at its creation (a TypeError naming the hook instead).

    Attributes:
        x_prior, P_prior: the prior the last updated frame was fused with; x_post, P_post:
            its a posteriori x(j, 0) and covariance; x_next, P_next: the a priori x(j+1, 0)
            of the next frame (see :class:`~estimators.core.base.Estimator`).
        background_image: the current estimate of the unknown background (H, W), or None.
        kernel_estimate: the camera's kernel scaled by the current nuisance estimate.
        nuisance_estimate: the nuisance's current (mean, covariance) in log units, or None.
        nuisance: the nuisance's settings (None: off); nn: its components (0, 2 or 3).
        tracking: the tracking state (:class:`~estimators.ibe.tracking.Tracking`: the
            window, the track's cost record, an open contest), to read.
        model: the MAP cost's model (:class:`~estimators.ibe.problem.MapModel`), shared by
            the solves.
        solver, startup: the settings in use.

    Raises:
        InvalidInputError: an option of the wrong type (a non-integer ``horizon``, a
            non-real number, a ``use_prior`` that is not a bool, a choice that is not a
            string, ``solver``, ``startup`` or ``nuisance`` not a settings object), or a model that is not
            one (see :class:`~estimators.core.base.Estimator`).
        ValueError: an option out of range (``horizon`` below 1 or above 100, a
            ``huber_delta``, ``background_spacing`` or ``reacquire`` not positive,
            ``background_drift`` negative), an unknown ``weighting``, ``loss`` or
            ``background`` (the message names the accepted values), ``background_spacing``
            without a background, or ``Q`` / ``P0`` not a finite symmetric positive
            semi-definite (nx, nx) matrix, a ``background_test`` not in (0, 1), or a camera
            whose stray light changes (:func:`~estimators.core.base.check_known_light`).
    """

    def __init__(
        self,
        plant: Plant | list | None = None,
        timing: Timing | None = None,
        camera: Camera | None = None,
        axes: int = 1,
        *,
        # the model
        background: str | None = "auto",
        background_spacing: float | None = None,
        background_drift: float | None = None,
        background_test: float | None = LIGHT_CHANGE_ALPHA,
        disturbance=None,
        horizon: int = 1,
        Q=None,
        P0=None,
        use_prior: bool = True,
        weighting: str = "camera",
        # robustness
        loss: str = "auto",
        huber_delta: float = 3.0,
        reacquire: float | None = 5.0,
        # tuned internals
        solver: GaussNewtonSettings | None = None,
        startup: StartupSettings | None = None,
        nuisance: NuisanceSettings | bool | None = True,
    ):
        super().__init__(plant, timing, camera, axes, disturbance=disturbance)
        self._choose(horizon, weighting, loss, background, use_prior, huber_delta, reacquire)
        self.solver = _settings("solver", solver, GaussNewtonSettings)
        self.startup = _settings("startup", startup, StartupSettings)
        self._step_peak = self.camera.kernel.peak * self.timing.tf
        self._var_floor = VARIANCE_FLOOR * self._step_peak**2
        self._make_background(self.background, background_spacing, background_drift, background_test)
        self._make_nuisance(nuisance)
        self.P0 = self.default_P0() if P0 is None else self._cov("P0", P0)
        self.Q = self.default_Q(self.P0) if Q is None else self._cov("Q", Q)
        # the secondary unknowns c = [background, nuisance] (nc of them): constant but for
        # their random walks from frame to frame
        walks = ([self.background_drift**2 * np.eye(self.nb)] if self.nb else []) + (
            [np.diag(self.nuisance.walk_std(self.nn) ** 2)] if self.nn else [])
        self._Qz = block_diag(self.Q, *walks) if self.nc else self.Q
        self._F = block_diag(self.lifted.As, np.eye(self.nc)) if self.nc else self.lifted.As
        self.model = MapModel(self.camera, self.lifted, self._bg, self.weighting, self.loss, self.huber_delta,
                              self.noise_std(), self._var_floor, self.solver, self.nn)
        self._candidates = CandidateSearch(self.lifted, self.camera, self._families(), self._bg, self.startup,
                                           self.noise_std())
        self.reset()

    def __init_subclass__(cls, **kwargs):
        """Refuse a subclass that overrides :meth:`_correct` or :meth:`_start`: an update
        runs the generators :meth:`_correct_steps` and :meth:`_start_steps`, which those
        only drive, so such an override would be passed by.

        Raises:
            TypeError: such a subclass (the message names the hook to override instead).
        """
        super().__init_subclass__(**kwargs)
        for driver, hook in (("_correct", "_correct_steps"), ("_start", "_start_steps")):
            if driver in vars(cls):
                raise TypeError(
                    f"{cls.__qualname__} overrides IBE.{driver}, which only drives the generator {hook}: "
                    f"override {hook} instead (yield from super().{hook}(...) runs the IBE's own)"
                )

    def _choose(self, horizon, weighting, loss, background, use_prior, huber_delta, reacquire) -> None:
        """Check and keep the choices of the model and the robustness."""
        self.horizon = integer("horizon", horizon, 1, MAX_HORIZON)
        self.weighting = choice("weighting", weighting, ("camera", "uniform"))
        loss = choice("loss", loss, ("auto", "l2", "huber"))
        if loss == "auto":  # Huber's threshold is in noise sigmas: a noise-free camera has none
            noisy = self.camera.read_noise > 0 or self.camera.gain is not None
            loss = "huber" if noisy else "l2"
        self.loss = loss
        background = choice("background", background, ("auto", "spline", None))
        # "auto" is the spline on every camera: a camera model that knows its stray light knows
        # it only roughly, and every result of the IBE was measured with the spline on
        self.background = "spline" if background == "auto" else background
        self.use_prior = flag("use_prior", use_prior)
        self.huber_delta = number("huber_delta", huber_delta, positive=True, limit=MAX_HUBER_DELTA)
        self.reacquire = None if reacquire is None else number("reacquire", reacquire, positive=True,
                                                               limit=MAX_REACQUIRE)

    def _make_background(self, background, spacing, drift, test=None) -> None:
        """The unknown background's basis (``_bg``, None without one), random walk, the
        innovation test's false-alarm rate (``background_test``) and cold prior."""
        if background is None:
            self._bg = None
            if spacing is not None:
                raise ValueError("background_spacing needs background='spline' or 'auto'")
        else:
            default = self.default_background_spacing(self.camera.kernel)
            spacing = default if spacing is None else number("background_spacing", spacing, positive=True)
            per_axis = BACKGROUND_MAX_PER_AXIS_1D if min(self.camera.shape) == 1 else BACKGROUND_MAX_PER_AXIS_2D
            self._bg = SplineBackground.shared(self.camera.shape, float(spacing), per_axis)
        self.nb = 0 if self._bg is None else self._bg.nb
        drift = BACKGROUND_DRIFT * self.noise_std() if drift is None else number(
            "background_drift", drift, nonnegative=True
        )
        if drift > MAX_BACKGROUND_DRIFT:
            raise ValueError(f"background_drift must be <= {MAX_BACKGROUND_DRIFT:g}, got {drift!r}")
        self.background_drift = float(drift)
        if test is not None:
            test = number("background_test", test, positive=True)
            if test >= 1.0:
                raise InvalidValueError(f"background_test must be a false-alarm rate in (0, 1), got {test!r}",
                                        "background_test")
        self.background_test = test
        self._light = (False, 1.0)  # the latest frame's (changed, inflation): diagnostics
        self._last_lit = None  # (tracking, frame, pixels near its fitted streak): _follow_light
        self._light_fired = None  # (tracking, frame) of the test's latest alarm: _carry_light
        self._light_history = None  # (tracking, basis, frame, last backgrounds): _carry_light
        self._light_carried = False  # the coming frame's background prior carried on its motion
        # the background's cold-start prior information
        self._c_info0 = None if self._bg is None else self._bg.prior_information(
            BACKGROUND_LEVEL_STD * self._step_peak, BACKGROUND_ROUGHNESS_STD * self._step_peak
        )
        # ... and a clean frame's (the self-calibration's: :meth:`_cold_fits`)
        self._c_info_clean = None if self._bg is None else self._bg.prior_information(
            CLEAN_BACKGROUND_SIGMAS * self.noise_std(), CLEAN_BACKGROUND_SIGMAS * self.noise_std()
        )

    def _make_nuisance(self, nuisance) -> None:
        """The nuisance's settings (None: off), its components ``nn`` (an isotropic width on
        a row sensor or with one axis, sx and sy on a 2-D sensor with two) and ``nc``, the
        secondary unknowns with the background's."""
        if nuisance is True:
            nuisance = NuisanceSettings()
        elif nuisance is False:
            nuisance = None
        elif nuisance is not None and not isinstance(nuisance, NuisanceSettings):
            raise InvalidInputError(
                f"nuisance must be a NuisanceSettings, True (its defaults) or None / False (off), got {nuisance!r}",
                "nuisance")
        self.nuisance = nuisance
        self.nn = 0 if nuisance is None else (3 if self.axes == 2 and min(self.camera.shape) > 1 else 2)
        self.nc = self.nb + self.nn

    def _families(self) -> list[np.ndarray]:
        """The state indices (of one axis's block) start-up candidates move: the states a
        start-up fit leaves free (the held ones stay zero); with free disturbance states a
        second family, the mirror's state alone (the disturbance at its prior mean, zero).
        A streak the mirror's own ringing draws over much of the sensor is near it, and the
        cloud over all the free states is too thin there to seed the basin (the start-up
        then settles on wild tones)."""
        n = self.lifted.n
        free = np.setdiff1d(np.arange(n), self._held[: len(self._held) // self.axes] % n)
        families = [free]
        if np.any(free >= self.plant_order):
            families.append(free[free < self.plant_order])
        return families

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
        self._tracking = Tracking()
        self._reset_nuisance()
        self._static = self._new_static()  # the compact static light's map, empty
        self._relifted()  # a coarse model the reset restored was made at its own frequencies

    def _reset_nuisance(self) -> None:
        """The nuisance back at its prior: mean zero (the camera's kernel), its prior covariance;
        no frames left to hold it on (:data:`STRAY_SETTLE_FRAMES`)."""
        self._settle = 0
        # each component is reported at the model until the data move it off (_anchored)
        self._anchor = np.ones(self.nn, dtype=bool)
        self._nu = np.zeros(self.nn)
        self._nu_P = np.diag(self.nuisance.prior_std(self.nn) ** 2) if self.nn else np.zeros((0, 0))

    #: What an IBE carries from frame to frame (every other attribute is made from its model
    #: and settings at construction): the base's state bookkeeping, then the joint prior and
    #: posterior of the secondary unknowns, the background's and nuisance's estimates, the
    #: nuisance's hold and anchor, the tracking and the compact static light's map (whose
    #: merge also swaps the background's basis, model and priors: :meth:`_merge_static`;
    #: :meth:`take_over` hands them over).
    CARRIED = (
        "x_prior", "P_prior", "x_post", "P_post", "x_next", "P_next", "_reset_P0", "_fused", "frame",
        "diagnostics", "_last_inputs", "_off_sensor",
        "_c_prior", "_c_post", "_Pz_prior", "_Pz_post", "_nu", "_nu_P", "_settle", "_anchor", "_tracking",
        "_static", "_last_lit", "_light_fired", "_light_history", "_light_carried",
        "tone_frequencies", "tone_frequency_cov", "_tone_signed", "_tone_lifted", "tone_gain",
    )

    def take_over(self, other: IBE, kernel_shift: np.ndarray | list[float] | None = None) -> None:
        """Go on where ``other`` stopped: this IBE takes (copies of) everything ``other``
        carries from frame to frame (:attr:`CARRIED`): the prior of the coming frame
        ``(x_next, P_next)`` and the last posterior, the joint covariance of the state, the
        background's coefficients and the kernel's nuisance, the nuisance's hold and anchor,
        the tracking (window, cost record, an open contest), the frame count and the last
        diagnostics. Only the model changes: from the coming frame on, this IBE's plant,
        process noise and camera predict and render (the prior it takes was propagated by
        ``other``'s). An IBE that takes over from one of its own model and settings goes
        on bit for bit as ``other`` would have (online re-identification,
        :class:`~estimators.sysid.adapt.Adaptive`, swaps its model this way). ``other`` is
        left as it was; the two share nothing mutable afterwards (the carried state is
        copied as one whole, so what ``other``'s shares, e.g. ``_c_post`` is ``_c_prior``
        after a skipped frame, this one's shares too).

        A new calibration of the spot (``kernel_shift``: this IBE's camera kernel is
        ``other``'s scaled by ``exp(kernel_shift)``, :meth:`blur_env.kernel.Kernel.scaled`)
        re-expresses the carried nuisance about it, every mean of it (the estimate, the
        priors and posteriors, the tracked window's, an open contest's)::

            nu <- nu - kernel_shift        (the kernel rendered, camera's scaled by exp(nu), unchanged)

        and anchors it there again: while the data cannot tell the nuisance from zero
        (:data:`ANCHOR_SIGMAS`) the new kernel is the model, as a camera's kernel is.

        Args:
            other: the IBE to go on from: the same timing (the carried window's inputs
                and the lifted blur are per its frame and exposure), axes, sensor shape,
                state size, background functions (their count: the knots are uniform over
                the sensor, so the same count is the same basis and the coefficients mean
                the same light) and nuisance components (on in both or off in both).
            kernel_shift: None (the same kernel), or ``(nn,)`` log factors
                ``[log f, log s]`` (``[log f, log sx, log sy]``), as the nuisance's.

        Raises:
            InvalidInputError: ``other`` is not an IBE, or ``kernel_shift`` not real numbers.
            InvalidValueError: the two differ in any of those (field ``"other"``; the
                message names which), or ``kernel_shift`` is not ``nn`` finite numbers
                (none without the nuisance; field ``"take_over: kernel_shift"``).
        """
        if not isinstance(other, IBE):
            raise InvalidInputError(f"take_over: other must be an IBE, got {other!r}", "other")
        if other.timing != self.timing:
            raise InvalidValueError(f"take_over: other's timing {other.timing} differs from this IBE's "
                                    f"{self.timing}", "other")
        self._match_static(other)  # the fine background of a merged static map, or the coarse one
        mine, theirs = (self.axes, self.camera.shape, self.nx, self.nb, self.nn), (
            other.axes, other.camera.shape, other.nx, other.nb, other.nn)
        if mine != theirs:
            raise InvalidValueError(f"take_over: the IBEs' sizes differ: (axes, sensor shape, nx, nb, nn) = "
                                    f"{theirs} (other) and {mine} (this one)", "other")
        field = "take_over: kernel_shift"
        shift = None if kernel_shift is None else real_array(field, kernel_shift)  # finite, or it raises
        if shift is not None and shift.shape != (self.nn,):
            raise InvalidValueError(f"{field} must be {self.nn} log factors (the nuisance's), got {kernel_shift!r}",
                                    field)
        if (self.tone_frequencies is None) != (other.tone_frequencies is None) or (
                self.tone_frequencies is not None and self.tone_frequencies.shape != other.tone_frequencies.shape):
            raise InvalidValueError("take_over: one IBE tracks its tones' frequencies and the other does not (or "
                                    "not as many): give both the same DisturbanceModel tones and frequency_std",
                                    "other")
        carried = copy.deepcopy({name: getattr(other, name) for name in self.CARRIED})  # one memo: aliases kept
        for name, value in carried.items():
            setattr(self, name, value)
        if self.tone_frequencies is not None:  # the model at the frequencies other's had
            self.retune(self._tone_lifted)
        if shift is not None:
            self._shift_nuisance(shift)

    def _shift_nuisance(self, shift: np.ndarray) -> None:
        """Every carried mean of the nuisance less ``shift`` (:meth:`take_over`), anchored again."""
        self._nu = self._nu - shift
        for name in ("_c_prior", "_c_post"):  # c = [background, nuisance]
            c = getattr(self, name)
            if c is not None:
                setattr(self, name, np.concatenate([c[: self.nb], c[self.nb :] - shift]))
        tracking = self._tracking
        tracking.window = [e if e.zbar is None else replace(e, zbar=np.concatenate(
            [e.zbar[: self.nx + self.nb], e.zbar[self.nx + self.nb :] - shift])) for e in tracking.window]
        if tracking.contest is not None:
            hyps = tuple(Fit(**{**h.__dict__, "c": np.concatenate([h.c[: self.nb], h.c[self.nb :] - shift])})
                         for h in tracking.contest.hypotheses)
            tracking.contest = replace(tracking.contest, hypotheses=hyps)
        self._anchor = np.ones(self.nn, dtype=bool)  # every component at the new kernel's model

    @staticmethod
    def default_background_spacing(kernel: Kernel) -> float:
        """The background's default knot spacing for ``kernel``, in pixels:
        ``BACKGROUND_SPACING_SIGMAS * max(kernel.std)`` (the IBE's ``background_spacing``
        when not given; an estimator that swaps IBEs of moving kernels,
        :class:`~estimators.sysid.adapt.Adaptive`, keeps its nominal kernel's so that the
        handed-over coefficients mean the same light)."""
        return BACKGROUND_SPACING_SIGMAS * float(np.max(kernel.std))

    @property
    def kernel_estimate(self):
        """The camera's kernel scaled by the current nuisance estimate
        (:func:`~estimators.ibe.problem.nuisance_kernel`): brightness ``exp(log f)``, width
        ``exp(log s)``; the camera's kernel itself without the nuisance."""
        if not self.nn:
            return self.camera.kernel
        return nuisance_kernel(self.camera.kernel, self._nu)

    @property
    def nuisance_estimate(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The nuisance's current ``(mean, cov)`` in log units: ``[log f, log s]`` or
        ``[log f, log sx, log sy]`` and its covariance (the last frame's posterior, or the
        next frame's prior once it is predicted; the prior after a reset); None when off."""
        if not self.nn:
            return None
        return self._nu.copy(), self._nu_P.copy()

    @property
    def tracking(self) -> Tracking:
        """The tracking state: the window, the track's cost record and any open contest
        (:class:`~estimators.ibe.tracking.Tracking`; read it, the estimator moves it)."""
        return self._tracking

    @property
    def background_image(self) -> np.ndarray | None:
        """The estimated unknown background (H, W) in counts, beyond the camera's own."""
        c = self._c_post if self._c_post is not None else self._c_prior
        if self._bg is None or c is None:
            return None
        return self._bg.image(c[: self.nb])

    def _prior(self) -> tuple[np.ndarray, np.ndarray]:
        """The joint prior (mean, information) of the frame being corrected (``x_prior``)."""
        nx = self.nx
        if self._Pz_prior is None:  # background not seen yet: the state prior, c's cold prior
            P = self.P_prior
            info_x = _inv_spd(P) if (self.use_prior and P is not None) else np.zeros((nx, nx))
            if not self.nc:
                return self.x_prior.copy(), info_x
            c0 = self._c_prior
            return np.concatenate([self.x_prior, c0]), block_diag(info_x, *self._secondary_info(held=True))
        zbar = np.concatenate([self.x_prior, self._c_prior]) if self.nc else self.x_prior.copy()
        return zbar, self._information(self._Pz_prior)

    def _information(self, P: np.ndarray) -> np.ndarray:
        """Prior information from a joint covariance; without ``use_prior`` the background's
        marginal alone (the state is left to the frame)."""
        if self.use_prior:
            return _inv_spd(P)
        info = np.zeros_like(P)
        if self.nc:
            info[self.nx :, self.nx :] = _inv_spd(P[self.nx :, self.nx :])
        return info

    def _window_map(self, theta: np.ndarray, window: list[Entry]) -> tuple[np.ndarray, np.ndarray]:
        """The newest frame's start from the window's first, and the joint map ``Fw`` of [x, c]."""
        x, Phi = theta, np.eye(self.nx)
        for e in window[:-1]:
            x = self.lifted.next_start(x, e.us)
            Phi = self.lifted.As @ Phi
        if not self.nc:
            return x, Phi
        Fw = np.eye(self.nx + self.nc)
        Fw[: self.nx, : self.nx] = Phi
        return x, Fw

    def _request(self, window: list[Entry], theta0, c0, zbar, info, coarse: bool = False) -> SolveRequest:
        """The request of a fit of ``window`` (:class:`~estimators.ibe.solver.SolveRequest`)."""
        return SolveRequest(self.model, window, theta0, c0, zbar, info, coarse)

    # the correction ------------------------------------------------------------------------
    def _correct(self, Y, us) -> Correction:
        """The correction with each solve served at once (:meth:`_correct_steps` driven)."""
        return drive(self._correct_steps(Y, us))

    def _correct_steps(self, Y, us, start: StartUp | None = None):
        """The correction, a generator of its solves (:class:`~estimators.ibe.solver.SolveRequest`),
        so many estimators' fits can run as one batch (:mod:`estimators.core.batch`): the
        start-up's fits of this very frame (``start``), the second frame of a contest, or the
        track. The hook a subclass overrides (class docstring). Returns the
        :class:`~estimators.core.base.Correction`."""
        tracking = self._tracking
        if start is not None:
            return self._static_report(self._started(start, Y, us))
        if self.nc and self._c_prior is None:
            self._c_prior = self._cold_c(Y, clean=False)
        zbar, info = self._prior()
        # the first frame after a reset holds the nuisance as a cold start does (its state
        # prior is no earlier frame's: alone it cannot tell a wider spot from a longer path)
        # ... and so do the first frames after a cold start on stray light, until the
        # background has been carried over a few of them (the light would trade with the
        # spot's brightness and width)
        held = bool(self.nn) and (self._Pz_prior is None or self._settle > 0)
        self._settle = max(self._settle - 1, 0)
        entry = Entry(Y, us, zbar, info, held=held, extra=self._prior_extra(), carried=self._light_carried)
        if tracking.contest is not None:
            out = yield from self._decide(entry)
        else:
            out = yield from self._track(entry)
        out = yield from self._learn_static(Y, us, out)
        return self._static_report(out)

    def _started(self, startup: StartUp, Y, us) -> Correction:
        """The frame the start-up fitted: its best hypothesis is the estimate, the others
        (if any) compete with it on the next frame."""
        hyps = startup.hypotheses
        self._c_prior = startup.background  # the background's prior mean: the start-up's guess
        self._settle = 0 if startup.explained else STRAY_SETTLE_FRAMES
        contest = Contest(ContestKind.STARTUP, hyps) if len(hyps) > 1 else None
        zbar, info = self._cold_prior(self._c_prior, startup.clean)
        entry = Entry(Y, us, zbar=zbar, info=info if info is not None else self._cold_info(startup.clean), cold=True,
                      held=bool(self.nn), explained=startup.explained)
        self._tracking.begin(entry, contest)
        return self._finish(startup.fit, self._diag(startup.fit, "start-up"), [entry])

    def _track(self, entry: Entry):
        """The tracked fit of the window with ``entry`` (a generator of its solve); a track
        lost or questioned opens a contest."""
        tracking = self._tracking
        free = self._frees_cold(tracking.window)
        K = max(self.horizon, 2) if free else self.horizon
        if K > 1 and len(tracking.window) >= K:  # the oldest frame leaves: the next one's arrival
            tracking.window[1] = self._passed(tracking.window[0], tracking.window[1])
        tracking.extend(entry, K, self.lifted)
        fit = yield from self._window_fit(free)
        fit = yield from self._profile_tones(fit)
        fit = yield from self._follow_light(fit, entry)
        diag = self._diag(fit, "")
        lost = not self._path_on_sensor(fit.last_path)
        q = fit.data_cost / fit.expected
        # the track's reference cost: what the noise explains, until a contest the track won
        # set it to the track's own (light the model lacks then raises it for good)
        questioned, ref = tracking.observe(q, self.reacquire)
        if self.reacquire is not None and (lost or questioned):
            why = "off the sensor" if lost else f"cost {q:.3g} x the noise's, {q / ref:.3g} x the track's"
            fit = yield from self._open_contest(entry, fit, why, diag, lost)
        elif lost:
            diag.converged = False
            diag.reason = "the estimate puts the spot off the sensor (no light to fit there)"
        out = self._finish(fit, diag, tracking.window)
        tracking.trim(self.horizon, self.lifted)
        return out

    def _frees_cold(self, window: list[Entry]) -> bool:
        """Whether the next tracked frame refits the start-up's frame with it, the nuisance
        freed: the window is a cold start's lone frame that held the nuisance on light the
        model explains. One frame cannot tell a wider spot from a longer path, and the
        next frame alone, under that frame's posterior linearized in the nuisance (the
        consider covariance), settles a kernel 10 % off in a wrong, sure minimum (the
        brightness a few percent off and the path with it for many frames); the two frames
        together tell them apart, as a contest's do."""
        if not self.nn or len(window) != 1:
            return False
        w = window[0]
        return w.cold and w.held and w.explained and w.info is not None

    def _window_fit(self, free: bool):
        """The tracked window's fit (a generator of its solves); ``free``: its cold first
        frame's nuisance freed (:meth:`_frees_cold`), held again where the fit's nuisance is
        no kernel a lab has (:meth:`_plausible`)."""
        tracking = self._tracking
        held = tracking.window[0]
        if free:
            tracking.window[0] = replace(held, info=self._freed(held.info), held=False)
        for _ in range(2):
            first = tracking.window[0]
            if len(tracking.window) == 1:
                theta0, c0 = first.zbar[: self.nx], first.zbar[self.nx :]
            else:
                theta0, c0 = tracking.theta, self._c_post
            fit = yield self._request(list(tracking.window), theta0, c0, first.zbar, first.info)
            if not free or self._plausible(fit):
                fit = yield from self._cold_refit(fit, first)
                return self._weak_at_prior(fit, first)
            tracking.window[0], free = held, False
        return self._weak_at_prior(fit, first)

    def _cold_refit(self, fit: Fit, first: Entry):
        """A frame fitted alone (``use_prior=False``, a window of one frame) of a plant with
        modes a frame forgets (:attr:`_fast_modes`) whose fit leaves more than
        ``STREAK_SIGMAS`` above what the noise explains is fitted again, under the
        same prior, from the start-up's candidates of the frame, the moment shell's on a
        plant of third order or more, and the fit's own path reversed; the lowest cost of
        them all is the frame's (a generator of the solves).

        Without the state's prior a frame's fit starts from the last frame's propagated,
        and a mode the plant forgets within a frame (an actuator lag) starts it wherever the
        inputs drove the last frame's error: on a short streak, whose direction a frame tells
        weakly, the fit then settles far off (measured, the mirror behind a 50 /s lag, frames
        alone: 5 of 120 frames 13-92 standard deviations off, their paths 10-143 px, at
        costs up to 8.9x the true minimum's, each on one frame only, so no contest). A fit the
        noise explains is kept: a short streak's path and its reversal fit one frame alike,
        and its lowest-cost fit is the wrong one about as often as not (measured, every frame
        refitted so: 19 of the 120 frames off, not 3); the last frame's propagated start,
        where it leaves no misfit, is the better guess. With the prior (the default) the
        track is the prior's business, and nothing changes; nor on a plant without fast
        modes (the paper's mirror: there the last frame's start is good, and a misfit is
        light the model lacks, whose refits pick wrong minima: measured, the frame-alone
        efficiency on the paper's mirror fell from above 0.9 to 0.012)."""
        window = self._tracking.window
        if self.use_prior or self._fast_modes is None or len(window) != 1 or not (
                fit.data_cost > fit.expected + STREAK_SIGMAS * np.sqrt(max(fit.expected, 0.0))):
            return fit
        Y, us = first.Y, first.us
        raw = self.signal(Y)
        S = raw - self._bg.image(fit.c[: self.nb]) if self.nb else raw
        starts = self._candidates.families_of(S, raw, us)[0][: self.startup.refined]
        if self.plant_order >= 3:
            shell = self._candidates.families_of(S, raw, us, shell=True)[0]
            shell = self._candidates.rank_by_frame(shell, Y, us, self._bg.image(fit.c[: self.nb]) if self.nb else None,
                                                   self.model.valid(Y), self.model.variance)
            starts += shell[:SHELL_PICKS]
        starts.append(self._candidates.reversed(fit.theta, us))
        fits = yield [self._request(list(window), x, fit.c, first.zbar, first.info) for x in starts]
        fits = [f for f in fits if self._path_on_sensor(f.last_path) and np.isfinite(f.cost)]
        return min([fit] + fits, key=lambda f: f.cost if np.isfinite(f.cost) else np.inf)

    def _cold_info(self, clean: bool = False) -> np.ndarray:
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
                state[h, h] = 1.0 / (self.startup.held_fraction**2 * np.diag(P0)[h])
        if not self.nc:
            return state
        return block_diag(state, *self._secondary_info(True, clean))

    def _secondary_info(self, held: bool, clean: bool = False) -> list[np.ndarray]:
        """The prior information blocks of the secondary unknowns: the background's cold
        prior (``clean``: a clean frame's, :meth:`_cold_fits`) and the nuisance's carried one
        (``held``: a cold start's, or the first frame's after a reset, which holds it at its
        estimate, at ``startup.held_fraction`` of its standard deviation)."""
        blocks = [self._c_info_clean if clean else self._c_info0] if self.nb else []
        if self.nn:
            info = _inv_spd(self._nu_P)
            blocks.append(info / self.startup.held_fraction**2 if held else info)
        return blocks

    def _cold_fits(self, Y, us):
        """The start-up's fits of a frame (:meth:`_startup_fits`), the secondary unknowns'
        start they were fitted from and whether under the clean frame's background prior.

        With the self-calibration (``nuisance`` on) and a background, first as a clean frame:
        the background at zero (the camera's own) under the clean prior (a loose prior would
        trade the streak's light for a background the frame does not have: a third to a half
        of a single frame's efficiency, and a guess that climbs into a faint streak's tails
        biases the fit); if the best fit then leaves more than ``CLEAN_MISFIT`` times what
        the noise explains (stray light, which the clean prior cannot follow), again as
        without it: the loose prior about the background's guess under the frame's light.

        A clean fit that leaves ``STREAK_SIGMAS`` above what the noise explains, but at most
        ``CLEAN_MISFIT`` times it (beyond, stray light: the loose prior's turn), is searched
        again, wider and scored on the frame as it is (:meth:`_wide_search`); its best fit
        joins the first search's if it beats their best.

        Whether the frame's light is the model's (``explained``: a contest's two-frame fit
        frees the nuisance on it): the clean fit held, or the loose background did not
        explain the misfit either (``KERNEL_MISFIT``: it is at the streak's scale, the
        kernel's, not stray light's, which would trade with the spot's brightness and
        width). A generator of the
        solves; returns ``(c0, clean, explained, fits)``."""
        clean = bool(self.nb) and self.nuisance is not None
        c0 = self._cold_c(Y, clean)
        fits = yield from self._cold_search(Y, us, c0, clean)
        misfit = fits[0].data_cost
        if clean and fits[0].expected + STREAK_SIGMAS * np.sqrt(fits[0].expected) < misfit <= (
                CLEAN_MISFIT * fits[0].expected):
            # candidates scored on the frame as it is (the clean prior's own view of it); only
            # its best fit joins, and only if it beats the first search's: a kernel the model
            # has only roughly (a calibrated PSF) leaves a misfit here too, and the wide
            # search's many near-equal fits would crowd the first search's hypotheses out of
            # the contest that decides between them (measured: an obstructed pupil's frames
            # lost for 26 frames)
            wide = yield from self._startup_fits(Y, us, c0, clean, wide=True)
            best = min(wide, key=lambda f: f.cost, default=None)
            if best is not None and best.cost < fits[0].cost:
                fits = sorted(fits + [best], key=lambda f: f.cost)
        if clean and fits[0].data_cost > CLEAN_MISFIT * fits[0].expected:
            clean = False
            c0 = self._cold_c(Y, clean)
            fits = yield from self._cold_search(Y, us, c0, clean)
            return c0, False, fits[0].data_cost > KERNEL_MISFIT * fits[0].expected, fits
        return c0, clean, True, fits

    def _cold_search(self, Y, us, c0, clean: bool):
        """The start-up's fits of a frame under one background prior (a generator of the
        solves): the mean-matched design's (:meth:`_startup_fits`), joined by the moment
        shell's best fit (:func:`~estimators.ibe.startup.moment_shell`) where that is a
        minimum of its own (its path apart from every fit's) and beats them all. A mirror
        that rings through the exposure (stiff, behind a lag) draws a streak whose paths of
        the frame's mean and spread lie on a thin shell the design's cloud barely meets
        (measured: a mirror 3x the paper's natural frequency behind a 50 /s lag, 6 of 10
        cold starts in minima 50-700 px RMS off the path). A second-order plant's shell is
        two points a radius, on the line of states the design covers with all of its own:
        its search is the design's alone (the paper's mirror, with or without a disturbance
        model, bit for bit as before); where the design found the shell's best minimum too,
        nothing changes either."""
        if self.plant_order < 3:
            return (yield from self._startup_fits(Y, us, c0, clean, hopeless=CLEAN_HOPELESS if clean else None))
        fits = yield from self._startup_fits(Y, us, c0, clean)
        shell = yield from self._startup_fits(Y, us, c0, clean, shell=True)
        shell = sorted((f for f in shell if self._path_on_sensor(f.last_path)), key=lambda f: f.cost)
        if not shell or shell[0].cost >= fits[0].cost:
            return fits
        y = self.lifted.exposure_outputs(shell[0].theta, us)
        if any(self._path_distance(y, f.theta, us) <= self._separation() for f in fits):
            return fits  # the design's minimum (a fit of it a little further converged)
        # the shell's fits, best first, then the design's: each a minimum of its own (one
        # frame of a ringing path may fit a wrong one a little better than the true one,
        # whose fit must then be among the hypotheses the next frame decides between)
        joined: list = []
        for f in shell + fits:
            y = self.lifted.exposure_outputs(f.theta, us)
            if all(self._path_distance(y, k.theta, us) > self._separation() for k in joined):
                joined.append(f)
        return joined

    def _cold_c(self, Y, clean: bool) -> np.ndarray | None:
        """The secondary unknowns' start on a frame without a propagated prior: the
        background's (``clean``: zero; else the guess under the frame's light,
        :meth:`_baseline_fit`) and the nuisance's carried estimate (None without either)."""
        if not self.nc:
            return None
        bg = [] if not self.nb else [np.zeros(self.nb) if clean else self._baseline_fit(Y)]
        return np.concatenate(bg + ([self._nu] if self.nn else []))

    @property
    def _held(self) -> np.ndarray:
        """States a start-up fit holds at their prior mean: the tones too slow to turn by
        ``slow_tone`` radians over an exposure (on one frame they are a bias), per axis."""
        model = self.disturbance_model
        if model is None:
            return np.zeros(0, dtype=int)
        exposure = self.timing.exposure_steps * self.timing.tf
        held = [2 * i + q for i, f in enumerate(model.frequencies)
                if 2 * np.pi * f * exposure < self.startup.slow_tone for q in (0, 1)]
        return self.disturbance_index.reshape(self.axes, -1)[:, held].ravel()

    def _plausible(self, fit: Fit) -> bool:
        """Whether a fit's nuisance is within ``PLAUSIBLE_SIGMAS`` of its carried estimate's
        standard deviations (a fit beyond has put a wrong path down to the kernel)."""
        d = fit.c[self.nb :] - self._nu
        return bool(np.all(np.abs(d) <= PLAUSIBLE_SIGMAS * np.sqrt(np.diag(self._nu_P))))

    def _freed(self, info: np.ndarray) -> np.ndarray:
        """A held prior's information with the nuisance freed: its carried information."""
        n = slice(self.nx + self.nb, self.nx + self.nc)
        info = info.copy()
        info[n, n] = _inv_spd(self._nu_P)
        return info

    def _covariance(self, hessian: np.ndarray, first: Entry) -> np.ndarray:
        """The covariance of a fit of a window starting at ``first``: the inverse Hessian
        (the Laplace approximation), or, where the fit held the nuisance (``first.held``),
        Schmidt's consider covariance: with ``a = [theta, c]``, ``K = H_aa^-1 H_an`` and
        the nuisance's carried covariance ``P_n``::

            P_aa = H_aa^-1 + K P_n K^T,   P_an = -K P_n,   P_nn = P_n

        The fit learnt nothing of the nuisance, but its estimate of the state is off by
        ``-K (nu - nu_held)`` if the kernel is: the next frames, freeing the nuisance,
        correct both (a state fitted with the kernel a little off is not reported sure)."""
        if not (self.nn and first.held):
            return _inv_spd(hessian)
        a, n = slice(0, self.nx + self.nb), slice(self.nx + self.nb, self.nx + self.nc)
        Paa = _inv_spd(hessian[a, a])
        if not np.isfinite(Paa).all():  # no covariance (the callers' NaN), without a warning
            return np.full(hessian.shape, np.nan)
        K = Paa @ hessian[a, n]
        KP = K @ self._nu_P
        Pz = np.empty_like(hessian)
        Pz[a, a] = Paa + KP @ K.T
        Pz[a, n] = -KP
        Pz[n, a] = -KP.T
        Pz[n, n] = self._nu_P
        return 0.5 * (Pz + Pz.T)

    def _release(self, Pz: np.ndarray) -> np.ndarray:
        """``Pz`` of a fit that held :attr:`_held`: those states get their prior variance
        back, uncorrelated (the fit learnt nothing of them; the next frames do). (A held
        nuisance's uncertainty is in ``Pz`` already: :meth:`_covariance`.)"""
        h = self._held
        if not len(h):
            return Pz
        P0 = self._reset_P0 if self._reset_P0 is not None else self.default_P0()
        Pz = Pz.copy()
        Pz[h, :] = Pz[:, h] = 0.0
        Pz[h, h] = np.diag(P0)[h]
        return Pz

    def _cold_prior(self, c0, clean: bool = False) -> tuple[np.ndarray | None, np.ndarray | None]:
        """``(zbar, info)`` of a start-up fit: the prior mean zero with :meth:`_cold_info`
        (None, None: no prior at all, without a background or disturbance model)."""
        if not self.nc and self.disturbance_model is None:
            return None, None
        zbar = np.zeros(self.nx) if not self.nc else np.concatenate([np.zeros(self.nx), c0])
        return zbar, self._cold_info(clean)

    def _open_contest(self, entry: Entry, tracked: Fit, why: str, diag: Diagnostics, lost: bool):
        """The track may be lost: it and fresh start-up fits compete on this and the next frame.

        A track whose spot is off the sensor has no light to fit: the best fresh fit replaces
        it at once (the others still compete on the next frame). A generator of its solves;
        returns the fit to report.
        """
        tracking = self._tracking
        # the tracked fit's background may have soaked up the streak: a fresh guess of it, and
        # the contest (and whatever wins it) starts from the background's cold prior
        c0, clean, explained, fits = yield from self._cold_fits(entry.Y, entry.us)
        fresh = [f for f in fits if self._path_on_sensor(f.last_path)]
        now = self._at_window_end(tracked)  # the contest's window is this frame alone
        hyps = self._distinct(fresh, entry.us, [] if lost else [now])
        tracking.heard()
        if not lost and len(hyps) <= 1:  # nothing to compete with: the track and its window go on
            diag.reason = f"track questioned ({why}); no other start-up fit"
            return tracked
        if lost and not hyps:
            diag.converged = False
            diag.reason = f"fit lost ({why}); no start-up fit on the sensor"
            return tracked
        tracking.rebase()
        hyps = hyps[: self.startup.hypotheses + 1]
        kind = ContestKind.STARTUP if lost else ContestKind.REACQUISITION
        contest = Contest(kind, tuple(hyps), tracked.data_cost / tracked.expected) if len(hyps) > 1 else None
        cold = None if c0 is None else np.concatenate([np.zeros(self.nx), c0])
        tracking.begin(Entry(entry.Y, entry.us, cold, self._cold_info(clean), cold=True, held=bool(self.nn),
                             explained=explained), contest)
        self._settle = 0 if explained else STRAY_SETTLE_FRAMES
        report = hyps[0]
        if lost:
            diag.iterations, diag.cost, diag.converged = report.iterations, report.data_cost, report.converged
            diag.chi_square, diag.expected_chi_square = 2.0 * report.data_cost, 2.0 * report.expected
            diag.reason = f"re-acquired: the tracked fit was {why}"
            diag.extra["reacquired"] = True
        else:
            diag.reason = f"track questioned ({why}); {len(hyps) - 1} start-up fits compete on the next frame"
        diag.extra["contest"] = True
        return report

    def _distinct(self, fits: list[Fit], us, keep: list[Fit]) -> list[Fit]:
        """``keep`` and those of ``fits`` whose exposure paths are apart from all kept before."""
        sep = self._separation()
        for f in fits:
            y = self.lifted.exposure_outputs(f.theta, us)
            if all(self._path_distance(y, h.theta, us) > sep for h in keep):
                keep.append(f)
        return keep

    def _at_window_end(self, fit: Fit) -> Fit:
        """The fit of the window's first frame start moved to its newest frame's start."""
        window = self._tracking.window
        if len(window) <= 1:
            return fit
        x, Fw = self._window_map(fit.theta, window)
        hessian = fit.hessian
        if hessian is not None:
            hessian = _inv_spd(Fw @ _inv_spd(hessian) @ Fw.T)
        return Fit(**{**fit.__dict__, "theta": x, "hessian": hessian})

    def _decide(self, entry: Entry):
        """The second frame of a contest: the hypotheses refitted on both frames until one
        wins beyond doubt (:meth:`_contest_fits`, a generator of the solves), the winner by
        :meth:`~estimators.ibe.tracking.Contest.winner`."""
        tracking = self._tracking
        contest = tracking.contest
        hyps = contest.hypotheses
        first = tracking.window[0]
        if first.zbar is None:  # no prior at all: the state's mean zero, the background's this frame's
            c_mean = entry.zbar[self.nx :] if self.nc else np.zeros(0)
            first = replace(first, zbar=np.concatenate([np.zeros(self.nx), c_mean]))
        held = first
        # two frames tell the width: the nuisance is freed, where the frames show no light the
        # model lacks (stray light would trade with the spot's brightness and width)
        if first.held and first.explained and first.info is not None:
            first = replace(first, info=self._freed(first.info), held=False)
        fits, best = yield from self._contest_fits(contest, first, entry)
        if first is not held and not self._plausible(fits[best]):  # no kernel a lab has: held again
            first = held
            fits, best = yield from self._contest_fits(contest, first, entry)
        fit = fits[best]
        window = [first, self._arrival(entry, hyps[best], held)]
        tracking.conclude(window)
        diag = self._diag(fit, "")
        diag.extra["hypotheses"] = len(hyps)
        if contest.reacquisition:
            diag.extra["reacquired"] = best != 0
            diag.reason = "re-acquired: a start-up fit beat the track on two frames" if best else (
                "the track held against the start-up fits on two frames"
            )
            # a track that held: its own cost, the lower of the contest's two fits of it
            tracking.rebase(min(contest.track_cost, fit.data_cost / fit.expected) if best == 0 else None)
        out = self._finish(fit, diag, window)
        tracking.trim(self.horizon, self.lifted)
        return out

    def _contest_fits(self, contest: Contest, first: Entry, entry: Entry):
        """The hypotheses' two-frame fits of ``[first, entry]`` and the winner's index (a
        generator of the solves), in rounds that stop once the contest is decided beyond
        doubt (:meth:`~estimators.ibe.tracking.Contest.settled`: a winner that explains both
        frames as the noise does, whose rivals could at best tie): every fit capped at
        :data:`~estimators.ibe.tracking.CONTEST_ROUND` iterations; then the leader carried to
        its end; then the others. A fit that ended within its first round is the uncapped
        solve's, bit for bit; one carried on starts where its round left it (a warm start).
        Where no hypothesis explains even its own frame
        (:meth:`~estimators.ibe.tracking.Contest.may_settle`: light the model lacks), every
        fit goes to its end at once, as before. On the row and the fast camera the losers'
        fits took most of a contest's iterations, 2-20 each, to end 11x-30x above the winner
        or tied with it."""
        window = [first, entry]
        if not contest.may_settle():
            fits = yield [self._capped(window, h, self.solver.max_iter) for h in contest.hypotheses]
            return fits, contest.winner([f.cost for f in fits], [self._leaves_sensor(f, first) for f in fits])
        fits = list((yield [self._capped(window, h, CONTEST_ROUND) for h in contest.hypotheses]))
        off = [self._leaves_sensor(f, first) for f in fits]
        best = contest.settled(fits, off)
        lead = contest.winner([f.cost for f in fits], off)
        for group in ([lead], [i for i in range(len(fits)) if i != lead]):
            if best is not None:
                return fits, best
            rest = [i for i in group if not fits[i].converged]
            if rest:
                more = yield [self._capped(window, fits[i], self.solver.max_iter) for i in rest]
                for i, f in zip(rest, more):
                    fits[i] = replace(f, iterations=f.iterations + fits[i].iterations)
                    off[i] = self._leaves_sensor(fits[i], first)
            best = contest.settled(fits, off)
        return fits, best if best is not None else contest.winner([f.cost for f in fits], off)

    def _capped(self, window: list[Entry], start, iterations: int) -> SolveRequest:
        """A contest's fit of ``window`` from ``start`` (a fit: its state and secondary
        unknowns) under the window's first prior, at most ``iterations`` Gauss-Newton
        iterations (the solver's ``max_iter``: the estimator's own request)."""
        first = window[0]
        if iterations >= self.solver.max_iter:
            return self._request(window, start.theta, start.c, first.zbar, first.info)
        model = replace(self.model, solver=replace(self.solver, max_iter=iterations))
        return SolveRequest(model, window, start.theta, start.c, first.zbar, first.info)

    def _leaves_sensor(self, fit: Fit, first: Entry) -> bool:
        """Whether a contest's two-frame fit puts the spot off the sensor on either frame."""
        return not (self._path_on_sensor(self.lifted.exposure_outputs(fit.theta, first.us))
                    and self._path_on_sensor(fit.last_path))

    def _arrival(self, entry: Entry, win: Fit, first: Entry) -> Entry:
        """The contest's second frame with its arrival prior: the winner's first-frame fit
        propagated (as it was, for a fit without a Hessian)."""
        if win.hessian is None:
            return entry
        P1 = self._F @ self._release(self._covariance(win.hessian, first)) @ self._F.T + self._Qz
        return self._arriving(entry, np.concatenate([win.theta, win.c]), P1, first.us)

    def _prior_extra(self) -> np.ndarray | None:
        """The covariance the coming frame's prior took on beyond the last fit's propagation
        (:attr:`Entry.extra <estimators.ibe.problem.Entry>`): ``P_prior - (F P_post F^T + Q)``
        (None without a prior or a posterior, or with a window of one frame: no frame passes
        its prior on)."""
        if self.horizon == 1 or not self.use_prior or self._Pz_post is None or self._Pz_prior is None:
            return None
        extra = self._Pz_prior - self._propagated(self._Pz_post)
        return extra if np.any(extra) else None

    def _propagated(self, Pz: np.ndarray, extra: np.ndarray | None = None) -> np.ndarray:
        """A joint covariance one frame on, symmetrized: ``F P F^T + Q`` (plus ``extra``)."""
        P = self._F @ Pz @ self._F.T + self._Qz
        if extra is not None:
            P = P + extra
        return 0.5 * (P + P.T)

    def _arriving(self, nxt: Entry, z: np.ndarray, P: np.ndarray, us: np.ndarray) -> Entry:
        """``nxt`` with the arrival prior of ``z = [x, c]`` at the frame before it (inputs
        ``us``) moved on to it, of covariance ``P`` there: ``zbar = [As x + Bs us, c]``."""
        nx = self.nx
        return replace(nxt, zbar=np.concatenate([self.lifted.next_start(z[:nx], us), z[nx:]]),
                       info=self._information(P))

    def _passed(self, first: Entry, nxt: Entry) -> Entry:
        """The frame ``nxt`` with its arrival prior once the window's oldest frame ``first``
        leaves it: ``first``'s MAP update under its own arrival prior, linearized at the
        window's fit ``z* = [theta, c]`` (the smoothed estimate of its start), propagated::

            H = J^T W J + Lambda,   g = J^T W r - Lambda (z* - zbar),   z = z* + H^-1 g,
            zbar_next = [As x + Bs us, c],   P_next = F P F^T + Q + extra

        (``P`` the fit's covariance of ``H``, :meth:`_covariance`; ``extra`` what ``nxt``'s own
        prior took on beyond its propagation, :meth:`_prior_extra`; anchored nuisance
        components conditioned on the model, as :meth:`_anchored`; fast modes the frame informs
        weakly kept at the prior, as :meth:`_weak_at_prior`). Each frame's arrival is
        then made from the one before, one chain through all the frames: the prior each
        frame arrived with came from the fit ``K`` frames earlier, and the window's fits ran
        as ``K`` interleaved chains, each with its own error (measured, a horizon of three
        on a 23 Hz tone: period-three RMS errors of 0.09, 2.66, 1.61 px). ``nxt`` keeps its
        own prior without a window fit, a prior of ``first``, the state's prior
        (``use_prior=False``), or where its background was carried on the light's motion."""
        tracking = self._tracking
        if (not self.use_prior or tracking.theta is None or tracking.c is None or first.zbar is None
                or first.info is None or nxt.carried or nxt.zbar is None):
            return nxt
        nx = self.nx
        problem = WindowProblem(self.model, [first], first.zbar, first.info)
        r, pred, J = problem.residual(tracking.theta, tracking.c, True)
        w = problem.irls_weights(r, problem.weights(pred))
        H, g = problem.system(r, w, J, tracking.theta, tracking.c, joint=True)
        step = np.linalg.lstsq(H, g, rcond=None)[0]
        z = np.concatenate([tracking.theta, tracking.c]) + step
        if self._fast_modes is not None and not first.cold:  # as the window's fits (:meth:`_weak_at_prior`)
            theta, c, H, _ = prior_kept(z[:nx], z[nx:], H, first.zbar, first.info, self._fast_modes)
            z = np.concatenate([theta, c])
        Pz = self._covariance(H, first)
        if not (np.all(np.isfinite(Pz)) and np.all(np.isfinite(z))):
            return nxt
        if first.cold:
            Pz = self._release(Pz)
        if self.nn and not first.held and self._anchor.any():
            z = _conditioned(z, Pz, nx + self.nb + np.flatnonzero(self._anchor))
        return self._arriving(nxt, z, self._propagated(Pz, nxt.extra), first.us)

    def _finish(self, fit: Fit, diag: Diagnostics, window: list[Entry]):
        """Store the fit: the window start, background and a posteriori covariance."""
        self._tracking.fitted(fit.theta, fit.c)
        K = len(window)
        x, Fw = self._window_map(fit.theta, window) if K > 1 else (fit.theta, None)
        Pz = None if fit.hessian is None else self._covariance(fit.hessian, window[0])
        if Pz is not None and np.all(np.isfinite(Pz)):
            if window[0].cold:
                Pz = self._release(Pz)
            if K > 1:
                Pz = Fw @ Pz @ Fw.T
            self._Pz_post = 0.5 * (Pz + Pz.T)
        else:
            self._Pz_post = None
        self._c_post = fit.c.copy() if self.nc else None
        if self.nn and self._Pz_post is not None and not window[0].held:
            x = self._anchored(x)
        P_post = None if self._Pz_post is None else self._Pz_post[: self.nx, : self.nx].copy()
        if self.nn:
            n = slice(self.nx + self.nb, self.nx + self.nc)
            self._nu = self._c_post[self.nb :].copy()
            if self._Pz_post is not None:
                self._nu_P = self._Pz_post[n, n].copy()
            diag.nuisance, diag.nuisance_cov = self._nu.copy(), self._nu_P.copy()
        diag.extra["horizon"] = K
        diag.extra.setdefault("hypotheses", 1)
        return Correction(x, P_post, diag, on_sensor=self._path_on_sensor(fit.last_path))

    def _anchored(self, x: np.ndarray) -> np.ndarray:
        """The posterior mean of a fit that freed the nuisance, conditioned on the camera's
        model ``nu_S = 0`` for the components ``S`` the data do not refute (each still
        anchored and its estimate within :data:`ANCHOR_SIGMAS` of its posterior standard
        deviation): with ``z = [x, c, nu]`` and the posterior covariance ``P``::

            z <- z + P_zS P_SS^-1 (0 - nu_S),   nu_S <- 0,   P unchanged

        (the Gaussian posterior's conditional mean; the covariance keeps the marginal, so the
        nuisance's information accumulates and a kernel really off is found a few frames
        later). Per component: a spot only brighter than modelled frees the brightness and
        keeps its width at the model's (free, the width's 0.1 % of noise would trade with a
        slow streak's spread: 1.2x the error on the paper's row). Once refuted (``_anchor``
        False), a component is free (its estimate kept) until a reset: re-anchored every
        frame, the mean would lose each frame's evidence (only the covariance keeps it), and
        a kernel off by less than the first freed frames show would never be found. Updates
        ``_c_post`` and ``_anchor``; returns the (window end's) state."""
        n = slice(self.nx + self.nb, self.nx + self.nc)
        P = self._Pz_post
        nu = self._c_post[self.nb :]
        self._anchor = self._anchor & (np.abs(nu) <= ANCHOR_SIGMAS * np.sqrt(np.diag(P[n, n])))
        if not self._anchor.any():
            return x
        z = _conditioned(np.concatenate([x, self._c_post]), P, self.nx + self.nb + np.flatnonzero(self._anchor))
        self._c_post = z[self.nx :]
        return z[: self.nx]

    def _diag(self, fit: Fit, reason: str) -> Diagnostics:
        d = Diagnostics(iterations=fit.iterations, cost=fit.data_cost, converged=fit.converged, reason=reason,
                        chi_square=2.0 * fit.data_cost, expected_chi_square=2.0 * fit.expected)
        d.extra["prior_cost"] = fit.cost - fit.data_cost
        d.extra["outliers"] = fit.outliers
        if self.nb:  # the frame's innovation test on the background (:meth:`_follow_light`)
            d.extra["background_changed"], d.extra["background_inflation"] = self._light
            d.extra["background_carried"] = self._light_carried
            self._light = (False, 1.0)
        return d

    def _skip(self, us) -> None:
        # a frame without a spot: no information, the prior carries on; the window breaks
        self._tracking.break_window()
        self._Pz_post = self._Pz_prior
        self._c_post = self._c_prior

    def _propagate_cov(self, P, us):
        """Propagate the a posteriori covariance (and background) to the next frame's prior."""
        self._light_carried = False
        if self._Pz_post is not None:
            self._Pz_prior = self._propagated(self._Pz_post)
            self._c_prior = None if not self.nc else self._c_post.copy()
            self._carry_light()
            if self.nn:
                n = slice(self.nx + self.nb, self.nx + self.nc)
                self._nu_P = self._Pz_prior[n, n].copy()
            return self._Pz_prior[: self.nx, : self.nx].copy()
        if self.nn:
            self._nu_P = self._nu_P + np.diag(self.nuisance.walk_std(self.nn) ** 2)
        self._Pz_prior = None  # the background not seen yet: the state alone
        return super()._propagate_cov(P, us)

    def _reinitialize(self) -> None:
        # a divergence may come of a wild nuisance too: it starts again from its prior
        self._tracking.forget()
        self._Pz_prior = self._Pz_post = None
        self._reset_nuisance()

    def _commit(self, us) -> None:
        self._tracking.commit(us)

    # tones that move (:mod:`estimators.core.base`) -------------------------------------------
    def _relifted(self) -> None:
        """The model's tones moved (:meth:`~estimators.core.base.Estimator.retune`): the MAP
        model and the joint transition ``F`` follow the new lifting (the start-up's
        candidate search keeps the one it was made with: it only seeds the fits, which the
        MAP model refines)."""
        if getattr(self, "model", None) is None or self.model.lifted is self.lifted:
            return
        self.model = replace(self.model, lifted=self.lifted)
        F = np.array(self._F, dtype=float, copy=True)
        F[: self.nx, : self.nx] = self.lifted.As
        self._F = F
        self.__dict__.pop("_fast_modes", None)

    #: The window (frames) the frequencies' fit needs; an IBE of a shorter ``horizon``
    #: tracks them by the phase lock (:mod:`estimators.core.base`).
    PROFILE_FRAMES = 3
    #: The finite-difference step of the window's prediction in each frequency, in its
    #: prior's standard deviations.
    PROFILE_DELTA = 0.05
    #: The largest move of a frequency per frame, in its prior's standard deviations.
    PROFILE_REACH = 1.0
    #: How far (prior standard deviations) the fit may take a frequency from the model's.
    PROFILE_BOUND = 3.0
    #: Gauss-Newton steps of the frequencies per frame (each re-lifts and refits the window).
    PROFILE_ITERATIONS = 1
    #: The shares of a step tried in turn until the window's refit costs no more than its
    #: fit at the old frequencies (none: the frequencies stay).
    PROFILE_SHARES = (1.0, 0.5)
    #: A window whose prior costs more than this many times its frames' data cost does not
    #: read the frequencies: the estimate carried into it and its frames disagree, and the
    #: fit's state is a compromise of the two that neither the frequencies nor the state
    #: explain (measured, exact tones, vibration seed 5: the window after the start-up's,
    #: its prior 4.9 x the noise's cost against 1.7 for its frames, stepped 12 Hz by -0.28 Hz
    #: where its frames alone read +0.54; the loop then ran at 20 px against 1.4 at the
    #: model's frequencies).
    PROFILE_PRIOR_CONFLICT = 2.0
    #: The model is lifted at a tone's estimated frequency only once the estimate lies more
    #: than this many of its standard deviations off the model's, at the model's own before
    #: (:meth:`_significant`): on exact tones the estimate wanders 0.005-0.012 Hz about 12 Hz,
    #: and a window loop lifted 0.08 % off ran at 4.3 px against 0.48 px at the model's
    #: frequency (vibration, seed 0), while the estimate goes on gathering the frames' evidence.
    PROFILE_SIGNIFICANCE = 1.0
    #: A track's window that reads the frequencies before they are acquired scans them
    #: (:meth:`_acquire_tones`) where its frames' data cost exceeds this many times what the
    #: noise explains (measured on the first windows of the vibration task's loop: exact
    #: tones 0.995-0.999, seeds 0-2; tones 2-3 % off 1.13-5.1).
    SCAN_MISFIT = 1.1
    #: The scan's candidates, in prior standard deviations about the model's frequency.
    SCAN_GRID = tuple(np.arange(-3.0, 3.01, 0.5).round(1).tolist())
    #: The scan's spacing (prior sigmas): the largest standard deviation of a point it keeps.
    SCAN_STEP = 0.5
    #: The scan's beam: the lowest candidates of a round that scan the tones not moved yet.
    SCAN_BEAM = 3
    #: The scan's frequencies are kept where they explain the window (:meth:`_scan_explains`):
    #: its data cost at most this many times the noise's ...
    SCAN_EXPLAINED = 1.5
    #: ... and this share of the excess over it gone.
    SCAN_SHARE = 0.75
    #: Gauss-Newton steps of the frequencies that refine the scan's best point (:meth:`_refine_scan`).
    SCAN_REFINE = 2
    #: The scans a track tries before it leaves the frequencies to the steps (:meth:`_acquire_tones`).
    SCAN_TRIES = 3

    def _locks_phase(self) -> bool:
        return not self._profiles_tones()

    def _profiles_tones(self) -> bool:
        """Whether the frequencies are fitted over the window (:meth:`_profile_tones`): a
        model that tracks them and a window of at least :attr:`PROFILE_FRAMES` frames."""
        return self.tone_frequencies is not None and self.horizon >= self.PROFILE_FRAMES

    def _profile_tones(self, fit: Fit):
        """The tones' frequencies as parameters of the window's fit (a generator of the
        solves; returns the window's fit at the new frequencies).

        One exposure tells a tone's phase hardly at all once the loop cancels it, a window of
        three frames pins it (CRB 0.01-0.17 rad), and over the window a frequency error
        ``df`` slips the phase ``2 pi df Ts`` per frame: the window's cost, minimized over the
        state at each frequency, is the frequencies' profile likelihood. Its Gauss-Newton step
        at the fit ``theta`` (:meth:`_frequency_step`: ``df`` of covariance ``V``) is read as a
        measurement of ``f`` and fused, per tone, with the estimate carried (variance ``P``,
        the model's prior at first, ``frequency_drift``'s walk between frames)::

            R = K (V + s^2),   s = PHASE_NOISE / (2 pi (K - 1) Ts),   G = P / (P + R),
            f <- f + G df,   P <- (1 - G) P

        (``K`` frames share each frame: its information counted once; ``s``: the phase error
        of a fit beyond its covariance, the phase lock's floor, over the window's span), by at
        most :attr:`PROFILE_REACH` prior sigmas a frame and
        within :attr:`PROFILE_BOUND` of the model's. A window whose prior term costs more than
        :attr:`PROFILE_PRIOR_CONFLICT` times its data term does not move them: its frames and
        the estimate carried into it disagree, and its step reads the disagreement. The
        model is re-made at the estimate where it is significant (:meth:`_significant`; at the
        model's own frequency elsewhere, :meth:`retune`) and the window fitted again from ``theta``; a
        refit that costs more than the fit at the old frequencies tries the
        next share of the step (:attr:`PROFILE_SHARES`), and none kept leaves them (and ``P``)
        as they were; :attr:`PROFILE_ITERATIONS` times. (Fits of the window at probe frequencies
        ``f +- h`` instead, a parabola through their costs, failed: each probe's fit of long
        streaks settles in its own local minimum, thousands of cost units apart, and the
        probes' costs show those, not the profile.) A window shorter than
        :attr:`PROFILE_FRAMES` leaves ``fit`` as it is."""
        window = self._tracking.window
        if not self._profiles_tones() or len(window) < self.PROFILE_FRAMES:
            return fit
        first, shape = window[0], self._tone_f0.shape
        f0 = self._tone_f0.reshape(-1)
        sigma = np.sqrt(np.diag(self._tone_var0))
        if fit.cost - fit.data_cost > self.PROFILE_PRIOR_CONFLICT * fit.data_cost:
            return fit
        if not self._tracking.scanned:
            fit = yield from self._acquire_tones(fit, window)
        for _ in range(self.PROFILE_ITERATIONS):
            f, f_lift = self.tone_frequencies.reshape(-1), self._tone_lifted.reshape(-1).copy()
            df, V = self._frequency_step(fit, window, f_lift)
            Pp = np.diag(self.tone_frequency_cov)
            R = self._reading_variance(V, len(window))
            gain = Pp / (Pp + R)
            step = np.clip(gain * (f_lift + df - f), -self.PROFILE_REACH * sigma, self.PROFILE_REACH * sigma)
            P_new = np.maximum((1.0 - gain) * Pp, 1e-12 * sigma ** 2)
            moved = False
            for share in self.PROFILE_SHARES:  # backtracking: a step the window's cost refutes is halved
                f_new = np.clip(f + share * step, f0 - self.PROFILE_BOUND * sigma, f0 + self.PROFILE_BOUND * sigma)
                if np.array_equal(f_new, f):
                    break
                target = self._significant(f_new, P_new)
                if np.array_equal(target, f_lift):  # the model stays where it is: nothing to refute
                    moved = True
                    break
                self.retune(target.reshape(shape))
                refit = yield self._request(list(window), fit.theta, fit.c, first.zbar, first.info)
                if refit.cost <= fit.cost:
                    fit, moved = refit, True
                    break
            if moved:
                self.tone_frequencies = f_new.reshape(shape)
                self.tone_frequency_cov = np.diag(P_new)
            elif not np.array_equal(self._tone_lifted.reshape(-1), f_lift):
                self.retune(f_lift.reshape(shape))
            if not moved:
                break
        return fit

    def _acquire_tones(self, fit: Fit, window: list[Entry]):
        """A track's windows that read the frequencies until they are acquired (a generator
        of the solves; returns the window's fit): a window its frequencies fit as the noise
        does (data cost at most :attr:`SCAN_MISFIT` times the noise's) acquires them as they
        are; one they misfit is scanned (:meth:`_scan_tones`), a kept scan acquires them, and
        after :attr:`SCAN_TRIES` scans the track stops trying (a first window can hold a
        start-up that no frequency explains: measured, tones 2.4 and 2.8 % off, 233 px off
        at the start, 20 x the noise's cost before and after the first window's scan, the
        second window's scan kept)."""
        tracking = self._tracking
        if fit.data_cost <= self.SCAN_MISFIT * fit.expected:
            tracking.scanned = True
            return fit
        tracking.scans += 1
        scanned = yield from self._scan_tones(fit, window)
        tracking.scanned = scanned is not fit or tracking.scans >= self.SCAN_TRIES
        return scanned

    def _scan_tones(self, fit: Fit, window: list[Entry]):
        """A window that reads the frequencies before they are acquired, where its frames
        misfit (:meth:`_acquire_tones`), scans them over their prior (a generator of the
        solves; returns the window's fit at the frequencies kept).

        The profile is no parabola over the prior: a tone 3 % off slips its phase by a
        radian a frame, the window's fit at the model's frequency is a compromise of the
        frames, and its Gauss-Newton step (:meth:`_frequency_step`) may point either way
        (measured: 12 Hz tones 3 % above the model's, seed 1, stepped from 12 to 11.64 Hz,
        the window's cost 9 600 against 5 100 at the true 12.36 Hz and 10 200 at 12). The
        window is fitted again with one tone at ``f_0 + k sigma`` for each ``k`` of
        :attr:`SCAN_GRID`, the others held, each from the fit it moves away from: a beam
        search. The :attr:`SCAN_BEAM` lowest candidates that cost less than the point they
        moved from each scan the tones not moved yet, until none is left or none improves;
        one tone's scan alone can mislead while the other is off (5.13 and 11.72 Hz against
        a model at 5 and 12: 5 Hz alone reads 4.62 Hz, 4 770 against 5 370 for 12 Hz at
        11.64). The lowest cost found, refined within its grid cell (:meth:`_refine_scan`),
        is kept where it explains the window (:meth:`_scan_explains`; else the fit and the
        frequencies stay). A kept point is the window's measurement of the frequencies, of
        variance ``R = K (V + s^2)`` as the steps read one (:meth:`_profile_tones`), fused
        with the prior, ``P R / (P + R)``, at most ``(SCAN_STEP sigma)^2``; the model is
        lifted there, and the Gauss-Newton steps go on from it (measured: 1 % off, seed 0,
        the scan found 12.118 Hz of 12.12; given the grid's variance instead, which the
        significance test weighs the estimate's 0.118 Hz offset against, the loop ran at
        39 px, no control's level, and at 1.2 px with the reading's)."""
        shape, first = self._tone_f0.shape, window[0]
        f0 = self._tone_f0.reshape(-1)
        sigma = np.sqrt(np.diag(self._tone_var0))
        at = self._tone_lifted.reshape(-1).copy()
        seen = {at.tobytes()}
        # (frequencies, tones moved, the fit it starts from, the cost to beat: None, the
        # reference's): the current frequencies' refit first, the reference
        candidates = [(at, (), fit, None)] + self._scan_moves(at, (), fit, None, f0, sigma, seen)
        best, ref = None, None
        while candidates:
            fits = yield [SolveRequest(self._model_at(g), list(window), start.theta, start.c, first.zbar, first.info)
                          for g, _, start, _ in candidates]
            costs = [r.cost if np.isfinite(r.cost) else np.inf for r in fits]
            ref = costs[0] if ref is None else ref
            beam = []
            for n in np.argsort(costs, kind="stable"):
                g, moved, _, beat = candidates[n]
                if best is None or costs[n] < best[0]:
                    best = (costs[n], g, moved, fits[n])
                if moved and len(beam) < self.SCAN_BEAM and costs[n] < (ref if beat is None else beat):
                    beam.append((g, moved, fits[n], costs[n]))
            candidates = [c for b in beam for c in self._scan_moves(*b, f0, sigma, seen)]
        _, at, moved, scanned = best
        if not moved:
            return fit
        lifted = self._tone_lifted.copy()
        scanned, at, R = yield from self._refine_scan(scanned, window, at)
        if not self._scan_explains(scanned, fit.data_cost):
            self.retune(lifted)
            return fit
        # the scan's point read as the window's measurement of the frequencies, fused with
        # what they were known to (the prior, at first): ``P R / (P + R)``, at most the
        # grid's spacing where the window cannot tell them (a singular reading)
        P = np.diag(self.tone_frequency_cov)
        var = np.minimum(P * R / (P + R), (self.SCAN_STEP * sigma) ** 2)
        # the model stays lifted where the scan left it: the steps below re-lift as they read it
        self.tone_frequencies = at.reshape(shape)
        self.tone_frequency_cov = np.diag(var)
        return scanned

    def _refine_scan(self, scanned: Fit, window: list[Entry], at: np.ndarray):
        """The scan's best point ``at`` (flat, Hz) refined within its grid cell (a generator
        of the solves; returns the fit, the frequencies, the model lifted at them, and the
        window's reading of them, the variance ``R`` of :meth:`_profile_tones`): up to
        :attr:`SCAN_REFINE` Gauss-Newton steps of the frequencies (:meth:`_frequency_step`),
        each at most half the grid's spacing a tone, kept while the refit costs less (a tone
        between two grid points leaves the window misfit by the grid's error: measured,
        tones 2 % off, 1.56 x the noise's cost at the nearest point)."""
        shape, first = self._tone_f0.shape, window[0]
        half = 0.5 * self.SCAN_STEP * np.sqrt(np.diag(self._tone_var0))
        self.retune(at.reshape(shape))
        for i in range(self.SCAN_REFINE + 1):
            df, V = self._frequency_step(scanned, window, at)
            g = at + np.clip(df, -half, half)
            if i == self.SCAN_REFINE or not np.any(g != at):
                break
            self.retune(g.reshape(shape))
            refit = yield self._request(list(window), scanned.theta, scanned.c, first.zbar, first.info)
            if not refit.cost < scanned.cost:  # ``V`` is the reading at ``at`` already
                self.retune(at.reshape(shape))
                break
            scanned, at = refit, g
        return scanned, at, self._reading_variance(V, len(window))

    def _reading_variance(self, V: np.ndarray, K: int) -> np.ndarray:
        """The variance of a window's reading of each frequency (flat), its step's covariance
        ``V`` (:meth:`_frequency_step`) over a window of ``K`` frames::

            R = K (V_ii + s^2),   s = PHASE_NOISE / (2 pi (K - 1) Ts)

        (``K`` windows share each frame: its information counted once; ``s`` the phase lock's
        floor over the window's span; infinite where the window does not read a frequency)."""
        Ts = self.timing.tf * self.timing.frame_steps
        floor = self.PHASE_NOISE / (2.0 * np.pi * (K - 1) * Ts)
        Vd = np.diag(V)
        return K * (np.where(np.isfinite(Vd) & (Vd > 0), Vd, np.inf) + floor ** 2)

    def _model_at(self, f: np.ndarray) -> MapModel:
        """The MAP model with the tones at ``f`` (flat, Hz), the estimator left as it is (a
        search over frequencies fits at several; :meth:`retune` moves the estimator's own)."""
        return replace(self.model, lifted=self._lifted_at(f.reshape(self._tone_f0.shape))[2])

    def _scan_explains(self, scanned: Fit, before: float) -> bool:
        """Whether the scan's frequencies explain the window: its refit's data cost at most
        :attr:`SCAN_EXPLAINED` times what the noise explains, and at least
        :attr:`SCAN_SHARE` of the excess of the data cost ``before`` (the fit at the current
        frequencies) gone. A window that misfits for another reason (a spot wider or a
        mirror softer than the model's) finds frequencies that take some of its misfit, not
        all (measured on the vibration task, seeds 0-2: a spot 10 % wider went from 20 and
        28 to 4.7 and 3.8 x the noise's cost, a mirror 5 % softer to 1.4-2.8 x; tones 2-3 %
        off, refined, to 0.97-1.43 x, 95-100 % of the excess gone)."""
        e = max(scanned.expected, 1.0)
        return bool(scanned.data_cost <= self.SCAN_EXPLAINED * e
                    and before - scanned.data_cost >= self.SCAN_SHARE * (before - e))

    def _scan_moves(self, at, moved, start: Fit, beat, f0, sigma, seen: set) -> list:
        """The scan's candidates from the frequencies ``at`` (flat, Hz; tones ``moved``
        already, fitted by ``start`` at the cost ``beat``): each other tone at each point of
        :attr:`SCAN_GRID` (``f_0 + k sigma``), those ``seen`` left out (and added to it)."""
        out = []
        for i in range(at.size):
            if i in moved:
                continue
            for k in self.SCAN_GRID:
                g = at.copy()
                g[i] = f0[i] + k * sigma[i]
                if g.tobytes() not in seen:
                    seen.add(g.tobytes())
                    out.append((g, (*moved, i), start, beat))
        return out

    def _significant(self, f: np.ndarray, var: np.ndarray) -> np.ndarray:
        """The frequencies the model is lifted at: the estimate ``f`` (flat, Hz) where it lies
        more than :attr:`PROFILE_SIGNIFICANCE` standard deviations (``sqrt(var)``) off the
        model's ``f_0``, ``f_0`` elsewhere: ``where(|f - f_0| > k sqrt(var), f, f_0)``."""
        f0 = self._tone_f0.reshape(-1)
        return np.where(np.abs(f - f0) > self.PROFILE_SIGNIFICANCE * np.sqrt(var), f, f0)

    def _tone_model_frequencies(self) -> np.ndarray:
        """The frequencies to lift the model at: with the window's fit, the significant part
        of the estimate (:meth:`_significant`); else the base's (the estimate)."""
        if not self._profiles_tones():
            return super()._tone_model_frequencies()
        return self._significant(self.tone_frequencies.reshape(-1),
                                 np.diag(self.tone_frequency_cov)).reshape(self._tone_f0.shape)

    def _frequency_step(self, fit: Fit, window: list[Entry], f) -> tuple[np.ndarray, np.ndarray]:
        """The window's Gauss-Newton step ``df`` of the frequencies ``f`` (flat, Hz) on its
        MAP cost with the state free, and its covariance. With ``J_t`` the prediction's
        Jacobian in the state (:meth:`~estimators.ibe.problem.WindowProblem.residual`),
        ``J_f`` its central difference in each frequency (the window re-lifted at
        ``f_i +- delta_i``, the fit's state held), ``W`` the pixels' weights and ``r`` the
        residual::

            H = [[H_tt, J_t^T W J_f], [J_f^T W J_t, J_f^T W J_f]],   g = [g_t, J_f^T W r],
            [d_t, df] = H^-1 g

        (``H_tt, g_t`` the state's own system with its prior, the background held); the
        covariance is the f block of ``H^-1``, the inverse of the profile's curvature (zero
        step and infinite variance where ``H`` is singular)."""
        first = window[0]
        problem = WindowProblem(self.model, list(window), first.zbar, first.info)
        r, pred, J = problem.residual(fit.theta, fit.c, True)
        w = problem.weights(pred)
        Htt, gt = problem.system(r, w, J, fit.theta, fit.c, joint=False)
        Htt, gt = Htt[: self.nx, : self.nx], gt[: self.nx]
        Jt = np.moveaxis(J, 1, 0)[: self.nx].reshape(self.nx, -1)
        delta = self.PROFILE_DELTA * np.sqrt(np.diag(self._tone_var0))
        Jf = np.empty((f.size, r.size))
        for i in range(f.size):
            preds = []
            for side in (1.0, -1.0):
                g = f.copy()
                g[i] += side * delta[i]
                model = self._model_at(g)
                preds.append(WindowProblem(model, list(window), first.zbar, first.info).residual(
                    fit.theta, fit.c, False)[1])
            Jf[i] = ((preds[0] - preds[1]) / (2.0 * delta[i])).reshape(-1)
        wf = np.broadcast_to(w, r.shape).reshape(-1)
        Jfw = Jf * wf
        Hff = Jfw @ Jf.T
        gf = Jfw @ r.reshape(-1)
        H = np.block([[Htt, Jt @ Jfw.T], [Jfw @ Jt.T, Hff]])
        Hinv = _inv_spd(H)
        step = Hinv @ np.concatenate([gt, gf])
        if not np.all(np.isfinite(step)):  # a singular window (no light): the frequencies stay
            return np.zeros_like(f), np.diag(np.full(f.size, np.inf))
        return step[self.nx :], Hinv[self.nx :, self.nx :]

    def _add_prior_cov(self, dP) -> None:
        """The frequencies' part of the prior covariance, in the joint one too (the state's block)."""
        super()._add_prior_cov(dP)
        if self._Pz_prior is not None:
            Pz = self._Pz_prior.copy()
            Pz[: self.nx, : self.nx] += dP
            self._Pz_prior = 0.5 * (Pz + Pz.T)

    def _follow_light(self, fit: Fit, entry: Entry):
        """The innovation test of the carried background on the tracked frame ``entry``, and
        the frame refitted under a widened prior where the test says the light changed (a
        generator of the refit's solves; returns the fit to report).

        The test (:func:`~estimators.ibe.background.light_change`) reads the frame's
        residual at the prior's background ``b(c_prior)`` in its far pixels: those beyond
        ``FAR_MARGIN_SIGMAS`` kernel sigmas (and, about the prior's streak, as many standard
        deviations of the prior's path) of every pixel where the prior's streak or the
        fit's passes ``STREAK_WEAK_SIGMAS`` noise sigmas. There the residual is the
        background's change and the noise whatever the streak did (the fit's streak is where
        the frame put it, when the prior's path is off: unmodelled motion fires no alarm).
        A change widens only the background's block of the frame's prior covariance,
        coefficient by coefficient, by what the far pixels show: the state's prior and its
        correlations stay (the light's change is taken by the background, which the far
        pixels pin), and so do the means. The frame is then fitted alone under that prior
        (a window of several frames would hold one background for two lights), from the
        prior's mean and from the first fit's, the lower cost kept. Sets ``_light``
        ``(changed, inflation)`` for the diagnostics, ``inflation`` the largest factor a
        coefficient's random-walk standard deviation was widened by (relative to the
        default drift when ``background_drift`` is zero)."""
        self._light = (False, 1.0)
        tracking = self._tracking
        if not self.nb or self.background_test is None or self._Pz_prior is None or entry.zbar is None:
            return fit
        nx, nb, P = self.nx, self.nb, self._Pz_prior
        problem = WindowProblem(self.model, [entry], None, None)
        x_fit, _ = self._window_map(fit.theta, tracking.window)
        r, pred = self._at_prior(problem, fit, entry)
        _, pred_fit, _ = problem.residual(x_fit, fit.c, jacobian=False)
        # the margins: the spot's size, and about the prior's streak the prior's uncertainty
        # of its path (per axis)
        M = problem.M[0]  # (Ne, axes, nx)
        path_var = np.einsum("kan,nm,kam->ka", M, P[:nx, :nx], M).max(axis=0)
        spot = float(np.max(self.camera.kernel.std))
        weak = STREAK_WEAK_SIGMAS * self.noise_std()
        near = self._near(pred[0] - self.camera.baseline - self._bg.image(entry.zbar[nx : nx + nb]) > weak,
                          FAR_MARGIN_SIGMAS * (np.sqrt(np.maximum(path_var, 0.0)) + spot))
        lit = self._near(pred_fit[0] - self.camera.baseline - self._bg.image(fit.c[:nb]) > weak,
                         FIT_MARGIN_SIGMAS * np.full(len(path_var), spot))
        # ... and about the last frame's: where the streak just was, a background that took
        # some of its light (motion the model lacks) shows it as the streak moves on
        last = self._last_lit
        self._last_lit = (tracking, self.frame + 1, lit)
        if last is not None and last[0] is tracking and last[1] == self.frame:
            near = near | last[2]
        both = near | lit
        valid = problem.valid[0]
        cb = slice(nx, nx + nb)
        w = self.model.weights(pred[0], valid)
        delta = self.huber_delta if self.loss == "huber" else None
        out = light_change(self._bg, r[0], w, valid & ~both, P[cb, cb], self._c_info0, self.background_test, delta)
        if not out.changed and fit.data_cost > LIGHT_MISFIT * fit.expected:
            # the fit may have gone to new light near the path (its streak's margin hides
            # it): the far pixels of the prior's streak alone, the frame misfit as it is
            out = light_change(self._bg, r[0], w, valid & ~near, P[cb, cb], self._c_info0, self.background_test,
                               delta)
        if not out.changed:
            return fit
        Pz = P.copy()
        idx = np.arange(nx, nx + nb)
        Pz[idx, idx] += out.extra_variance
        self._Pz_prior = Pz
        self._light_fired = (tracking, self.frame + 1)
        widened = replace(entry, info=self._information(Pz))
        tracking.window = [widened]
        starts = [(entry.zbar[:nx], entry.zbar[nx:]), (x_fit, fit.c)]
        fits = yield [self._request([widened], t, c, widened.zbar, widened.info) for t, c in starts]
        walk = self.background_drift if self.background_drift > 0 else BACKGROUND_DRIFT * self.noise_std()
        self._light = (True, float(np.sqrt(1.0 + out.extra_variance.max() / walk**2)))
        fit = min(fits, key=lambda f: f.cost if np.isfinite(f.cost) else np.inf)
        return self._weak_at_prior(fit, widened)

    def _at_prior(self, problem: WindowProblem, fit: Fit, entry: Entry) -> tuple[np.ndarray, np.ndarray]:
        """The residual and prediction (1, H, W) of the frame ``entry`` (``problem``'s) at its
        prior mean: the tracked fit's own first render where its solve started there on this
        frame alone (the same render, bit for bit: the image does not depend on whether its
        Jacobian was taken), else rendered."""
        nx, start = self.nx, fit.start
        if (start is not None and len(self._tracking.window) == 1 and start[2].shape[0] == 1
                and np.array_equal(start[0], entry.zbar[:nx]) and np.array_equal(start[1], entry.zbar[nx:])):
            return problem.residual_of(start[2]), start[2]
        r, pred, _ = problem.residual(entry.zbar[:nx], entry.zbar[nx:], jacobian=False)
        return r, pred

    def _carry_light(self) -> None:
        """The background's prior mean of the next frame, for a light that changes: the
        frame's posterior carried on as the light moved and brightened over the last frames
        (:func:`~estimators.ibe.background.predict_light`), where the innovation test fired
        within :data:`LIGHT_MEMORY_FRAMES` frames on this track and the last three frames'
        backgrounds say the light moves as one shape does steadily. The background's prior
        covariance takes the forecast's variance on top of its random walk (the same
        forecast's miss on this frame), and the test widens it further where the frame says
        the forecast missed. A light
        that never changed is never carried: the background stays a constant with its
        random walk, bit for bit. Records this frame's background (``_light_history``, on
        the track and basis it was fitted on), sets ``_c_prior`` and ``_light_carried``
        (``diagnostics.extra["background_carried"]`` of the coming frame)."""
        if not self.nb or self._c_post is None:
            return
        tracking, frame, c = self._tracking, self.frame + 1, self._c_post[: self.nb]
        past = self._light_history
        kept = past[3] if past is not None and past[0] is tracking and past[1] is self._bg and (
            past[2] == frame - 1) else ()
        history = (*kept[-2:], c.copy())
        self._light_history = (tracking, self._bg, frame, history)
        fired = self._light_fired
        if len(history) < 3 or fired is None or fired[0] is not tracking or frame - fired[1] >= LIGHT_MEMORY_FRAMES:
            return
        forecast = predict_light(self._bg, history)
        if forecast is not None:
            self._c_prior[: self.nb] = forecast.mean
            self._light_carried = True
            idx = np.arange(self.nx, self.nx + self.nb)
            self._Pz_prior[idx, idx] += forecast.extra_variance
            # a light carried on its motion is still changing: the test may stay quiet while
            # the motion predicts it, and the carrying with it
            self._light_fired = (tracking, frame)

    def _near(self, lit: np.ndarray, margin: np.ndarray) -> np.ndarray:
        """The pixels within ``margin`` (pixels per axis: x, then y if given) of a lit one:
        a box dilation of ``lit`` (H, W)."""
        H, W = self.camera.shape
        rx = int(np.ceil(margin[0]))
        ry = int(np.ceil(margin[1])) if len(margin) > 1 else rx
        size = (1 if H == 1 else 2 * min(ry, H) + 1, 2 * min(rx, W) + 1)
        return ndimage.maximum_filter(lit, size=size, mode="constant", cval=False)

    # cold start ----------------------------------------------------------------------------
    def _baseline_fit(self, Y) -> np.ndarray:
        """The unknown background under a frame's light (the start-up's first guess of c)."""
        S = self.signal(Y)
        valid = self.model.valid(Y)
        var = self.model.variance(np.where(np.isfinite(Y), Y, 0.0))
        return robust_baseline(self._bg, S, var, valid, stiffness=self.startup.baseline_stiffness,
                               min_std=self.startup.baseline_min_std * self._step_peak)

    def _start(self, Y, us) -> StartUp:
        """The start-up with each solve served at once (:meth:`_start_steps` driven)."""
        return drive(self._start_steps(Y, us))

    def _start_state(self, start: StartUp) -> np.ndarray:
        """The a priori x(0, 0) of a start-up: its best fit's."""
        return start.fit.theta.copy()

    def _start_steps(self, Y, us):
        """Cold start: the background, candidates from path moments, refined hypotheses (a
        generator of its solves; the hook a subclass overrides, class docstring). Returns
        the :class:`~estimators.ibe.tracking.StartUp`: the fits the frame's correction
        reports and the background guess they were fitted under."""
        c0, clean, explained, fits = yield from self._cold_fits(Y, us)
        sep = self._separation()
        keep: list[Fit] = []
        for f in fits:
            if all(self._path_distance(self.lifted.exposure_outputs(f.theta, us), k.theta, us) > sep for k in keep):
                keep.append(f)
            if len(keep) >= self.startup.hypotheses:
                break
        return StartUp(tuple(keep), background=c0, clean=clean, explained=explained)

    def _weak_at_prior(self, fit: Fit, first: Entry) -> Fit:
        """A tracked fit whose fast modes (the plant forgets them within a frame: an
        actuator lag, :func:`~estimators.ibe.startup.fast_projector`) the frame informs
        weakly (under ``WEAK_INFORMATION`` times the prior), those modes kept at the prior
        (:func:`~estimators.ibe.startup.prior_kept`, the consider update): their value at a
        frame start is the inputs' and the process noise's, and where the truth is calmer
        than the default ``Q`` a frame moves them by its noise alone (measured on the mirror
        behind a 100 /s lag, a truth without process noise: the actuator's RMS error 1.28x
        MomentEKF's, kept 0.11x). The fit as it is without a state prior (a cold start's,
        ``use_prior=False``) or fast modes; the paper's mirror has none."""
        E = self._fast_modes
        if E is None or first.cold or not self.use_prior or fit.hessian is None:
            return fit
        theta, c, hessian, kept = prior_kept(fit.theta, fit.c, fit.hessian, first.zbar, first.info, E)
        if not kept:
            return fit
        return replace(fit, theta=theta, c=c, hessian=hessian)

    @cached_property
    def _wide_search(self) -> CandidateSearch:
        """The widened start-up search (:data:`STREAK_SIGMAS`), made when first needed."""
        settings = replace(self.startup, candidates=WIDE_CANDIDATES * self.startup.candidates)
        return CandidateSearch(self.lifted, self.camera, self._families(), self._bg, settings, self.noise_std())

    @cached_property
    def _fast_modes(self) -> np.ndarray | None:
        """The projector onto the modes of ``As`` a frame forgets (None: none)."""
        return fast_projector(self.lifted.As)

    def _separation(self) -> float:
        """The RMS distance (pixels) beyond which two exposure paths are distinct minima
        (``hypothesis_separation`` of the spot size)."""
        return self.startup.hypothesis_separation * float(np.min(self.camera.kernel.std))

    def _path_distance(self, y, theta, us) -> float:
        """RMS distance (pixels) between the exposed outputs ``y`` and those of ``theta``."""
        return float(np.sqrt(np.mean((y - self.lifted.exposure_outputs(theta, us)) ** 2)))

    def _startup_fits(self, Y, us, c0, clean: bool = False, wide: bool = False, shell: bool = False,
                      hopeless: float | None = None):
        """Single-frame fits from moment-matched candidates, best first (on the sensor only);
        a generator of its solves. ``wide``: the widened search of :data:`STREAK_SIGMAS`, its
        candidates scored on the frame as it is
        (:meth:`~estimators.ibe.startup.BinnedProfile.scores`); ``shell``: the candidates of
        the moment shell (:func:`~estimators.ibe.startup.moment_shell`); ``hopeless``: the
        coarse fits as they are where the best leaves more than this many times what the
        noise explains (:data:`CLEAN_HOPELESS`)."""
        raw = self.signal(Y)
        S = raw - self._bg.image(c0[: self.nb]) if self.nb else raw
        search = self._wide_search if wide else self._candidates
        families = search.families_of(S, raw, us, smooth=not wide, shell=shell)
        joint = families[0]
        window = [Entry(Y, us, None, None)]
        cc = np.zeros(0) if not self.nc else c0
        zbar, info = self._cold_prior(c0, clean)
        # screen by one render each, refine the best few (more if those leave the sensor)
        if self.axes == 2 or shell:  # the axes' candidates combined, or the shell's: ranked by the frame itself
            joint = self._candidates.rank_by_frame(joint, Y, us, self._bg.image(cc[: self.nb]) if self.nb else None,
                                                   self.model.valid(Y), self.model.variance)
        # the first ``refined`` candidates are always refined, and the other family's best
        # (the mirror's state alone): asked for at once
        fits, first = [], None
        refined, tries = self.startup.refined, self.startup.tries
        if wide:
            refined, tries = WIDE_REFINED * refined, WIDE_REFINED * tries
        # the frame's best few of the shell's picks are each fitted to SHELL_FIT_NEAR
        coarse = SHELL_FIT_NEAR if shell else True
        if shell:
            refined = tries = SHELL_PICKS
        extra = [fam[0] for fam in families[1:] if fam]
        solved = yield [self._request(window, x, cc, zbar, info, coarse=coarse) for x in joint[:refined] + extra]
        solved, alone = solved[: len(solved) - len(extra)], solved[len(solved) - len(extra) :]
        for k, x in enumerate(joint):
            f = solved[k] if k < len(solved) else (yield self._request(window, x, cc, zbar, info, coarse=coarse))
            first = first or f
            if self._path_on_sensor(f.last_path):
                fits.append(f)
            if len(fits) >= refined or k + 1 >= tries:
                break
        fits += [f for f in alone if self._path_on_sensor(f.last_path)]
        fits = fits or [first]
        fits.sort(key=lambda f: f.cost)
        if hopeless is not None and fits[0].data_cost > hopeless * fits[0].expected:
            return fits  # this prior cannot explain the frame: nothing of it to refine
        # the best fit's reversal (every axis's path run backwards) is always a hypothesis
        # too: one frame cannot tell them apart, the next frame must be given the choice
        rev = self._candidates.reversed(fits[0].theta, us)
        if self._path_distance(self.lifted.exposure_outputs(rev, us), fits[0].theta, us) > self._separation():
            f = yield self._request(window, rev, cc, zbar, info, coarse=coarse)
            if self._path_on_sensor(f.last_path):
                fits.append(f)
                fits.sort(key=lambda f: f.cost)
        # the coarse fits ranked; the best is solved to the end (the frame's estimate), the
        # others are refined by the next frame's two-frame fit
        best = yield self._request(window, fits[0].theta, fits[0].c, zbar, info)
        if self._path_on_sensor(best.last_path) or not self._path_on_sensor(fits[0].last_path):
            fits[0] = best
        return fits

    # compact static light (:mod:`estimators.ibe.static_light`) -----------------------------
    def _new_static(self) -> StaticLight | None:
        """An empty static map (None without the unknown background: the camera's light is
        then exact); an IBE that had merged one goes back to its coarse background (a reset)."""
        saved = getattr(self, "_coarse", None)
        if saved is not None:
            (self._bg, self.nb, self.nc, self._c_info0, self._c_info_clean, self._Qz, self._F, self.model,
             self._candidates) = saved
            self._coarse = None
        if self._bg is None:
            return None
        return StaticLight(self._bg, self._step_peak, self.noise_std())

    def _learn_static(self, Y: np.ndarray, us, out: Correction):
        """Feed the static map one corrected frame: the frame ``Y`` less the fit's prediction
        of it (streak, camera background and coarse background), on the pixels the fitted
        streak leaves dark (:func:`~estimators.ibe.static_light.streak_free_weights`); once
        the map shows compact light, merge it (:meth:`_merge_static`) and fit the frame
        again under the fine background (:meth:`_refit_static`) where its state agrees with
        its prior (:func:`~estimators.ibe.static_light.settled`).

        Only a settled fit teaches it: none while a contest is open (the track is in
        question), none of a fit off the sensor or without a covariance. A generator of the
        refit's solve; returns the frame's correction (the refit's, if any)."""
        st = self._static
        # light carried on its motion into this frame moves: it is not static light (an alarm
        # alone is not enough: a static blob the start-up misread fires the light test too)
        if (st is None or st.merged or self._light_carried or self._tracking.contest is not None or not out.on_sensor
                or self._c_post is None or self._Pz_post is None):
            return out
        problem = WindowProblem(self.model, [Entry(Y, us, None, None)], None, None)
        _, pred, _ = problem.residual(out.x_post, self._c_post, jacobian=False)
        streak = pred[0] - self.camera.baseline - self._bg.image(self._c_post[: self.nb])
        valid = problem.valid[0]
        sy, sx = (float(v) for v in np.broadcast_to(self.camera.kernel.std, (2,))[::-1])
        w = streak_free_weights(streak, self.model.variance(pred[0]), valid, (MARGIN_SIGMAS * sy, MARGIN_SIGMAS * sx))
        st.observe(np.where(valid, Y - pred[0], 0.0), w)
        if not st.engaged:
            return out
        # a frame whose state the prior disagrees with (a track still settling) is not refitted: its
        # prior would pull the refit, the fine background's freedom following, into another minimum
        refit = (self._Pz_prior is not None and self._c_prior is not None and bool(self._tracking.window)
                 and settled(out.x_post - self.x_prior, self.P_prior))
        nb = self.nb
        start = self._window_map(self._tracking.theta, self._tracking.window)[0] if refit else None
        self._merge_static()
        if refit:
            out = yield from self._refit_static(Y, us, out, nb, start)
        return out

    def _refit_static(self, Y: np.ndarray, us, out: Correction, nb: int, start: np.ndarray):
        """Fit the frame that merged the static map again, under the fine background: the
        coarse fit of it blamed the compact light on the path (the map shows it only once
        a few frames have), and the next frames would start from that. Its prior is the
        frame's own (coarse, ``nb`` coefficients) in the fine basis, as the merge's (the fit
        starts at the coarse fit's: the frame's start ``start`` and the merged background)::

            c_fine = T c + M_-j,   P_z <- A P_z A^T + diag(0, P_M,-j, 0)

        with the map of the frames before this one (``M_-j``, ``P_M,-j``:
        :meth:`~estimators.ibe.static_light.StaticLight.before_last`; this frame's pixels
        then count once) and the nuisance at its restarted prior. A refit whose spot leaves
        the sensor, without a covariance, or that explains the frame worse than the coarse fit
        did (its data cost higher: another minimum) is dropped (the merge's posterior kept);
        ``diagnostics.extra["static_refit"]`` says which (True: the refit's). A generator of
        the solve; returns the correction."""
        st = self._static
        nx, fine, T = self.nx, st.basis, st.refinement
        M, P_M = st.before_last()
        A = block_diag(np.eye(nx), T, np.eye(self.nn))
        Pz = A @ self._Pz_prior @ A.T
        f = slice(nx, nx + fine.nb)
        Pz[f, f] += P_M
        c = np.concatenate([T @ self._c_prior[:nb] + M, self._nu]) if self.nn else T @ self._c_prior[:nb] + M
        if self.nn:
            n = slice(nx + fine.nb, nx + self.nc)
            Pz[n, :] = Pz[:, n] = 0.0
            Pz[n, n] = self._nu_P
        merged = (self._c_post, self._Pz_post, self._tracking.theta, self._nu, self._nu_P, self._anchor)
        self._c_prior, self._Pz_prior = c, 0.5 * (Pz + Pz.T)
        zbar, info = self._prior()
        entry = Entry(Y, us, zbar, info)
        self._tracking.extend(entry, self.horizon, self.lifted)
        # from the coarse fit's estimate (the merge's): the prior mean is a frame behind, and
        # on a track still settling the fine background's freedom can hold it in another minimum
        fit = yield self._request([entry], start, self._c_post, zbar, info)
        fit = self._weak_at_prior(fit, entry)
        diag = self._diag(fit, out.diagnostics.reason)
        diag.extra = {**out.diagnostics.extra, "prior_cost": diag.extra["prior_cost"],
                      "outliers": diag.extra["outliers"]}
        refit = self._finish(fit, diag, self._tracking.window)
        # the fine background holds the coarse one: a refit that explains the frame worse
        # found another minimum
        if not refit.on_sensor or self._Pz_post is None or fit.data_cost > out.diagnostics.cost:
            (self._c_post, self._Pz_post, self._tracking.theta, self._nu, self._nu_P, self._anchor) = merged
            self._tracking.break_window()
            out.diagnostics.extra["static_refit"] = False
            return out
        refit.diagnostics.extra["static_refit"] = True
        return refit

    def _merge_static(self) -> None:
        """The IBE's background becomes the map's fine one, the coarse estimate and the map
        together: with the refinement ``T`` (:func:`~estimators.ibe.static_light.refinement`)
        and ``A = diag(I, T, I)`` over ``z = [x, c, nu]``::

            c_fine = T c + M,   P_z <- A P_z A^T + diag(0, P_M, 0)

        (the map is the light the coarse fit left: independent of it). From the next frame
        on the fine background is carried as the coarse one was, its random walk per
        coefficient ``background_drift``; a cold prior (a contest's) keeps the coarse one's
        curvature (its roughness std times ``roughness_scale``). The window restarts at the
        next frame (its entries hold the coarse priors)."""
        st = self._static
        fine, T = st.basis, st.refinement
        nx, nb = self.nx, self.nb
        A = block_diag(np.eye(nx), T, np.eye(self.nn))
        Pz = A @ self._Pz_post @ A.T
        f = slice(nx, nx + fine.nb)
        Pz[f, f] += st.covariance
        c = np.concatenate([T @ self._c_post[:nb] + st.coefficients, self._c_post[nb:]])
        if self.nn:  # the kernel's nuisance was fitted under light the model lacked: it starts again
            self._reset_nuisance()
            n = slice(nx + fine.nb, nx + fine.nb + self.nn)
            c[fine.nb :] = self._nu
            Pz[n, :] = Pz[:, n] = 0.0
            Pz[n, n] = self._nu_P
            self._settle = MERGE_SETTLE_FRAMES
        self._use_background(st)
        self._c_post, self._Pz_post = c, 0.5 * (Pz + Pz.T)
        self._tracking.break_window()
        st.merged = True

    def _match_static(self, other: IBE) -> None:
        """Before a take-over: this IBE's background of the kind ``other``'s is (the coarse
        one, or the fine one a merged static map left), so that the coefficients it takes fit
        (a sensor of another shape is refused by the take-over itself)."""
        mine = self._static is not None and self._static.merged
        theirs = other._static is not None and other._static.merged
        if mine and not theirs:
            self._static = self._new_static()  # back to the coarse background
        elif theirs and not mine and self._bg is not None and self._bg.shape == other._bg.shape:
            self._use_background(other._static)

    def _use_background(self, static: StaticLight) -> None:
        """Put the fine background of ``static`` in the coarse one's place: its size, cold
        priors (roughness std times ``static.roughness_scale``: the coarse one's curvature),
        random walk (the coarse one's, ``T diag(drift^2) T^T``), the MAP model and the
        start-up's search (the coarse ones kept for a reset, :meth:`_new_static`)."""
        bg, roughness_scale = static.basis, static.roughness_scale
        self._coarse = (self._bg, self.nb, self.nc, self._c_info0, self._c_info_clean, self._Qz, self._F,
                        self.model, self._candidates)
        nx, n = self.nx, slice(self.nx + self.nb, self.nx + self.nc)
        Qn = self._Qz[n, n]
        self._bg, self.nb = bg, bg.nb
        self.nc = self.nb + self.nn
        self._c_info0 = bg.prior_information(BACKGROUND_LEVEL_STD * self._step_peak,
                                             BACKGROUND_ROUGHNESS_STD * self._step_peak * roughness_scale)
        clean = CLEAN_BACKGROUND_SIGMAS * self.noise_std()
        self._c_info_clean = bg.prior_information(clean, clean * roughness_scale)
        # the light changes as smoothly as before: the coarse walk in the fine basis (compact
        # light is static; a walk per fine coefficient would let the streak trade with it)
        T = static.refinement
        self._Qz = block_diag(self._Qz[:nx, :nx], self.background_drift**2 * (T @ T.T), Qn)
        self._F = block_diag(self.lifted.As, np.eye(self.nc))
        self.model = replace(self.model, background=bg)
        self._candidates = CandidateSearch(self.lifted, self.camera, self._families(), bg, self.startup,
                                           self.noise_std())


    def _static_report(self, out: Correction) -> Correction:
        """The correction with the compact static light's norm in its diagnostics
        (``"static_map"``, counts; 0.0: none held)."""
        st = self._static
        if st is not None:
            c = None if self._c_post is None else self._c_post[: self.nb]
            out.diagnostics.extra["static_map"] = st.norm(c)
        return out


def _settings(name: str, value, cls: type):
    """``value`` if it is a ``cls`` (None: ``cls()``, the defaults), else an InvalidInputError."""
    if value is None:
        return cls()
    if not isinstance(value, cls):
        raise InvalidInputError(f"{name} must be a {cls.__name__} (or None: the defaults), got {value!r}")
    return value


def _conditioned(z: np.ndarray, P: np.ndarray, S: np.ndarray) -> np.ndarray:
    """The Gaussian ``(z, P)``'s mean conditioned on ``z_S = 0``::

        z <- z + P_zS P_SS^-1 (0 - z_S),   z_S <- 0
    """
    z = z + P[:, S] @ np.linalg.solve(P[np.ix_(S, S)], -z[S])
    z[S] = 0.0
    return z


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
