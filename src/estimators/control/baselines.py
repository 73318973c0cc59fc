"""Baselines: no control, and camera loops on the frame centroid.

:class:`CentroidPolicy` is the camera loop's machinery (the centroid of each frame, a
discrete controller per axis updated on it, its command held between frames); its
controllers are :class:`IntegratorPolicy`'s plain integrator (``integrator`` in
``blur-env control``) and the tuned :class:`~estimators.control.classical.FrameRatePolicy`
(``frame_rate``).
"""

from __future__ import annotations

from collections.abc import Sequence

import control
import gymnasium as gym
import numpy as np

from blur_env.errors import InvalidValueError
from blur_env.validation import number

from .policy import Policy
from .supervisor import StreakTracker

__all__ = ["CentroidPolicy", "IntegratorPolicy", "ZeroPolicy"]


class ZeroPolicy(Policy):
    """No control: ``a = 0``."""

    name = "zero"

    def __init__(self, env: gym.Env):
        self._zero = np.zeros(env.unwrapped.axes, dtype=np.float32)

    def act(self, obs) -> np.ndarray:
        return self._zero


class CentroidPolicy(Policy):
    """A camera loop: a discrete controller per axis on the frame centroid, updated once per frame.

    On each new frame, ``m = sum eta w / sum w - eta0`` (the centroid of the streak's light
    ``w`` above its flanks, in px from the rest position: the streak as the supervisor
    finds it, :class:`~estimators.control.supervisor.StreakTracker`, the run of light of the
    spot's flux near the last frame's streak, so stray light elsewhere on the sensor, a
    glow, a ramp or a blob, does not pull the centroid) and per axis ``c = Cc xc + Dc m``,
    ``xc <- Ac xc + Bc m`` (the controller at the frame period, from the centroid to the
    normalized action); ``c`` is held between frames, and through a frame without light or
    whose streak cannot be told apart from other light (stray light on it: its centroid
    would be the blend's; so where stray light stays within a streak's length of the spot
    for many frames the loop holds its last command over them).

    Args:
        env: the env.
        controllers: one SISO ``control.StateSpace`` per axis, ``dt`` the frame period.

    Raises:
        InvalidValueError: not one SISO controller per axis at the frame period (field
            ``controllers``).
    """

    name = "centroid"

    def __init__(self, env: gym.Env, controllers: Sequence[control.StateSpace]):
        base = env.unwrapped
        self.axes = base.axes
        controllers = list(controllers)
        Ts = base.timing.frame_period
        if len(controllers) != self.axes or any(
                not isinstance(c, control.StateSpace) or c.ninputs != 1 or c.noutputs != 1
                or not np.isclose(float(c.dt), Ts, rtol=1e-9) for c in controllers):
            raise InvalidValueError(
                f"controllers must be {self.axes} SISO control.StateSpace systems with dt = {Ts!r} (the frame "
                f"period), got {controllers!r}", "controllers")
        self.controllers = tuple(controllers)
        self._ss = [tuple(np.asarray(m, float) for m in control.ssdata(c)) for c in controllers]
        self.streak = StreakTracker(env)
        self.reset()

    def reset(self) -> None:
        self._xc = [np.zeros(A.shape[0]) for A, *_ in self._ss]
        self.c = np.zeros(self.axes)
        self.streak.reset()

    def centroid(self, image: np.ndarray) -> np.ndarray | None:
        """The streak's centroid minus eta0 (axes,), or None for a frame without light or
        with an unclear streak (:class:`~estimators.control.supervisor.StreakTracker`)."""
        got, unclear = self.streak.measure(image)
        return None if got is None or unclear else np.asarray(got[2], float)

    def act(self, obs) -> np.ndarray:
        if obs["new_frame"]:
            m = self.centroid(obs["image"])
            if m is not None:
                for a, (A, B, C, D) in enumerate(self._ss):
                    self.c[a] = float(C[0] @ self._xc[a]) + float(D[0, 0]) * m[a]
                    self._xc[a] = A @ self._xc[a] + B[:, 0] * m[a]
        return self.c


class IntegratorPolicy(CentroidPolicy):
    """The plain camera loop: an integrator on the centroid, ``u <- u - g m / G0`` per frame.

    ``G0`` the plant's DC gain per axis, ``g`` the loop gain per frame, ``u`` the physical
    input held between frames (``c = u / action_scale``): ``-K(z) = -(g / (G0 s)) z / (z - 1)``.
    The default ``g = 0.2`` removes a constant offset in about ten frames; its loop on the
    paper's lightly damped mirror (3.2 Hz, damping 0.015, seen by the frames at its 0.68 Hz
    alias) has a gain margin of 5.5 dB, below the tuned loop's 6 dB, and rings
    (``blur-env analyze``); it is worse than no control on three of ``blur-env control``'s
    four scenarios: a strawman beside the tuned ``frame_rate``.

    Args:
        env: the env.
        gain: ``g``, the loop gain per frame (> 0).

    Raises:
        InvalidValueError: ``gain`` not positive and finite; a plant of zero or infinite DC gain.
    """

    name = "integrator"

    def __init__(self, env: gym.Env, gain: float = 0.2):
        base = env.unwrapped
        self.gain = number("gain", gain, positive=True)
        dc = np.array([p.dc_gain() for p in base.plants], float)
        if not np.all(np.isfinite(dc) & (dc != 0)):
            raise InvalidValueError(f"plant: the integrator needs a finite, nonzero DC gain, got {dc.tolist()}",
                                    "plant")
        scale = np.broadcast_to(np.asarray(base.action_scale, float), (base.axes,))
        Ts = base.timing.frame_period
        # c(j) = xc - k m, xc <- xc - k m (xc = c(j - 1)), k = g / (G0 s)
        ks = self.gain / (dc * scale)
        super().__init__(env, [control.ss([[1.0]], [[-k]], [[1.0]], [[-k]], Ts) for k in ks])
