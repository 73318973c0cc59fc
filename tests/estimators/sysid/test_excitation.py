"""identification_excitation: within the actuator's limits and the camera's room, in its band,
on the record's harmonics with the crest factor its docstring gives."""

from __future__ import annotations

import importlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blur_env import Camera, GaussianKernel, Plant, Timing
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.plant import discretize
from estimators.core.lifting import fast_trajectory, lift
from estimators.sysid import identification_excitation
from estimators.sysid.excitation import crest_factor

excitation = importlib.import_module("estimators.sysid.excitation")

TIMING = Timing(start_step=100)


def _outputs(u, plants, axes):
    lifted = lift([discretize(p, TIMING.tf) for p in plants], TIMING, axes)
    return fast_trajectory(lifted, np.zeros(lifted.nx), u)[1:] @ lifted.C.T


@settings(max_examples=15, deadline=None)
@given(st.floats(0.01, 1e4), st.floats(0.05, 1.0), st.integers(1, 2))
def test_the_input_stays_within_the_limits_and_the_spot_within_the_room(limit, fraction, axes):
    camera = Camera() if axes == 1 else Camera(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64, 64)))
    plants = [Plant.fsm()] * axes
    u = identification_excitation(plants, limit, timing=TIMING, camera=camera, axes=axes, frames=3,
                                  fraction=fraction)
    assert u.shape == (100 + 3 * 400, axes)
    assert np.all(np.abs(u) <= limit * (1 + 1e-12))
    y = _outputs(u, plants, axes)
    room = camera.room(axes) * fraction
    assert np.all(np.abs(y).max(axis=0) <= room * (1 + 1e-9))
    # one of the two bounds is reached: the input is as strong as the limits allow
    assert np.any(np.isclose(np.abs(u).max(axis=0), limit) | np.isclose(np.abs(y).max(axis=0), room))


def test_the_power_lies_in_the_band_and_the_axes_differ():
    band = (1.0, 10.0)
    u = identification_excitation(Plant.fsm(), 300.0, timing=Timing(), axes=2, frames=25, band=band,
                                  camera=Camera(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64, 64))))
    spectrum = np.abs(np.fft.rfft(u[:, 0])) ** 2
    f = np.fft.rfftfreq(len(u), d=1e-3)
    inside = (f >= 0.9 * band[0]) & (f <= 1.1 * band[1])
    assert spectrum[inside].sum() > 0.95 * spectrum.sum()
    assert abs(np.corrcoef(u[:, 0], u[:, 1])[0, 1]) < 0.5


def test_the_default_band_brackets_the_resonance():
    u = identification_excitation(Plant.fsm(), 1.0, frames=25)
    spectrum = np.abs(np.fft.rfft(u[:, 0])) ** 2
    f = np.fft.rfftfreq(len(u), d=1e-3)
    peak = f[np.argmax(spectrum)]
    assert 0.2 * 20 / (2 * np.pi) * 0.9 <= peak <= 5 * 20 / (2 * np.pi) * 1.1


def test_bad_arguments_are_refused_naming_them():
    cases = [({"limits": 0.0}, "identification_excitation: limits"),
             ({"limits": [1.0, 2.0]}, "identification_excitation: limits"),
             ({"band": (5.0, 1.0)}, "identification_excitation: band"),
             ({"band": (1.0, 600.0)}, "identification_excitation: band"),
             ({"fraction": 1.5}, "identification_excitation: fraction"),
             ({"lines": 0}, "identification_excitation: lines"),
             ({"frames": 0}, "identification_excitation: frames")]
    for kwargs, field in cases:
        with pytest.raises(InvalidValueError) as exc:
            identification_excitation(Plant.fsm(), **{"limits": 1.0, **kwargs})
        assert exc.value.field == field, kwargs
    with pytest.raises(InvalidInputError) as exc:
        identification_excitation("fsm", 1.0)
    assert exc.value.field == "identification_excitation: plant"


@pytest.mark.parametrize("start, lines, most", [(1000, 12, 2.45), (0, 12, 2.45), (1000, 30, 2.2)])
def test_the_crest_factor_is_what_the_docstring_says(start, lines, most):
    """Measured 2.29-2.35 (12 lines) and 2.07 (30), against 2.8-3.4 for Schroeder's phases
    on the same harmonics (the module docstring's numbers)."""
    timing = Timing(start_step=start)
    u = identification_excitation(Plant.fsm(), 1.0, timing=timing, frames=20, lines=lines)
    crest = float(crest_factor(u)[0])
    assert crest <= most, crest
    K = len(u)
    lo, hi = excitation._band(None, [Plant.fsm()], timing.tf)
    m = excitation._harmonics(lo, hi, lines, K, timing.tf)
    ell = np.arange(lines)
    schroeder = -2 * np.pi * np.array([np.sum(m[i] - m[:i]) for i in ell]) / lines
    assert crest < 0.85 * crest_factor(excitation._multisine(m, K, schroeder)[:, None])[0]
    # on the record's harmonics: all the power in the lines, none leaks between them
    power = np.abs(np.fft.rfft(u[:, 0])) ** 2
    assert power[m].sum() > (1 - 1e-12) * power.sum() and np.count_nonzero(power > 1e-12 * power.max()) == lines


def test_the_crest_factor_of_known_signals():
    k = np.arange(4000)
    assert crest_factor(np.sin(2 * np.pi * 5 * k / 4000)[:, None])[0] == pytest.approx(np.sqrt(2), rel=1e-9)
    assert crest_factor(np.sign(np.sin(2 * np.pi * 5 * k / 4000 + 0.1))[:, None])[0] == pytest.approx(1.0)


@pytest.mark.parametrize("plant, poles", [
    (Plant(A=[[-30.0]], B=[[30.0]], C=[[1.0]]), (30.0,)),  # first order: its pole, not 1 rad/s
    (Plant(A=[[0.0, -400.0, 0.0], [1.0, -0.6, 5.0], [0.0, 0.0, -80.0]], B=[[0.0], [0.0], [80.0]],
           C=[[0.0, 900.0, 0.0]]), (20.0, 80.0)),  # a mirror with an actuator lag
])
def test_the_default_band_comes_from_the_poles(plant, poles):
    lo, hi = excitation._band(None, [plant], 1e-3)
    assert lo == pytest.approx(0.2 * min(poles) / (2 * np.pi), rel=1e-6)
    assert hi == pytest.approx(5 * max(poles) / (2 * np.pi), rel=1e-6)
    u = identification_excitation(plant, 1.0, frames=10)
    assert np.all(np.isfinite(u)) and np.abs(u).max() <= 1.0 + 1e-12
    # a pole beyond the Nyquist frequency's reach: the band stops below it
    fast = Plant(A=[[-5000.0]], B=[[5000.0]], C=[[1.0]])
    assert excitation._band(None, [fast], 1e-3)[1] == pytest.approx(0.9 * 500.0)
    with pytest.raises(InvalidValueError, match="no pole off 0"):
        excitation._band(None, [Plant(A=[[0.0]], B=[[1.0]], C=[[1.0]])], 1e-3)
