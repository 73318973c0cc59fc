"""Plug in your own estimator: a linear Kalman filter on the frame's first moment.

Subclass ``estimators.Estimator``, implement ``_correct`` (frame j against ``x_prior`` and
``P_prior``, the prior it is fused with) and declare the covariance the base starts a prior
from (``P0``) and its process noise (``Q``): the base class checks each frame (masks hot
pixels, skips frames without light), propagates the prior between frames (``x_next``,
``P_next``), restarts on divergence and gives your estimator ``run``, ``trajectory`` and
the ``FastStateObservation`` wrapper for free.

    python examples/custom_estimator.py [--frames 12]
"""

import argparse

import gymnasium as gym
import numpy as np

import blur_env  # noqa: F401
from estimators import IBE, Correction, Diagnostics, Estimator, FastStateObservation
from estimators.core.lifting import vec_inputs


class CentroidKalman(Estimator):
    """``m1(j) = Cs x(j, 0) + Ds vec(us)`` (eq. 23-24, about eta0), one Kalman update per frame."""

    def __init__(self, *args, r: float = 1.0, **kwargs):
        super().__init__(*args, **kwargs)
        self.R = r * np.eye(self.axes)  # the first moment's noise, px^2
        self.P0 = self.default_P0()  # a prior set without a covariance starts from it
        self.Q = 1e-4 * self.P0  # the base's prediction: P_next = As P_post As^T + Q

    def _correct(self, Y, us) -> Correction:
        m1 = self.measure(Y)[: self.axes]
        if not np.all(np.isfinite(m1)):
            return Correction(self.x_prior.copy(), self.P_prior, Diagnostics(skipped=True, reason="no light"))
        Cs = self.lifted.Cs
        y = m1 - (Cs @ self.x_prior + self.lifted.Ds @ vec_inputs(us))
        S = Cs @ self.P_prior @ Cs.T + self.R
        K = self.P_prior @ Cs.T @ np.linalg.inv(S)
        x_post = self.x_prior + K @ y
        P_post = (np.eye(self.nx) - K @ Cs) @ self.P_prior
        return Correction(x_post, 0.5 * (P_post + P_post.T), Diagnostics(cost=float(y @ y), converged=True))


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=12)
    args = parser.parse_args()
    env = gym.make("TipTiltMirror-v0", max_frames=args.frames)
    for est in (CentroidKalman.from_env(env, r=4.0), IBE.from_env(env)):
        wrapped = FastStateObservation(env, est)
        x_hat, info = wrapped.reset(seed=1)
        errors = []
        while True:
            x_hat, _, terminated, truncated, info = wrapped.step(np.zeros(1, np.float32))
            errors.append(float(900.0 * (x_hat[1] - info["state"][1])))
            if terminated or truncated:
                break
        rms = np.sqrt(np.mean(np.square(errors[3 * 400:])))
        print(f"{type(est).__name__:15s} fast-rate output error {rms:8.3f} px RMS from frame 3")


if __name__ == "__main__":
    main()
