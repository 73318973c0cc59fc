"""System identification from blur: the plant and the kernel from a recording's streaks.

- :mod:`.model`: the parametrizations of an axis in the nominal's coordinates (natural
  frequency, damping ratio and DC gain; with an actuator lag's rate; or the observable
  canonical form's coefficients of any order) and the exact sensitivities of their lifted
  matrices.
- :mod:`.identify`: :func:`~estimators.sysid.identify.identify`, maximum likelihood with
  every frame's x(j, 0) by Levenberg-Marquardt on the block-arrow normal equations, the
  process noise chosen by the evidence; a poor fit warns
  (:class:`~estimators.sysid.identify.IdentificationWarning`), a degenerate one raises
  :class:`~estimators.sysid.identify.IdentificationError`.
- :mod:`.excitation`: :func:`~estimators.sysid.excitation.identification_excitation`, the
  documented input for identification.
- :mod:`.result`: :class:`~estimators.sysid.result.Identification`, the identified model,
  its Fisher covariance and its TOML config.
- :mod:`.tones`: :func:`~estimators.sysid.tones.identify_tones`, the disturbance's tones in a
  recording (how many, their frequencies with standard errors, amplitudes, phases, a bias)
  from the frames' centroids, spreads and third moments, :class:`~estimators.sysid.tones.ToneIdentification`
  and its :meth:`~estimators.sysid.tones.ToneIdentification.model`.
- :mod:`.adapt`: :class:`~estimators.sysid.adapt.Adaptive`, the IBE on a plant
  re-identified online from its own recent frames (:class:`~estimators.sysid.adapt.AdaptationSettings`).

The layer sits above the estimators and recordings (pyproject's import contract): it fits
their image model, starts from the IBE's states and reads recordings.
"""

from .adapt import AdaptationSettings, Adaptive
from .excitation import identification_excitation
from .identify import IdentificationError, IdentificationWarning, identify
from .result import Identification
from .tones import ToneIdentification, identify_tones

__all__ = ["AdaptationSettings", "Adaptive", "Identification", "IdentificationError", "IdentificationWarning",
           "ToneIdentification", "identification_excitation", "identify", "identify_tones"]
