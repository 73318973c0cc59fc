"""The interface every estimator shares, and input validation.

An estimator runs at the frame rate on arrays, with or without the env::

    est = IBE(plant=Plant.fsm(), timing=Timing(), camera=Camera())   # or IBE.from_env(env)
    est.reset(x0=guess)                  # a priori x(0,0); None: the estimator's own start-up
    x_post = est.update(image, inputs)   # frame j and the N physical inputs of period j
    est.x_prior, est.x_post              # the prior frame j was fused with, its posterior
    est.x_next                           # a priori x(j+1, 0) = As x_post + Bs us(j)
    est.trajectory()                     # a posteriori x(j, k), k = 0..N
    est.propagate(inputs_next)           # causal x(j+1, k) from the inputs applied so far

States are axis-major, the layout of the env's ``info["state"]``; inputs are (N, axes).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, ClassVar, NamedTuple, Protocol, runtime_checkable

import numpy as np

from blur_env.camera import Camera
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.kernel import GaussianKernel
from blur_env.model import resolve_model
from blur_env.noise import pixel_variance
from blur_env.plant import Plant, controllability_gramian, discretize, matrix_powers
from blur_env.rendering import render
from blur_env.timing import Timing
from blur_env.validation import flag

from .disturbance_model import DisturbanceModel
from .lifting import Lifted, fast_trajectory, lift
from .persist import Persistent

__all__ = [
    "Estimator", "Diagnostics", "Correction", "RunResult", "BatchRequest", "CorrectRequest", "DEFAULT_Q_FRACTION",
    "check_known_light",
]

#: Default process noise of the frame-rate state, as a fraction of the default (or given) P0:
#: one percent of the prior standard deviation per frame period.
DEFAULT_Q_FRACTION = 1e-4
#: Without an ADC, a pixel further from the modelled background than this many times the
#: brightest light the spot can put on one pixel (plus 20 noise sigmas) is impossible: a
#: defective pixel or a corrupted value. With an ADC the range is the ADC's own, 0..2^bits-1.
IMPOSSIBLE_PIXEL_FACTOR = 1e3
#: What a correction or a start-up may raise from its numerics (its arguments were checked
#: before): the frame then only predicts, and says why.
_NUMERICAL_FAILURES = (ValueError, ArithmeticError, np.linalg.LinAlgError)
#: Largest physical input accepted (beyond it the lifted states overflow).
MAX_INPUT = 1e100
#: The range of output gains |C A^i| an estimator works with: beyond it the states of a
#: spot on the sensor (or their squares) leave float range. Rescale the plant's state.
OUTPUT_GAIN_RANGE = (1e-30, 1e30)
#: A pixel above all its neighbours by this many noise sigmas (of a difference) more than the
#: optics allow is a spike (a hot pixel, a cosmic-ray hit), masked like an impossible value.
SPIKE_NOISE_SIGMAS = 10.0
#: A frame whose informative pixels are more than this fraction saturated carries no position.
SATURATED_FRACTION = 0.5
#: The largest change of a tone's frequency estimate one frame makes, in cycles per frame
#: period (a phase correction beyond half a cycle is ambiguous).
MAX_FREQUENCY_STEP = 0.25
#: Frames in a row whose estimate puts the spot off the sensor (while the frame shows one)
#: before the estimator declares divergence and starts again from its start-up.
DIVERGED_FRAMES = 2


def check_known_light(camera: Camera) -> None:
    """Refuse an estimator's camera model whose stray light changes while the camera runs.

    An estimator treats its camera's stray light as known, static background; light that
    changes (``camera.stray_changes``) cannot be that. The estimator is given the camera
    without it (``from_env`` does so by default), and an IBE's unknown background follows it.

    Raises:
        InvalidValueError: the camera's stray light changes (field ``"camera.stray_light"``).
    """
    if getattr(camera, "stray_changes", False):
        raise InvalidValueError(
            "camera.stray_light changes while the camera runs: an estimator's camera model takes only static "
            "stray light as known background; pass the camera without it (dataclasses.replace(camera, "
            "stray_light=None), as from_env does by default) and the IBE's unknown background follows the light",
            "camera.stray_light",
        )


@dataclass
class Diagnostics:
    """What one update did.

    Fields every estimator fills: ``iterations`` (solver iterations; 0 for the closed-form
    updates), ``cost`` (the estimator's objective at its estimate, see below), ``converged``,
    ``seconds`` (wall time of the update), ``skipped`` (the frame brought no information and
    only the prediction ran) with ``reason``, ``pixels`` (pixels the update used: finite,
    possible values; saturated ones count for the moment estimators, not for IBE),
    ``masked`` (pixels left out as impossible or non-finite), ``reinitialized`` (divergence
    was detected and the estimator restarted from its start-up on this frame).

    Named per estimator (None where it does not apply):

    - ``moment_residual`` (MBE1, MomentEKF): measured minus predicted moments about the
      kernel centre eta0, pixel units (``px^p``). MBE1's ``cost`` is its squared norm.
    - ``nis`` (MomentEKF): the normalized innovation squared ``y^T S^-1 y``, chi-square with
      ``M`` degrees of freedom when the filter is consistent; MomentEKF's ``cost``.
      ``innovation_cov`` is ``S`` in pixel units.
    - ``chi_square`` (IBE): the weighted sum of squared pixel residuals of the newest frames
      (Huber's rho in place of the squares under ``loss="huber"``), and
      ``expected_chi_square`` its mean at the truth (about the number of pixels). IBE's
      ``cost`` is half of ``chi_square``.
    - ``nuisance`` (IBE with its free kernel nuisance): the estimate of the kernel's log
      brightness and log width scales, ``[log f, log s]`` or ``[log f, log sx, log sy]``
      (``exp`` of it: the factors), and ``nuisance_cov`` its covariance.

    ``extra`` holds what is particular to one estimator (IBE: horizon, hypotheses, contest;
    with its unknown background ``background_changed``, whether the frame's innovation test
    said the light changed, and ``background_inflation``, the largest factor a background
    coefficient's random walk was widened by on it, 1.0 for none; ``background_carried``,
    whether the frame's background prior was carried on the light's motion; ``static_map``,
    the norm of the compact static light map, and ``static_refit`` on the frame it was
    swapped in).
    """

    iterations: int = 0
    cost: float | None = None  # None before any update
    converged: bool = False
    seconds: float = 0.0
    skipped: bool = False
    reason: str = ""
    pixels: int = 0
    masked: int = 0
    reinitialized: bool = False
    moment_residual: np.ndarray | None = None
    nis: float | None = None
    innovation_cov: np.ndarray | None = None
    chi_square: float | None = None
    expected_chi_square: float | None = None
    nuisance: np.ndarray | None = None
    nuisance_cov: np.ndarray | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def note(self, why: str) -> None:
        """Append ``why`` to ``reason``."""
        self.reason = f"{self.reason}; {why}" if self.reason else why

    def as_dict(self) -> dict:
        """The fields as a flat dict (``extra`` merged in); arrays are copied."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "extra"}
        for k, v in d.items():
            if isinstance(v, np.ndarray):
                d[k] = v.copy()
        d.update(self.extra)
        return d


@dataclass
class Correction:
    """What a subclass's correction step hands back to :meth:`Estimator.update`.

    Attributes:
        x_post: the a posteriori x(j, 0) (nx,).
        P_post: its covariance (nx, nx), or None for an estimator without one.
        diagnostics: the update's :class:`Diagnostics` (``skipped=True``: the frame turned out
            to hold no information; the base then predicts only).
        x_next: the a priori x(j+1, 0) when it is not ``As x_post + Bs vec(us)`` (MBE1 sets
            eq. 21 exactly), or that product where the correction computed it (the moment
            EKF's compiled kernel); None: the base propagates.
        on_sensor: the subclass's verdict on whether x_post keeps the spot on the sensor
            over the exposure (None: the base checks).

    Both ``x_next`` and ``on_sensor`` are made from ``x_post``: code that moves
    ``x_post`` afterwards sets them to None, so that the base derives them anew.
    """

    x_post: np.ndarray
    P_post: np.ndarray | None
    diagnostics: Diagnostics
    x_next: np.ndarray | None = None
    on_sensor: bool | None = None


def check_output_gain(axis: int, gain: float, C) -> None:
    """The check every estimator makes of its model, and a recording of the model it holds:
    an axis' exposed outputs ``max_i |C A^i|`` (i < Ne) within :data:`OUTPUT_GAIN_RANGE`,
    else the frames do not depend on the state in float arithmetic.

    Raises:
        ValueError: ``gain`` (of axis ``axis``, output matrix ``C``) outside the range.
    """
    lo, hi = OUTPUT_GAIN_RANGE
    if not lo <= gain <= hi:
        raise ValueError(
            f"plant (axis {axis}): the exposed outputs' gain |C A^i| is {gain:.3g}, outside {lo:g}..{hi:g}: no "
            f"estimator can use it (the frames would not depend on the state in float arithmetic; rescale the "
            f"plant's state), C={np.asarray(C).tolist()}"
        )


def check_estimable(plants, timing) -> None:
    """The model check every estimator makes (:func:`check_output_gain` on each axis), made
    without building the lifted model (which a long exposure makes large): for a recording
    at load, or a command's world before its run.

    Raises:
        ValueError: a plant no estimator can use (its message names the axis and ``C``).
    """
    for a, plant in enumerate(plants):
        d = discretize(plant, timing.tf)
        check_output_gain(a, _output_gain(d.A, d.C[0], timing.exposure_steps), plant.C)


def _output_gain(A: np.ndarray, c: np.ndarray, steps: int) -> float:
    """``max_i |C A^i|`` over ``i < steps`` (inf where it overflows), in blocks of powers so
    that a long exposure of a high-order plant needs little memory."""
    block = matrix_powers(A, min(steps, 4096))
    gain, done = 0.0, 0
    with np.errstate(over="ignore", invalid="ignore"):
        while done < steps:
            rows = np.einsum("j,kji->ki", c, block[: min(len(block), steps - done)])
            gain = max(gain, float(np.nan_to_num(np.abs(rows), nan=np.inf).max()))
            c, done = rows[-1] @ A, done + len(rows)
    return gain


@runtime_checkable
class BatchRequest(Protocol):
    """The batching protocol: what an update's generator (:meth:`Estimator.update_steps`)
    yields, a solve request.

    :func:`drive` needs only :meth:`solve`; :func:`estimators.core.batch.update_many` checks
    every request's type against it (Python's structural check of a protocol: the class has
    the three methods below) and refuses one that is not, with a TypeError naming its type.
    The moment estimators' :class:`CorrectRequest` and the IBE's
    :class:`estimators.ibe.solver.SolveRequest` are such requests.
    """

    def solve(self) -> Any:
        """The solve alone (what :func:`drive` calls)."""

    def batch_key(self) -> Any:
        """A hashable key: requests of one type with equal keys may run as one batch
        (None: this one never does)."""

    @classmethod
    def solve_many(cls, requests: list) -> list:
        """The results of like requests (one type, equal keys) at once, an entry None where
        a request is left to its own :meth:`solve`."""


class CorrectRequest(NamedTuple):
    """A correction an update asks for, ``est._correct(Y, us)`` (``Y`` checked and masked):
    the solve request (the batching protocol of :func:`estimators.core.batch.update_many`)
    that an estimator with a batched correction (``batched_correction = True``) yields, so
    that many estimators' corrections run at once (their class's :meth:`Estimator.correct_many`)."""

    est: Estimator
    Y: np.ndarray
    us: np.ndarray

    def solve(self) -> Correction:
        """The correction alone (what :func:`drive` calls)."""
        return self.est._correct(self.Y, self.us)

    def batch_key(self) -> tuple | None:
        """Requests with equal keys run as one batch: the estimator's declared
        :attr:`Estimator.batch_model` (None: never batched)."""
        model = self.est.batch_model
        return None if model is None else ("correct",) + model

    @classmethod
    def solve_many(cls, requests: list) -> list:
        """The corrections of like requests (equal :meth:`batch_key`) at once: the
        estimators' class's :meth:`Estimator.correct_many` (an entry None: that request is
        left to its own :meth:`solve`)."""
        return type(requests[0].est).correct_many(requests)


@dataclass
class RunResult:
    """An estimator run over a recording (:meth:`Estimator.run`), J frames.

    Row j holds what the estimator's attributes of the same names hold after
    ``update(frame j)`` (zeros for a state None, NaN for a covariance None).

    Attributes:
        x_prior: (J, nx) the a priori x(j, 0) each frame was fused with (zeros, the prior
            mean, while a cold start has no prior yet). On a divergence-restart frame
            (``diagnostics[j].reinitialized``) it is the prediction the frame arrived with,
            which the restart abandoned, not the start-up's state the frame was then fused
            with (see :meth:`Estimator.update`).
        P_prior: (J, nx, nx) its covariance (None for an estimator without one; NaN while a
            cold start has no prior: the start-up fits its first frame alone; a filter that
            holds its start-up covariance from the reset, MomentEKF, gives that one; the
            abandoned prediction's on a restart frame).
        x_post: (J, nx) the a posteriori x(j, 0) (the a priori one for a skipped frame;
            zeros while a cold start waits for a spot).
        P_post: (J, nx, nx) its covariance (None likewise; NaN before the first spot, or
            where the update gave none).
        trajectory: (J * N + 1, nx) the fast-rate states x(j, k), every period's from its
            a posteriori start; the last row is the a priori x(J, 0).
        diagnostics: the J updates' :class:`Diagnostics`.
    """

    x_prior: np.ndarray
    P_prior: np.ndarray | None
    x_post: np.ndarray
    P_post: np.ndarray | None
    trajectory: np.ndarray
    diagnostics: list[Diagnostics]


def spot_excess(camera: Camera, at_rest: float) -> float:
    """The most a pixel of the spot at rest (``at_rest`` counts at its peak) stands above its
    brightest neighbour: what a frame of the spot may show without a spike (a hot pixel, a
    cosmic ray).

    For a Gaussian of width s, ``at_rest (1 - exp(-1/2 s^2))`` (the peak pixel over the next);
    for any other kernel, the largest such excess of the kernel rendered at rest on the
    camera's geometry (a row: its two neighbours; a 2-D sensor: its four) over a 4 x 4 grid of
    sub-pixel offsets -- a sharp PSF's core (an Airy pattern's) stands out more than a
    Gaussian of its width, and the screen must not mask it.
    """
    kernel = camera.kernel
    if isinstance(kernel, GaussianKernel):
        s = float(np.min(kernel.std))
        return at_rest * -np.expm1(-0.5 / s**2)
    r = int(np.ceil(3.0 * float(np.max(kernel.std)))) + 3
    n = 2 * r + 1
    d = np.arange(4) / 4.0
    row = camera.shape[0] == 1
    dx, dy = np.meshgrid(d, [0.0] if row else d)
    positions = np.stack([r + dx.ravel(), (np.full(dx.size, kernel.center[1]) if row else r + dy.ravel())], -1)
    frames = render(positions[:, None, :], kernel, (1 if row else n, n), 1.0, mode=camera.mode)
    nb = np.full(frames.shape, -np.inf)
    nb[..., :, 1:] = frames[..., :, :-1]
    np.maximum(nb[..., :, :-1], frames[..., :, 1:], out=nb[..., :, :-1])
    if not row:
        np.maximum(nb[..., 1:, :], frames[..., :-1, :], out=nb[..., 1:, :])
        np.maximum(nb[..., :-1, :], frames[..., 1:, :], out=nb[..., :-1, :])
    # 0.1 % over: a frame sums its steps in another order than this one image (rounding)
    return 1.001 * at_rest / kernel.peak * float(np.max(frames - nb))


class Estimator(Persistent):
    """Base class: model parts, lifting, state bookkeeping, frame checks and validation;
    ``save``/``load`` to a state file (:class:`~estimators.core.persist.Persistent`).

    Attributes (the names and meanings of filterpy's filters, ``filterpy.kalman``):
        x_prior, P_prior: the prior of the current epoch. After ``update(frame j)``: the
            a priori x(j, 0) frame j was fused with and its covariance (``x_prior`` None
            for a cold start's frame, which had no prior; ``P_prior`` then what the reset
            left, None or MomentEKF's P0; on a divergence restart the abandoned prediction,
            see :meth:`update`); after :meth:`reset` or
            :meth:`predict`: the prior of the coming frame, :attr:`x_next`/:attr:`P_next`.
            ``RunResult.x_prior[j]``/``P_prior[j]`` are these after update j.
        x_post, P_post: the a posteriori x(j, 0) of the last updated frame and its
            covariance (``RunResult.x_post[j]``/``P_post[j]``); None before any update
            (and while a cold start waits for a spot). :meth:`predict` keeps them.
        x_next, P_next: the a priori x(j+1, 0) the next update fuses with (``As x_post +
            Bs vec(us(j))``, MBE1's eq. 21) and its covariance (``As P_post As^T + Q``);
            None while there is no prior.
        P: the current covariance (filterpy's ``P``): ``P_post`` after an update (``P_next``
            where the update gave none), ``P_next`` after a reset or a prediction.
        P0, Q: the covariance a prior set without one starts from and the process noise
            per frame period (None for an estimator without a covariance).
        frame: index of the last frame used (-1 before one); diagnostics: the last update's.

    A subclass implements :meth:`_correct` (frame j against ``x_prior``/``P_prior``) and
    declares in its constructor ``P0`` (usually :meth:`default_P0`) and ``Q`` (usually
    :meth:`default_Q`) if it has a covariance; an estimator without one leaves them None,
    and ``P_prior``/``P_post`` stay None. It may override :meth:`_start` (a cold start
    without a prior) and the covariance hooks :meth:`_initial_cov` and
    :meth:`_propagate_cov`. One whose corrections batch declares ``batched_correction =
    True`` and implements :meth:`correct_many` and :meth:`_batch_constants` (a subclass of it
    that brings its own ``_correct`` declares ``batched_correction`` again).

    Every frame is checked before it reaches the subclass: non-finite pixels, values no
    camera of the model can produce, and spikes no optics can (a pixel far above all its
    neighbours: a hot pixel, a cosmic-ray hit) are masked (set to NaN, counted in
    ``diagnostics.masked``); a frame with no informative pixel, one more than half
    saturated, or one without a spot brings no information, and only the prediction runs
    (``diagnostics.skipped`` with its ``reason``). An estimate that is not finite, or that
    puts the spot off the sensor on :data:`DIVERGED_FRAMES` frames in a row, is treated as
    divergence: the estimator restarts from its start-up on the frame at hand
    (``diagnostics.reinitialized``).

    Errors: a value of the wrong kind raises :class:`~blur_env.errors.InvalidInputError`
    (both a ``TypeError`` and a ``ValueError``); one out of range or of the wrong shape a
    ``ValueError``; both name the argument.
    """

    #: The covariance (nx, nx) a prior set without one starts from (``reset(x0=...)``, a
    #: start-up), unless ``reset`` was given its own; None: no covariance. Set by a subclass.
    P0: np.ndarray | None = None
    #: The process noise (nx, nx) per frame period of :meth:`_propagate_cov`; None: none.
    Q: np.ndarray | None = None

    def __init__(
        self,
        plant: Plant | list | None = None,
        timing: Timing | None = None,
        camera: Camera | None = None,
        axes: int = 1,
        *,
        disturbance=None,
    ):
        self.plants, self.timing, self.camera, self.axes = resolve_model(
            plant, timing, camera, axes
        )
        check_known_light(self.camera)
        # a disturbance model appends its states to every axis' plant (disturbance_model.py)
        if disturbance is not None and not isinstance(disturbance, DisturbanceModel):
            raise InvalidInputError(f"disturbance must be None or a DisturbanceModel, got {disturbance!r}")
        self.disturbance_model = disturbance
        self.plant_order = self.plants[0].n
        self._plain_plants = list(self.plants)
        if disturbance is not None:
            self.plants = [disturbance.augment(p) for p in self.plants]
        self._discrete = [discretize(p, self.timing.tf) for p in self.plants]
        self.lifted: Lifted = lift(self._discrete, self.timing, self.axes)
        self._init_tones()
        for a in range(self.axes):
            check_output_gain(a, float(np.abs(self.lifted.O[a]).max()), self.plants[a].C)
        self._output_range = self.camera.output_bounds(self.axes)
        self.nx = self.lifted.nx
        self._pixel_range = self._possible_range()
        # frame screening constants: full scale, pixels the known light saturates, spot level
        sat = self.camera.saturation
        self._saturation = sat if np.isfinite(sat) else None
        dead = np.asarray(self.camera.baseline) >= sat
        self._dead = dead if np.ndim(dead) and dead.any() else None
        one_step = self.camera.kernel.peak * self.timing.tf
        self._spot_threshold = max(6.0 * self.noise_std(), 0.5 * one_step)
        cam = self.camera
        at_rest = cam.kernel.peak * self.timing.tf * self.timing.exposure_steps
        top = min(float(np.max(cam.baseline)) + at_rest, sat)
        sigma_top = float(np.sqrt(pixel_variance(top, read_noise=cam.read_noise, gain=cam.gain, bits=cam.bits)))
        self._spike_bound = spot_excess(cam, at_rest) + SPIKE_NOISE_SIGMAS * np.sqrt(2.0) * sigma_top
        self.x_prior: np.ndarray | None = None
        self.x_post: np.ndarray | None = None
        self.x_next: np.ndarray | None = None
        self.P_prior: np.ndarray | None = None
        self.P_post: np.ndarray | None = None
        self.P_next: np.ndarray | None = None
        self._reset_P0: np.ndarray | None = None
        self._fused = False  # the last call was an update that fused its frame (x_post is its)
        self.frame = -1
        self.diagnostics = Diagnostics()
        self._last_inputs: np.ndarray | None = None
        self._off_sensor = 0

    def __repr__(self) -> str:
        t, c = self.timing, self.camera
        own = "".join(f", {k}={v}" for k, v in self._repr_args().items())
        return (
            f"{type(self).__name__}(axes={self.axes}, nx={self.nx}{own}, "
            f"timing=Timing(tf={t.tf:g}, N={t.frame_steps}, Ne={t.exposure_steps}), "
            f"camera shape={c.shape}, frame={self.frame})"
        )

    def _repr_args(self) -> dict:
        """The estimator's own settings for its repr."""
        return {}

    @property
    def P(self) -> np.ndarray | None:
        """The current covariance (filterpy's ``P``): ``P_post`` after an update that fused
        its frame (``P_next`` where it gave none), ``P_next`` after a reset or a prediction."""
        return self.P_post if self._fused and self.P_post is not None else self.P_next

    @classmethod
    def from_env(cls, env, *, stray_light_known: bool = False, **kwargs):
        """Build from a ``TipTiltMirrorEnv`` (or a wrapper of one): its plant, timing, camera, axes.

        The env's stray light is part of the world, not of the estimator's model: by default
        the estimator's camera has none (the paper's robustness setting, where stray light is
        an unknown disturbance). ``stray_light_known=True`` hands it over as calibrated
        background.

        Raises:
            InvalidInputError: ``env`` is not a TipTiltMirrorEnv or a wrapper of one.
        """
        base = getattr(env, "unwrapped", env)
        missing = [a for a in ("plants", "timing", "camera", "axes") if not hasattr(base, a)]
        if missing:
            raise InvalidInputError(
                f"env must be a TipTiltMirrorEnv (or a wrapper of one), got {env!r} "
                f"(it has no {', '.join(missing)})"
            )
        camera = base.camera
        if not flag("stray_light_known", stray_light_known) and camera.stray_light is not None:
            camera = dataclasses.replace(camera, stray_light=None)
        return cls(
            plant=list(base.plants), timing=base.timing, camera=camera, axes=base.axes, **kwargs
        )

    # state ---------------------------------------------------------------------------------
    def reset(self, x0=None, P0=None) -> None:
        """Set the a priori x(0, 0) (None: the estimator's start-up decides) and covariance.

        ``P0`` without ``x0`` is the covariance the moment estimators start from when their
        start-up sets the state; IBE's start-up fits the first frame alone and uses its fit's.

        Raises:
            ValueError: ``x0`` is not a finite (nx,) state or ``P0`` not a finite symmetric
                positive semi-definite (nx, nx) matrix.
        """
        self.x_next = None if x0 is None else self.check_state("x0", x0)
        self._reset_P0 = None if P0 is None else self._cov("P0", P0)
        self.P_next = self._reset_P0
        if self.x_next is not None and self.P_next is None:
            self.P_next = self._initial_cov()
        self.x_prior, self.P_prior = self.x_next, self.P_next  # the prior of the coming frame
        self.x_post = self.P_post = None
        self._fused = False
        self.frame = -1
        self.diagnostics = Diagnostics()
        self._last_inputs = None
        self._off_sensor = 0
        self._reset_tones()

    def update(self, image, inputs) -> np.ndarray:
        """Use frame j; return the a posteriori x(j, 0) and keep the a priori x(j+1, 0).

        Afterwards ``x_prior``/``P_prior`` are the prior frame j was fused with,
        ``x_post``/``P_post`` its posterior and ``x_next``/``P_next`` the next frame's prior.

        One rule gives ``x_prior``/``P_prior`` on every frame: they are the prediction the
        frame arrived with, ``x_next``/``P_next`` before the update. On an ordinary frame
        that is the prior it was fused with. A frame fused with a start-up's state instead
        keeps the prediction it arrived with: a cold start's (``x_prior`` None, ``P_prior``
        what the reset left; ``RunResult.x_prior[j]`` zeros), and a divergence restart's
        (``diagnostics.reinitialized``): there ``x_prior``/``P_prior`` (and
        ``RunResult.x_prior[j]``/``P_prior[j]``) hold the prediction the divergence check
        abandoned, not the start-up's state and covariance the frame was then fused with
        (so ``x_post - x_prior`` shows the jump of the restart).

        Args:
            image: frame j, (H, W) counts of the camera's shape; NaN marks a pixel without
                information (as do infinite and impossible values).
            inputs: the N physical inputs of period j, (N, axes) (or (N,) with one axis).

        Returns:
            The a posteriori x(j, 0) (nx,): the a priori one when the frame is skipped (the
            prior mean, zero, while a cold start still waits for a spot).

        Raises:
            ValueError: the image's shape or the inputs' shape is wrong, or inputs not finite.
            InvalidInputError: the image is not a real numeric array.
        """
        return drive(self.update_steps(image, inputs))

    def update_steps(self, image, inputs):
        """:meth:`update` as a generator, the estimator's side of the batching protocol.

        Its first step checks the frame and the inputs (raising as :meth:`update` does);
        then it yields the solves its correction (and start-up) asks for: a solve request,
        an object with ``solve()``, ``batch_key()`` and the classmethod
        ``solve_many(requests)`` (:class:`BatchRequest`), or a list of independent ones. It
        is sent each one's result (a list for a list), or has the solve's exception thrown
        into it, and returns the a posteriori x(j, 0) as :meth:`update` does, with the same
        attributes afterwards.
        :meth:`update` serves each solve at once (:func:`drive`);
        :func:`estimators.core.batch.update_many` serves many estimators' solves in batches.

        Args:
            image: frame j, as :meth:`update` takes it.
            inputs: the N physical inputs of period j, as :meth:`update` takes them.

        Returns:
            A generator whose return value (``StopIteration.value``) is the a posteriori
            x(j, 0).
        """
        Y = self._image(image)
        us = self._inputs(inputs)
        t0 = time.perf_counter()
        Y, masked, empty, signal = self._inspect_frame(Y)
        pixels = Y.size - masked
        # the prior this frame is fused with: the correction reads x_prior/P_prior (a
        # start-up or a restart replaces them while the update runs; afterwards they are
        # what the frame had, RunResult's x_prior[j]/P_prior[j])
        fused_with = self.x_prior, self.P_prior = self.x_next, self.P_next
        start = None  # what the start-up found on this frame (None: no start-up ran)
        if self.x_prior is None and signal:
            try:
                start = yield from self._start_steps(Y, us)
            except _NUMERICAL_FAILURES as exc:  # the start-up waits for the next frame
                signal, empty = False, f"start-up failed ({type(exc).__name__}: {exc})"
            else:
                self.x_prior = self._start_state(start)
                self.P_prior = self._initial_cov()
        if self.x_prior is None and not signal:
            # no prior and nothing to see: the start-up waits for a frame with a spot
            # (it estimates that frame's own x(j, 0), so nothing needs propagating)
            self.x_post = self.P_post = None
            self._fused = False
            self.frame += 1
            self.diagnostics = Diagnostics(
                skipped=True, reason=f"{empty or 'no spot in frame'}; start-up waits for one",
                seconds=time.perf_counter() - t0, pixels=pixels, masked=masked,
            )
            return np.zeros(self.nx)  # the prior mean
        if signal:
            corr = yield from self._safe_correct_steps(Y, us, start)
            corr = self._check_divergence(corr, Y, us)
        else:
            corr = Correction(self.x_prior.copy(), None, Diagnostics(skipped=True, reason=empty or "no spot in frame"))
        diag = corr.diagnostics
        diag.pixels, diag.masked = pixels, masked
        x_post = self._fuse(corr, us, fused_with)
        diag.seconds = time.perf_counter() - t0
        return x_post

    def _fuse(self, corr: Correction, us: np.ndarray, fused_with: tuple) -> np.ndarray:
        """Keep a correction (a skipped one: the prior is the posterior) and predict the
        next frame's prior; ``x_prior``/``P_prior`` go back to ``fused_with``, what the
        frame had. Returns a copy of the a posteriori x(j, 0)."""
        diag = corr.diagnostics
        if diag.skipped:
            self._skip(us)
            x_post, P_post, x_next = self.x_prior.copy(), self.P_prior, None
        else:
            x_post, P_post, x_next = corr.x_post, corr.P_post, corr.x_next
        self.x_post = x_post
        self.P_post = None if P_post is None else 0.5 * (P_post + P_post.T)
        if self.tone_frequencies is not None and self._correct_tones(fused_with, us) and x_next is not None:
            x_next = None  # the correction's own prediction was the old model's
        self.x_next = self.lifted.next_start(x_post, us) if x_next is None else x_next
        self.P_next = self._propagate_cov(self.P_post if self.P_post is not None else self.P_prior, us)
        if self.tone_frequencies is not None:
            self._predict_tones(x_post, self.P_post if self.P_post is not None else self.P_prior)
        self.x_prior, self.P_prior = fused_with
        self._fused = True
        self._after(us)
        self._last_inputs = us
        self.frame += 1
        self.diagnostics = diag
        return x_post.copy()

    def _safe_correct(self, Y: np.ndarray, us: np.ndarray, start=None) -> Correction:
        """The subclass's correction; a numerical failure inside it (the arguments were
        checked before) makes the frame a prediction, with the failure as the reason.
        ``start``: what the start-up returned on this very frame (None: none ran)."""
        return drive(self._safe_correct_steps(Y, us, start))

    def _safe_correct_steps(self, Y: np.ndarray, us: np.ndarray, start=None):
        """:meth:`_safe_correct` as a generator of the correction's solves."""
        try:
            return (yield from self._correct_steps(Y, us, start))
        except _NUMERICAL_FAILURES as exc:
            return Correction(self.x_prior.copy(), None, Diagnostics(
                skipped=True, reason=f"update failed ({type(exc).__name__}: {exc}); predicted only"
            ))

    def _check_divergence(self, corr: Correction, Y: np.ndarray, us: np.ndarray) -> Correction:
        """Accept a correction, or flag it and restart from the start-up on this frame."""
        diag = corr.diagnostics
        if diag.skipped:
            return corr
        finite = bool(np.isfinite(corr.x_post).all()) and (
            corr.P_post is None or bool(np.isfinite(corr.P_post).all())
        )
        on_sensor = corr.on_sensor
        if finite and on_sensor is None and diag.converged:
            on_sensor = self._stays_on_sensor(corr.x_post, us)
        if finite and on_sensor is not False:
            self._off_sensor = 0
            return corr
        self._off_sensor = self._off_sensor + 1 if finite else DIVERGED_FRAMES
        if self._off_sensor < DIVERGED_FRAMES:
            diag.converged = False
            diag.note("the estimate puts the spot off the sensor")
            return corr
        # diverged: the estimate cannot be where the frame shows a spot; start again
        why = "non-finite estimate" if not finite else (
            f"the spot off the sensor on {self._off_sensor} frames in a row"
        )
        self._off_sensor = 0
        self._reinitialize()
        try:
            start = self._start(Y, us)
            self.x_prior = self._start_state(start)
        except _NUMERICAL_FAILURES as exc:
            diag = Diagnostics(skipped=True, reinitialized=True, reason=(
                f"diverged ({why}); the start-up failed ({type(exc).__name__}: {exc}): predicted only"
            ))
            return Correction(self.x_prior.copy(), None, diag)
        self.P_prior = self._initial_cov()
        fresh = self._safe_correct(Y, us, start)
        d = fresh.diagnostics
        if not (np.all(np.isfinite(fresh.x_post)) and (
            fresh.P_post is None or np.all(np.isfinite(fresh.P_post))
        )):
            d = Diagnostics(converged=False)
            fresh = Correction(self.x_prior.copy(), self.P_prior, d)
        d.reinitialized = True
        d.note(f"diverged ({why}): restarted from the start-up")
        return fresh

    def commit_inputs(self, inputs) -> np.ndarray | None:
        """Replace the inputs of the last updated period by the complete ones; returns x(j+1, 0).

        A frame can arrive before its period ends (``Ne + readout < N``): a causal user
        updates with the inputs known so far (zeros after them) and commits the full N once
        the period is over. Only :attr:`x_next` moves: the correction used the exposed
        inputs, which were all known. While a cold start still waits for a spot there is no
        estimate to move: returns None; after a :meth:`predict` the period is past: returns
        ``x_next`` as it is.

        Raises:
            RuntimeError: no update came before.
        """
        us = self._inputs(inputs)
        if not self._fused:
            if self.frame < 0:
                raise RuntimeError("commit_inputs() needs an update() first")
            return None if self.x_next is None else self.x_next.copy()
        self._last_inputs = us
        self.x_next = self.lifted.next_start(self.x_post, us)
        self._commit(us)
        return self.x_next.copy()

    def predict(self, inputs) -> np.ndarray:
        """Propagate the a priori x(j+1, 0) without a frame (a frame missed): returns it anew.

        As filterpy's ``predict``: ``x_next``/``P_next`` move one period on and are the new
        ``x_prior``/``P_prior`` (the prior of the coming frame); ``x_post``/``P_post`` keep
        the last update's.

        Raises:
            RuntimeError: there is no prior yet (no ``reset(x0=...)`` and no update).
        """
        us = self._inputs(inputs)
        if self.x_next is None:
            raise RuntimeError("predict() needs a prior: call reset(x0=...) or update() first")
        self._skip(us)  # as in update(): before the prior moves on
        x_from, P_from = self.x_next, self.P_next
        self.x_next = self.lifted.next_start(self.x_next, us)
        self.P_next = self._propagate_cov(self.P_next, us)
        if self.tone_frequencies is not None:
            self._predict_tones(x_from, P_from)
        self.x_prior, self.P_prior = self.x_next, self.P_next
        self._fused = False
        self._after(us)
        self.frame += 1
        return self.x_next.copy()

    def run(self, frames, inputs, *, x0=None, P0=None) -> RunResult:
        """Run over a recording from a reset, in the spirit of filterpy's ``batch_filter``.

        Args:
            frames: J frames, (J, H, W) or any sequence of J (H, W) frames; ``None`` (or a
                frame all NaN) is a missed frame: the estimator predicts through it (a cold
                start goes on waiting for a spot).
            inputs: (J, N, axes) (or (J, N) with one axis): each period's inputs.
            x0: the a priori x(0, 0), passed to :meth:`reset` (None: the estimator's start-up).
            P0: its covariance, passed to :meth:`reset`.

        Returns:
            A :class:`RunResult` with the a priori and a posteriori states and covariances,
            the fast-rate trajectory and the diagnostics of every frame.

        Raises:
            InvalidInputError: ``frames`` is not a sequence of frames; a frame is not real.
            ValueError: the frames and inputs do not have J entries each or the wrong shapes
                (the message names the frame).
        """
        if isinstance(frames, np.ndarray) and frames.dtype != object:
            if frames.ndim != 3:
                raise ValueError(f"frames must be (J, H, W) or a sequence of J frames, got shape {frames.shape}")
            seq = list(frames)
        elif isinstance(frames, (list, tuple, np.ndarray)):
            seq = list(frames)
        else:
            raise InvalidInputError(f"frames must be (J, H, W) or a sequence of J frames, got {_brief(frames)}")
        U = _float_array("inputs", inputs)
        if U.ndim == 2 and self.axes == 1:
            U = U[..., None]
        if U.ndim != 3 or len(U) != len(seq):
            raise ValueError(
                f"inputs must have shape (J, N, axes) with J = {len(seq)} frames, got {U.shape}"
            )
        missed = np.full(self.camera.shape, np.nan)
        images = []
        for j, Y in enumerate(seq):
            try:
                images.append(missed if Y is None else self._image(Y))
            except ValueError as exc:  # InvalidInputError too
                raise type(exc)(f"frames[{j}]: {exc}") from exc
        self.reset(x0, P0)
        J, nx = len(seq), self.nx
        xa, xp = np.zeros((J, nx)), np.zeros((J, nx))
        Pa, Pp = np.full((J, nx, nx), np.nan), np.full((J, nx, nx), np.nan)
        traj, diags = [], []
        for j, (Y, us) in enumerate(zip(images, U)):
            xp[j] = self.update(Y, us)
            if seq[j] is None:
                self.diagnostics.reason = "frame missed; " + self.diagnostics.reason
            # the attributes of the same names (RunResult: zeros / NaN for None)
            if self.x_prior is not None:
                xa[j] = self.x_prior
            if self.P_prior is not None:
                Pa[j] = self.P_prior
            if self.P_post is not None:
                Pp[j] = self.P_post
            traj.append(fast_trajectory(self.lifted, xp[j], self._inputs(us))[:-1])
            diags.append(self.diagnostics)
        last = np.zeros(nx) if self.x_next is None else self.x_next
        trajectory = np.concatenate(traj + [last[None]]) if traj else last[None]
        has_cov = not np.all(np.isnan(Pp))
        return RunResult(xa, Pa if has_cov else None, xp, Pp if has_cov else None, trajectory, diags)

    def trajectory(self) -> np.ndarray:
        """A posteriori fast-rate states x(j, k), k = 0..N, of the last updated period: (N+1, nx)
        (from ``x_post``; a :meth:`predict` since does not change it).

        Raises:
            RuntimeError: no update came before.
        """
        if self.x_post is None or self._last_inputs is None:
            raise RuntimeError("trajectory() needs an update() first")
        return fast_trajectory(self.lifted, self.x_post, self._last_inputs)

    def exposure_path(self) -> np.ndarray:
        """The a posteriori pointing over the last updated frame's exposure, ``y(j, i) = O_i
        x_post + G_i vec(us)`` for ``i < Ne``: (Ne, axes) px about eta0 (what the frame's
        fit says the spot did while the frame was exposed; a :meth:`predict` since does not
        change it).

        Raises:
            RuntimeError: no update came before.
        """
        if self.x_post is None or self._last_inputs is None:
            raise RuntimeError("exposure_path() needs an update() first")
        return self.lifted.exposure_outputs(self.x_post, self._last_inputs)

    def propagate(self, inputs) -> np.ndarray:
        """Causal estimate x(j+1, k) from the a priori x(j+1, 0) and the k inputs applied since.

        ``inputs`` (k, axes) (or (k,) with one axis), any k >= 0: past the period's end the
        estimate runs on through the next periods.

        Raises:
            RuntimeError: there is no prior yet; ValueError: the inputs' shape or values.
        """
        if self.x_next is None:
            raise RuntimeError("propagate() needs a prior: call reset(x0=...) or update() first")
        u = _float_array("inputs", inputs)
        if u.ndim == 1 and self.axes == 1:
            u = u[:, None]
        if u.ndim != 2 or u.shape[1] != self.axes:
            raise ValueError(f"inputs must have shape (k, axes={self.axes}), got {u.shape}")
        if not np.all(np.isfinite(u)) or np.abs(u).max(initial=0.0) > MAX_INPUT:
            raise ValueError(f"inputs must be finite and at most {MAX_INPUT:g} in magnitude")
        return fast_trajectory(self.lifted, self.x_next, u)[-1]

    def measure(self, Y) -> np.ndarray:
        """First moments (axes,) of the spot's light in frame ``Y`` about the kernel centre eta0.

        ``m10 - eta_x0`` (and ``m01 - eta_y0``) of :meth:`signal` (eq. 12), pixel units: the
        mean exposed output of a noise-free frame (MomentEKF's ``measure`` returns these
        first, then its higher orders). NaN when the frame holds no net light. The frame is
        checked and masked as :meth:`update` does (impossible values and spikes hold no light).

        Raises:
            InvalidInputError: the image is not a real numeric array; ValueError: its shape.
        """
        return self._first_moments(self._inspect_frame(self._image(Y))[0])

    def _first_moments(self, Y: np.ndarray) -> np.ndarray:
        """:meth:`measure` of frames (..., H, W) already checked and masked: (..., axes)."""
        S = self.signal(Y)
        total = S.sum(axis=(-2, -1))
        H, W = S.shape[-2:]
        c = self.camera.kernel.center
        with np.errstate(invalid="ignore", divide="ignore"):
            m = [(S.sum(axis=-2) @ (np.arange(W) - c[0])) / total]
            if self.axes == 2:
                m.append((S.sum(axis=-1) @ (np.arange(H) - c[1])) / total)
        return np.where((total > 0)[..., None], np.stack(m, axis=-1), np.nan)

    # subclass hooks --------------------------------------------------------------------------
    def _start(self, Y: np.ndarray, us: np.ndarray):
        """The start-up without a prior, on the frame at hand: what it found, whose
        :meth:`_start_state` is the a priori x(0, 0), and which the correction of the same
        frame gets (:meth:`_correct_steps`'s ``start``). The rest state unless a subclass
        knows better."""
        return np.zeros(self.nx)

    def _start_state(self, start) -> np.ndarray:
        """The a priori x(0, 0) of what :meth:`_start` returned (the state itself unless a
        subclass's start-up returns more, as the IBE's fits)."""
        return start

    def _start_steps(self, Y: np.ndarray, us: np.ndarray):
        """:meth:`_start` as a generator of its solves (see :meth:`_correct_steps`)."""
        yield from ()
        return self._start(Y, us)

    def _correct(self, Y: np.ndarray, us: np.ndarray) -> Correction:
        """The correction step: frame j (masked pixels NaN) against ``x_prior``/``P_prior``,
        the prior it is fused with (a start-up's state on a cold start's frame)."""
        raise NotImplementedError

    def _correct_steps(self, Y: np.ndarray, us: np.ndarray, start=None):
        """:meth:`_correct` as a generator that yields the solves it needs (solve requests:
        objects with ``solve()``, ``batch_key()`` and ``solve_many()``, or lists of them, whose
        results are sent back). A class that declares ``batched_correction = True`` yields its
        correction as a :class:`CorrectRequest`; any other runs ``_correct`` at once. An
        estimator whose solves batch otherwise (the IBE) overrides this."""
        if not self.batched_correction:
            yield from ()
            return self._correct(Y, us)
        return (yield CorrectRequest(self, Y, us))

    # batched corrections (estimators.core.batch.update_many) ---------------------------------
    #: Whether the corrections of many estimators of this class can run as one batch
    #: (declared, never inferred). A class that declares it True implements
    #: :meth:`correct_many` and :meth:`_batch_constants`. A subclass of a batched class that
    #: brings its own ``_correct`` must declare it again in its own body: ``False`` (its
    #: correction runs alone) or ``True`` (its :meth:`correct_many` does what its
    #: ``_correct`` does); else the class is refused at its creation (see
    #: :meth:`__init_subclass__`).
    batched_correction: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs):
        """Refuse a subclass of a batched class that overrides ``_correct`` without declaring
        ``batched_correction`` in its own body: it would inherit a batched correction that is
        not its own, and :func:`~estimators.core.batch.update_many` would give other results
        than its ``update``.

        Raises:
            TypeError: such a subclass (the message names it and says what to declare).
        """
        super().__init_subclass__(**kwargs)
        own = vars(cls)
        if "_correct" in own and "batched_correction" not in own and cls.batched_correction:
            declares = next(k for k in cls.__mro__ if "batched_correction" in vars(k))
            raise TypeError(
                f"{cls.__qualname__} overrides _correct of a batched estimator "
                f"({declares.__qualname__} declares batched_correction = True): declare "
                f"batched_correction = False in {cls.__qualname__}'s body (its correction then runs "
                f"alone in update_many), or True with a correct_many that does what its _correct does"
            )

    @cached_property
    def batch_model(self) -> tuple | None:
        """What the corrections of a batch share: the class, the camera (the same object:
        the frames' geometry, noise and known light) and the model's constants
        (:meth:`_batch_constants`); None when this estimator's corrections are never batched.
        Computed once, on first use (the model is fixed at construction)."""
        if not self.batched_correction:
            return None
        constants = self._batch_constants()
        return None if constants is None else (type(self), id(self.camera)) + constants

    def _batch_constants(self) -> tuple | None:
        """The constants of the model a batched correction assumes equal across a batch
        beside the camera (hashable: arrays as bytes), or None: this one is never batched."""
        return None

    @classmethod
    def correct_many(cls, requests: list) -> list:
        """:meth:`_correct` of many estimators of one :attr:`batch_model` at once, one
        :class:`CorrectRequest` each: their corrections, an entry None where one is left to
        its own ``_correct``. Implemented by a class with ``batched_correction = True``."""
        raise NotImplementedError(f"{cls.__name__} declares no batched correction")

    def _initial_cov(self) -> np.ndarray | None:
        """Covariance of a prior set without one (``reset(x0=...)``, a start-up): the
        ``P0`` given to ``reset``, else the declared :attr:`P0`."""
        P0 = self._reset_P0 if self._reset_P0 is not None else self.P0
        return None if P0 is None else P0.copy()

    def _propagate_cov(self, P: np.ndarray | None, us: np.ndarray) -> np.ndarray | None:
        """``P_next = As P As^T + Q`` with the declared :attr:`Q` (None stays None)."""
        if P is None:
            return None
        As = self.lifted.As
        Q = self.Q
        Pn = As @ P @ As.T + (0.0 if Q is None else Q)
        return 0.5 * (Pn + Pn.T)

    def _skip(self, us: np.ndarray) -> None:
        """A frame brought no information (before the prior moves on)."""

    def _after(self, us: np.ndarray) -> None:
        """After every update and prediction, once ``x_next``/``P_next`` moved on."""

    def _commit(self, us: np.ndarray) -> None:
        """The last period's inputs were completed (see :meth:`commit_inputs`)."""

    def _reinitialize(self) -> None:
        """Divergence: forget what the estimate was built on (the start-up runs next)."""

    # default covariances ---------------------------------------------------------------------
    def default_P0(self) -> np.ndarray:
        """The default a priori covariance of x(0, 0), per axis (block diagonal).

        ``W = Bs_a Bs_a^T``, the state covariance one frame period of unit white input
        produces (:func:`blur_env.plant.controllability_gramian` over N steps), scaled so
        that the output spread over the exposure ``sqrt(mean_i O_i W O_i^T)`` is a third of
        the room the spot has (:meth:`blur_env.camera.Camera.room`: from eta0 to the nearest
        pixel edge less 3 kernel sigmas, at least one sigma); plus 1e-9 of its largest
        eigenvalue on the diagonal.

        Returns:
            (nx, nx) symmetric positive definite.
        """
        lf = self.lifted
        n = lf.n
        # the spot's room from rest, one helper for env and estimators (to the pixel edges)
        room = self.camera.room(self.axes, margin=3.0)
        std = self.camera.kernel.std
        P0 = np.zeros((self.nx, self.nx))
        for a, d in enumerate(self._discrete):
            blk = slice(a * n, (a + 1) * n)
            # one frame period of unit white input: Bs_a Bs_a^T, the N-step Gramian
            Wa = controllability_gramian(d.A, d.B, self.timing.frame_steps)
            target = max(room[a] / 3.0, std[a])
            Oa = lf.O[a][:, blk]
            out_var = float(np.mean(np.einsum("in,nm,im->i", Oa, Wa, Oa)))
            if not (np.isfinite(out_var) and out_var > 0):
                Wa = np.eye(n)
                out_var = float(np.mean(np.sum(Oa**2, axis=1)))
                out_var = out_var if out_var > 0 else 1.0
            Pa = Wa * (target**2 / out_var)
            lam = float(np.max(np.linalg.eigvalsh(0.5 * (Pa + Pa.T))))
            P0[blk, blk] = Pa + 1e-9 * max(lam, 1e-300) * np.eye(n)
            model = self.disturbance_model
            if model is not None:  # the input cannot excite these: their own prior
                p = self.plant_order
                d = slice(a * n + p, (a + 1) * n)
                P0[a * n:a * n + p, d] = 0.0
                P0[d, a * n:a * n + p] = 0.0
                gain = abs(self._plain_plants[a].dc_gain())
                # not ``std``: that name holds the kernel's widths for the next axis
                d_std = model.std if model.std is not None else (target / gain if 0 < gain < np.inf else 1.0)
                P0[d, d] = d_std**2 * np.eye(n - p)
        return P0

    def default_Q(self, P0: np.ndarray) -> np.ndarray:
        """The default process noise per frame period: ``1e-4 P0``, and a disturbance
        model's ``(rate Ts)^2`` on its states when it gives a ``rate``."""
        Q = DEFAULT_Q_FRACTION * np.asarray(P0, dtype=float)
        model = self.disturbance_model
        if model is not None and model.rate is not None:
            d = self.disturbance_index
            Ts = self.timing.tf * self.timing.frame_steps
            Q[np.ix_(d, d)] = (model.rate * Ts) ** 2 * np.eye(len(d))
        return Q

    @property
    def plant_index(self) -> np.ndarray:
        """Indices of the plant's states in the (axis-major) state; with a disturbance model
        the other indices are its states (:attr:`disturbance_index`)."""
        n, p = self.lifted.n, self.plant_order
        return np.array([a * n + i for a in range(self.axes) for i in range(p)])

    @property
    def disturbance_index(self) -> np.ndarray:
        """Indices of the disturbance model's states (empty without one)."""
        n, p = self.lifted.n, self.plant_order
        return np.array([a * n + i for a in range(self.axes) for i in range(p, n)], dtype=int)

    def disturbance_input(self, x) -> np.ndarray:
        """The disturbance input ``w = h^T d`` per axis that state ``x`` holds: (axes,) zeros
        without a disturbance model."""
        model = self.disturbance_model
        if model is None:
            return np.zeros(self.axes)
        d = np.asarray(x, float)[self.disturbance_index].reshape(self.axes, -1)
        return d @ model.h

    # tones that move (disturbance_model.py) -------------------------------------------------
    #
    # With a model that tracks its tones' frequencies (``frequency_std`` > 0) the estimator
    # carries, beside its state, the frequencies ``f`` (per axis and tone, Hz) and their
    # variances ``P_ff`` (a diagonal matrix): a phase lock whose phase detector is the
    # estimator's own correction of each tone's (in phase, quadrature) pair. Two facts shape it:
    #
    # - an image is time-reversal symmetric: a frame tells the part of a tone's motion odd
    #   about the exposure's centre only by its size, never its sign, so a fit may take the
    #   streak's mirror reading. Only the part the exposure's mean position sees is signed
    #   (:meth:`_even_phase_step`: the correction projected on it, read as a phase step);
    # - once the loop cancels a tone, the leftover streak is shorter than the kernel and the
    #   frames hardly see the tone's phase at all: any phase diffusion then lets the phase
    #   wander unseen (exact tones: 0.5 px -> 100 px), and corrections read as frequency
    #   error walk the frequency off (the joint extended Kalman filter this replaced).
    #
    # So a frame moves the frequencies, and the coming prior's tone phases diffuse, only
    # where it told the sign of its leftover motion (:meth:`_signed_frame`: the loop acted
    # over the exposure and the leftover path spreads beyond SIGNED_STREAK kernel widths);
    # otherwise the model is the rigid one at the current estimate. Per signed frame and
    # tone (:func:`~estimators.core.disturbance_model.phase_lock_update`):
    #
    #     nu = f_model + dphi / (2 pi Ts) - f,  S = P_ff + (var(dphi) + PHASE_NOISE^2) / (2 pi Ts)^2,
    #     f <- f + (P_ff / S) nu,  P_ff <- (1 - P_ff / S) P_ff      (held where |nu| > PHASE_LOCK_GATE sqrt(S))
    #
    # and the prediction after it adds the phase diffusion ``(2 pi Ts)^2 P_ff`` along each
    # tone's phase direction to ``P_next``; ``P_ff`` grows by ``(frequency_drift f0)^2 Ts``
    # per period. The model (plants, discretization, lifting) is re-made at the estimate
    # when it moved (:meth:`retune`). :attr:`tone_gain` is what a controller should cancel
    # of each tone, ``E[cos(delta)] = exp(-var(phi)/2)`` over the period the estimate is used
    # in, so an uncertain phase is not cancelled into a doubled tone (``LQRPolicy``).

    #: A re-lift once the model's frequencies are this far (phase over one frame period, rad)
    #: from the estimate: below, the lifted model's error is far below a frame's noise.
    RETUNE_PHASE = 1e-3
    #: A frame's phase step beyond this many sigmas of the frequency's prediction leaves
    #: the frequency where it was (an outlier: the fit took another reading of the streak).
    PHASE_LOCK_GATE = 3.0
    #: The phase error (rad, one sigma) of a frame's fit beyond what its covariance says
    #: (the Laplace approximation at the fit's optimum does not see its other readings):
    #: a floor on each phase step's noise, so no single frame pins a frequency.
    PHASE_NOISE = 0.2
    #: A frame tells the sign of its leftover motion once its exposed path spreads (RMS)
    #: more than this many kernel widths.
    SIGNED_STREAK = 1.0

    def _init_tones(self) -> None:
        """The frequency tracking's constants (nothing without a model that tracks them)."""
        model = self.disturbance_model
        self.tone_frequencies: np.ndarray | None = None  # (axes, tones) Hz, the estimate
        self.tone_frequency_cov: np.ndarray | None = None  # (axes*tones, axes*tones), diagonal
        self._tone_signed = False  # whether the last frame told the sign of its leftover motion
        self._tone_lifted: np.ndarray | None = None  # (axes, tones): the frequencies ``lifted`` has
        #: per axis and tone the share of its estimate a controller should cancel (the
        #: section's comment); None without frequency tracking
        self.tone_gain: np.ndarray | None = None
        if model is None or not model.tracks_frequencies:
            return
        Ts = self.timing.tf * self.timing.frame_steps
        model.check_frame_period(Ts)
        self._tone_f0 = np.tile(np.asarray(model.frequencies, float), (self.axes, 1))
        self._tone_var0 = np.diag(np.tile(model.frequency_prior_std, self.axes) ** 2)
        self._tone_walk = np.diag((model.frequency_drift * self._tone_f0.reshape(-1)) ** 2 * Ts)
        self._tone_lifted = self._tone_f0.copy()  # the frequencies the lifted model has
        self._reset_tones()

    def _reset_tones(self) -> None:
        """The frequencies back at their prior (the model's), uncorrelated with the state."""
        if self._tone_lifted is None:
            return
        self.tone_frequencies = self._tone_f0.copy()
        self.tone_frequency_cov = self._tone_var0.copy()
        self._tone_signed = False  # whether the last frame told the sign of its leftover motion
        self.tone_gain = np.ones_like(self._tone_f0)
        if not np.array_equal(self._tone_lifted, self._tone_f0):
            self.retune(self._tone_f0)

    def retune(self, frequencies) -> None:
        """Re-make the model with the tones at ``frequencies`` (Hz, (axes, tones) or one row
        for every axis): the augmented plants, their discretization and the lifting (the
        wrappers' fast propagation follows ``lifted``), and what the subclass built on them
        (:meth:`_relifted`). The estimate and covariances are kept (the tone states mean
        the same at any frequency).

        Raises:
            RuntimeError: the estimator tracks no frequencies.
            InvalidValueError: not one finite frequency > 0 per axis and tone (field
                ``"frequencies"``).
        """
        if self.tone_frequencies is None:
            raise RuntimeError("retune() needs a disturbance model with tones and a frequency_std > 0")
        f = np.asarray(frequencies, dtype=float)
        shape = self._tone_f0.shape
        if f.ndim == 1 and f.shape == shape[1:]:
            f = np.tile(f, (shape[0], 1))
        if f.shape != shape or not np.all(np.isfinite(f)) or np.any(f <= 0):
            raise InvalidValueError(f"retune: frequencies must be {shape} finite numbers > 0 Hz, got {frequencies!r}",
                                    "frequencies")
        self.plants, self._discrete, self.lifted = self._lifted_at(f)
        self._tone_lifted = f.copy()
        self._relifted()

    def _lifted_at(self, f: np.ndarray) -> tuple[list, list, Lifted]:
        """The augmented plants, their discretization and the lifting with the tones at ``f``
        (Hz, (axes, tones)), the estimator left as it is (:meth:`retune`; a search over
        frequencies fits at several)."""
        model = self.disturbance_model
        plants = [model.augment(p, f[a]) for a, p in enumerate(self._plain_plants)]
        discrete = [discretize(p, self.timing.tf) for p in plants]
        # not cached: an estimate's frequencies are its own (they would evict shared lifts)
        return plants, discrete, lift(discrete, self.timing, self.axes, cache=False)

    def _locks_phase(self) -> bool:
        """Whether a frame's correction moves the frequencies through the phase lock (the
        section's comment); a subclass that finds them otherwise (the IBE's profile search
        over its window) says False, and the lock only re-lifts where they moved."""
        return True

    def _relifted(self) -> None:
        """The lifted model changed (:meth:`retune`): a subclass re-makes what it built on it."""

    def _add_prior_cov(self, dP: np.ndarray) -> None:
        """Add ``dP`` to the coming frame's prior covariance ``P_next`` (a subclass that
        keeps a joint covariance of more unknowns adds it there too)."""
        if self.P_next is not None:
            P = self.P_next + dP
            self.P_next = 0.5 * (P + P.T)

    def tone_phases(self, x, P) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each tone's phase, squared amplitude and phase variance in state ``x`` of
        covariance ``P`` (:func:`~estimators.core.disturbance_model.tone_phases`), each
        (axes, tones)."""
        from .disturbance_model import tone_phases

        idx = self.disturbance_index.reshape(self.axes, -1)
        d = np.asarray(x, float)[idx]
        Pd = np.asarray(P, float)[idx[:, :, None], idx[:, None, :]]
        return tone_phases(d, Pd, len(self.disturbance_model.frequencies))

    def _correct_tones(self, fused_with: tuple, us: np.ndarray) -> bool:
        """The frequencies' posterior from the frame's correction of each tone's phase (the
        section's comment), and the model re-made where it moved by more than
        :attr:`RETUNE_PHASE`. Returns whether it was."""
        from .disturbance_model import phase_lock_update

        P, P_post = self.P_prior, self.P_post
        start = self.x_prior is not fused_with[0]  # a start-up's (or a restart's) prior: no phase to compare
        if start and fused_with[0] is not None:  # a restart: the frequencies may be what diverged
            self.tone_frequencies = self._tone_f0.copy()
            self.tone_frequency_cov = self._tone_var0.copy()
        self._tone_signed = P_post is not None and self._signed_frame(us)
        if not start and P is not None and self._tone_signed and self._locks_phase():
            dphi, var = self._even_phase_step(P, P_post)
            Ts = self.timing.tf * self.timing.frame_steps
            f, Pff, _ = phase_lock_update(dphi, self.tone_frequencies.reshape(-1), self._tone_lifted.reshape(-1),
                                          np.diag(self.tone_frequency_cov), var + self.PHASE_NOISE ** 2, Ts,
                                          self.PHASE_LOCK_GATE)
            # one frame tells a frequency only within half a cycle per frame period
            step = MAX_FREQUENCY_STEP / Ts
            f = np.clip(f, self.tone_frequencies.reshape(-1) - step, self.tone_frequencies.reshape(-1) + step)
            self.tone_frequencies = np.maximum(f, 0.5 * self._tone_f0.reshape(-1)).reshape(self._tone_f0.shape)
            self.tone_frequency_cov = np.diag(np.maximum(Pff, 1e-12 * np.diag(self._tone_var0)))
        Ts = self.timing.tf * self.timing.frame_steps
        target = self._tone_model_frequencies()
        moved = 2 * np.pi * np.abs(target - self._tone_lifted) * Ts
        if np.max(moved) > self.RETUNE_PHASE:
            self.retune(target)
            return True
        return False

    def _tone_model_frequencies(self) -> np.ndarray:
        """The frequencies the model is lifted at when the tones are retuned: the estimate
        (the IBE's window fit lifts only its significant part)."""
        return self.tone_frequencies

    def _even_phase_step(self, P: np.ndarray, P_post: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each tone's phase step that the frame's correction shows in the exposure's mean
        position, and its variance (per axis and tone, flat). The exposure's mean output
        sees the tone's pair through ``g`` (the exposure's mean of the lifted output map);
        the phase moves the pair along ``tau = (Q, -I)``, so

            dphi = g^T (d_post - d_prior) / (g^T tau),   var = g^T (P_prior + P_post) g / (g^T tau)^2

        The mean is the streak's signed moment: the fit's time-reversed reading (which
        flips the pair's part odd about the exposure's centre) leaves it as it is."""
        idx = self.disturbance_index.reshape(self.axes, -1)
        m = self._tone_f0.shape[1]
        O = np.asarray(self.lifted.O, float)  # (axes, Ne, nx)
        rows = np.stack([idx[:, 0:2 * m:2], idx[:, 1:2 * m:2]], axis=-1)  # (axes, tones, 2)
        g = O.mean(axis=1)[np.arange(self.axes)[:, None, None], rows]  # (axes, tones, 2)
        x0, x1 = np.asarray(self.x_prior, float)[rows], np.asarray(self.x_post, float)[rows]
        tau = np.stack([x0[..., 1], -x0[..., 0]], axis=-1)
        gt = np.sum(g * tau, axis=-1)
        Pg = (P + P_post)[rows[..., :, None], rows[..., None, :]]  # (axes, tones, 2, 2)
        gPg = np.einsum("atk,atkl,atl->at", g, Pg, g)
        with np.errstate(divide="ignore", invalid="ignore"):
            dphi = np.where(gt != 0, np.sum(g * (x1 - x0), axis=-1) / np.where(gt != 0, gt, 1.0), 0.0)
            var = np.where(gt != 0, gPg / np.where(gt != 0, gt * gt, 1.0), np.inf)
        return dphi.reshape(-1), var.reshape(-1)

    def _signed_frame(self, us: np.ndarray) -> bool:
        """Whether the frame told the sign of its leftover motion (the section's comment):
        the loop acted over its exposure (the input is no mirror image of itself: without
        one the frame cannot tell a tone from its time-reversed reading) and the posterior's
        exposed path spreads more than :attr:`SIGNED_STREAK` kernel widths (a shorter
        streak shows its length, not its direction)."""
        Ne = self.timing.exposure_steps
        u = np.asarray(us, float).reshape(-1, self.axes)[:Ne]
        if not np.any(u):
            return False
        y = self.lifted.exposure_outputs(self.x_post, us)  # (Ne, axes)
        spread = np.sqrt(np.sum(np.var(y, axis=0)))
        width = float(np.sqrt(np.sum(self.camera.kernel.std[: self.axes] ** 2)))
        return bool(spread > self.SIGNED_STREAK * width)

    def _predict_tones(self, x_from: np.ndarray, P_from: np.ndarray | None) -> None:
        """The frequencies' part of the prediction from ``x_from`` (covariance ``P_from``) to
        the coming prior ``x_next`` (the section's comment): the phase diffusion added to
        ``P_next`` along each tone's phase and the frequencies' random walk;
        :attr:`tone_gain` for the period on from ``x_from``."""
        from .disturbance_model import phase_diffusion

        Ts = self.timing.tf * self.timing.frame_steps
        Pff = np.diag(self.tone_frequency_cov)
        if P_from is not None:
            # the estimate from x(j, 0) is used from the frame's delivery (after its exposure)
            # until the next one's: the mean of E[cos(delta(t))] over that stretch
            _, _, var = self.tone_phases(x_from, P_from)
            t = self.timing.tf * self.timing.exposure_steps + np.linspace(0.0, Ts, 5)[:, None]
            var_t = var.reshape(-1) + phase_diffusion(Pff, t)
            self.tone_gain = np.exp(-0.5 * np.maximum(var_t, 0.0)).mean(axis=0).reshape(self._tone_f0.shape)
        # the phase diffuses only after a frame that told its sign: once the loop cancels the
        # tones the frames are blind to it, and a diffusing phase would wander off unseen
        dvar = phase_diffusion(Pff, Ts) if self._tone_signed else np.zeros_like(Pff)
        if self.P_next is not None and self.x_next is not None and np.any(dvar > 0):
            idx = self.disturbance_index.reshape(self.axes, -1)
            m = self._tone_f0.shape[1]
            d = np.asarray(self.x_next, float)[idx]
            I, Q = d[:, 0:2 * m:2].reshape(-1), d[:, 1:2 * m:2].reshape(-1)
            rows = np.stack([idx[:, 0:2 * m:2].reshape(-1), idx[:, 1:2 * m:2].reshape(-1)], axis=1)  # (nf, 2)
            tau = np.stack([Q, -I], axis=1)  # d(I, Q)/d phi per tone
            dP = np.zeros_like(self.P_next)
            dP[rows[:, :, None], rows[:, None, :]] = tau[:, :, None] * tau[:, None, :] * dvar[:, None, None]
            self._add_prior_cov(dP)
        self.tone_frequency_cov = self.tone_frequency_cov + self._tone_walk

    # frames --------------------------------------------------------------------------------
    def _stays_on_sensor(self, x: np.ndarray, us: np.ndarray) -> bool:
        """Whether the spot of x(j, 0) stays on the sensor over the exposure (a sanity check:
        a frame with a spot cannot come from a state that puts it elsewhere)."""
        return self._path_on_sensor(self.lifted.exposure_outputs(x, us))

    def _path_on_sensor(self, y: np.ndarray) -> bool:
        """Whether the spot stays on the sensor along exposed outputs y (Ne, axes)."""
        lo, hi = self._output_range
        if y.shape[-1] == 1:  # one axis: scalar bounds (this runs on every update)
            return bool(lo[0] <= y.min() and y.max() <= hi[0])
        return bool((y.min(axis=0) >= lo).all() and (y.max(axis=0) <= hi).all())

    @cached_property
    def _baseline(self) -> np.ndarray | float:
        """The camera model's frame without a spot as the ADC delivers it (clipped at full
        scale: a pixel the known light saturates reads full scale, and holds no spot);
        computed once (the camera is fixed at construction)."""
        base = self.camera.baseline
        sat = self.camera.saturation
        return np.minimum(base, sat) if np.ndim(base) else min(base, sat)

    def _possible_range(self) -> tuple[float, float]:
        """The pixel values a camera of the model can deliver (see IMPOSSIBLE_PIXEL_FACTOR)."""
        cam = self.camera
        if cam.bits is not None:
            return 0.0, cam.saturation
        base = np.asarray(cam.baseline, dtype=float)
        spot = cam.kernel.peak * self.timing.tf * self.timing.exposure_steps
        top = float(base.max()) + spot
        sigma = float(np.sqrt(pixel_variance(top, read_noise=cam.read_noise, gain=cam.gain)))
        reach = IMPOSSIBLE_PIXEL_FACTOR * (spot + 20.0 * sigma + 1.0)
        return float(base.min()) - reach, float(base.max()) + reach

    def _inspect_frame(self, Y: np.ndarray) -> tuple[np.ndarray, int, str | None, bool]:
        """One pass over a frame: ``(Y, masked, empty, spot)``.

        Non-finite and impossible pixels set to NaN and counted (``masked``); ``empty`` says
        why the frame carries no position (None when it may); ``spot``: its brightest pixel
        stands out of the noise (a spot at rest peaks at ``a Ne Tf``; a streak spreads it,
        never below half of one step's worth ``a Tf``, nor within six noise sigmas).
        """
        lo, hi = self._pixel_range
        sat = self._saturation
        mx, mn = Y.max(), Y.min()
        # a frame whose range is below the spike bound has no spike (NaN: the slow path)
        spikes = self._spikes(Y) if not float(mx) - float(mn) <= self._spike_bound else None
        if lo <= mn and mx <= hi and self._dead is None and spikes is None:  # the common case
            if sat is not None and mx >= sat:
                full = int(np.count_nonzero(Y >= sat))
                if full > SATURATED_FRACTION * Y.size:
                    return Y, 0, f"frame saturated ({full} of {Y.size} informative pixels at full scale)", False
            brightest = mx - self._baseline if not np.ndim(self._baseline) else (Y - self._baseline).max()
            return Y, 0, None, bool(brightest > self._spot_threshold)
        ok = (Y >= lo) & (Y <= hi)  # NaN compares False
        if spikes is not None:
            ok &= ~spikes
        masked = Y.size - int(np.count_nonzero(ok))
        if masked:
            Y = np.where(ok, Y, np.nan)
        informative = Y.size - masked
        if self._dead is not None:  # pixels the known light saturates hold nothing
            informative = int(np.count_nonzero(ok & ~self._dead))
        if informative == 0:
            return Y, masked, "no informative pixel (all NaN, impossible or saturated by known light)", False
        if sat is not None:
            full = int(np.count_nonzero(Y >= sat))
            if self._dead is not None:
                full = int(np.count_nonzero((Y >= sat) & ~self._dead))
            if full > SATURATED_FRACTION * informative:
                return Y, masked, f"frame saturated ({full} of {informative} informative pixels at full scale)", False
        with np.errstate(invalid="ignore"):
            excess = Y - self._baseline
            brightest = np.fmax.reduce(excess, axis=None) if masked else excess.max()
        return Y, masked, None, bool(brightest > self._spot_threshold)

    def _spikes(self, Y: np.ndarray) -> np.ndarray | None:
        """Pixels that stand above every neighbour by more than any light the optics can
        put there (hot pixels, cosmic-ray hits), or None when there are none.

        A spot of width sigma peaks above its neighbours by at most
        ``a Ne Tf (1 - exp(-1 / (2 sigma^2)))`` (a streak, a sum of such spots, by less); the
        bound adds ten noise sigmas of a pixel difference (:data:`SPIKE_NOISE_SIGMAS`).
        """
        H, W = Y.shape
        if H == 1 and W > 2:  # the row sensor: inner pixels against both neighbours, cheaply
            r = Y[0]
            inner = r[1:-1] - np.maximum(r[:-2], r[2:])
            if not inner.max() > self._spike_bound and not (
                r[0] - r[1] > self._spike_bound or r[-1] - r[-2] > self._spike_bound
            ):
                return None
        nb = np.full(Y.shape, -np.inf)
        if W > 1:
            nb[:, 1:] = Y[:, :-1]
            np.maximum(nb[:, :-1], Y[:, 1:], out=nb[:, :-1])
        if H > 1:
            np.maximum(nb[1:], Y[:-1], out=nb[1:])
            np.maximum(nb[:-1], Y[1:], out=nb[:-1])
        with np.errstate(invalid="ignore"):
            spike = (Y - nb) > self._spike_bound  # NaN: not a spike (it is masked anyway)
        return spike if spike.any() else None

    def signal(self, Y: np.ndarray) -> np.ndarray:
        """The spot's light: the frame less the known background (and the camera model's stray
        light, if it has one: known stray light is background, clipped at the ADC's full
        scale), NaN pixels set to zero."""
        S = np.asarray(Y, dtype=float) - self._baseline
        return np.where(np.isfinite(S), S, 0.0)

    def noise_std(self) -> float:
        """Per-pixel noise standard deviation at the background level (counts):
        :func:`blur_env.noise.pixel_variance` of the camera's background."""
        cam = self.camera
        var = pixel_variance(cam.background, read_noise=cam.read_noise, gain=cam.gain, bits=cam.bits)
        return float(np.sqrt(max(float(var), 1e-12)))

    # validation ------------------------------------------------------------------------------
    def _image(self, image) -> np.ndarray:
        Y = np.asarray(image)
        if Y.dtype.kind not in "fiu" or Y.dtype == bool:
            raise InvalidInputError(f"image must be a real numeric array, got dtype {Y.dtype}")
        if Y.shape != self.camera.shape:
            raise ValueError(f"image must have shape {self.camera.shape}, got {Y.shape}")
        return Y.astype(float)

    def _inputs(self, inputs) -> np.ndarray:
        u = _float_array("inputs", inputs)
        N = self.timing.frame_steps
        if u.ndim == 1 and self.axes == 1:
            u = u[:, None]
        if u.shape != (N, self.axes):
            raise ValueError(
                f"inputs must have shape (N, axes) = ({N}, {self.axes}) for one frame period, "
                f"got {u.shape}"
            )
        if not np.abs(u).max(initial=0.0) <= MAX_INPUT:  # also False for NaN
            if not np.isfinite(u).all():
                raise ValueError("inputs must be finite (got NaN or inf)")
            raise ValueError(f"inputs must be at most {MAX_INPUT:g} in magnitude, got {np.abs(u).max():.3g}")
        return u

    def check_state(self, name: str, x) -> np.ndarray:
        """``x`` as a finite (nx,) state whose outputs stay within float range, or an error
        naming ``name``.

        Raises:
            InvalidInputError: not real numbers; ValueError: the wrong shape or not finite.
        """
        v = _float_array(name, x)
        if v.shape != (self.nx,):
            raise ValueError(f"{name} must have shape ({self.nx},), got {np.shape(x)}")
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be finite, got {v.tolist()}")
        with np.errstate(all="ignore"):
            y = self.lifted.O @ v
        if not np.all(np.abs(y) < 1e15):
            raise ValueError(
                f"{name} puts the spot at outputs of order {float(np.max(np.abs(y))):.3g} px: "
                f"not a state of this sensor, got {v.tolist()}"
            )
        return v

    def _cov(self, name: str, P) -> np.ndarray:
        M = _float_array(name, P)
        if M.shape != (self.nx, self.nx):
            raise ValueError(f"{name} must be a ({self.nx}, {self.nx}) matrix, got shape {M.shape}: {_brief(P)}")
        if not np.all(np.isfinite(M)):
            raise ValueError(f"{name} must be finite, got {_brief(P)}")
        scale = max(float(np.abs(M).max()), 1e-300)
        if not np.allclose(M, M.T, rtol=1e-9, atol=1e-12 * scale):
            raise ValueError(f"{name} must be symmetric, got {M.tolist()}")
        if np.linalg.eigvalsh(0.5 * (M + M.T)).min() < -1e-9 * scale:
            raise ValueError(f"{name} must be positive semi-definite, got {M.tolist()}")
        with np.errstate(all="ignore"):
            spread = np.einsum("ain,nm,aim->ai", self.lifted.O, M, self.lifted.O)
        if not np.all(spread < 1e24):  # an output spread of 1e12 px: no sensor's covariance
            raise ValueError(
                f"{name} spreads the spot over {float(np.sqrt(np.max(spread))):.3g} px: not a "
                f"covariance of this sensor, got {M.tolist()}"
            )
        return 0.5 * (M + M.T)


def choice(name: str, value, options: tuple) -> Any:
    """``value`` if it is one of ``options``: InvalidInputError for a value of another type
    than the options', ValueError for one of the right type not among them."""
    wanted = " or ".join(repr(o) for o in options)
    if type(value) not in {type(o) for o in options}:
        raise InvalidInputError(f"{name} must be {wanted}, got {value!r}")
    if value in options:
        return value
    raise ValueError(f"{name} must be {wanted}, got {value!r}")


def _brief(value) -> str:
    """A value for an error message: arrays by shape and a few entries."""
    if isinstance(value, np.ndarray) and value.size > 6:
        return f"array of shape {value.shape}, dtype {value.dtype}: {np.array2string(value.ravel()[:4])[:-1]} ...]"
    text = repr(value)
    return text if len(text) <= 120 else text[:117] + "..."


def _float_array(name: str, value) -> np.ndarray:
    """``value`` as a float array of real numbers, or an InvalidInputError naming ``name``
    (a complex, bool or string value is refused, not cast)."""
    try:
        a = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be numeric, got {_brief(value)}") from exc
    if a.dtype.kind not in "fiu":
        raise InvalidInputError(f"{name} must be real numbers, got {_brief(value)} (dtype {a.dtype})")
    return a.astype(float)


def drive(steps):
    """Run an update generator (:meth:`Estimator.update_steps`), serving each solve it
    yields (or each of a list, in order) with its own ``solve()``; an exception from a solve
    is raised inside the generator, where the correction's own handling sees it. Returns
    the generator's value."""
    try:
        request = next(steps)
        while True:
            try:
                result = [r.solve() for r in request] if isinstance(request, list) else request.solve()
            except BaseException as exc:  # noqa: BLE001 (re-raised inside the generator)
                request = steps.throw(exc)
            else:
                request = steps.send(result)
    except StopIteration as done:
        return done.value
