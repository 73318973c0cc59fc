"""The estimator core, below every estimator: the interface they share, the lifted model,
observability, the image model over a horizon and its bound, calibration, disturbance models.

- :mod:`.base`: :class:`~estimators.core.base.Estimator` (the interface), its result and diagnostics.
- :mod:`.lifting`: multi-rate lifting (eq. 7-9, 23-24).
- :mod:`.observability`: Propositions 1 and 2.
- :mod:`.streak`: the image predictor over a horizon, its Jacobian, the Cramér-Rao bound.
- :mod:`.calibration`: the kernel from still frames: a Gaussian fit
  (:func:`~estimators.core.calibration.calibrate_kernel`) or a sampled PSF with its
  uncertainty, super-resolved from known offsets
  (:func:`~estimators.core.calibration.calibrate_psf`, :class:`~estimators.core.calibration.PsfCalibration`).
- :mod:`.disturbance_model`: disturbance states that augment any estimator's.
- :mod:`.batch`: :func:`~estimators.core.batch.update_many`, many estimators' updates at once.

It imports the simulator (:mod:`blur_env`) and nothing above it.
"""
