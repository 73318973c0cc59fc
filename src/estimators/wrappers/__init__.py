"""Gymnasium wrappers that hand a controller the estimator's fast-rate state.

- :mod:`.single`: :class:`~estimators.wrappers.single.FastStateObservation` on one env.
- :mod:`.vector`: :class:`~estimators.wrappers.vector.VectorFastStateObservation` on a batch.
- :mod:`.bookkeeping`: what both do for each env (:class:`~estimators.wrappers.bookkeeping.EstimatorTrack`:
  when a frame is used and a period committed, the causal propagation, the guard, the info).
"""

from .bookkeeping import EstimatorTrack, check_camera
from .single import FastStateObservation
from .vector import VectorFastStateObservation

__all__ = ["EstimatorTrack", "FastStateObservation", "VectorFastStateObservation", "check_camera"]
