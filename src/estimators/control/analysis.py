"""Frequency-domain analysis of a loop: sensitivities, disturbance rejection, margins.

:func:`loop_analysis` takes an env and a controller (a policy of :mod:`estimators.control`)
and returns a :class:`LoopAnalysis` of one axis, from the linear models of
:mod:`~estimators.control.loop_model`:

- **At the camera** (every loop that reads the frames): the loop broken at the frame's
  centroid, lifted over a frame period, is an LTI system ``L(z)`` at the frame rate (for the
  camera loop ``L = K(z) M(z)``; for an estimator's loop the estimator's update, the fast
  controller and the plant over a period). Its sensitivity ``S = 1 / (1 + L)``, complementary
  sensitivity ``T = L / (1 + L)`` up to the camera's Nyquist rate ``1/(2 Ts)``, and its gain,
  phase and delay margins (:func:`~estimators.control.classical.loop_margins`).
- **At the fast rate** (every loop): the disturbance rejection of a tone ``w(k) = cos(2 pi f k
  Tf)`` through the plant's disturbance input, up to the fast Nyquist rate. A loop through the
  camera is periodic (period ``N``), so a tone comes out with its aliases; the rejection is the
  ratio of the closed loop's RMS output to the open loop's, ``|S(f)| = sqrt(mean_i |Y_i|^2) /
  |P(f)|`` with ``Y_i`` the steady-state response over a period to ``e^(j 2 pi f k Tf)`` (the
  RMS over the tone's phase), and ``|T(f)| = sqrt(mean_i |Y_i - P(f) e^(j 2 pi f i Tf)|^2) /
  |P(f)|`` the part the loop adds (for an LTI loop exactly ``|S|`` and ``|T| = |1 - S|``).
  Below 1 the loop rejects the tone; above it amplifies it. Above the camera's Nyquist rate a
  frame-rate loop cannot reject a tone; an estimator with a model of the tone can.

The oracle LQR (the true state, no camera) is an LTI loop at the fast rate, broken at the
plant's input. For the moment EKF and the IBE the estimator is linearized
(:func:`~estimators.control.loop_model.linear_estimator`: an approximation); MBE1's loop is
exact. An estimator whose model the centroid cannot detect (a disturbance model with a tone
at a multiple of the frame rate: the ``_d`` loops on the vibration task) has no such model and
is refused (``ValueError``): reading the exposure's path instead
(``linear_estimator(..., measurement="path")``) gives these loops a linear model, but one the
env contradicts by 2x to 40x. :func:`measured_rejection` runs the env's closed loop on one tone to check it,
and :func:`measured_curve` tone by tone over a band: what ``blur-env analyze`` reports for the loops it cannot
model (a :class:`MeasuredRejection`).
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import gymnasium as gym
import numpy as np

from blur_env import Vibration
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.validation import integer, number

from .baselines import CentroidPolicy, ZeroPolicy
from .classical import FastClassicalPolicy, LoopMargins, loop_margins
from .loop_model import PeriodicLoop, disturbance_plant, linear_estimator, periodic_loop
from .lqr import LQRPolicy, OracleLQR
from .policy import Policy
from .supervisor import Supervisor

__all__ = ["LoopAnalysis", "MeasuredRejection", "camera_loop", "loop_analysis", "measured_curve", "measured_rejection",
           "periodic_rejection"]

_FAST_POINTS = 400  # frequencies of the fast-rate curves (log-spaced)
_FRAME_POINTS = 300  # of the camera-rate curves


@dataclass(frozen=True, eq=False)
class LoopAnalysis:
    """The frequency-domain view of one loop on one axis (module docstring).

    Attributes:
        name: the controller's name.
        structure: ``"camera"`` (a loop through the frames) or ``"oracle"`` (the true state).
        frequencies_hz: (F,) the fast-rate frequencies, up to ``1/(2 Tf)``.
        rejection: (F,) ``|S(f)|``, the disturbance rejection at the fast rate.
        complementary: (F,) ``|T(f)|``.
        frame_frequencies_hz: (G,) up to the camera's Nyquist rate (empty for the oracle).
        S, T: (G,) ``|S|``, ``|T|`` of the loop broken at the camera (at the plant's input for
            the oracle, on ``frequencies_hz``).
        margins: the :class:`~estimators.control.classical.LoopMargins` of that loop.
        nyquist_hz: the camera's Nyquist rate ``1/(2 Ts)``.
        spectral_radius: of the closed loop over a frame period (per fast step for the oracle).
        exact: False where the estimator is linearized (the moment EKF, the IBE).
        note: how the loop was modelled.
    """

    name: str
    structure: str
    frequencies_hz: np.ndarray
    rejection: np.ndarray
    complementary: np.ndarray
    frame_frequencies_hz: np.ndarray
    S: np.ndarray
    T: np.ndarray
    margins: LoopMargins
    nyquist_hz: float
    spectral_radius: float
    exact: bool
    note: str

    @property
    def stable(self) -> bool:
        return self.margins.stable

    def to_dict(self) -> dict:
        """JSON-ready: every array as a list."""
        return {
            "name": self.name, "structure": self.structure, "nyquist_hz": self.nyquist_hz,
            "spectral_radius": self.spectral_radius, "stable": self.stable, "exact": self.exact, "note": self.note,
            "margins": self.margins.to_dict(),
            "frequencies_hz": self.frequencies_hz.tolist(), "rejection": self.rejection.tolist(),
            "complementary": self.complementary.tolist(),
            "frame_frequencies_hz": self.frame_frequencies_hz.tolist(), "S": self.S.tolist(), "T": self.T.tolist(),
        }


def camera_loop(loop: PeriodicLoop, frame_period: float) -> tuple[control.StateSpace, np.ndarray]:
    """The loop broken at the camera, lifted over a frame period, and the closed loop's map.

    With the period's maps (module :mod:`~estimators.control.loop_model`) from the state at the
    period's start ``z(j)``: the centroid the update reads ``m(j) = Hm Phi[e] ... Phi[0] z(j)``
    and ``z(j+1) = Phi[N-1] ... Phi[0] z(j) + Phi[N-1] ... Phi[e+1] Gv v(j)`` (``e`` the event,
    ``v`` what the update reads in place of ``m``). ``G: v -> m``; the loop is ``L = -G``
    (closing ``v = m`` is positive feedback on ``G``).

    Returns:
        ``(L, Phi_closed)``: ``L`` a ``control.StateSpace`` at ``dt = frame_period``, and the
        closed loop's state map over a period.
    """
    before = loop.lifted(open_loop=True, stop=loop.event + 1)
    after = loop.lifted(open_loop=True, start=loop.event + 1)
    A = after @ before
    B = (after @ loop.Gv)[:, None]
    C = (loop.Hm @ before)[None]
    G = control.ss(A, B, C, np.zeros((1, 1)), frame_period)
    return -G, loop.lifted()


def periodic_rejection(loop: PeriodicLoop, open_loop: control.StateSpace, freqs_hz: np.ndarray,
                       closed: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(|S(f)|, |T(f)|)`` of a periodic loop at the fast rate (module docstring).

    The steady state to ``w(k) = e^(j w k)`` over a period: from ``z = 0`` one period gives
    ``z_N``; the periodic solution starts at ``Z0 = (e^(j w N) I - Phi_L)^-1 z_N`` and a second
    pass gives ``Y_i = Hy[i] z_i``. The N step maps are applied in turn (they are the loop's
    definition), each to every frequency at once.

    Args:
        loop: the :class:`PeriodicLoop`.
        open_loop: the plant from ``w`` to ``y`` at the fast rate (the open loop's response).
        freqs_hz: (F,) frequencies in Hz, below ``1/(2 Tf)``.
        closed: the closed loop's map over a period (default ``loop.lifted()``).
    """
    f = np.asarray(freqs_hz, float)
    w = 2 * np.pi * f * loop.dt
    N = loop.N
    Phi, Gw, Hy = loop.Phi, loop.Gw, loop.Hy
    nz = Phi.shape[1]
    phase = np.exp(1j * np.outer(np.arange(N), w))  # (N, F)
    z = np.zeros((nz, len(f)), complex)
    for i in range(N):
        z = Phi[i] @ z + np.outer(Gw[i], phase[i])
    PhiL = loop.lifted() if closed is None else closed
    eN = np.exp(1j * w * N)
    Z0 = np.stack([np.linalg.solve(eN[k] * np.eye(nz) - PhiL, z[:, k]) for k in range(len(f))], axis=1)
    P = np.asarray(open_loop(np.exp(1j * w))).ravel()
    acc_y = np.zeros(len(f))
    acc_t = np.zeros(len(f))
    z = Z0
    for i in range(N):
        Y = Hy[i] @ z
        acc_y += np.abs(Y) ** 2
        acc_t += np.abs(Y - P * phase[i]) ** 2
        z = Phi[i] @ z + np.outer(Gw[i], phase[i])
    absP = np.maximum(np.abs(P), 1e-300)
    return np.sqrt(acc_y / N) / absP, np.sqrt(acc_t / N) / absP


def _lqr_gain(policy: LQRPolicy, axis: int, scale: float, lin) -> np.ndarray:
    """The LQR's ``a = -g . x_hat`` on one axis's estimator state (normalized action): the
    plant's row of ``K`` and, with a disturbance model, the cancellation ``G h^T d``."""
    K = np.asarray(policy.K, float)
    p = lin.plant_states
    g = np.zeros(lin.n)
    g[:p] = K[axis, axis * p:(axis + 1) * p]
    h = getattr(policy, "_h", None)
    if h is not None and lin.n > p:
        g[p:] = float(np.asarray(policy._G)[axis]) * np.asarray(h, float)
    return g / scale


def _frequencies(env: gym.Env, frequencies) -> np.ndarray:
    tf = env.unwrapped.timing.tf
    nyq = 0.5 / tf
    if frequencies is None:
        return np.geomspace(min(1e-2, nyq * 1e-4), nyq * 0.999, _FAST_POINTS)
    f = np.atleast_1d(np.asarray(frequencies, float))
    if f.ndim != 1 or f.size == 0 or not np.all(np.isfinite(f) & (f > 0) & (f < nyq)):
        raise InvalidValueError(f"frequencies must be a non-empty list of Hz in (0, {nyq:g}), got {frequencies!r}",
                                "frequencies")
    return f


def _oracle(env: gym.Env, policy: OracleLQR, axis: int, f: np.ndarray) -> LoopAnalysis:
    base = env.unwrapped
    dist = disturbance_plant(env, axis)
    A, Bw, C, _ = (np.asarray(m, float) for m in control.ssdata(dist))
    n = A.shape[0]
    K = np.asarray(policy.K, float)[axis, axis * n:(axis + 1) * n]
    from blur_env.plant import discretize

    B = np.asarray(discretize(base.plants[axis], base.timing.tf).B, float)
    L = control.ss(A, B, K[None], np.zeros((1, 1)), base.timing.tf)
    closed = control.ss(A - B @ K[None], Bw, C, np.zeros((1, 1)), base.timing.tf)
    z = np.exp(2j * np.pi * f * base.timing.tf)
    yo, yc = np.asarray(dist(z)).ravel(), np.asarray(closed(z)).ravel()
    absP = np.maximum(np.abs(yo), 1e-300)
    S, T = np.abs(yc) / absP, np.abs(yc - yo) / absP
    margins = loop_margins(L, np.linalg.eigvals(A - B @ K[None]))
    return LoopAnalysis(policy.name, "oracle", f, S, T, f.copy(), S.copy(), T.copy(), margins,
                        0.5 / base.timing.frame_period, float(np.max(np.abs(np.linalg.eigvals(A - B @ K[None])))),
                        True, "LQR on the true state: an LTI loop at the fast rate, broken at the plant's input")


def loop_analysis(env: gym.Env, controller: Policy, *, axis: int = 0, frequencies=None) -> LoopAnalysis:
    """The :class:`LoopAnalysis` of ``controller`` on ``env`` (module docstring).

    Args:
        env: the env (plant, timing, action scale).
        controller: a :class:`~estimators.control.baselines.CentroidPolicy` (the camera loops:
            ``FrameRatePolicy``, ``IntegratorPolicy``), an
            :class:`~estimators.control.lqr.LQRPolicy`, a
            :class:`~estimators.control.classical.FastClassicalPolicy` or an
            :class:`~estimators.control.lqr.OracleLQR`; a
            :class:`~estimators.control.supervisor.Supervisor` is analyzed as the loop it
            supervises (its full mode).
        axis: which axis.
        frequencies: the fast-rate frequencies in Hz (default: 400 log-spaced from 0.01 Hz to
            the fast Nyquist rate).

    Raises:
        InvalidInputError: ``controller`` is not one of those (``ZeroPolicy`` has no loop).
        InvalidValueError: bad ``axis`` or ``frequencies``; an estimator's loop with a read-out
            delay past the next exposure (:func:`~estimators.control.loop_model.periodic_loop`).
        ValueError: an estimator without a steady-state gain.
    """
    base = env.unwrapped
    axis = integer("axis", axis, 0, base.axes - 1)
    f = _frequencies(env, frequencies)
    if isinstance(controller, Supervisor):
        # its top mode is the loop it supervises; the mode ladder is a switch outside an LTI model
        controller = controller.policy
    if isinstance(controller, ZeroPolicy):
        raise InvalidInputError("controller: zero has no loop to analyze", "controller")
    if isinstance(controller, OracleLQR):
        return _oracle(env, controller, axis, f)
    scale = float(np.broadcast_to(np.asarray(base.action_scale, float), (base.axes,))[axis])
    exact, note = True, "the camera loop on the frame centroid (exact for a spot on the sensor, without noise)"
    if isinstance(controller, CentroidPolicy):
        loop = periodic_loop(env, axis=axis, frame_controller=controller.controllers[axis])
    elif isinstance(controller, (LQRPolicy, FastClassicalPolicy)):
        lin = linear_estimator(controller.estimator, axis)
        exact = lin.exact
        reads = ("the frame's centroid" if lin.path is None else
                 f"the exposure's path (its mean and {(lin.path.k - 1) // 2} harmonics, each step's position seen "
                 "with the noise that gives their mean the centroid's: the streak's shape the centroid does not see)")
        note = (f"{lin.name} in the loop with its own gain (exact)" if exact else
                f"{lin.name} linearized at the spot at rest: the steady-state Kalman gain of its model on {reads} "
                "(an approximation: its covariance, start-up, gate and nonlinear fit are left out)")
        if isinstance(controller, LQRPolicy):
            loop = periodic_loop(env, axis=axis, estimator=lin, gain=_lqr_gain(controller, axis, scale, lin))
        else:
            loop = periodic_loop(env, axis=axis, estimator=lin, fast_controller=controller.designs[axis].state_space())
    else:
        raise InvalidInputError(
            f"controller: loop_analysis takes a CentroidPolicy, LQRPolicy, FastClassicalPolicy or OracleLQR, got "
            f"{controller!r}", "controller")
    Ts = base.timing.frame_period
    L, closed = camera_loop(loop, Ts)
    poles = np.linalg.eigvals(closed)
    margins = loop_margins(L, poles)
    ff = np.linspace(0.5 / Ts / _FRAME_POINTS, 0.5 / Ts, _FRAME_POINTS)
    Lf = np.asarray(L(np.exp(2j * np.pi * ff * Ts))).ravel()
    S_frame, T_frame = np.abs(1 / (1 + Lf)), np.abs(Lf / (1 + Lf))
    rej, comp = periodic_rejection(loop, disturbance_plant(env, axis), f, closed)
    return LoopAnalysis(getattr(controller, "name", type(controller).__name__), "camera", f, rej, comp, ff, S_frame,
                        T_frame, margins, 0.5 / Ts, float(np.max(np.abs(poles))), exact, note)


def _episode_rms(env_kwargs: dict, make_controller, tone: Vibration, frames: int, from_frame: int,
                 seed: int) -> tuple[float, float]:
    """RMS output (px) of the closed loop and of no control from ``from_frame`` on, the same
    seed (the same tone phase and camera noise draws), from the rest state; the closed loop's
    is inf where its spot left the sensor."""
    rms = []
    for controlled in (True, False):
        env = gym.make("TipTiltMirror-v0", **{**env_kwargs, "disturbance": tone, "max_frames": frames})
        policy = make_controller(env) if controlled else ZeroPolicy(env)
        loop = policy.wrap(env)
        policy.reset()
        nx = env.unwrapped.axes * env.unwrapped.n
        obs, _ = loop.reset(seed=seed, options={"state": np.zeros(nx)})
        ys, done, left = [], False, False
        while not done:
            action, _ = policy.predict(obs)
            obs, _, term, trunc, info = loop.step(action)
            ys.append(float(np.sum(np.asarray(info["output"], float) ** 2)))
            left, done = bool(term), bool(term or trunc)
        loop.close()
        start = env.unwrapped.timing.frame_start(from_frame)
        rms.append(np.inf if left else float(np.sqrt(np.mean(ys[start:]))))
    return rms[0], rms[1]


def _measured_args(frames, from_frame, frequency, amplitude) -> tuple[int, int, float, float]:
    frames = integer("frames", frames, 2)
    from_frame = integer("from_frame", from_frame, 0, frames - 1)
    return frames, from_frame, number("frequency", frequency, positive=True), number("amplitude", amplitude,
                                                                                      positive=True)


def measured_rejection(env_kwargs: dict, make_controller, frequency: float, amplitude: float, *,
                       frames: int = 80, from_frame: int = 40, seed: int = 0) -> float:
    """The env's closed loop on one tone: ``RMS(y closed) / RMS(y open)`` from ``from_frame`` on.

    Two episodes of ``TipTiltMirror-v0`` from the rest state (``options={"state": 0}``) with
    ``Vibration(frequencies=(f,), amplitudes=(a,))`` and the same seed (the same phase and
    camera noise draws): one under the controller, one under no control.

    Args:
        env_kwargs: ``gym.make`` arguments (``disturbance`` and ``max_frames`` are set here).
        make_controller: ``env -> policy``.
        frequency: the tone's frequency (Hz).
        amplitude: the tone's amplitude (input units).
        frames: the episode's length.
        from_frame: the first frame of the window.
        seed: the episodes' seed.

    Raises:
        ValueError: ``from_frame`` not below ``frames``, or an episode left the sensor.
    """
    frames, from_frame, f, a = _measured_args(frames, from_frame, frequency, amplitude)
    closed, open_ = _episode_rms(env_kwargs, make_controller, Vibration(frequencies=(f,), amplitudes=(a,)), frames,
                                 from_frame, seed)
    if not np.isfinite(closed):
        raise ValueError(f"measured_rejection: the spot left the sensor at {f:g} Hz (amplitude {a:g})")
    return float(closed / open_)


@dataclass(frozen=True, eq=False)
class MeasuredRejection:
    """A loop's disturbance rejection measured in the env, tone by tone (:func:`measured_curve`):
    what a loop without a linear model (a nonlinear estimator whose linearization the frames
    contradict) is judged by.

    Attributes:
        name: the controller's name.
        frequencies_hz: (F,) the tones.
        rejection: (F,) ``RMS(y closed) / RMS(y open)`` per tone; inf where the spot left the
            sensor.
        output_px: the open loop's steady RMS output each tone was scaled to (px).
        note: how it was measured.
    """

    name: str
    frequencies_hz: np.ndarray
    rejection: np.ndarray
    output_px: float
    note: str

    @property
    def left(self) -> np.ndarray:
        """(F,) the tones at which the closed loop's spot left the sensor."""
        return ~np.isfinite(self.rejection)

    def to_dict(self) -> dict:
        """JSON-ready (a tone the spot left the sensor at is ``null``)."""
        return {"name": self.name, "frequencies_hz": self.frequencies_hz.tolist(),
                "rejection": [float(r) if np.isfinite(r) else None for r in self.rejection],
                "output_px": self.output_px, "note": self.note}


def measured_curve(env_kwargs: dict, make_controller, frequencies, *, output_px: float = 10.0, frames: int = 50,
                   from_frame: int = 25, seed: int = 0, name: str | None = None) -> MeasuredRejection:
    """The closed loop's rejection measured in the env at each of ``frequencies``
    (:func:`measured_rejection` per tone). Each tone's amplitude is the one whose steady open-loop
    output has the RMS ``output_px``: ``a = sqrt(2) output_px / |P(f)|`` with ``P`` the plant from
    the disturbance input (:func:`~estimators.control.loop_model.disturbance_plant`), so every
    tone draws a streak of the same size whatever the mirror's resonance does to it.

    Args:
        env_kwargs: ``gym.make`` arguments of ``TipTiltMirror-v0`` (``disturbance`` and
            ``max_frames`` are set here).
        make_controller: ``env -> policy``.
        frequencies: the tones in Hz (each > 0).
        output_px: the open loop's RMS output per tone (px, > 0).
        frames: each episode's length.
        from_frame: the first frame of the window.
        seed: the episodes' seed.
        name: the loop's name (default: the policy's).

    Raises:
        InvalidValueError: bad ``frequencies``, ``output_px``, ``frames`` or ``from_frame``.
    """
    f = np.atleast_1d(np.asarray(frequencies, float))
    if f.ndim != 1 or f.size == 0 or not np.all(np.isfinite(f) & (f > 0)):
        raise InvalidValueError(f"frequencies must be one or more finite frequencies > 0 Hz, got {frequencies!r}",
                                "frequencies")
    px = number("output_px", output_px, positive=True)
    env = gym.make("TipTiltMirror-v0", **env_kwargs)
    P = disturbance_plant(env, 0)
    gain = np.abs(np.asarray(P(np.exp(2j * np.pi * f * env.unwrapped.timing.tf))).ravel())
    name = name or getattr(make_controller(env), "name", "loop")
    env.close()
    ratios = []
    for fk, gk in zip(f, gain):
        frames_, from_, fk, a = _measured_args(frames, from_frame, fk, np.sqrt(2.0) * px / gk)
        closed, open_ = _episode_rms(env_kwargs, make_controller, Vibration(frequencies=(fk,), amplitudes=(a,)),
                                     frames_, from_, seed)
        ratios.append(closed / open_)
    note = (f"measured in the env: one tone at a time, scaled to {px:g} px RMS open loop, from the rest state, "
            f"frames {from_frame}-{frames - 1} of {frames}, seed {seed}")
    return MeasuredRejection(name, f, np.asarray(ratios, float), px, note)


def analysis_figure(analyses: list[LoopAnalysis], path: str, *, tones_hz: tuple = (), title: str = "",
                    measured: tuple = (), nyquist_hz: float | None = None) -> str:
    """The loops' figure at ``path`` (PNG, PDF or SVG by its suffix): the disturbance rejection
    ``|S(f)|`` at the fast rate beside the camera's Nyquist rate (a vertical line) and the
    known tones (dotted), and ``|S|``, ``|T|`` at the camera with each loop's margins in the
    legend; the :class:`MeasuredRejection` of ``measured`` (loops without a linear model) as
    markers on the rejection panel, a tone the spot left the sensor at drawn at the top edge.
    matplotlib (the ``[plot]`` extra) is imported here. ``nyquist_hz``: the camera's Nyquist
    rate (default: the first analysis's).

    Returns:
        ``path``.

    Raises:
        ImportError: matplotlib is missing (the message says how to install it).
    """
    import io
    import os

    try:
        from matplotlib.figure import Figure
    except ImportError as exc:  # pragma: no cover - the plot extra is installed in development
        raise ImportError(f"analysis_figure needs matplotlib ({exc}): pip install 'blur-env[plot]'") from None
    from blur_env.files import atomic_write_bytes

    fig = Figure(figsize=(11.0, 9.0), layout="constrained")
    axes = fig.subplot_mosaic([["top", "top"], ["left", "right"]], height_ratios=[1.3, 1.0])
    top, left, right = axes["top"], axes["left"], axes["right"]
    colors = [f"C{i}" for i in range(10)]
    for i, a in enumerate(analyses):
        c = colors[i % 10]
        m = a.margins
        label = (f"{a.name}: GM {m.gain_margin_db:.1f} dB, PM {m.phase_margin_deg:.0f} deg"
                 + ("" if a.stable else " (unstable)") + ("" if a.exact else " (linearized)"))
        top.loglog(a.frequencies_hz, np.maximum(a.rejection, 1e-3), color=c, label=label)
        if a.structure == "camera":
            left.semilogy(a.frame_frequencies_hz, np.maximum(a.S, 1e-3), color=c, label=a.name)
            right.semilogy(a.frame_frequencies_hz, np.maximum(a.T, 1e-3), color=c, label=a.name)
    top_edge = 1e2
    for i, m in enumerate(measured, start=len(analyses)):
        r = np.where(np.isfinite(m.rejection), np.maximum(m.rejection, 1e-3), top_edge)
        top.loglog(m.frequencies_hz, r, color=colors[i % 10], ls="--", marker="o", ms=5,
                   label=f"{m.name}: measured in the env (no linear model)")
        if np.any(m.left):
            top.plot(m.frequencies_hz[m.left], np.full(int(np.sum(m.left)), top_edge), ls="none", marker="x", ms=9,
                     color=colors[i % 10], label=f"{m.name}: the spot left the sensor")
    nyq = nyquist_hz if nyquist_hz is not None else (analyses[0].nyquist_hz if analyses else 0.5)
    for ax in (top, left, right):
        ax.axhline(1.0, color="0.5", lw=0.8)
        ax.grid(True, which="both", alpha=0.3)
    top.axvline(nyq, color="k", ls="--", lw=1.2, label=f"camera Nyquist rate {nyq:g} Hz")
    for f in tones_hz:
        top.axvline(f, color="0.4", ls=":", lw=1.0)
    if tones_hz:
        top.plot([], [], color="0.4", ls=":", label="the scenario's tones: " + ", ".join(f"{f:g} Hz" for f in tones_hz))
    top.set_ylim(1e-3, None)  # an oracle's rejection reaches far below what a camera loop can
    for ax in (left, right):
        ax.set_ylim(1e-3, None)
    top.set_xlabel("frequency of a disturbance tone at the plant's input (Hz)")
    top.set_ylabel("|S|: RMS output closed / open loop")
    top.set_title(title or "disturbance rejection at the fast rate (below 1: rejected, above: amplified)")
    top.legend(fontsize=7, loc="lower left")
    left.set_title("|S| at the camera (loop broken at the frame centroid)")
    right.set_title("|T| at the camera")
    for ax in (left, right):
        ax.set_xlabel("frequency (Hz), up to the camera's Nyquist rate")
        ax.set_xlim(0.0, nyq)
    left.legend(fontsize=7)
    buf = io.BytesIO()
    fmt = os.path.splitext(path)[1].lstrip(".").lower() or "png"
    fig.savefig(buf, format=fmt, dpi=100)
    atomic_write_bytes(path, buf.getvalue())
    return path
