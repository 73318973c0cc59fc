"""Recordings of a true world with a nominal model that is off, for the identification tests."""

from __future__ import annotations

import dataclasses

import numpy as np

from blur_env import GaussianKernel, Plant
from estimators.experiments.episode import paper_setup
from estimators.experiments.logs import record
from estimators.recording import Recording

#: The issue's nominal model: natural frequency +5 %, damping +20 %, flux +10 % (the peak: ``brightness``), width +5 %.
ISSUE_OFFSETS = {"natural_frequency": 1.05, "damping": 1.2, "brightness": 1.1, "width": 1.05, "gain": 1.0}


def mirror(omega: float = 20.0, zeta: float = 0.015, gain: float = 2.25) -> Plant:
    """The paper's mirror structure (``Plant.fsm()`` at the defaults) of any resonance."""
    return Plant(A=[[0.0, -omega * omega], [1.0, -2.0 * zeta * omega]], B=[[gain * omega * omega / 900.0], [0.0]],
                 C=[[0.0, 900.0]])


def off_recording(seed: int, offsets: dict, frames: int = 20, axes: int = 1):
    """``(truth_recording, nominal_recording, truth)``: the world is the paper's setup (the
    env's gentle excitation, ``blur-env record``); the nominal model multiplies the truth's
    parameters by ``offsets`` (``width`` a number or one per axis); ``truth`` maps the
    identified parameters' names to their true values."""
    world = paper_setup(axes=axes, frames=frames)
    rec = record(world, seed)
    k = rec.camera.kernel
    width = np.broadcast_to(np.asarray(offsets["width"], dtype=float), (2,))
    kernel = GaussianKernel(sigma=k.std * width, peak=k.peak * offsets["brightness"], center=k.center)
    plant = mirror(20.0 * offsets["natural_frequency"], 0.015 * offsets["damping"], 2.25 * offsets["gain"])
    nominal = dataclasses.replace(rec, plants=(plant,) * axes, camera=dataclasses.replace(rec.camera, kernel=kernel))
    truth = {}
    for a in range(axes):
        truth |= {f"axis{a}.natural_frequency": 20.0, f"axis{a}.damping": 0.015, f"axis{a}.gain": 2.25}
    truth["kernel.brightness"] = 1.0 / offsets["brightness"]
    if rec.camera.shape[0] == 1:
        truth["kernel.width"] = 1.0 / width[0]
    else:
        truth["kernel.width_x"], truth["kernel.width_y"] = 1.0 / width
    return rec, nominal, truth


def output_error(recording: Recording, estimator) -> float:
    """RMS output error (px) of ``estimator``'s a posteriori trajectory on ``recording``
    against its truth, over the steady frames 3 .. J - 1."""
    res = estimator.run(recording.frames, recording.inputs)
    J, N = recording.n_frames, recording.timing.frame_steps
    C = np.vstack([p.C for p in recording.plants])
    n = recording.plants[0].n
    d = recording.states[: J * N] - res.trajectory[: J * N]
    y = np.stack([d[:, a * n:(a + 1) * n] @ C[a] for a in range(recording.axes)], axis=-1)
    return float(np.sqrt(np.mean(y.reshape(J, N, -1)[3:] ** 2)))
