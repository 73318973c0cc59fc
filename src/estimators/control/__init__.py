"""Controllers for the tip-tilt mirror, on the fast-rate state or on the frames.

One policy interface for baselines and trained agents, stable-baselines3's:
``policy.predict(obs) -> (action, state)``, with ``policy.reset()`` at each episode's start
and ``policy.wrap(env)`` giving the env whose observations the policy reads.

- :mod:`~estimators.control.lqr`: the discrete LQR gain (``scipy.linalg.solve_discrete_are``),
  :class:`LQRPolicy` on an estimator's fast-rate state (``FastStateObservation``) and
  :class:`OracleLQR` on the true state.
- :mod:`~estimators.control.baselines`: :class:`ZeroPolicy`, :class:`CentroidPolicy` (a camera
  loop on the frame centroid) and :class:`IntegratorPolicy` (its plain integrator).
- :mod:`~estimators.control.classical`: the tuned classical loops (python-control): an
  integrator with lead and notches under 45 degree / 6 dB margins, at the camera rate
  (:class:`FrameRatePolicy`) and at the fast rate on an estimator's state
  (:class:`FastClassicalPolicy`).
- :mod:`~estimators.control.loop_model`: the loop's LTI pieces (the fast plant, the lifted
  frame-rate plant, the loop over a frame period, estimators linearized).
- :mod:`~estimators.control.analysis`: :func:`loop_analysis`, sensitivities, disturbance
  rejection and margins of a loop (``blur-env analyze``).
- :mod:`~estimators.control.supervisor`: :class:`Supervisor`, a mode ladder over any loop
  (full, feedforward off, gain reduced, zero) that backs off when the frames say the loop
  makes the pointing worse or its model stops explaining them (the estimator loops' default).
"""

from .analysis import LoopAnalysis, loop_analysis
from .baselines import CentroidPolicy, IntegratorPolicy, ZeroPolicy
from .classical import (
    ClassicalDesign,
    DesignError,
    FastClassicalPolicy,
    FrameRatePolicy,
    design_fast_rate,
    design_frame_rate,
)
from .constrained import (
    antiwindup_gain,
    antiwindup_ladder,
    antiwindup_rung,
    antiwindup_step,
    circle_margin,
    demand_cutoff,
    held_model,
    jump_band,
    jump_forcing,
    saturation_gain,
)
from .lqr import SATURATION, LQRPolicy, OracleLQR, TrueStateObservation, dlqr, pointing_weights
from .policy import Policy
from .supervisor import MODES, Supervisor, SupervisorSettings, exposure_error

__all__ = [
    "SATURATION",
    "CentroidPolicy",
    "ClassicalDesign",
    "DesignError",
    "FastClassicalPolicy",
    "FrameRatePolicy",
    "IntegratorPolicy",
    "LoopAnalysis",
    "LQRPolicy",
    "MODES",
    "OracleLQR",
    "Policy",
    "Supervisor",
    "SupervisorSettings",
    "TrueStateObservation",
    "ZeroPolicy",
    "antiwindup_gain",
    "antiwindup_ladder",
    "antiwindup_rung",
    "antiwindup_step",
    "circle_margin",
    "demand_cutoff",
    "design_fast_rate",
    "design_frame_rate",
    "dlqr",
    "exposure_error",
    "held_model",
    "jump_band",
    "jump_forcing",
    "loop_analysis",
    "pointing_weights",
    "saturation_gain",
]
