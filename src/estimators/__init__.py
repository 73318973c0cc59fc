"""Estimators of the fast-rate state from slow, motion-blurred frames.

- :mod:`~estimators.lifting`: multi-rate lifting (eq. 7-9, 23-24).
- :mod:`~estimators.observability`: Propositions 1 and 2.
- :mod:`~estimators.base`: the interface every estimator shares.
- :mod:`~estimators.mbe`: MBE1, the Luenberger observer on the first moment (eq. 21).
- :mod:`~estimators.ekf`: MomentEKF, an extended Kalman filter on moments 1..p (filterpy).
- :mod:`~estimators.streak`: the image predictor over a horizon, its Jacobian, the CRLB.
- :mod:`~estimators.ibe`: IBE, Gauss-Newton on the whole streak (eq. 32).
- :mod:`~estimators.calibration`: the kernel from still frames.
- :mod:`~estimators.wrappers`: FastStateObservation, the Gymnasium wrapper.
- :mod:`~estimators.disturbance_model`: DisturbanceModel, disturbance states that augment
  any estimator's (tones, a bias, a band-limited term).
- :mod:`~estimators.recording`: Recording, camera logs on disk (docs/recording.md).
- :mod:`~estimators.experiments`: the paper's experiments (compare, sweeps, recordings),
  above the simulator and the estimators; :mod:`~estimators.cli`: the ``blur-env`` command.
  Neither is imported here.
"""

from .base import Correction, Diagnostics, Estimator, RunResult
from .calibration import calibrate_kernel
from .disturbance_model import DisturbanceModel
from .ekf import MomentEKF
from .ibe import IBE
from .lifting import Lifted, fast_trajectory, lift
from .mbe import MBE1, mbe1_gain
from .observability import (
    is_observable,
    mbep_locally_observable,
    mbep_sequence_locally_observable,
    mbep_sequence_sufficient,
    mbep_sufficient,
)
from .recording import Recording, RecordingError
from .streak import cramer_rao_bound, window_model
from .wrappers import FastStateObservation

__all__ = [
    "IBE",
    "MBE1",
    "MomentEKF",
    "is_observable",
    "mbe1_gain",
    "mbep_locally_observable",
    "mbep_sequence_locally_observable",
    "mbep_sequence_sufficient",
    "mbep_sufficient",
    "DisturbanceModel",
    "FastStateObservation",
    "Recording",
    "RecordingError",
    "Correction",
    "Diagnostics",
    "RunResult",
    "Estimator",
    "Lifted",
    "calibrate_kernel",
    "cramer_rao_bound",
    "fast_trajectory",
    "lift",
    "window_model",
]
