"""The classical baseline: an integrator with lead, notches at known tones, tuned under margins.

The loop an engineer would design with python-control, on the models of
:mod:`~estimators.control.loop_model`, in two places:

- **at the camera rate** (:func:`design_frame_rate`, :class:`FrameRatePolicy`): on the lifted
  frame-rate plant ``M(z)`` from the held command to the frame centroid, which holds the
  exposure's averaging, the read-out delay and the hold;
- **at the fast rate on an estimator's state** (:func:`design_fast_rate`,
  :class:`FastClassicalPolicy`): on the mirror's ZOH model ``P(z)`` at ``Tf``, acting every fast
  step on the estimated output ``C x_hat(k)`` of ``FastStateObservation``.

**The controller** (per axis, from the measured output in px to the normalized action, with
negative feedback ``c = -K(z) m``)::

    K(z) = k  z/(z - 1)  (z - z1)(z - z2) / ((z - p1)(z - p2))  prod_t N_t(z)

an integrator, two lead/lag sections (each of unit gain at DC, ``(1 - p)/(1 - z)``) and a notch
``N_t(z) = (z^2 - 2 cos(theta) z + 1) / (z^2 - 2 r cos(theta) z + r^2)`` (``r`` =
:data:`NOTCH_RADIUS`) at each known tone of the :class:`~estimators.DisturbanceModel` whose
frequency the loop cannot act on: at the camera rate a tone above the Nyquist rate ``1/(2 Ts)``
is seen only as its alias ``|f - round(f Ts) / Ts|`` (``theta = 2 pi f_alias Ts``), which the
loop would chase and so add to the error; the notch keeps the loop off it. A tone whose alias
is DC (a multiple of the frame rate, like the vibration task's 5 Hz at 2.5 frames/s) looks like
an offset in every frame: its notch ``(z - 1)^2 / (z - r)^2`` cancels the integrator, and the
loop has no DC action (offsets and that tone cannot be told apart from the frames). Tones within
the camera's band, and every tone at the fast rate, are left to the loop (a notch there would
stop it rejecting them).

**The tuning**: at the camera rate ``k, z1, p1, z2, p2`` minimize the loop's predicted
mean-square pointing error over an episode (frames :data:`DESIGN_FROM_FRAME` to the env's
``max_frames``) under the disturbance it faces, from the env's random start
(:class:`~estimators.control.loop_model.FrameEpisodeCost`: the periodic loop through the
exposure, the read-out and the hold, with the disturbance's second-order statistics as
states, :func:`~estimators.control.loop_model.disturbance_states`; the disturbance is the
env's own by default, its spectrum as an engineer measures it on the bench, or given). The
tuning thus weighs what the loop can do against what the disturbance is: where the camera can
do little (noise far above its Nyquist rate) it backs off to a low gain (starts at a
hundredth and a thousandth of the usual gain are among its starts) rather than add to the
error. At the fast rate they maximize the closed loop's decay rate ``-ln(rho) / dt`` (``rho``
the spectral radius of the closed loop: its slowest mode). Both subject to a phase margin of
at least ``min_phase_margin`` (45 degrees) at every gain crossover and a gain margin of at
least ``min_gain_margin_db`` (6 dB) at every phase crossover, both ways (a loop that a gain
change of 6 dB up or down destabilizes is refused), by Nelder-Mead from a fixed set of starts
(a short search from each, the best two refined) on a dense frequency grid. The design found
is then verified with ``control.stability_margins`` and the closed loop's poles
(``control.feedback``); a design that does not meet them raises :class:`DesignError` with what
it reached. Its RMS output under white noise at the plant's input, over the open loop's, is
reported with it (``parameters["white_noise_rms_ratio"]``), and at the camera rate the
predicted RMS error with and without the loop (``"predicted_rms_px"``,
``"predicted_rms_px_no_control"``). A design is kept per model (plant, timing, notches,
margins, disturbance, window, start): a process designs each once.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import control
import gymnasium as gym
import numpy as np
from scipy.linalg import LinAlgWarning, solve_discrete_lyapunov
from scipy.optimize import minimize

from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.validation import integer, number

from ..core.base import Estimator
from ..core.disturbance_model import DisturbanceModel
from ..wrappers.single import FastStateObservation
from .baselines import CentroidPolicy
from .loop_model import (
    FrameEpisodeCost,
    disturbance_plant,
    disturbance_states,
    fast_plant,
    frame_plant,
    periodic_loop,
    white_noise_rms,
)
from .policy import Policy

__all__ = [
    "ClassicalDesign",
    "DesignError",
    "FastClassicalPolicy",
    "FrameRatePolicy",
    "design_fast_rate",
    "design_frame_rate",
    "loop_margins",
]

#: The notches' pole radius at the design rate: at the frame rate a width of about
#: ``(1 - r) / (pi Ts)`` = 0.08 Hz.
NOTCH_RADIUS = 0.9
#: The margins a design must meet (the issue's: 45 degrees, 6 dB).
MIN_PHASE_MARGIN = 45.0
MIN_GAIN_MARGIN_DB = 6.0
#: Tones whose alias lies within this fraction of the frame rate of DC count as DC.
_DC_ALIAS = 1e-6
_GRID = 2000  # frequencies of the tuning's margin check
# the tuning's starts: (log10 of the gain relative to 1 / |P(1)|, then the corner frequencies
# of z1, p1, z2, p2 in units of the design rate's Nyquist frequency, negative for a zero or pole
# on the negative real axis): a lead-lag, a lag and a PI with lead, so the optimizer does not
# depend on one guess. At the frame rate the best designs put zeros near -1 (a lag that turns
# the phase at the mirror's aliased resonance); at the fast rate near 1 (corners far below the
# fast Nyquist rate).
_STARTS = {
    "frame": ((-1.0, 0.5, 0.5, 0.5, 0.5), (-1.0, -0.2, 0.6, -0.03, 0.4), (-1.5, 0.05, 0.2, -0.3, 0.7),
              (-0.5, 0.3, -0.6, 0.1, 0.25)),
    "fast": ((-3.5, 1e-3, 3e-2, 5e-3, 1e-1), (-3.0, 2e-3, 6e-2, 1e-2, 2e-1), (-4.0, 5e-4, 1e-2, 3e-3, 5e-2),
             (-2.5, 1e-3, 1e-1, 1e-2, 3e-1)),
}
#: the starts added where the design weighs a disturbance: a loop of a hundredth and a
#: thousandth of the plain starts' gain, so the tuning can back off where the camera can
#: do little against it
_BACK_OFF_STARTS = {"frame": ((-3.0, 0.5, 0.5, 0.5, 0.5), (-2.0, -0.2, 0.6, -0.03, 0.4)), "fast": ()}
#: the tuning's search: this many Nelder-Mead iterations from every start, then the best
#: _REFINED of them run to convergence (at most 500 more)
_ROUGH_ITERATIONS = 150
_REFINED = 2
#: Closed-loop poles within this distance of a notch's pole are the notch's own (the loop
#: leaves them where the notch put them): the decay rate the tuning maximizes leaves them out.
_NOTCH_POLE_DISTANCE = 0.05


def _start_point(corners: tuple) -> np.ndarray:
    """The tanh-parameters of the zeros and poles at the start's corners (``z = +-e^(-pi |c|)``)."""
    zs = np.sign(corners) * np.exp(-np.pi * np.abs(corners))
    return np.arctanh(np.clip(zs, -0.9999, 0.9999))


class DesignError(ValueError):
    """No controller of the structure meets the margins on this loop (the message says what
    the best design reached)."""


@dataclass(frozen=True)
class LoopMargins:
    """Margins of a SISO loop ``L`` (negative feedback, ``1 / (1 + L)``).

    Attributes:
        gain_margin_db: the smallest distance in dB of ``|L|`` from 1 at a phase crossover
            (inf: none), either way.
        phase_margin_deg: the smallest angle from -1 over the gain crossovers (inf: none).
        stability_margin: ``min |1 + L|``, the distance of the Nyquist plot from -1.
        delay_margin_s: the extra delay (s) the loop tolerates, ``min (PM mod 360) / w_c``
            over the gain crossovers (inf: none).
        crossover_hz: the gain crossover frequencies (Hz).
        stable: whether the closed loop is stable.
    """

    gain_margin_db: float
    phase_margin_deg: float
    stability_margin: float
    delay_margin_s: float
    crossover_hz: tuple = ()
    stable: bool = True

    def meets(self, min_phase_margin: float = MIN_PHASE_MARGIN, min_gain_margin_db: float = MIN_GAIN_MARGIN_DB) -> bool:
        """Whether the loop is stable with at least these margins."""
        return self.stable and self.phase_margin_deg >= min_phase_margin and self.gain_margin_db >= min_gain_margin_db

    def to_dict(self) -> dict:
        def f(x):
            return None if not np.isfinite(x) else float(x)

        return {"gain_margin_db": f(self.gain_margin_db), "phase_margin_deg": f(self.phase_margin_deg),
                "stability_margin": f(self.stability_margin), "delay_margin_s": f(self.delay_margin_s),
                "crossover_hz": [float(c) for c in self.crossover_hz], "stable": bool(self.stable)}


def _margin_grid(dt: float) -> np.ndarray:
    """rad/s up to the Nyquist rate: log-spaced over seven decades and linear near the top,
    dense enough that a lightly damped resonance's crossings are resolved."""
    nyq = np.pi / dt
    return np.unique(np.concatenate([np.geomspace(nyq * 1e-7, nyq, 3000), np.linspace(nyq * 1e-3, nyq, 3000)]))[:-1]


def loop_margins(L: control.LTI, closed_loop_poles: np.ndarray | None = None) -> LoopMargins:
    """The margins of the discrete SISO loop ``L`` by ``control.stability_margins``.

    On the loop's frequency response (``control.frd`` on a dense grid to the Nyquist rate:
    the polynomial method loses a lifted loop's crossings to its near-cancelling modes),
    ``stability_margins(..., returnall=True)`` gives every crossover: the gain margin is the
    smallest ``|20 log10 gm|`` over the phase crossovers (either way), the phase margin the
    smallest angle ``|PM|`` from -1 over the gain crossovers, the delay margin ``min (PM mod
    360) / w_c`` (the delay that turns a crossing onto -1; python-control's frequencies are in
    rad/s for a discrete system). Stability from the closed loop's poles
    (``control.feedback(L, 1)`` unless given).

    Args:
        L: the loop (negative feedback), discrete.
        closed_loop_poles: the closed loop's poles when the loop is not ``feedback(L, 1)``
            of an LTI system on its own (a lifted loop); None: computed.
    """
    w = _margin_grid(float(L.dt))
    gm, pm, sm, wpc, wgc, _ = control.stability_margins(control.frd(L, w), returnall=True)
    gm, pm, wgc = (np.atleast_1d(np.asarray(v, float)) for v in (gm, pm, wgc))
    gm = gm[np.isfinite(gm) & (gm > 0)]
    gm_db = float(np.min(np.abs(20 * np.log10(gm)))) if gm.size else np.inf
    keep = np.isfinite(pm) & np.isfinite(wgc) & (wgc > 0)
    pm, wgc = pm[keep], wgc[keep]
    # the angle from -1 at each gain crossover; a delay turns the crossing clockwise, onto -1
    # after (pm mod 360) degrees (a crossing below -180, pm < 0, goes round the circle first)
    pm_deg = float(np.min(np.abs(pm))) if pm.size else np.inf
    delay = float(np.min(np.radians(np.mod(pm, 360.0)) / wgc)) if pm.size else np.inf
    if closed_loop_poles is None:
        closed_loop_poles = control.poles(control.feedback(L, 1))
    stable = bool(np.all(np.abs(closed_loop_poles) < 1.0))
    sm = np.atleast_1d(np.asarray(sm, float))
    return LoopMargins(gm_db, pm_deg, float(np.min(sm)) if sm.size else np.inf, delay,
                       tuple(sorted(float(x) / (2 * np.pi) for x in wgc)), stable)


def _alias(f: float, Ts: float) -> float:
    """The frequency a tone ``f`` shows at in samples every ``Ts``: ``|f - round(f Ts)/Ts|``."""
    return abs(f - round(f * Ts) / Ts)


def notch_frequencies(model: DisturbanceModel | None, dt: float) -> tuple[float, ...]:
    """The frequencies (Hz, at the rate ``1/dt``) the design notches: the aliases of the
    model's tones above the Nyquist rate ``1/(2 dt)``, once each (module docstring)."""
    if model is None:
        return ()
    nyq = 0.5 / dt
    out: list[float] = []
    for f in model.frequencies:
        if f > nyq:
            fa = _alias(float(f), dt)
            fa = 0.0 if fa < _DC_ALIAS / dt else fa
            if not any(abs(fa - g) < _DC_ALIAS / dt for g in out):
                out.append(fa)
    return tuple(out)


def _notch_polys(freqs: tuple[float, ...], dt: float, r: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Numerator and denominator of the notches' product and how many (z - 1) factors of the
    numerator are at DC (to cancel against the integrator)."""
    num, den, dc = np.array([1.0]), np.array([1.0]), 0
    for f in freqs:
        c = np.cos(2 * np.pi * f * dt)
        if f == 0.0:  # (z - 1)^2 / (z - r)^2: one (z - 1) cancels the integrator below
            num, den, dc = np.polymul(num, [1.0, -1.0]), np.polymul(den, [1.0, -2 * r, r * r]), dc + 1
            num = np.polymul(num, [1.0, -1.0])
        else:
            num = np.polymul(num, [1.0, -2 * c, 1.0])
            den = np.polymul(den, [1.0, -2 * r * c, r * r])
    return num, den, dc


@dataclass(frozen=True, eq=False)
class ClassicalDesign:
    """A classical design for one axis (module docstring).

    Attributes:
        controller: ``K(z)`` (``control.TransferFunction``, ``dt`` the design rate) from the
            measured output (px) to the normalized action, with the loop ``c = -K m``.
        plant: the plant it was designed on (``M(z)`` or ``P(z)``).
        margins: the verified :class:`LoopMargins` of ``K P``.
        gain, zeros, poles: ``k``, ``(z1, z2)``, ``(p1, p2)``.
        notches: the notched frequencies (Hz).
        rate: ``"frame"`` or ``"fast"``.
        decay_rate: ``-ln(rho) / dt`` of the closed loop (1/s).
    """

    controller: control.TransferFunction
    plant: control.StateSpace
    margins: LoopMargins
    gain: float
    zeros: tuple
    poles: tuple
    notches: tuple
    rate: str
    decay_rate: float
    parameters: dict = field(default_factory=dict)

    @property
    def loop(self) -> control.LTI:
        """``L = K P``."""
        return self.controller * self.plant

    def state_space(self) -> control.StateSpace:
        """``-K(z)`` as a state-space system: the map from the measurement to the action."""
        return control.ss(-self.controller)

    def to_dict(self) -> dict:
        num, den = (np.asarray(v[0][0], float).ravel().tolist() for v in control.tfdata(self.controller)[:2])
        return {"rate": self.rate, "dt": float(self.controller.dt), "gain": self.gain,
                "zeros": list(self.zeros), "poles": list(self.poles), "notches_hz": list(self.notches),
                "controller_num": num, "controller_den": den, "decay_rate_per_s": self.decay_rate,
                "margins": self.margins.to_dict(), **self.parameters}


class _Tuner:
    """The tuning's objective on a fixed plant and notches (module docstring)."""

    def __init__(self, plant: control.StateSpace, notches: tuple[float, ...], min_pm: float, min_gm_db: float,
                 objective=None):
        self.plant, self.dt = plant, float(plant.dt)
        self.notches = notches
        self.nnum, self.nden, self.dc = _notch_polys(notches, self.dt, NOTCH_RADIUS)
        self.notch_poles = np.roots(self.nden) if len(self.nden) > 1 else np.zeros(0)
        # the fixed factors of K's numerator (z, the notches) and denominator (z - 1, the
        # notches), the DC notch's (z - 1) cancelled against the integrator's once here
        num, den = np.convolve([1.0, 0.0], self.nnum), np.convolve([1.0, -1.0], self.nden)
        for _ in range(self.dc):
            num, den = np.polydiv(num, [1.0, -1.0])[0], np.polydiv(den, [1.0, -1.0])[0]
        self.nnum_z, self.nden_int = num, den
        self.objective = objective
        if objective is not None:  # the loop's mean-square error over the open loop's
            self.J0 = objective(np.zeros(2), np.array([1.0, 0.0]))  # K = 0
        nyq = np.pi / self.dt
        self.w = np.geomspace(nyq * 1e-5, nyq * (1 - 1e-9), _GRID)
        self.z = np.exp(1j * self.w * self.dt)
        self.Pf = np.asarray(plant(self.z)).ravel()
        pn, pd = control.tfdata(control.tf(plant))[:2]
        self.pnum, self.pden = np.asarray(pn[0][0], float), np.asarray(pd[0][0], float)
        self.min_pm, self.min_gm = min_pm, 10 ** (min_gm_db / 20)
        dc = abs(complex(plant(1.0 - 1e-12))) if np.isfinite(abs(complex(plant(1.0 - 1e-12)))) else 1.0
        self.k0 = 1.0 / max(dc, 1e-300)

    def polys(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, tuple, tuple]:
        """``K(z)``'s numerator and denominator for the parameters (log10 gain, z1, p1, z2, p2 as atanh)."""
        k = self.k0 * 10.0 ** theta[0]
        z1, p1, z2, p2 = np.tanh(theta[1:])
        g = k * (1 - p1) * (1 - p2) / ((1 - z1) * (1 - z2))
        # np.convolve, not np.polymul: the same product without polymul's zero trimming,
        # which was half the tuning's time
        num = g * np.convolve(np.convolve([1.0, -z1], [1.0, -z2]), self.nnum_z)
        den = np.convolve(np.convolve([1.0, -p1], [1.0, -p2]), self.nden_int)
        return num, den, k, (float(z1), float(z2)), (float(p1), float(p2))

    def radius(self, num: np.ndarray, den: np.ndarray) -> float:
        """The closed loop's spectral radius, the notches' own poles left out: the roots of
        ``den_K den_P + num_K num_P`` farther than :data:`_NOTCH_POLE_DISTANCE` from them."""
        roots = np.roots(np.polyadd(np.polymul(den, self.pden), np.polymul(num, self.pnum)))
        if self.notch_poles.size and roots.size:
            own = np.min(np.abs(roots[:, None] - self.notch_poles[None]), axis=1) < _NOTCH_POLE_DISTANCE
            roots = roots[~own]
        return float(np.max(np.abs(roots))) if roots.size else 0.0

    def cost(self, theta: np.ndarray) -> float:
        if np.any(np.abs(theta[1:]) > 6.0):  # |z|, |p| < tanh(6) = 1 - 1.2e-5
            return 1e3
        num, den, *_ = self.polys(theta)
        L = np.polyval(num, self.z) / np.polyval(den, self.z) * self.Pf
        rho = self.radius(num, den)
        mag, ph = np.abs(L), np.angle(L)
        gc = np.nonzero(np.diff(np.sign(mag - 1.0)))[0]
        pm = np.min(180.0 - np.abs(np.degrees(ph[gc]))) if gc.size else 180.0
        pc = np.nonzero((np.diff(np.sign(np.imag(L))) != 0) & (np.real(L[:-1]) < 0))[0]
        gm = np.min(np.abs(np.log(mag[pc]))) if pc.size else 10.0
        penalty = max(0.0, self.min_pm + 2.0 - pm) / 10.0 + 5.0 * max(0.0, np.log(self.min_gm) + 0.02 - gm)
        if not rho < 1.0:  # unstable: the way back is towards a smaller spectral radius
            return 10.0 + rho + penalty
        if self.objective is None:
            return np.log(rho) + penalty  # -(the decay per design period)
        J = self.objective(num, den)
        if not np.isfinite(J):
            return 10.0 + penalty
        return float(np.log(J / self.J0)) + penalty  # the predicted mean-square error, relative


_DESIGNS: dict = {}


def _canonical(num: np.ndarray, den: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``-num/den`` (the map from the measurement to the action) in controllable canonical
    form, ``(A, B, C, D)``, without python-control's conversion. The gain sits in ``B``: a
    slow controller mode (the integrator) is then excited as little as the loop's gain says,
    and the loop's covariance stays well scaled at low gain."""
    den = np.asarray(den, float)
    num = -np.asarray(num, float) / den[0]
    den = den / den[0]
    n = len(den) - 1
    num = np.concatenate([np.zeros(n + 1 - len(num)), num])
    D = num[0]
    A = np.zeros((n, n))
    A[0, :] = -den[1:]
    A[1:, :-1] = np.eye(n - 1)
    C = num[1:] - D * den[1:]
    scale = float(np.max(np.abs(C))) or 1.0
    B = np.zeros((n, 1))
    B[0, 0] = scale
    return A, B, (C / scale)[None], np.array([[D]])


def _controller_ss(num: np.ndarray, den: np.ndarray, dt: float) -> control.StateSpace:
    """:func:`_canonical` as a ``control.StateSpace`` at ``dt``."""
    return control.ss(*_canonical(num, den), dt)


def _open_rms(env: gym.Env, axis: int) -> float:
    """The open loop's RMS output under unit white noise at the disturbance input."""
    A, Bw, C, _ = (np.asarray(m, float) for m in control.ssdata(disturbance_plant(env, axis)))
    P = solve_discrete_lyapunov(A, Bw @ Bw.T)
    return float(np.sqrt(C @ P @ C.T)[0, 0])


def _frame_rms_ratio(env: gym.Env, axis: int):
    """``(num, den) -> RMS ratio``: the camera loop's RMS output under white noise at the
    plant's input (:func:`~estimators.control.loop_model.white_noise_rms` of its periodic loop)
    over the open loop's."""
    rms0 = _open_rms(env, axis)
    dt = env.unwrapped.timing.frame_period

    def objective(num, den):
        loop = periodic_loop(env, axis=axis, frame_controller=_controller_ss(num, den, dt))
        return white_noise_rms(loop) / rms0

    return objective


def _fast_rms_ratio(env: gym.Env, axis: int):
    """``(num, den) -> RMS ratio`` of the fast LTI loop ``a = -K(z) y`` (a discrete Lyapunov
    equation of the closed loop) over the open loop's."""
    rms0 = _open_rms(env, axis)
    A, Bw, C, _ = (np.asarray(m, float) for m in control.ssdata(disturbance_plant(env, axis)))
    B = np.asarray(control.ssdata(fast_plant(env, axis))[1], float)
    tf = env.unwrapped.timing.tf

    def objective(num, den):
        Ac, Bc, Cc, Dc = (np.asarray(m, float) for m in control.ssdata(_controller_ss(num, den, tf)))
        nc = Ac.shape[0]
        Acl = np.block([[A + B @ Dc @ C, B @ Cc], [Bc @ C, Ac]])
        Bcl = np.vstack([Bw, np.zeros((nc, 1))])
        Ccl = np.hstack([C, np.zeros((1, nc))])
        if not np.max(np.abs(np.linalg.eigvals(Acl))) < 1.0:
            return np.inf
        with warnings.catch_warnings():  # a slow mode near the unit circle is ill-conditioned, not wrong
            warnings.simplefilter("ignore", LinAlgWarning)
            P = solve_discrete_lyapunov(Acl, Bcl @ Bcl.T)
        return float(np.sqrt(max((Ccl @ P @ Ccl.T)[0, 0], 0.0))) / rms0

    return objective


def _design(plant: control.StateSpace, notches: tuple[float, ...], rate: str, min_pm: float, min_gm_db: float,
            rms_ratio, key_extra: tuple, objective=None) -> ClassicalDesign:
    key = (rate, notches, min_pm, min_gm_db, float(plant.dt), key_extra,
           tuple(np.asarray(m, float).tobytes() for m in control.ssdata(plant)))
    hit = _DESIGNS.get(key)
    if hit is not None:
        return hit
    tuner = _Tuner(plant, notches, min_pm, min_gm_db, objective)
    starts = [np.array([st[0], *_start_point(st[1:])]) for st in _STARTS[rate]]
    if objective is not None:
        # a short search from every start, then the best few refined: most of a long
        # search's gain for half its evaluations (the starts' basins separate early)
        starts += [np.array([st[0], *_start_point(st[1:])]) for st in _BACK_OFF_STARTS[rate]]
        rough = sorted((minimize(tuner.cost, x0, method="Nelder-Mead",
                                 options={"maxiter": _ROUGH_ITERATIONS, "xatol": 1e-4, "fatol": 1e-5})
                        for x0 in starts), key=lambda r: r.fun)
        starts = [r.x for r in rough[:_REFINED]]
    # the decay rate's search runs every start to the end: a deeper search of it finds faster
    # fast-rate loops that meet the margins on the linear model yet, acting on an estimate
    # that jumps at each frame, drive the spot off the sensor (the EKF's, on the drift)
    best = None
    for x0 in starts:
        res = minimize(tuner.cost, x0, method="Nelder-Mead", options={"maxiter": 500, "xatol": 1e-6, "fatol": 1e-9})
        if best is None or res.fun < best.fun:
            best = res
    num, den, k, zeros, poles = tuner.polys(best.x)
    K = control.tf(num, den, tuner.dt)
    L = K * plant
    margins = loop_margins(L)
    if not margins.meets(min_pm, min_gm_db):
        raise DesignError(
            f"no {rate}-rate integrator with lead meets {min_pm:g} degrees and {min_gm_db:g} dB on this loop "
            f"(notches at {list(notches)} Hz): the best reached phase margin "
            f"{margins.phase_margin_deg:.1f} degrees, "
            f"gain margin {margins.gain_margin_db:.1f} dB, stable={margins.stable}")
    rho = tuner.radius(num, den)
    parameters = {"min_phase_margin_deg": min_pm, "min_gain_margin_db": min_gm_db,
                  "white_noise_rms_ratio": float(rms_ratio(num, den))}
    if objective is not None:
        parameters["predicted_rms_px"] = float(np.sqrt(objective(num, den)))
        parameters["predicted_rms_px_no_control"] = float(np.sqrt(tuner.J0))
    out = ClassicalDesign(controller=K, plant=plant, margins=margins, gain=float(k), zeros=zeros, poles=poles,
                          notches=notches, rate=rate, decay_rate=float(-np.log(rho) / tuner.dt),
                          parameters=parameters)
    if len(_DESIGNS) >= 64:
        _DESIGNS.pop(next(iter(_DESIGNS)))
    _DESIGNS[key] = out
    return out


def _frame_episode_objective(env: gym.Env, axis: int, disturbance, frames: int, from_frame: int):
    """``(num, den) -> J``: the camera loop's expected mean-square error (px^2) over frames
    ``from_frame .. frames - 1`` of an episode from the env's random start, under
    ``disturbance`` (:func:`~estimators.control.loop_model.episode_mean_square`)."""
    base = env.unwrapped
    cost = FrameEpisodeCost(env, axis, disturbance_states(disturbance, base.timing.tf), _start_covariance(env, axis),
                            frames, from_frame)

    def objective(num, den):
        return cost(*_canonical(num, den))

    return objective


def _start_covariance(env: gym.Env, axis: int) -> np.ndarray:
    """The second moment of the env's random ``x(0)`` of one axis (its draw before the
    scaling that keeps a rare large start on the sensor)."""
    base = env.unwrapped
    cov = getattr(base, "_init_cov", None)
    return np.zeros((base.n, base.n)) if cov is None else np.asarray(cov[axis], float)


def _model_key(env: gym.Env, axis: int) -> tuple:
    """What the objective depends on beyond the design plant: the disturbance input and the timing."""
    base = env.unwrapped
    return (base.timing, np.asarray(base.plants[axis].Bw, float).tobytes())


def _check_margins(min_phase_margin, min_gain_margin_db) -> tuple[float, float]:
    pm = number("min_phase_margin", min_phase_margin, positive=True)
    gm = number("min_gain_margin_db", min_gain_margin_db, positive=True)
    if pm >= 90.0:
        raise ValueError(f"min_phase_margin must be below 90 degrees, got {min_phase_margin!r}")
    return pm, gm


#: the design's default episode window: the frames it weighs start here (the loop first acts
#: on frame 0's read-out; ``blur-env control``'s steady-state RMS starts at frame 3 too)
DESIGN_FROM_FRAME = 3


def _episode(env: gym.Env, disturbance, frames, from_frame) -> tuple:
    """The design's disturbance and window checked: ``(disturbance, frames, from_frame)``."""
    base = env.unwrapped
    if isinstance(disturbance, str):
        if disturbance != "env":
            raise InvalidValueError(f"disturbance must be 'env', None or a blur_env disturbance, got "
                                    f"{disturbance!r}", "disturbance")
        disturbance = base.disturbance
    disturbance_states(disturbance, base.timing.tf)  # the kind checked here, before any work
    frames = integer("frames", base.max_frames or 30 if frames is None else frames, 2)
    from_frame = integer("from_frame", min(DESIGN_FROM_FRAME, frames - 1) if from_frame is None else from_frame, 0,
                         frames - 1)
    return disturbance, frames, from_frame


def design_frame_rate(env: gym.Env, model: DisturbanceModel | None = None, axis: int = 0, *,
                      disturbance="env", frames: int | None = None, from_frame: int | None = None,
                      min_phase_margin: float = MIN_PHASE_MARGIN,
                      min_gain_margin_db: float = MIN_GAIN_MARGIN_DB) -> ClassicalDesign:
    """The camera-rate design on ``M(z)`` (:func:`~estimators.control.loop_model.frame_plant`).

    The tuning minimizes the loop's predicted mean-square error over an episode under the
    disturbance it faces (the module docstring), within the margins.

    Args:
        env: the env (plant, timing with its exposure and read-out delay, action scale,
            the random start's spread).
        model: the disturbance's known structure: its tones above the camera's Nyquist rate
            are notched at their aliases (None: no notch).
        axis: which axis.
        disturbance: the disturbance whose second-order statistics the design weighs (its
            spectrum, as an engineer measures it on the bench before designing): ``"env"``
            (the default: the env's own), None (none: the start's ringing alone) or a
            ``blur_env`` ``White``, ``Vibration``, ``BandLimited`` or ``Drift``.
        frames: the episode's frames the error is predicted over (None: the env's
            ``max_frames``, 30 without one).
        from_frame: the first frame weighed (None: :data:`DESIGN_FROM_FRAME`).
        min_phase_margin: the phase margin to meet (degrees, below 90).
        min_gain_margin_db: the gain margin to meet (dB).

    Raises:
        DesignError: no design of the structure meets the margins.
        InvalidInputError, ValueError: a margin not a positive number (the phase's below 90),
            ``model`` not a DisturbanceModel, ``disturbance`` not one of those, ``axis`` not
            an axis, ``frames`` below 2 or ``from_frame`` not below it.
    """
    pm, gm = _check_margins(min_phase_margin, min_gain_margin_db)
    if model is not None and not isinstance(model, DisturbanceModel):
        raise InvalidInputError(f"model must be a DisturbanceModel or None, got {model!r}", "model")
    disturbance, frames, from_frame = _episode(env, disturbance, frames, from_frame)
    plant = frame_plant(env, axis)
    dt = float(plant.dt)
    key = (*_model_key(env, axis), repr(disturbance), frames, from_frame,
           _start_covariance(env, axis).tobytes())
    return _design(plant, notch_frequencies(model, dt), "frame", pm, gm, _frame_rms_ratio(env, axis), key,
                   _frame_episode_objective(env, axis, disturbance, frames, from_frame))


def design_fast_rate(env: gym.Env, axis: int = 0, *, min_phase_margin: float = MIN_PHASE_MARGIN,
                     min_gain_margin_db: float = MIN_GAIN_MARGIN_DB) -> ClassicalDesign:
    """The fast-rate design on the mirror's ``P(z)`` at ``Tf``
    (:func:`~estimators.control.loop_model.fast_plant`), for a loop on an estimator's state
    (the estimate taken as the output: the camera's delay is the estimator's to bridge).

    Raises:
        DesignError, InvalidInputError, ValueError: as :func:`design_frame_rate`.
    """
    pm, gm = _check_margins(min_phase_margin, min_gain_margin_db)
    return _design(fast_plant(env, axis), (), "fast", pm, gm, _fast_rms_ratio(env, axis), _model_key(env, axis))


class FrameRatePolicy(CentroidPolicy):
    """The tuned camera loop: :func:`design_frame_rate`'s controller on the frame centroid.

    On each frame with light, per axis ``xc <- A xc + B m``, ``c = C xc + D m`` (the
    state-space form of ``-K(z)``, ``m`` the centroid in px from the rest position); ``c``,
    the normalized action, is held between frames.

    Args:
        env: the env.
        model: the disturbance model whose tones are notched (None: none).
        disturbance: the disturbance the design weighs (:func:`design_frame_rate`; ``"env"``:
            the env's own).
        frames: the episode's frames the design weighs (None: the env's).
        from_frame: the first of them (None: :data:`DESIGN_FROM_FRAME`).
        min_phase_margin: the phase margin the design meets (degrees).
        min_gain_margin_db: the gain margin the design meets (dB).

    Attributes:
        designs: the :class:`ClassicalDesign` per axis.

    Raises:
        DesignError: as :func:`design_frame_rate`.
    """

    name = "frame_rate"

    def __init__(self, env: gym.Env, model: DisturbanceModel | None = None, *, disturbance="env",
                 frames: int | None = None, from_frame: int | None = None,
                 min_phase_margin: float = MIN_PHASE_MARGIN, min_gain_margin_db: float = MIN_GAIN_MARGIN_DB):
        self.designs = tuple(design_frame_rate(env, model, a, disturbance=disturbance, frames=frames,
                                               from_frame=from_frame, min_phase_margin=min_phase_margin,
                                               min_gain_margin_db=min_gain_margin_db)
                             for a in range(env.unwrapped.axes))
        super().__init__(env, [d.state_space() for d in self.designs])


class FastClassicalPolicy(Policy):
    """:func:`design_fast_rate`'s controller every fast step on an estimator's estimated output.

    ``e(k) = C x_hat(k)`` per axis (the plant's part of ``FastStateObservation``'s state),
    ``xc <- A xc + B e``, ``a = C xc + D e`` (``-K(z)`` at ``Tf``).

    Args:
        env: the env.
        estimator: the estimator whose state the loop reads (e.g. ``MomentEKF.from_env(env)``).
        name: the controller's name in tables.

    Raises:
        InvalidInputError: ``estimator`` is not an Estimator.
        DesignError: as :func:`design_fast_rate`.
    """

    def __init__(self, env: gym.Env, estimator: Estimator, name: str = "fast_classical", *,
                 min_phase_margin: float = MIN_PHASE_MARGIN, min_gain_margin_db: float = MIN_GAIN_MARGIN_DB):
        if not isinstance(estimator, Estimator):
            raise InvalidInputError(f"estimator must be an Estimator, got {estimator!r}", "estimator")
        self.estimator, self.name = estimator, name
        base = env.unwrapped
        self.axes = base.axes
        self.designs = tuple(design_fast_rate(env, a, min_phase_margin=min_phase_margin,
                                              min_gain_margin_db=min_gain_margin_db) for a in range(self.axes))
        self._ss = [tuple(np.asarray(m, float) for m in control.ssdata(d.state_space())) for d in self.designs]
        n, p = estimator.lifted.n, estimator.plant_order
        self._C = [np.asarray(estimator._discrete[a].C, float)[0, :p] for a in range(self.axes)]
        self._rows = [slice(a * p, (a + 1) * p) for a in range(self.axes)]
        self._n = n
        self.reset()

    def wrap(self, env: gym.Env) -> gym.Env:
        return FastStateObservation(env, self.estimator)

    def reset(self) -> None:
        self._xc = [np.zeros(A.shape[0]) for A, *_ in self._ss]

    def act(self, obs) -> np.ndarray:
        x = np.asarray(obs["plant"] if isinstance(obs, dict) else obs, dtype=float)
        out = np.empty(self.axes)
        for a, (A, B, C, D) in enumerate(self._ss):
            e = float(self._C[a] @ x[self._rows[a]])
            out[a] = float(C[0] @ self._xc[a]) + float(D[0, 0]) * e
            self._xc[a] = A @ self._xc[a] + B[:, 0] * e
        return out
