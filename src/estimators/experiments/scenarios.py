"""The closed-loop disturbance scenarios, shared by ``blur-env control`` and ``blur-env train``.

| scenario       | disturbance through the plant's input (``blur_env.TASKS`` where registered)      |
|----------------|-----------------------------------------------------------------------------------|
| `none`         | none: damping the initial ringing                                                 |
| `vibration`    | tones at 5 and 12 Hz, above the camera's 1.25 Hz Nyquist rate (about 40, 20 px)   |
| `drift`        | a DC offset (about 50 px) plus a 0.2 Hz swing (about 100 px)                      |
| `band_limited` | low-pass noise, std 10 input units (about 20 px), cut-off 5 Hz                    |

Each scenario has the disturbance the plant gets (:data:`SCENARIOS`) and the disturbance
model an estimator that knows its structure is given (:data:`MODELS`): the tones'
frequencies, a bias, not their amplitudes or phases. Both the closed-loop benchmark
(:mod:`~estimators.experiments.closed_loop`) and training
(:mod:`~estimators.experiments.training`) read them here, so neither imports the other for
them.
"""

from __future__ import annotations

import blur_env
from blur_env import BandLimited

from ..core.disturbance_model import DisturbanceModel

__all__ = ["MODELS", "SCENARIOS"]

#: The disturbance each scenario feeds through the plant's input (None: none).
SCENARIOS: dict[str, object] = {
    "none": None,
    "vibration": blur_env.TASKS["TipTiltMirrorVibration-v0"]["disturbance"],
    "drift": blur_env.TASKS["TipTiltMirrorDrift-v0"]["disturbance"],
    "band_limited": BandLimited(std=10.0, cutoff=5.0),
}
#: The disturbance model the estimators that take one get per scenario (None: none).
MODELS: dict[str, DisturbanceModel | None] = {
    "none": None,
    "vibration": DisturbanceModel(frequencies=(5.0, 12.0)),
    # the swing's tone and the offset's bias: one frame cannot tell them apart (the IBE's
    # start-up holds the slow tone and lets the bias take the constant input), the frames
    # that follow can (the tone turns by 29 degrees a frame period)
    "drift": DisturbanceModel(frequencies=(0.2,), bias=True),
    # none: 5 Hz noise forgets itself in 32 ms, far less than a 400 ms frame period, so no
    # estimate from the frames predicts it between them
    "band_limited": None,
}
