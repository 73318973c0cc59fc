"""The closed-loop disturbance scenarios, shared by ``blur-env control`` and ``blur-env train``.

| scenario       | disturbance through the plant's input (``blur_env.TASKS`` where registered)      |
|----------------|-----------------------------------------------------------------------------------|
| `none`         | none: damping the initial ringing                                                 |
| `vibration`    | tones at 5 and 12 Hz, above the camera's 1.25 Hz Nyquist rate (about 40, 20 px)   |
| `drift`        | a DC offset (about 50 px) plus a 0.2 Hz swing (about 100 px)                      |
| `band_limited` | low-pass noise, std 10 input units (about 20 px), cut-off 5 Hz                    |

Each scenario has the disturbance the plant gets (:data:`SCENARIOS`) and the disturbance
model an estimator that knows its structure is given (:data:`MODELS`, each
:func:`implied_model` of its disturbance): the tones' frequencies, a bias, not their
amplitudes or phases; for band-limited noise below the frames' Nyquist rate its cut-off and
its stationary standard deviation (a wider band is white to the frames: none). Both the closed-loop benchmark
(:mod:`~estimators.experiments.closed_loop`) and training
(:mod:`~estimators.experiments.training`) read them here, so neither imports the other for
them.
"""

from __future__ import annotations

import blur_env
from blur_env import BandLimited, Drift, Vibration, White
from blur_env.errors import InvalidInputError

from ..core.disturbance_model import DisturbanceModel

__all__ = ["FRAME_PERIOD", "MODELS", "SCENARIOS", "implied_model"]

#: The disturbance each scenario feeds through the plant's input (None: none).
SCENARIOS: dict[str, object] = {
    "none": None,
    "vibration": blur_env.TASKS["TipTiltMirrorVibration-v0"]["disturbance"],
    "drift": blur_env.TASKS["TipTiltMirrorDrift-v0"]["disturbance"],
    "band_limited": BandLimited(std=10.0, cutoff=5.0),
}


#: The frame period of the scenarios' camera (``blur_env.Timing()``'s: 400 fast steps of 1 ms).
FRAME_PERIOD = float(blur_env.Timing().tf * blur_env.Timing().frame_steps)


def implied_model(disturbance, frame_period: float = FRAME_PERIOD) -> DisturbanceModel | None:
    """The disturbance model a disturbance's structure implies, for the ``_d`` estimators.

    - :class:`~blur_env.Vibration` (a :class:`~blur_env.SweptVibration` too: its start):
      its tones' frequencies, ``DisturbanceModel(frequencies=f)``;
    - :class:`~blur_env.Drift`: its swing's tone and its offset's bias,
      ``DisturbanceModel(frequencies=(f,), bias=True)`` (a bias alone for ``f = 0``). One
      frame cannot tell them apart (the IBE's start-up holds the slow tone and lets the bias
      take the constant input); the frames that follow can (0.2 Hz turns by 29 degrees a
      frame period);
    - :class:`~blur_env.BandLimited` (first-order low-pass noise of cut-off ``f_c`` and
      stationary std ``sigma``): one band-limited state of its cut-off and, as its prior,
      its stationary std, ``DisturbanceModel(cutoff=f_c, std=sigma)``: the state the noise
      is, ``d/dt w = -2 pi f_c w + noise``, where ``f_c`` lies below the frames' Nyquist rate
      ``1 / (2 frame_period)``; a wider band (the noise forgets itself within a fraction of a
      frame period, ``1 / (2 pi f_c)`` under 127 ms at 400 ms frames) is white to a loop that
      acts on frames: None. Measured with ``blur-env control``'s band (5 Hz, seeds 0-2), the IBE
      loop given the model ended at 1.00x no control against 0.70x without it; at 1 Hz the
      model gives 0.55x against 0.73x without (seeds 0-5);
    - :class:`~blur_env.White` and None: None (white noise has no state to track).

    Args:
        disturbance: one of ``blur_env``'s disturbances, or None.
        frame_period: the camera's frame period in seconds (the band-limited rule).

    Returns:
        The model, or None where the disturbance has no structure to track.

    Raises:
        InvalidInputError: ``disturbance`` is not one of those.
    """
    if disturbance is None or isinstance(disturbance, White):
        return None
    if isinstance(disturbance, Vibration):
        return DisturbanceModel(frequencies=tuple(disturbance.frequencies))
    if isinstance(disturbance, Drift):
        tone = (disturbance.frequency,) if disturbance.frequency > 0 else ()
        return DisturbanceModel(frequencies=tone, bias=True)
    if isinstance(disturbance, BandLimited):
        if not disturbance.std > 0 or disturbance.cutoff >= 0.5 / frame_period:  # nothing the frames can track
            return None
        return DisturbanceModel(cutoff=disturbance.cutoff, std=disturbance.std)
    raise InvalidInputError(f"implied_model: disturbance must be a blur_env disturbance (Vibration, Drift, "
                            f"BandLimited, White) or None, got {disturbance!r}", "disturbance")


#: The disturbance model the estimators that take one get per scenario (None: none): each
#: scenario's :func:`implied_model`.
MODELS: dict[str, DisturbanceModel | None] = {name: implied_model(d) for name, d in SCENARIOS.items()}
