"""Fast-rate discrete LQR on an estimate of the state, and on the true state (the oracle).

For the fast model ``x(k+1) = A x(k) + B u(k)`` (block diagonal over the axes, ZOH at Tf)
the gain minimizes ``sum_k x^T Q x + u^T R u``:

    P = A^T P A - A^T P B (R + B^T P B)^-1 B^T P A + Q      (the discrete Riccati equation)
    K = (R + B^T P B)^-1 B^T P A,        u(k) = -K x(k)

``P`` from ``scipy.linalg.solve_discrete_are``. The weights follow the env's reward:
``Q = C^T C / sigma^2`` (pointing error in spot radii) and ``R = rho / action_scale^2`` per
axis (``rho`` per unit of normalized action squared).
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy.linalg import solve_discrete_are

from blur_env.errors import InvalidInputError
from blur_env.plant import discretize, stack_axes
from blur_env.validation import integer, number

from ..core.base import Estimator
from ..wrappers.single import FastStateObservation
from .policy import Policy

__all__ = ["LQRPolicy", "OracleLQR", "TrueStateObservation", "dlqr", "pointing_weights"]

# normalized action^2 per (spot radius)^2 of error: at 1e-4 the loop saturates the actuator
# most of the time under the vibration task (and cancels nothing); 1e-2 leaves it room
DEFAULT_RHO = 1e-2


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
    """``(A, B, Q, R)`` of the env's fast model with the reward's weights (module docstring)."""
    base = env.unwrapped
    st = stack_axes([discretize(p, base.timing.tf) for p in base.plants])
    A, B, C = np.asarray(st.A), np.asarray(st.B), np.asarray(st.C)
    Q = C.T @ C / base.reward_scale**2
    R = np.diag(rho / np.asarray(base.action_scale, float) ** 2)
    return A, B, Q, R


class _LQR(Policy):
    """``a = (-K x - G w_hat) / action_scale`` on the state the wrapped env observes.

    With a disturbance estimate (``FastStateObservation`` of an estimator with a
    :class:`~estimators.DisturbanceModel`: the observation ``{"plant": x, "disturbance": d}``)
    the estimated disturbance input ``w_hat = h^T d`` per axis is cancelled through the
    input: ``G = (B^T B)^-1 B^T Bw`` per axis (1 when it enters where the input does).
    """

    def __init__(self, env: gym.Env, rho: float = DEFAULT_RHO):
        A, B, Q, R = pointing_weights(env, rho)
        self.K = dlqr(A, B, Q, R)
        self.nx = A.shape[0]
        base = env.unwrapped
        self._scale = np.asarray(base.action_scale, float)
        self._G = np.array([float(np.linalg.lstsq(np.asarray(p.B, float), np.asarray(p.Bw, float), rcond=None)[0][0, 0])
                            for p in base.plants])
        self._h = None

    def act(self, obs) -> np.ndarray:
        if isinstance(obs, dict):
            x = np.asarray(obs["plant"], dtype=float)
            d = np.asarray(obs["disturbance"], dtype=float).reshape(len(self._scale), -1)
            w = d @ self._h
            return (-(self.K @ x) - self._G * w) / self._scale
        return -(self.K @ np.asarray(obs, dtype=float)) / self._scale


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

    Raises:
        ValueError: ``settle_frames`` negative, or ``max_misfit`` not positive.
        InvalidInputError: ``gate`` not a bool or None.
    """

    def __init__(self, env: gym.Env, estimator: Estimator, rho: float = DEFAULT_RHO, name: str = "lqr", *,
                 gate: bool | None = None, settle_frames: int = SETTLE_FRAMES, max_misfit: float = MAX_MISFIT):
        super().__init__(env, rho)
        self.estimator = estimator
        self.name = name
        if gate is None:
            gate = estimator.disturbance_model is not None
        if not isinstance(gate, (bool, np.bool_)):
            raise InvalidInputError(f"gate must be True, False or None, got {gate!r}")
        self.gate = bool(gate)
        self.settle_frames = integer("settle_frames", settle_frames, 0)
        self.max_misfit = number("max_misfit", max_misfit, positive=True)
        if estimator.disturbance_model is not None:
            self._h = estimator.disturbance_model.h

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

    def act(self, obs) -> np.ndarray:
        if not self.trusted():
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
    """LQR on the true state: the bound no estimator-based loop beats (without preview)."""

    name = "oracle_lqr"

    def wrap(self, env: gym.Env) -> gym.Env:
        return TrueStateObservation(env)
