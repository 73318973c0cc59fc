"""Controllers for the tip-tilt mirror, on the fast-rate state or on the frames.

One policy interface for baselines and trained agents, stable-baselines3's:
``policy.predict(obs) -> (action, state)``, with ``policy.reset()`` at each episode's start
and ``policy.wrap(env)`` giving the env whose observations the policy reads.

- :mod:`~estimators.control.lqr`: the discrete LQR gain (``scipy.linalg.solve_discrete_are``),
  :class:`LQRPolicy` on an estimator's fast-rate state (``FastStateObservation``) and
  :class:`OracleLQR` on the true state.
- :mod:`~estimators.control.baselines`: :class:`ZeroPolicy` and :class:`FrameRatePolicy`, an
  integrator on the image centroid updated at the camera rate (a plain camera loop).
"""

from .baselines import FrameRatePolicy, ZeroPolicy
from .lqr import LQRPolicy, OracleLQR, TrueStateObservation, dlqr, pointing_weights
from .policy import Policy

__all__ = [
    "FrameRatePolicy",
    "LQRPolicy",
    "OracleLQR",
    "Policy",
    "TrueStateObservation",
    "ZeroPolicy",
    "dlqr",
    "pointing_weights",
]
