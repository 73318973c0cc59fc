"""Estimators of the fast-rate state from slow, motion-blurred frames.

- :mod:`~estimators.core.lifting`: multi-rate lifting (eq. 7-9, 23-24).
- :mod:`~estimators.core.observability`: Propositions 1 and 2.
- :mod:`~estimators.core.base`: the interface every estimator shares.
- :mod:`~estimators.moments.mbe`: MBE1, the Luenberger observer on the first moment (eq. 21).
- :mod:`~estimators.moments.ekf`: MomentEKF, an extended Kalman filter on moments 1..p (filterpy).
- :mod:`~estimators.core.streak`: the image predictor over a horizon, its Jacobian, the CRLB.
- :mod:`~estimators.ibe.estimator`: IBE, Gauss-Newton on the whole streak (eq. 32).
- :mod:`~estimators.core.calibration`: the kernel from still frames.
- :mod:`~estimators.wrappers.single`: FastStateObservation, the Gymnasium wrapper.
- :mod:`~estimators.core.disturbance_model`: DisturbanceModel, disturbance states that augment
  any estimator's (tones, a bias, a band-limited term).
- :mod:`~estimators.recording.archive`: Recording, camera logs on disk (docs/recording.md).
- :mod:`~estimators.experiments`: the paper's experiments (compare, sweeps, recordings),
  above the simulator and the estimators; :mod:`~estimators.cli`: the ``blur-env`` command.
  Neither is imported here.
"""

from __future__ import annotations

import importlib

# Each public name and the module that defines it, imported on first use (PEP 562): the
# ``blur-env`` command imports :mod:`estimators.cli` for ``--help`` without the estimators,
# the simulator or SciPy behind them.
_HOMES = {
    "Correction": "core.base", "Diagnostics": "core.base", "Estimator": "core.base", "RunResult": "core.base",
    "calibrate_kernel": "core.calibration",
    "DisturbanceModel": "core.disturbance_model",
    "MomentEKF": "moments.ekf",
    "IBE": "ibe",
    "Lifted": "core.lifting", "fast_trajectory": "core.lifting", "lift": "core.lifting",
    "MBE1": "moments.mbe", "mbe1_gain": "moments.mbe",
    "is_observable": "core.observability", "mbep_locally_observable": "core.observability",
    "mbep_sequence_locally_observable": "core.observability", "mbep_sequence_sufficient": "core.observability",
    "mbep_sufficient": "core.observability",
    "Recording": "recording", "RecordingError": "recording",
    "cramer_rao_bound": "core.streak", "window_model": "core.streak",
    "FastStateObservation": "wrappers",
}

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


def __getattr__(name: str):
    """A public name, imported from its module on first use (then cached here)."""
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'estimators' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{home}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
