"""Online adaptation: the IBE on a plant and kernel re-identified from its own recent frames.

:class:`Adaptive` is an :class:`~estimators.core.base.Estimator` that runs an
:class:`~estimators.ibe.IBE` on every frame and, every ``every`` frames, identifies the plant
(per axis the natural frequency, damping ratio and DC gain, :mod:`estimators.sysid.model`)
and the kernel's brightness and width (``kernel="scale"``) from the last ``window`` frames,
then swaps the identified model into the IBE: its plant, and its camera's kernel, the
nominal's scaled by the tracked factors. The IBE's own nuisance (``IBE(nuisance=...)``)
follows the spot from frame to frame about that kernel: anchored at it while its frames
cannot tell them apart (:data:`~estimators.ibe.estimator.ANCHOR_SIGMAS`), so that the
window's kernel, fitted on many frames jointly with the plant, is the one the states are
conditioned on; a kernel left to the anchored nuisance alone would be held at the nominal
while it drifts, and its misfit put down to the path.

The parameters ``theta`` (all axes, in :data:`~estimators.sysid.model.PLANT_PARAMETERS`
order per axis, then the kernel's log factors ``[log f, log s]``, ``[log f, log sx, log sy]``
on a 2-D sensor, about the nominal kernel) and their drift rate ``r`` per frame are a
Kalman filter's state ``s = [theta; r]`` (the kernel's prior and walk are the IBE's
nuisance's, its rate's prior ``kernel_rate_std``; the plant's scale ``|theta_0|`` is 1 for
the kernel's logs). From frame to frame::

    theta(j+1) = theta(j) + r(j) + w(j)     w ~ N(0, diag((walk |theta_0|)^2))
    r(j+1) = r(j) + v(j)                    v ~ N(0, diag((rate_walk |theta_0|)^2))

(an integrated random walk: a slowly varying plant is tracked, a steady drift without lag;
``rate_std = rate_walk = 0``: no rate, a plain random walk). A re-identification is a
measurement: the window's maximum-likelihood fit (:func:`~estimators.sysid.identify.identify`,
started from the current model and from the IBE's own a posteriori states of the window's
frames) gives ``theta_w`` with its Fisher covariance ``R`` (the states marginalized; the
kernel's logs are the fit's factors' about the IBE's current kernel plus that kernel's own),
the parameters at the window's centre, ``d = (window + 1) / 2`` frames before the coming
one::

    H = [I, -d I]       nu = theta_w - H s        S = H P H^T + c R        K = P H^T S^-1
    s <- s + K nu       P <- (I - K H) P (I - K H)^T + K c R K^T    (Joseph's form)

the Laplace approximation of the posterior of the prior times the window's likelihood.
``c = max(1, window / every)`` counts each frame's information once although overlapping
windows see it ``window / every`` times. A window whose plant fit is far from the model
(``nu^T S^-1 nu`` of the plant's parameters beyond the ``gate`` quantile of the chi-square
distribution with as many degrees of freedom: a local minimum, a window that does not show
the plant; the kernel's part is not gated, a spot that moved faster than its walk and rate
allow is taken as the window measured it),
or whose fit fails or leaves a parameter undetermined or at its bound (the window does not
show the plant: :class:`~estimators.sysid.identify.IdentificationWarning`'s problems), is
refused: a noisy window does not throw the model away.

The swap keeps the state estimate: the new IBE takes over every quantity the old one
carried from frame to frame (the prior of the coming frame, the background, the
nuisance with its hold and anchor, the tracking: :meth:`~estimators.ibe.IBE.take_over`,
the nuisance re-expressed about the new kernel and anchored there again); only the model
it predicts and renders with changes, from the coming frame on (the states' coordinates are
the nominal's for every ``theta``, :mod:`estimators.sysid.model`; the background's knots
stay the nominal kernel's, ``background_spacing``).
With a drift rate the model is swapped on every frame, to the parameters predicted for it.
The model's own uncertainty enters the process noise (``inflate``): to first order the
next frame's start ``As(theta) x + Bs(theta) us`` has the added covariance::

    Q_theta = sum_pq P_pq dF_p M dF_q^T       dF_p = [dAs/dtheta_p, dBs/dtheta_p]

with ``M = E[z z^T]``, ``z = [x(j, 0); us(j)]``, the window's mean over its states and inputs
(before any window: the state's prior ``P0`` and no input). The IBE runs with
``Q + Q_theta``: a model known to 5 % trusts its prediction less than an exact one.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections import deque
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from blur_env.camera import Camera
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.kernel import Kernel
from blur_env.plant import Plant
from blur_env.timing import Timing
from blur_env.validation import flag, integer, number

from ..core.base import Estimator
from ..ibe import IBE
from ..ibe.settings import NuisanceSettings
from ..recording.archive import Recording
from .identify import NOT_SHOWN, IdentificationWarning, _kernel_names, _process_noise, identify
from .model import PLANT_PARAMETERS, AxisModel, axis_sensitivity
from .result import Identification

__all__ = ["AdaptationSettings", "Adaptive", "fuse", "model_noise"]

#: Largest ``every`` and ``window`` (frames): a window's fit costs time and memory linearly.
MAX_WINDOW = 1000
#: Largest relative prior standard deviation and walk of a parameter.
MAX_RELATIVE_STD = 10.0
#: The window fit's kernels :class:`Adaptive` tracks: the brightness and width, or none.
ADAPTED_KERNELS = ("scale", None)
#: What a window's fit may raise from its numerics: the window is then refused.
_FIT_FAILURES = (ValueError, ArithmeticError, np.linalg.LinAlgError)

def _triple(name: str, value, *, positive: bool) -> tuple[float, float, float]:
    """A number, or one per parameter ``(natural_frequency, damping, gain)``, as a triple."""
    values = value if isinstance(value, (tuple, list)) else (value,) * 3
    if len(values) != 3:
        raise InvalidValueError(f"AdaptationSettings.{name} must be a number or 3 numbers "
                                f"{PLANT_PARAMETERS}, got {value!r}", f"AdaptationSettings.{name}")
    return tuple(number(f"AdaptationSettings.{name}", v, positive=positive, nonnegative=not positive,
                        limit=MAX_RELATIVE_STD) for v in values)


@dataclass(frozen=True)
class AdaptationSettings:
    """How :class:`Adaptive` re-identifies the plant (module docstring).

    Attributes:
        every: frames between re-identifications (default 10).
        window: frames each re-identification fits, the newest (default 20; at least 2).
        prior_std: the nominal parameters' prior standard deviation relative to their
            values, one number or one per parameter ``(natural_frequency, damping, gain)``
            (default ``(0.1, 0.5, 0.2)``: a lab's model within 10 % in frequency).
        walk: the parameters' random walk per frame relative to their nominal values, one
            number or a triple (default ``(5e-5, 5e-4, 5e-5)``: 0.09 % in frequency over 300
            frames).
        rate_std: the prior standard deviation of the drift rate per frame relative to the
            nominal values, a number or a triple (default 1e-3: up to 30 % over 300 frames);
            0 with ``rate_walk`` 0: no drift rate.
        rate_walk: the drift rate's random walk per frame (relative; default 0: a steady
            drift).
        process_noise: the window fit's ``process_noise`` (:func:`~estimators.sysid.identify.identify`;
            default 1e-4 times the IBE's ``Q``: the mirror's own motion between frames, as a
            world without disturbance has it; 1 or None, the IBE's ``Q``, under a disturbance).
        kernel: the window fit's kernel: ``"scale"`` (default: its brightness and width
            free about the IBE's current estimate, and tracked: module docstring) or None
            (held at it; the IBE's nuisance alone follows the kernel).
        kernel_rate_std: the prior standard deviation of the kernel's drift per frame, in
            log units (default 1e-3: up to 30 % over 300 frames; 0: no drift rate of the
            kernel). Its prior and random walk are the IBE's nuisance's
            (:class:`~estimators.ibe.settings.NuisanceSettings`).
        gate: the chi-square quantile beyond which a window's plant fit is refused
            (default 0.999; None: never refused).
        inflate: add the model's uncertainty to the IBE's process noise (default True).
        max_iter: Levenberg-Marquardt iterations of a window's fit (default 20).

    Raises:
        InvalidInputError: a field of the wrong kind.
        InvalidValueError: a field out of range (``every`` or ``window`` outside
            1..1000 and 2..1000, a negative walk, a ``gate`` outside (0, 1)).
    """

    every: int = 10
    window: int = 20
    prior_std: float | tuple[float, float, float] = (0.1, 0.5, 0.2)
    walk: float | tuple[float, float, float] = (5e-5, 5e-4, 5e-5)
    rate_std: float | tuple[float, float, float] = 1e-3
    rate_walk: float | tuple[float, float, float] = 0.0
    process_noise: object = 1e-4
    kernel: str | None = "scale"
    kernel_rate_std: float = 1e-3
    gate: float | None = 0.999
    inflate: bool = True
    max_iter: int = 20

    def __post_init__(self) -> None:
        name = "AdaptationSettings."
        object.__setattr__(self, "every", integer(name + "every", self.every, 1, MAX_WINDOW))
        object.__setattr__(self, "window", integer(name + "window", self.window, 2, MAX_WINDOW))
        object.__setattr__(self, "prior_std", _triple("prior_std", self.prior_std, positive=True))
        for field in ("walk", "rate_std", "rate_walk"):
            object.__setattr__(self, field, _triple(field, getattr(self, field), positive=False))
        if self.kernel not in ADAPTED_KERNELS:
            raise InvalidValueError(f"{name}kernel must be 'scale' or None, got {self.kernel!r}", name + "kernel")
        object.__setattr__(self, "kernel_rate_std", number(name + "kernel_rate_std", self.kernel_rate_std,
                                                           nonnegative=True, limit=MAX_RELATIVE_STD))
        if self.gate is not None:
            gate = number(name + "gate", self.gate, positive=True)
            if not gate < 1.0:
                raise InvalidValueError(f"{name}gate must be in (0, 1) or None, got {self.gate!r}", name + "gate")
            object.__setattr__(self, "gate", gate)
        object.__setattr__(self, "inflate", flag(name + "inflate", self.inflate))
        object.__setattr__(self, "max_iter", integer(name + "max_iter", self.max_iter, 1, 10_000))


def fuse(state: np.ndarray, P: np.ndarray, measured: np.ndarray, R: np.ndarray, gate: float | None,
         H: np.ndarray | None = None, gated: int | None = None) -> tuple[np.ndarray, np.ndarray, float, bool]:
    """The Kalman update of the parameters' state with a window's fit (module docstring).

    Args:
        state: (q,) the prior mean; P: (q, q) its covariance.
        measured: (p,) the window's fit; R: (p, p) its covariance.
        gate: the chi-square quantile beyond which the fit is refused (None: never).
        H: (p, q) what the fit measures of the state (None: the identity, ``p = q``).
        gated: the first ``gated`` components of the fit are the gate's (None: all): their
            innovation's ``nu_g^T S_gg^-1 nu_g``, chi-square with ``gated`` degrees of freedom.

    Returns:
        ``(state, P, d2, accepted)``: the posterior (the prior where refused), the
        normalized innovation squared of the gated components and whether it was used.
    """
    H = np.eye(len(state)) if H is None else H
    nu = measured - H @ state
    S = H @ P @ H.T + R
    g = len(nu) if gated is None else gated
    d2 = float(nu[:g] @ np.linalg.solve(S[:g, :g], nu[:g]))
    if not np.isfinite(d2) or (gate is not None and d2 > chi2.ppf(gate, g)):
        return state, P, d2, False
    K = np.linalg.solve(S, H @ P).T  # P H^T S^-1 (S, P symmetric)
    I_KH = np.eye(len(state)) - K @ H
    P_new = I_KH @ P @ I_KH.T + K @ R @ K.T
    return state + K @ nu, 0.5 * (P_new + P_new.T), d2, True


def model_noise(models: list[AxisModel], theta: np.ndarray, P: np.ndarray, timing: Timing,
                M: np.ndarray) -> np.ndarray:
    """``Q_theta``, the next frame start's covariance from the parameters' (module docstring).

    Args:
        models: the axes' parametrizations; theta: (3 axes,) the parameters; P: their
            covariance.
        timing: the frames' timing.
        M: (nx + N axes, nx + N axes) the second moment of ``z = [x(j, 0); vec(us(j))]``
            (the inputs axis by axis, each its N steps).

    Returns:
        (nx, nx) symmetric positive semi-definite.
    """
    p, n, N = len(PLANT_PARAMETERS), models[0].nominal.n, timing.frame_steps
    nx = n * len(models)
    dF = np.zeros((len(theta), nx, nx + N * len(models)))
    for a, model in enumerate(models):  # axes, not steps
        sens = axis_sensitivity(model, theta[a * p:(a + 1) * p], timing)
        rows, cols = slice(a * n, (a + 1) * n), slice(a * p, (a + 1) * p)
        dF[cols, rows, a * n:(a + 1) * n] = sens.dAs
        dF[cols, rows, nx + a * N:nx + (a + 1) * N] = sens.dBs
    Q = np.einsum("pij,jk,qlk,pq->il", dF, M, dF, P, optimize=True)
    return 0.5 * (Q + Q.T)


def _delegate(name: str, doc: str) -> property:
    """A read-only attribute of the IBE that runs inside."""
    return property(lambda self: getattr(self._inner, name), doc=doc)


class _Window:
    """The newest frames, their committed inputs and the IBE's x(j, 0) of them, and the
    IBE's background at the newest (what a window's fit needs)."""

    def __init__(self, size: int):
        self.frames: deque = deque(maxlen=size)
        self.inputs: deque = deque(maxlen=size)
        self.states: deque = deque(maxlen=size)
        self.background: np.ndarray | None = None
        self.since = 0  # frames since the last re-identification (or the start)

    def clear(self) -> None:
        for d in (self.frames, self.inputs, self.states):
            d.clear()
        self.background = None

    def add(self, frame: np.ndarray, inputs: np.ndarray, state: np.ndarray, background) -> None:
        self.frames.append(frame)
        self.inputs.append(inputs)
        self.states.append(state)
        self.background = background
        self.since += 1

    def second_moment(self) -> np.ndarray:
        """``mean z z^T`` of ``z = [x(j, 0); vec(us(j))]`` (inputs axis by axis) over the window."""
        U = np.stack(list(self.inputs))  # (J, N, axes)
        Z = np.concatenate([np.stack(list(self.states)), U.transpose(0, 2, 1).reshape(len(U), -1)], axis=1)
        return Z.T @ Z / len(Z)


class Adaptive(Estimator):
    """The IBE on a plant identified online from its own frames (see the module docstring).

    Args:
        plant: the nominal plant, one or one per axis (second order, as
            :class:`~estimators.sysid.model.AxisModel` takes it).
        timing: the timing, as every estimator's.
        camera: the camera, as every estimator's.
        axes: 1 or 2, as every estimator's.
        adaptation: an :class:`AdaptationSettings` (None: its defaults).
        **options: the inner IBE's keyword arguments (``background``, ``nuisance``, ``Q``,
            ``horizon``, ...; not ``disturbance``: the identified plant has no disturbance
            states).

    Attributes:
        x_prior, P_prior, x_post, P_post, x_next, P_next, frame, diagnostics: the inner
            IBE's (:class:`~estimators.core.base.Estimator`); every update's
            ``diagnostics.extra`` holds ``plant`` (the parameters, :attr:`names` order),
            ``plant_std``, and ``adapted`` (a window's fit was used before this frame), with
            the window's ``nis`` where one was tried.
        names: the plant parameters' names (``axis{a}.natural_frequency``, ``.damping``,
            ``.gain``); kernel_names: the kernel's tracked log factors'
            (``kernel.log_brightness``, ``kernel.log_width`` or ``.log_width_x`` and
            ``.log_width_y``; none with ``kernel=None``).
        theta, theta_cov: the plant parameters' current estimate and covariance; rate: their
            drift per frame. kernel_log, kernel_log_cov: the kernel's; kernel: the kernel
            model of the coming frame (the nominal's scaled). Every update's
            ``diagnostics.extra`` also holds ``kernel_log`` and ``kernel_log_std``.
        params, std: name -> value and name -> standard deviation.
        plants: the current plants (those the inner IBE runs on).
        ibe: the inner IBE (read it: the estimator replaces it at every swap).
        identification: the last window's :class:`~estimators.sysid.result.Identification`
            (None before one).
        adaptations, refusals: windows used and refused.

    Raises:
        InvalidInputError: ``adaptation`` is not an AdaptationSettings, or a model or option
            of the wrong kind (as the IBE's).
        InvalidValueError: a ``disturbance`` option, a plant the parametrization cannot
            take, or the settings' ``process_noise`` not a positive factor or a positive
            definite (nx, nx) matrix (``identify: process_noise``); ValueError: an IBE option
            out of range.
    """

    def __init__(self, plant: Plant | list | None = None, timing: Timing | None = None, camera: Camera | None = None,
                 axes: int = 1, *, adaptation: AdaptationSettings | None = None, **options):
        if adaptation is None:
            adaptation = AdaptationSettings()
        if not isinstance(adaptation, AdaptationSettings):
            raise InvalidInputError(f"adaptation must be an AdaptationSettings or None, got {adaptation!r}",
                                    "adaptation")
        if options.get("disturbance") is not None:
            raise InvalidValueError("Adaptive: the disturbance option is not supported (the identified plant "
                                    "has no disturbance states)", "disturbance")
        self.settings = adaptation
        first = IBE(plant, timing, camera, axes, **options)  # checks the model and the options
        _process_noise(adaptation.process_noise, first.Q)  # the window fit's, checked before any frame
        if first.background is not None and options.get("background_spacing") is None:
            # the nominal kernel's knots, kept as the tracked kernel's width moves (the
            # background's coefficients then mean the same light from one IBE to the next)
            options["background_spacing"] = IBE.default_background_spacing(first.camera.kernel)
        self._options = dict(options)
        self.timing, self.camera, self.axes = first.timing, first.camera, first.axes
        self._models = [AxisModel.from_plant(p, f"plant[{a}]") for a, p in enumerate(first.plants)]
        self.names = tuple(f"axis{a}.{n}" for a in range(self.axes) for n in PLANT_PARAMETERS)
        self._theta0 = np.concatenate([m.theta0 for m in self._models])
        #: the kernel's tracked log factors' names (none with ``kernel=None``), as the window fit's
        self.kernel_names = () if adaptation.kernel is None else tuple(
            n.replace("kernel.", "kernel.log_") for n in _kernel_names(self.camera))
        self._Q_given = options.get("Q") is not None
        self._nominal = first
        self.forget()

    # the model ----------------------------------------------------------------------------
    def forget(self) -> None:
        """Back to the nominal model and its prior, and :meth:`reset`."""
        st, p, k = self.settings, len(self._theta0), len(self.kernel_names)
        q = p + k
        scale = np.abs(self._theta0)
        nuisance = self._nominal.nuisance or NuisanceSettings()  # the kernel's prior and walk
        prior = np.concatenate([np.tile(st.prior_std, self.axes) * scale, _kernel_stds(nuisance.prior_std, k)])
        walk = np.concatenate([np.tile(st.walk, self.axes) * scale, _kernel_stds(nuisance.walk_std, k)])
        rate = np.concatenate([np.tile(st.rate_std, self.axes) * scale, np.full(k, st.kernel_rate_std)])
        rate_walk = np.concatenate([np.tile(st.rate_walk, self.axes) * scale, np.zeros(k)])
        # [theta; kernel; their drift rates per frame]
        self._s = np.concatenate([self._theta0, np.zeros(k), np.zeros(q)])
        self._Ps = np.diag(np.concatenate([prior, rate])) ** 2
        self._walk = np.diag(np.concatenate([walk, rate_walk])) ** 2
        self._F = np.block([[np.eye(q), np.eye(q)], [np.zeros((q, q)), np.eye(q)]])
        self._rate = bool(np.any(np.diag(self._Ps)[q:] > 0) or np.any(np.diag(self._walk)[q:] > 0))
        self.identification = None
        self.adaptations = self.refusals = 0
        self._window = _Window(st.window)
        P0 = self._nominal.P0
        M = np.zeros((self._nominal.nx + self.timing.frame_steps * self.axes,) * 2)
        M[: P0.shape[0], : P0.shape[0]] = P0  # before any window: the state's prior, no input
        self._inner = self._build(M)
        self.reset()

    @property
    def theta(self) -> np.ndarray:
        """The parameters' current estimate (:attr:`names` order), for the coming frame."""
        return self._s[: len(self._theta0)].copy()

    @property
    def theta_cov(self) -> np.ndarray:
        """Their covariance."""
        p = len(self._theta0)
        return self._Ps[:p, :p].copy()

    @property
    def rate(self) -> np.ndarray:
        """The parameters' drift per frame (zeros without a drift rate)."""
        q = len(self._theta0) + len(self.kernel_names)
        return self._s[q:q + len(self._theta0)].copy()

    @property
    def kernel_log(self) -> np.ndarray:
        """The kernel's tracked log factors (:attr:`kernel_names` order: ``log f``, the log
        width or widths) about the nominal camera's kernel, for the coming frame (empty
        with ``kernel=None``)."""
        p = len(self._theta0)
        return self._s[p:p + len(self.kernel_names)].copy()

    @property
    def kernel_log_cov(self) -> np.ndarray:
        """Their covariance."""
        p, k = len(self._theta0), len(self.kernel_names)
        return self._Ps[p:p + k, p:p + k].copy()

    @property
    def kernel(self) -> Kernel:
        """The current kernel model: the nominal camera's scaled by ``exp(kernel_log)``
        (the inner IBE's camera kernel; its nuisance follows the spot about it)."""
        return _scaled(self.camera.kernel, self.kernel_log)

    @property
    def plants(self) -> list[Plant]:
        """The current plants, one per axis."""
        return [m.plant(t) for m, t in zip(self._models, self._split(self.theta))]

    @property
    def params(self) -> dict[str, float]:
        """Parameter name -> current estimate."""
        return dict(zip(self.names, (float(v) for v in self.theta)))

    @property
    def std(self) -> dict[str, float]:
        """Parameter name -> current standard deviation."""
        return dict(zip(self.names, (float(v) for v in np.sqrt(np.diag(self.theta_cov)))))

    @property
    def ibe(self) -> IBE:
        """The inner IBE (replaced at every swap)."""
        return self._inner

    def _split(self, theta: np.ndarray) -> list[np.ndarray]:
        p = len(PLANT_PARAMETERS)
        return [theta[a * p:(a + 1) * p] for a in range(self.axes)]

    def _build(self, M: np.ndarray | None) -> IBE:
        """The IBE of the current parameters (plant and kernel), its ``Q`` inflated by
        ``Q_theta`` of the moment ``M`` (None: the last inflation, as the parameters only
        drifted since)."""
        self._built = self.kernel_log  # the kernel the IBE renders with
        camera = dataclasses.replace(self.camera, kernel=_scaled(self.camera.kernel, self._built))
        kw = dict(self._options, plant=self.plants, timing=self.timing, camera=camera, axes=self.axes)
        if not self.settings.inflate:
            return IBE(**kw)
        if M is not None:
            base = kw["Q"] if self._Q_given else IBE(**kw).Q  # the IBE's own Q of this plant
            self._Q = base + model_noise(self._models, self.theta, self.theta_cov, self.timing, M)
        return IBE(**{**kw, "Q": self._Q})

    def _swap(self, M: np.ndarray | None) -> None:
        """The IBE of the current parameters takes over the state (:meth:`~estimators.ibe.IBE.take_over`)."""
        before = self._built
        new = self._build(M)
        moved = self._built - before
        # no kernel moved: no shift, so the nuisance's anchor stays as the data left it
        shift = _nuisance_shift(moved, new.nn) if self.kernel_names and new.nn and np.any(moved != 0) else None
        new.take_over(self._inner, kernel_shift=shift)
        self._inner = new

    # the Estimator interface ----------------------------------------------------------------
    x_prior = _delegate("x_prior", "The prior the last updated frame was fused with (the inner IBE's).")
    P_prior = _delegate("P_prior", "Its covariance.")
    x_post = _delegate("x_post", "The a posteriori x(j, 0) of the last updated frame.")
    P_post = _delegate("P_post", "Its covariance.")
    x_next = _delegate("x_next", "The a priori x(j+1, 0) of the next frame.")
    P_next = _delegate("P_next", "Its covariance.")
    P = _delegate("P", "The current covariance (filterpy's P).")
    frame = _delegate("frame", "The last frame used (-1 before one).")
    diagnostics = _delegate("diagnostics", "The last update's diagnostics.")
    lifted = _delegate("lifted", "The current model's lifted matrices.")
    nx = _delegate("nx", "The state's size.")
    plant_order = _delegate("plant_order", "The plant's order per axis.")
    disturbance_model = _delegate("disturbance_model", "None (no disturbance states).")
    P0 = _delegate("P0", "The current IBE's P0.")
    Q = _delegate("Q", "The current IBE's process noise (inflated by the model's uncertainty).")
    kernel_estimate = _delegate("kernel_estimate", "The IBE's current kernel (its nuisance's estimate).")
    nuisance_estimate = _delegate("nuisance_estimate", "The IBE's nuisance (mean, cov) in log units.")
    background_image = _delegate("background_image", "The IBE's estimate of the unknown background.")

    def _repr_args(self) -> dict:
        return {"every": self.settings.every, "window": self.settings.window}

    def reset(self, x0=None, P0=None) -> None:
        """Reset the state (the inner IBE's :meth:`~estimators.core.base.Estimator.reset`);
        the identified model is kept (the plant is the world's, not the episode's:
        :meth:`forget` goes back to the nominal), the window starts empty."""
        self._inner.reset(x0, P0)
        self._window.clear()
        self._window.since = 0
        self._open = False

    def update_steps(self, image, inputs):
        """:meth:`~estimators.core.base.Estimator.update_steps`: a due re-identification from
        the window before the frame, then the IBE's update (a generator of its solves)."""
        Y, us = self._image(image), self._inputs(inputs)  # checked before anything changes
        adapted = self._adapt() if self._due() else None
        q = len(self._theta0) + len(self.kernel_names)
        if self._rate and not (adapted and adapted["accepted"]) and np.any(self._s[q:] != 0.0):
            self._swap(None)  # the drift: this frame's parameters
        x_post = yield from self._inner.update_steps(Y, us)
        self._after_update(Y, us, adapted)
        return x_post

    def predict(self, inputs) -> np.ndarray:
        """The IBE's :meth:`~estimators.core.base.Estimator.predict` (a missed frame: in the
        window as a frame of NaN)."""
        us = self._inputs(inputs)
        x = None if self._inner.x_next is None else self._inner.x_next.copy()
        out = self._inner.predict(us)
        self._window.add(np.full(self.camera.shape, np.nan), us, x, self._window.background)
        self._predict_parameters()
        self._open = False
        return out

    def commit_inputs(self, inputs):
        """The IBE's :meth:`~estimators.core.base.Estimator.commit_inputs`; the window keeps
        the committed inputs of its newest period."""
        out = self._inner.commit_inputs(inputs)
        if self._open:
            self._window.inputs[-1] = self._inputs(inputs)
            self._open = False
        return out

    def trajectory(self) -> np.ndarray:
        return self._inner.trajectory()

    def propagate(self, inputs) -> np.ndarray:
        return self._inner.propagate(inputs)

    def check_state(self, name: str, x) -> np.ndarray:
        return self._inner.check_state(name, x)

    def default_P0(self) -> np.ndarray:
        return self._inner.default_P0()

    def measure(self, Y) -> np.ndarray:
        return self._inner.measure(Y)

    # adaptation -----------------------------------------------------------------------------
    def _predict_parameters(self) -> None:
        """One frame on: ``s <- F s``, ``P <- F P F^T + W`` (module docstring)."""
        self._s = self._F @ self._s
        Ps = self._F @ self._Ps @ self._F.T + self._walk
        self._Ps = 0.5 * (Ps + Ps.T)

    def _after_update(self, Y: np.ndarray, us: np.ndarray, adapted: dict | None) -> None:
        inner, window = self._inner, self._window
        if inner.diagnostics.reinitialized or inner.x_post is None:
            window.clear()  # a window across a restart (or before a spot) shows no one trajectory
        else:
            window.add(Y, us, inner.x_post.copy(), inner.background_image)
            self._open = True
        self._predict_parameters()
        extra = inner.diagnostics.extra
        extra["plant"], extra["plant_std"] = self.theta.copy(), np.sqrt(np.diag(self.theta_cov))
        if self.kernel_names:
            extra["kernel_log"], extra["kernel_log_std"] = self.kernel_log, np.sqrt(np.diag(self.kernel_log_cov))
        extra["adapted"] = bool(adapted and adapted["accepted"])
        if adapted is not None:
            extra["adaptation_nis"] = adapted["nis"]
            inner.diagnostics.note(adapted["reason"])

    def _due(self) -> bool:
        w = self._window
        return w.since >= self.settings.every and len(w.frames) >= self.settings.window

    def _adapt(self) -> dict:
        """Fit the window, fuse the fit with the model, swap the model in if it was used."""
        window, s = self._window, self.settings
        window.since = 0
        try:
            with warnings.catch_warnings():  # a poor window is the gate's to judge; its problems go in the reason
                warnings.simplefilter("ignore", IdentificationWarning)
                ident = identify(self._recording(), x0=np.stack(list(window.states)), kernel=s.kernel,
                                 process_noise=s.process_noise, max_iter=s.max_iter)
        except _FIT_FAILURES as exc:
            self.refusals += 1
            return {"accepted": False, "nis": float("nan"), "reason": f"plant fit refused ({exc})"}
        self.identification = ident
        poor = f"; the fit: {'; '.join(ident.problems)}" if ident.problems else ""
        if any(words in problem for problem in ident.problems for words in NOT_SHOWN):
            self.refusals += 1  # a window that does not show the plant says nothing of it
            return {"accepted": False, "nis": float("nan"), "reason": f"plant fit refused ({poor[2:]})"}
        p = len(self._theta0)
        measured, R = self._measurement(ident)
        q = len(measured)
        R = R * max(1.0, s.window / s.every)
        H = np.hstack([np.eye(q), -0.5 * (s.window + 1) * np.eye(q)])  # the window's centre
        # the gate judges the plant's part: a window whose plant fit is far from the model (a
        # local minimum) is refused; the kernel's, fitted robustly on the whole window, is
        # taken even where it moved more than its walk and rate allow
        state, cov, d2, ok = fuse(self._s, self._Ps, measured, R, s.gate, H, gated=p)
        if ok and all(t[0] > 0 and t[1] > 0 for t in self._split(state[:p])):
            self._s, self._Ps = state, cov
            self.adaptations += 1
            self._swap(window.second_moment())
            return {"accepted": True, "nis": d2, "reason": f"plant re-identified (nis {d2:.3g}{poor})"}
        self.refusals += 1
        return {"accepted": False, "nis": d2, "reason": f"plant fit refused (nis {d2:.3g}{poor})"}

    def _measurement(self, ident: Identification) -> tuple[np.ndarray, np.ndarray]:
        """What a window's fit measures of ``[theta; kernel]`` and its covariance: the plant's
        parameters, and the kernel's log factors about the nominal kernel, ``log F`` of the
        fit's factors ``F`` of the window's kernel (the inner IBE's estimate: its camera's
        kernel, ``exp(kernel_log)`` when built, times its nuisance's) plus that kernel's own
        log factors; ``cov(log F) = cov(F) / (F F^T)`` (the fit's delta method undone).

        Raises:
            RuntimeError: the fit's parameters are not :attr:`names` then the kernel's, in
                that order (what the slices read).
        """
        p, k = len(self._theta0), len(self.kernel_names)
        expected = self.names + tuple(n.replace("kernel.log_", "kernel.") for n in self.kernel_names)
        if tuple(ident.names[: p + k]) != expected:  # the order read below: identify's second-order plant
            raise RuntimeError(f"Adaptive: the window's fit has parameters {ident.names[: p + k]}, "
                               f"expected {expected} in that order")
        values, cov = ident.values[: p + k], ident.cov[: p + k, : p + k]
        if not k:
            return values, cov
        nu = self._inner.nuisance_estimate
        own = self._built + (_nuisance_log(nu[0], k) if nu is not None else 0.0)
        factors = values[p:]
        scale = np.concatenate([np.ones(p), 1.0 / factors])
        return np.concatenate([values[:p], own + np.log(factors)]), cov * np.outer(scale, scale)

    def _recording(self) -> Recording:
        """The window as a recording of the current model, the IBE's kernel and background."""
        window = self._window
        camera = dataclasses.replace(self.camera, kernel=self._inner.kernel_estimate)
        camera = _with_background(camera, window.background)
        return Recording(frames=np.stack(list(window.frames)), inputs=np.stack(list(window.inputs)),
                         timing=self.timing, camera=camera, plants=tuple(self.plants))


def _kernel_stds(per_component, k: int) -> np.ndarray:
    """The kernel's ``k`` tracked log factors' standard deviations from the nuisance's
    (``NuisanceSettings.prior_std`` or ``walk_std`` of ``[log f, log s, ...]``)."""
    return per_component(k) if k else np.zeros(0)


def _scaled(kernel: Kernel, log: np.ndarray) -> Kernel:
    """``kernel`` scaled by ``exp(log)`` (``[log f, log s]`` or ``[log f, log sx, log sy]``)."""
    if not len(log):
        return kernel
    width = math.exp(log[1]) if len(log) == 2 else (math.exp(log[1]), math.exp(log[2]))
    return kernel.scaled(math.exp(log[0]), width)


def _nuisance_log(nu: np.ndarray, k: int) -> np.ndarray:
    """An IBE's nuisance ``[log f, log s...]`` as the ``k`` tracked log factors (an
    isotropic width as both widths of a 2-D sensor's fit)."""
    return nu if len(nu) == k else np.array([nu[0], nu[1], nu[1]])


def _nuisance_shift(delta: np.ndarray, nn: int) -> np.ndarray:
    """A change ``delta`` of the tracked log factors as the IBE's ``nn`` nuisance components.

    A 2-D sensor's fit tracks a width per axis (three factors) while the IBE of one mirror
    axis (``axes=1``) frees one isotropic width (``nn = 2``): that width's shift is then the
    mean of the two, ``[d log f, (d log sx + d log sy) / 2]``; the camera the IBE renders
    with is scaled by both, so what the mean leaves of their difference is the nuisance's to
    take up from the data (as a fixed kernel's anisotropy is)."""
    return delta if len(delta) == nn else np.array([delta[0], 0.5 * (delta[1] + delta[2])])


def _with_background(camera: Camera, background: np.ndarray | None) -> Camera:
    """``camera`` with the IBE's estimate of the unknown background as known light: its
    minimum added to the dark level, the rest as stray light (``camera`` as it is without
    an estimate, with stray light of its own, or where the shifted level is no camera's)."""
    if background is None or camera.stray_light is not None:
        return camera
    low = float(np.min(background))
    try:
        return dataclasses.replace(camera, background=camera.background + low, stray_light=background - low)
    except ValueError:
        return camera
