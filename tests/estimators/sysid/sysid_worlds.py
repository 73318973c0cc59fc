"""Recordings of a true world with a nominal model that is off, for the identification tests."""

from __future__ import annotations

import dataclasses

import numpy as np

from blur_env import GaussianKernel, Plant
from blur_env.plant import discretize
from estimators.core.lifting import lift
from estimators.experiments.episode import paper_setup
from estimators.experiments.logs import record
from estimators.recording import Recording
from estimators.sysid.model import axis_sensitivity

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


def _steady_errors(recording: Recording, estimator) -> tuple[np.ndarray, np.ndarray]:
    """``(output (J - 3, N, axes), state (J - 3, N, nx))``: the errors of ``estimator``'s a
    posteriori trajectory on ``recording`` against its truth, over the steady frames 3 .. J - 1."""
    res = estimator.run(recording.frames, recording.inputs)
    J, N = recording.n_frames, recording.timing.frame_steps
    C = np.vstack([p.C for p in recording.plants])
    n = recording.plants[0].n
    d = recording.states[: J * N] - res.trajectory[: J * N]
    y = np.stack([d[:, a * n:(a + 1) * n] @ C[a] for a in range(recording.axes)], axis=-1)
    return y.reshape(J, N, -1)[3:], d.reshape(J, N, -1)[3:]


def output_error(recording: Recording, estimator) -> float:
    """RMS output error (px) of ``estimator``'s a posteriori trajectory on ``recording``
    against its truth, over the steady frames 3 .. J - 1."""
    return float(np.sqrt(np.mean(_steady_errors(recording, estimator)[0] ** 2)))


def output_and_state_errors(recording: Recording, estimator) -> tuple[float, np.ndarray]:
    """``(output, per state (nx,))``: :func:`output_error` and each state's RMS error over
    the same frames (the states in the recording's coordinates, which an estimate on an
    identified model shares only where its parametrization keeps them)."""
    y, d = _steady_errors(recording, estimator)
    return float(np.sqrt(np.mean(y**2))), np.sqrt(np.mean(d**2, axis=(0, 1)))


def lag_plant(omega: float = 20.0, zeta: float = 0.015, gain: float = 2.25, rate: float = 50.0) -> Plant:
    """The paper's mirror behind a first-order actuator lag ``rate / (s + rate)`` (the structure
    of ``LAG_PLANT`` in tests/estimators/ibe/test_ibe_robust.py: states (mirror rate, mirror
    angle, actuator), the mirror driven by the actuator), 50 /s by default."""
    w2 = omega * omega
    return Plant(A=[[0.0, -w2, gain * w2 / 900.0], [1.0, -2.0 * zeta * omega, 0.0], [0.0, 0.0, -rate]],
                 B=[[0.0], [0.0], [rate]], C=[[0.0, 900.0, 0.0]])


#: A lag scene's nominal model off: the mirror as the issue's offsets, the lag's rate -7 %.
LAG_OFFSETS = dict(ISSUE_OFFSETS, rate=0.93)


def lag_recording(seed: int, offsets: dict, frames: int = 20):
    """``(truth_recording, nominal_recording, truth_plant)``: the paper's setup with the mirror
    behind a 50 /s lag (the env's gentle excitation), the nominal model's mirror, gain and
    lag rate multiplied by ``offsets`` and its kernel's peak and width by theirs."""
    truth = lag_plant()
    rec = record(paper_setup(plant=truth, frames=frames), seed)
    k = rec.camera.kernel
    kernel = GaussianKernel(sigma=k.std * offsets["width"], peak=k.peak * offsets["brightness"], center=k.center)
    plant = lag_plant(20.0 * offsets["natural_frequency"], 0.015 * offsets["damping"], 2.25 * offsets["gain"],
                      50.0 * offsets["rate"])
    nominal = dataclasses.replace(rec, plants=(plant,), camera=dataclasses.replace(rec.camera, kernel=kernel))
    return rec, nominal, truth


def assert_sensitivities(model, theta: np.ndarray, timing) -> None:
    """The parametrization's exact sensitivities of the lifted matrices (``axis_sensitivity``)
    equal central differences of the lifted matrices, to the differences' own rounding."""
    sens = axis_sensitivity(model, theta, timing)
    assert sens.dAs.shape[0] == len(theta) == model.size
    for p in range(len(theta)):
        h = 1e-6 * max(abs(theta[p]), float(np.abs(theta).max()) * 1e-3)
        step = np.zeros(len(theta))
        step[p] = h
        hi = lift(discretize(model.plant(theta + step), timing.tf), timing, 1)
        lo = lift(discretize(model.plant(theta - step), timing.tf), timing, 1)
        for name, exact in (("As", sens.dAs[p]), ("Bs", sens.dBs[p]), ("O", sens.dO[p]), ("Gc", sens.dGc[p])):
            fd = (getattr(hi, name) - getattr(lo, name)) / (2 * h)
            fd = fd[0] if name in ("O", "Gc") else fd
            scale = max(np.abs(exact).max(), np.abs(fd).max(), 1e-300)
            roundoff = 1e-13 * np.abs(getattr(hi, name)).max() / h  # the difference's own rounding
            assert np.abs(fd - exact).max() <= 2e-6 * scale + roundoff, (p, name)
