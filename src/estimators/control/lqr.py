"""Fast-rate discrete LQR on an estimate of the state, and on the true state (the oracle).

For the fast model ``x(k+1) = A x(k) + B u(k)`` (block diagonal over the axes, ZOH at Tf)
the gain minimizes ``sum_k x^T Q x + u^T R u``:

    P = A^T P A - A^T P B (R + B^T P B)^-1 B^T P A + Q      (the discrete Riccati equation)
    K = (R + B^T P B)^-1 B^T P A,        u(k) = -K x(k)

``P`` from ``scipy.linalg.solve_discrete_are``. The weights follow the env's reward:
``Q = C^T C / sigma^2`` (pointing error in spot radii) and ``R = rho / action_scale^2`` per
axis (``rho`` per unit of normalized action squared).

The actuator's limit: the env clips the normalized action to ``[-1, 1]``. With
``saturation="antiwindup"`` (the default) both policies add the model-recovery anti-windup
of :mod:`~estimators.control.constrained`, which equals the plain law while nothing
saturates and keeps the clipped loop out of the limit cycle the plain ``sat(-K x)`` falls
into; ``saturation=None`` is the plain law, clipped.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy.linalg import solve_discrete_are

from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.plant import discretize, stack_axes
from blur_env.validation import integer, number

from ..core.base import Estimator
from ..wrappers.single import FastStateObservation
from .constrained import LEVEL_STEP, antiwindup_ladder, antiwindup_rung, antiwindup_step, demand_cutoff, held_model
from .policy import Policy

__all__ = ["SATURATION", "LQRPolicy", "OracleLQR", "TrueStateObservation", "dlqr", "pointing_weights"]

# normalized action^2 per (spot radius)^2 of error: at 1e-4 the loop saturates the actuator
# most of the time under the vibration task (and cancels nothing); 1e-2 leaves it room
DEFAULT_RHO = 1e-2
#: the ways a policy handles the actuator's limit (``saturation=``), the default first; None:
#: the plain law, clipped by the env
SATURATION = ("antiwindup", None)
#: the anti-windup's xi counts as recovered (is set to zero) once the plain law's response to
#: it, |K xi|, is below this share of full scale
_XI_RESOLUTION = 1e-9
#: the share of recent actions (a running mean moved by CLIPPING_STEP per action, about the
#: last 0.4 s at the fast rate) clipped on an axis from which the saturation counts as
#: persistent (a lock clips most steps: about 120 actions in): only then, or when the demand
#: itself reaches the limit (DEMAND_AT_LIMIT), does the anti-windup step down the gain ladder.
#: A short clip (a start-up's, an estimate's jump at a frame) is recovered fastest by the plain
#: law, which a low rung would leave ringing at the mirror's resonance for seconds (the
#: disturbance-cancelling IBE loop on the vibration task: 2.6 px on seed 1 against 1.2)
PERSISTENT_CLIPPING = 0.25
CLIPPING_STEP = 0.0025
#: the demand's tone amplitude (``sqrt(2)`` times its running median, over full scale) from
#: which a clip counts as structural (every peak of the demand reaches the limit) rather than
#: a transient's: the ladder is used at once
DEMAND_AT_LIMIT = 0.8
_LEVEL_AT_LIMIT = DEMAND_AT_LIMIT / np.sqrt(2.0)  # the running median of |demand| a sine of that amplitude has


def dlqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The discrete LQR gain ``K = (R + B^T P B)^-1 B^T P A`` (``u = -K x``).

    Raises:
        ValueError: no stabilizing solution (an uncontrollable unstable mode, Q or R not
            positive (semi)definite).
    """
    try:
        P = solve_discrete_are(A, B, Q, R)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ValueError(f"dlqr: the Riccati equation has no stabilizing solution: {exc}") from None
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


def pointing_weights(env: gym.Env, rho: float = DEFAULT_RHO) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(A, B, Q, R)`` of the env's fast model with the reward's weights (module docstring).

    Raises:
        InvalidValueError: ``rho`` not finite and > 0 (``field`` ``"rho"``).
    """
    rho = number("rho", rho, positive=True)  # else dlqr fails later without naming it
    base = env.unwrapped
    st = stack_axes([discretize(p, base.timing.tf) for p in base.plants])
    A, B, C = np.asarray(st.A), np.asarray(st.B), np.asarray(st.C)
    Q = C.T @ C / base.reward_scale**2
    R = np.diag(rho / np.asarray(base.action_scale, float) ** 2)
    return A, B, Q, R


def check_saturation(saturation) -> str | None:
    """``saturation`` checked: one of :data:`SATURATION`.

    Raises:
        InvalidInputError: not a string or None.
        InvalidValueError: a string that is not a known option.
    """
    if saturation is not None and not isinstance(saturation, str):
        raise InvalidInputError(f"saturation must be 'antiwindup' or None, got {saturation!r}", "saturation")
    if saturation not in SATURATION:
        raise InvalidValueError(f"saturation must be 'antiwindup' or None, got {saturation!r}", "saturation")
    return saturation


class _LQR(Policy):
    """``a = (-K x - G w_hat) / action_scale`` on the state the wrapped env observes.

    With a disturbance estimate (``FastStateObservation`` of an estimator with a
    :class:`~estimators.DisturbanceModel`: the observation ``{"plant": x, "disturbance": d}``)
    the estimated disturbance input ``w_hat = h^T d`` per axis is cancelled through the
    input: ``G = (B^T B)^-1 B^T Bw`` per axis (1 when it enters where the input does).

    With ``saturation="antiwindup"`` the law is the anti-windup's
    (:mod:`~estimators.control.constrained`): ``u_lin = -K (x - xi) - G w_hat``,
    ``u = sat(u_lin - K_aw xi)``, ``xi <- A_M xi + B_M (u - u_lin)``, with ``K_aw`` per
    axis the rung of the gain ladder the high-passed demand's running median :attr:`level`
    picks (:attr:`rung`); ``xi``, the level and the rung are zero at :meth:`reset`. The same
    as the plain law while nothing saturates.
    """

    def __init__(self, env: gym.Env, rho: float = DEFAULT_RHO, saturation: str | None = "antiwindup"):
        self.saturation = check_saturation(saturation)
        A, B, Q, R = pointing_weights(env, rho)
        base = env.unwrapped
        steps = int(base.control_steps)
        if steps > 1:
            # an action holds for M fast steps: the fast-rate gain held that long over-drives
            # the mirror (and can diverge), so the law is the LQR of the model sampled at the
            # action rate, x(k+M) = A^M x(k) + sum_i A^i B u, with the cost of M fast steps
            A, B = held_model(A, B, steps)
            Q, R = steps * Q, steps * R
            steps = 1
        self.K = dlqr(A, B, Q, R)
        self.nx = A.shape[0]
        self._scale = np.asarray(base.action_scale, float)
        self._G = np.array([float(np.linalg.lstsq(np.asarray(p.B, float), np.asarray(p.Bw, float), rcond=None)[0][0, 0])
                            for p in base.plants])
        self._h = None
        if self.saturation == "antiwindup":
            # per axis (the stacked model is block diagonal over them; equal axes share the cache)
            n, axes = base.n, base.axes
            ladders, cutoffs, self._aw_models = [], [], []
            for a in range(axes):
                block = slice(a * n, (a + 1) * n)
                model = (A[block, block], B[block, a:a + 1], Q[block, block], R[a:a + 1, a:a + 1])
                ladders.append(antiwindup_ladder(*model))
                cutoffs.append(demand_cutoff(*model))
                self._aw_models.append(model)
            # the demand's high-pass per action: y <- alpha (y + u - u_prev) (backward Euler)
            self._hp_alpha = 1.0 / (1.0 + np.array(cutoffs) * steps)
            rungs = max(len(f) for _, f, _ in ladders)
            # padded with each axis's last rung (jump-free, forcing inf)
            self._aw_gains = np.stack([np.concatenate([g[:, 0], np.repeat(g[-1:, 0], rungs - len(g), 0)])
                                       for g, _, _ in ladders])  # (axes, rungs, n)
            for a in range(axes):  # rung 0 is the plain law: the stacked design's own rows
                self._aw_gains[a, 0] = self.K[a, a * n:(a + 1) * n]
            self._aw_forcing = np.stack([np.concatenate([f, np.full(rungs - len(f), np.inf)]) for _, f, _ in ladders])
            #: the factor on R of each axis's lowest anti-windup gain (constrained.antiwindup_gain)
            self.rho_aw_factor = np.array([c[-1] for _, _, c in ladders])
            self._A_M, self._B_M = held_model(A, B, steps)
        self._action_dt = float(base.timing.tf) * int(base.control_steps)
        self._axes, self._zero = np.arange(len(self._scale)), np.zeros(len(self._scale))
        self._rung0 = np.zeros(len(self._scale), dtype=int)
        self._scale_min = float(np.min(self._scale))
        # this class's reset, not a subclass's: LQRPolicy sets its estimator after this
        _LQR.reset(self)

    @property
    def K_aw(self) -> np.ndarray:
        """The anti-windup loop's gain now (axes, nx): each axis's rung, block diagonal."""
        n = self.nx // len(self._scale)
        K = np.zeros_like(self.K)
        for a, r in enumerate(self.rung):
            K[a, a * n:(a + 1) * n] = self._aw_gains[a, r]
        return K

    def reset(self) -> None:
        """Forget the anti-windup's state (``xi = 0``, the demand's level and rung zero)."""
        self.xi = np.zeros(self.nx)
        #: per axis, the running median of |u_lin| / action_scale and the anti-windup's rung
        self.level = np.zeros(len(self._scale))
        self.rung = np.zeros(len(self._scale), dtype=int)
        self._hp, self._last = np.zeros(len(self._scale)), np.zeros(len(self._scale))
        #: per axis, the running share of clipped actions and whether the saturation has been
        #: persistent since xi last recovered (the ladder is used only then)
        self.clipping = np.zeros(len(self._scale))
        self.engaged = np.zeros(len(self._scale), dtype=bool)
        self._clipping_any = False

    def act(self, obs) -> np.ndarray:
        if isinstance(obs, dict):
            x = np.asarray(obs["plant"], dtype=float)
            d = np.asarray(obs["disturbance"], dtype=float).reshape(len(self._scale), -1)
            feedforward = self._G * self._disturbance_input(d)
        else:
            x = np.asarray(obs, dtype=float)
            feedforward = None
        u = -(self.K @ x)  # the plain law
        if feedforward is not None:
            u = u - feedforward
        if self.saturation is not None:
            # u_lin = -K (x - xi) - G w_hat; off the ladder the plain law's own bits are applied
            u_lin = u + self.K @ self.xi if self.xi.any() else u
            u, self.xi = self._antiwindup(u_lin, u)
        return u / self._scale

    def _forcing_at_tones(self, frequencies) -> None:
        """Count each rung's weakest locking forcing at the tones the loop cancels only
        (:func:`~estimators.control.constrained.antiwindup_ladder`'s ``tones``): ``frequencies``
        in Hz, at the action rate (aliased there). A tone's demand then steps down only to
        the first rung it cannot lock, not to the one no tone can (a 23 Hz tone: 10 ms to
        recover a clip rather than 85)."""
        w = np.abs(np.angle(np.exp(2j * np.pi * np.asarray(frequencies, float) * self._action_dt)))
        w = w[w > 0]  # a tone on a multiple of the action rate is a constant to the law
        if self.saturation != "antiwindup" or not w.size:
            return
        rungs = self._aw_forcing.shape[1]
        self._aw_forcing = np.stack([np.concatenate([f, np.full(rungs - len(f), np.inf)])
                                     for f in (antiwindup_ladder(*m, tones=w)[1] for m in self._aw_models)])

    def _disturbance_input(self, d: np.ndarray) -> np.ndarray:
        """The disturbance input the feedforward cancels per axis, ``h^T d`` (``d`` (axes, states))."""
        return d @ self._h

    def _antiwindup(self, u_lin: np.ndarray, plain: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The anti-windup's action and next ``xi`` for the linear law's ``u_lin``, the rung
        from the demand's running median (:func:`~estimators.control.constrained.antiwindup_rung`)
        while the saturation is persistent (:data:`PERSISTENT_CLIPPING`), else rung 0: the
        plain law ``plain = -K x - G w_hat`` (``u_lin - K xi``; given, its own bits are the
        action, so a loop the ladder never engages acts as the plain clipped law bit for bit).

        Every fast step runs this on a few numbers, so it keeps to few numpy calls: at rest
        (``xi = 0``) and within the limit it only tracks the demand's level."""
        demand = u_lin / self._scale
        hp = self._hp_alpha * (self._hp + demand - self._last)
        self._hp, self._last = hp, demand
        level = self.level
        self.level = level = np.maximum(level + LEVEL_STEP * np.sign(np.abs(hp) - level), 0.0)
        xi = self.xi
        clipped = np.abs(u_lin) > self._scale
        if not xi.any():
            if not clipped.any():  # the plain law's command, nothing to recover
                if self._clipping_any:
                    self.clipping = self.clipping * (1.0 - CLIPPING_STEP)
                    self._clipping_any = bool(self.clipping.any())
                return u_lin, xi
            feedback = self._zero
        else:
            # rung 0 (K_aw = K) is the plain clipped law; lower rungs only while the
            # saturation is persistent
            if self.engaged.any():
                self.rung = np.where(self.engaged, antiwindup_rung(self._aw_forcing, level), 0)
                gains = self._aw_gains[self._axes, self.rung]  # (axes, n)
            else:
                self.rung = self._rung0
                gains = self._aw_gains[:, 0]
            feedback = (gains * xi.reshape(len(level), -1)).sum(axis=1)
            clipped = np.abs(u_lin - feedback) > self._scale
        command, xi = antiwindup_step(u_lin, xi, feedback, self._A_M, self._B_M, self._scale)
        if plain is not None:  # rung 0 (K_aw = K): the plain law, in its own bits
            command = np.where(self.rung == 0, plain, command) if self.engaged.any() else plain
        if clipped.any() or self._clipping_any:
            self.clipping = self.clipping + CLIPPING_STEP * (clipped - self.clipping)
            self._clipping_any = True
            self.engaged |= (self.clipping > PERSISTENT_CLIPPING) | (level >= _LEVEL_AT_LIMIT)
        if xi.any() and np.max(np.abs(self.K @ xi)) <= _XI_RESOLUTION * self._scale_min:
            xi = np.zeros_like(xi)  # recovered: below what moves the law, and the plain law's bits again
            self.engaged[:] = False
        return command, xi


#: The trust gate's defaults: frames before the loop closes (a start-up's hypotheses are
#: decided on its second frame), and the largest misfit (chi-square over its expectation)
#: of an update the loop acts on.
SETTLE_FRAMES = 2
MAX_MISFIT = 3.0


class LQRPolicy(_LQR):
    """LQR on an estimator's fast-rate state: the observation of ``FastStateObservation``.

    With the trust gate (``gate``; by default on for an estimator with a disturbance
    model) the loop acts only on an estimate it can trust and else holds the actuator at
    zero (the mirror rings as without control rather than being driven by a wrong
    estimate): once the estimator has used ``settle_frames`` frames, and while its last
    update converged with a misfit ``chi_square / expected_chi_square`` (where the
    estimator reports one) of at most ``max_misfit`` and opened no contest. A one-frame
    start-up with a disturbance model can settle on wild tones that fit its frame (the
    disturbance states are weakly seen in one exposure) and look confident, and a lost
    track misfits its frame; acting on them drove the spot off the sensor in 12 of 30
    vibration episodes (docs/control.md). Without a disturbance model the start-up
    is well posed and the gate would only cost: the loop acts at once, on every update.

    Args:
        env: the env (for its model and action scale).
        estimator: builds the wrapper's estimator (e.g. ``IBE.from_env(env)``).
        rho: the action weight (module docstring).
        gate: the trust gate on or off (None: on with a disturbance model).
        settle_frames: with the gate, frames the estimator uses before the loop closes.
        max_misfit: with the gate, the largest misfit acted on.
        saturation: how the loop handles the actuator's limit: ``"antiwindup"`` (the
            default: the model-recovery anti-windup of
            :mod:`~estimators.control.constrained`, the plain law while nothing saturates;
            its state is zeroed while the gate holds the loop open) or None (the plain law,
            clipped: it can lock into a saturated limit cycle).

    Raises:
        ValueError: ``settle_frames`` negative, or ``max_misfit`` not positive.
        InvalidInputError: ``gate`` not a bool or None, ``saturation`` not a string or None.
        InvalidValueError: ``saturation`` not one of :data:`SATURATION`.
    """

    def __init__(self, env: gym.Env, estimator: Estimator, rho: float = DEFAULT_RHO, name: str = "lqr", *,
                 gate: bool | None = None, settle_frames: int = SETTLE_FRAMES, max_misfit: float = MAX_MISFIT,
                 saturation: str | None = "antiwindup"):
        super().__init__(env, rho, saturation)
        self.estimator = estimator
        self.name = name
        if gate is None:
            gate = estimator.disturbance_model is not None
        if not isinstance(gate, (bool, np.bool_)):
            raise InvalidInputError(f"gate must be True, False or None, got {gate!r}", "gate")
        self.gate = bool(gate)
        self.settle_frames = integer("settle_frames", settle_frames, 0)
        self.max_misfit = number("max_misfit", max_misfit, positive=True)
        if estimator.disturbance_model is not None:
            self._h = estimator.disturbance_model.h
            # the demand's tones are the model's: a rung counts the forcing at them only
            self._forcing_at_tones(estimator.disturbance_model.frequencies)

    def wrap(self, env: gym.Env) -> gym.Env:
        return FastStateObservation(env, self.estimator)

    def trusted(self) -> bool:
        """Whether the loop acts on the estimator's last update (the class docstring)."""
        if not self.gate:
            return True
        est = self.estimator
        if est.frame < 0:
            return self.settle_frames == 0  # no frame yet: the prior, where asked for
        if est.frame + 1 < self.settle_frames:
            return False
        d = est.diagnostics
        if not d.converged or d.extra.get("contest"):
            return False
        if d.chi_square is not None and d.expected_chi_square:
            return d.chi_square <= self.max_misfit * d.expected_chi_square
        return True

    def _disturbance_input(self, d: np.ndarray) -> np.ndarray:
        """``h^T d`` per axis, each tone's in-phase state weighted by the estimator's
        :attr:`~estimators.core.base.Estimator.tone_gain` where it tracks its tones'
        frequencies: ``E[cos(delta)]`` of the tone's phase error over the coming frame
        period, the share of an uncertain tone that cancelling removes on average rather
        than doubling it (the plain ``h^T d`` where the frequencies are exact)."""
        gain = getattr(self.estimator, "tone_gain", None)
        if gain is None:
            return d @ self._h
        weights = np.tile(self._h, (d.shape[0], 1))
        weights[:, 0:2 * gain.shape[1]:2] *= gain
        return (d * weights).sum(axis=1)

    def act(self, obs) -> np.ndarray:
        if not self.trusted():
            self.xi[:] = 0.0  # the loop is open: nothing of the saturation's to recover
            return np.zeros(len(self._scale))
        return super().act(obs)


class TrueStateObservation(gym.ObservationWrapper):
    """The true state x(k) as the observation (for the oracle; a real loop never has it)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        nx = env.unwrapped.axes * env.unwrapped.n
        big = float(np.finfo(np.float32).max)
        self.observation_space = spaces.Box(-big, big, shape=(nx,), dtype=np.float32)

    def observation(self, observation):
        return self.env.unwrapped.state.astype(np.float32)


class OracleLQR(_LQR):
    """The fast-rate LQR on the true plant state ``x(k)`` (``TrueStateObservation``).

    What it bounds: linear state feedback ``u = -K x`` with this ``K`` and perfect state
    knowledge, i.e. what any estimator feeding the same law (``LQRPolicy`` without a
    disturbance model) can at best reach. It is no bound for loops that know the
    disturbance: it sees only the plant's state, not the disturbance's, so it rejects a tone
    only through the loop's sensitivity at its frequency, where a ``_d`` loop
    (``LQRPolicy`` on an estimator with a :class:`~estimators.DisturbanceModel`) cancels the
    estimated tone through the input and beats it (single tones of 17 to 47 Hz at half the
    full-scale input: 0.07 to 0.5 px from frame 3 against 0.67 to 0.73). Without preview of
    the disturbance, and with the actuator's limit handled as ``saturation`` says (the
    default anti-windup: the same law while nothing saturates; with ``saturation=None`` the
    clipped law, which a tone can lock into a limit cycle).

    Args:
        env: the env (for its model and action scale).
        rho: the action weight (module docstring).
        saturation: ``"antiwindup"`` (the default) or None, as for :class:`LQRPolicy`.

    Raises:
        InvalidInputError: ``saturation`` not a string or None.
        InvalidValueError: ``saturation`` not one of :data:`SATURATION`.
    """

    name = "oracle_lqr"

    def wrap(self, env: gym.Env) -> gym.Env:
        return TrueStateObservation(env)
