"""Baselines: no control, and the plain camera loop (an integrator on the frame centroid)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from .policy import Policy

__all__ = ["FrameRatePolicy", "ZeroPolicy"]


class ZeroPolicy(Policy):
    """No control: ``a = 0``."""

    name = "zero"

    def __init__(self, env: gym.Env):
        self._zero = np.zeros(env.unwrapped.axes, dtype=np.float32)

    def act(self, obs) -> np.ndarray:
        return self._zero


class FrameRatePolicy(Policy):
    """What a plain camera loop does: an integrator on the image centroid, updated once per frame.

    On each new frame, ``m = sum eta (Y - b)+ / sum (Y - b)+ - eta0`` (the centroid of the
    light above the known background ``b``, in px from the rest position) and
    ``u <- u - g m / G0`` with ``G0`` the plant's DC gain per axis and ``g`` the loop gain per
    frame; ``u`` is held between frames. The default ``g = 0.2`` removes a constant offset in about
    ten frames; at 0.5 the steps of ``u`` ring the paper's lightly damped mirror (3.2 Hz, damping
    0.015) so hard that the loop is worse than none.
    """

    name = "frame_rate"

    def __init__(self, env: gym.Env, gain: float = 0.2):
        base = env.unwrapped
        self.gain = float(gain)
        self.axes = base.axes
        self._center = np.asarray(base.camera.kernel.center, float)[: self.axes]
        self._background = np.asarray(base.camera.baseline, float)
        self._dc = np.array([p.dc_gain() for p in base.plants])
        self._scale = np.asarray(base.action_scale, float)
        H, W = base.camera.shape
        self._cols, self._rows = np.arange(W, dtype=float), np.arange(H, dtype=float)
        self.reset()

    def reset(self) -> None:
        self.u = np.zeros(self.axes)

    def centroid(self, image: np.ndarray) -> np.ndarray | None:
        """The light's centroid minus eta0 (axes,), or None for a frame without light."""
        w = np.clip(np.asarray(image, float) - self._background, 0.0, None)
        total = w.sum()
        if not total > 0:
            return None
        eta = [w.sum(axis=0) @ self._cols / total, w.sum(axis=1) @ self._rows / total]
        return np.array(eta[: self.axes]) - self._center

    def act(self, obs) -> np.ndarray:
        if obs["new_frame"]:
            m = self.centroid(obs["image"])
            if m is not None:
                self.u = self.u - self.gain * m / self._dc
        return self.u / self._scale
