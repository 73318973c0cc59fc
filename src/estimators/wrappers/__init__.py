"""Gymnasium wrappers that hand a controller the estimator's fast-rate state.

- :mod:`.single`: :class:`~estimators.wrappers.single.FastStateObservation` on one env.
- :mod:`.vector`: :class:`~estimators.wrappers.vector.VectorFastStateObservation` on a batch.
"""

from .single import FastStateObservation, check_camera
from .vector import VectorFastStateObservation

__all__ = ["FastStateObservation", "VectorFastStateObservation", "check_camera"]
