"""Estimators of the fast-rate state from slow, motion-blurred frames.

The package is layered: each sub-package imports only those below it (and the simulator,
:mod:`blur_env`, below them all), a contract ``lint-imports`` checks (pyproject.toml's
``[tool.importlinter]``). Top to bottom:

- :mod:`~estimators.cli`: the ``blur-env`` command.
- :mod:`~estimators.experiments`: the paper's experiments (compare, sweeps, recordings,
  the closed loop and training), reproducible from the command line and from Python.
- :mod:`~estimators.control`: controllers (LQR on an estimator's state, baselines) behind
  stable-baselines3's policy interface.
- :mod:`~estimators.wrappers`: the Gymnasium wrappers, FastStateObservation on one env and
  VectorFastStateObservation on a batch.
- :mod:`~estimators.sysid`: system identification from blur, ``identify`` (the plant and
  kernel of a recording by maximum likelihood) and its excitation.
- :mod:`~estimators.ibe`: IBE, Gauss-Newton on the whole streak (eq. 32), with its
  start-up and background model; :mod:`~estimators.moments`: MBE1, the Luenberger observer
  on the first moment (eq. 21), and MomentEKF, an extended Kalman filter on moments 1..p
  (filterpy); :mod:`~estimators.recording`: Recording, camera logs on disk
  (docs/recording.md). None of the three imports another.
- :mod:`~estimators.core`: what every estimator builds on: the interface they share
  (:mod:`~estimators.core.base`), multi-rate lifting (:mod:`~estimators.core.lifting`,
  eq. 7-9, 23-24), Propositions 1 and 2 (:mod:`~estimators.core.observability`), the image
  predictor over a horizon, its Jacobian and the CRLB (:mod:`~estimators.core.streak`), the
  kernel from still frames, Gaussian or a sampled PSF (:mod:`~estimators.core.calibration`),
  disturbance models that augment any estimator's state
  (:mod:`~estimators.core.disturbance_model`) and many estimators' updates at once
  (:mod:`~estimators.core.batch`).

The public names below come from ``core``, ``moments``, ``ibe``, ``wrappers``,
``recording`` and ``sysid``; ``control``, ``experiments`` and ``cli`` sit above them and none of their
names is imported here.
"""

from __future__ import annotations

import importlib
import sys

# Each public name and its home under estimators (the module that defines it, or the sub-package
# that exports it), imported on first use (PEP 562) by name, not by an import statement: the
# ``blur-env`` command imports :mod:`estimators.cli` for ``--help`` without the estimators,
# the simulator or SciPy behind them.
_HOMES = {
    "Correction": "core.base", "Diagnostics": "core.base", "Estimator": "core.base", "RunResult": "core.base",
    "update_many": "core.batch",
    "calibrate_kernel": "core.calibration", "calibrate_psf": "core.calibration", "PsfCalibration": "core.calibration",
    "DisturbanceModel": "core.disturbance_model",
    "Lifted": "core.lifting", "fast_trajectory": "core.lifting", "lift": "core.lifting",
    "is_observable": "core.observability", "mbep_locally_observable": "core.observability",
    "mbep_sequence_locally_observable": "core.observability", "mbep_sequence_sufficient": "core.observability",
    "mbep_sufficient": "core.observability",
    "cramer_rao_bound": "core.streak", "window_model": "core.streak",
    "MBE1": "moments.mbe", "mbe1_gain": "moments.mbe", "MomentEKF": "moments.ekf",
    "IBE": "ibe", "GaussNewtonSettings": "ibe", "StartupSettings": "ibe", "NuisanceSettings": "ibe",
    "Recording": "recording", "RecordingError": "recording",
    "FastStateObservation": "wrappers", "VectorFastStateObservation": "wrappers",
    "identify": "sysid", "Identification": "sysid", "identification_excitation": "sysid",
    "IdentificationWarning": "sysid", "IdentificationError": "sysid",
    "Adaptive": "sysid", "AdaptationSettings": "sysid",
    "save": "core.persist", "load": "core.persist", "StateFileError": "core.persist",
}

__all__ = [
    "IBE",
    "GaussNewtonSettings",
    "StartupSettings",
    "NuisanceSettings",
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
    "VectorFastStateObservation",
    "Recording",
    "RecordingError",
    "Correction",
    "Diagnostics",
    "RunResult",
    "Estimator",
    "Lifted",
    "calibrate_kernel",
    "calibrate_psf",
    "PsfCalibration",
    "cramer_rao_bound",
    "fast_trajectory",
    "lift",
    "update_many",
    "window_model",
    "identify",
    "Identification",
    "identification_excitation",
    "IdentificationWarning",
    "IdentificationError",
    "Adaptive",
    "AdaptationSettings",
    "save",
    "load",
    "StateFileError",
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


# The Gymnasium ids with the estimator's fast-rate state built in (TipTiltMirrorVibrationState-v0,
# ...: estimators.wrappers.registration, which registers them as it loads), wherever Gymnasium is
# loaded already: gym.make("estimators:<id>") and the RL Zoo's --gym-packages load it first. The
# ``blur-env`` command's --help loads neither (and so none of the estimators above).
if "gymnasium" in sys.modules:
    importlib.import_module(".wrappers.registration", __name__)
