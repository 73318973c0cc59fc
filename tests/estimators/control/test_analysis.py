"""loop_analysis: the predicted rejection of a tone against the env's closed loop, the
margins' consistency with the design, the refusals."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

import blur_env  # noqa: F401  (registers the tasks)
from blur_env.errors import InvalidInputError, InvalidValueError
from estimators import MBE1
from estimators.control import (
    FrameRatePolicy,
    IntegratorPolicy,
    LQRPolicy,
    OracleLQR,
    ZeroPolicy,
    loop_analysis,
)
from estimators.control.analysis import measured_curve, measured_rejection

#: The model against the env: the centroid of a noisy frame and the float32 action differ
#: from the linear model's by far less than this (measured: within 4 %), over a 25-frame
#: window (the tone's aliases beat against it).
TOLERANCE = 0.08


def _quiet_camera_loop(env):
    return FrameRatePolicy(env, disturbance=None)


@pytest.mark.parametrize(("make", "frequency", "amplitude"), [
    # the same controller in the analysis and the episode: the camera loop designed for the
    # start's ringing alone (by default it weighs the env's disturbance, here the probing tone)
    (_quiet_camera_loop, 0.3, 40.0),    # in the camera's band: amplified by the loop's waterbed
    (_quiet_camera_loop, 3.18, 4.0),    # the mirror's resonance, damped through its alias
    (IntegratorPolicy, 2.9, 10.0),      # the plain integrator rings the mirror
    (lambda env: LQRPolicy(env, MBE1.from_env(env)), 0.05, 4.0),  # MBE1 in the loop (exact): amplified 7x
])
def test_predicted_rejection_matches_the_closed_loop_env(make, frequency, amplitude):
    env = gym.make("TipTiltMirror-v0")
    predicted = float(loop_analysis(env, make(env), frequencies=[frequency]).rejection[0])
    measured = measured_rejection({}, make, frequency, amplitude, frames=50, from_frame=25)
    assert measured == pytest.approx(predicted, rel=TOLERANCE)


def test_analysis_of_the_camera_loop_matches_its_design():
    env = gym.make("TipTiltMirror-v0")
    pol = FrameRatePolicy(env)
    a = loop_analysis(env, pol)
    d = pol.designs[0].margins
    assert a.structure == "camera" and a.exact and a.stable
    assert a.margins.gain_margin_db == pytest.approx(d.gain_margin_db, abs=0.05)
    assert a.margins.phase_margin_deg == pytest.approx(d.phase_margin_deg, abs=0.5)
    assert a.nyquist_hz == pytest.approx(1.25)
    assert a.frame_frequencies_hz.max() == pytest.approx(1.25)
    assert a.frequencies_hz.max() < 500.0
    # T = 1 - S at the camera, an LTI loop there
    assert np.all(np.abs(a.S - a.T) <= 1.0 + 1e-9) and np.all(np.abs(a.S + a.T) >= 1.0 - 1e-9)
    json.dumps(a.to_dict())


def test_the_integrators_gain_margin_is_below_6_db():
    env = gym.make("TipTiltMirror-v0")
    a = loop_analysis(env, IntegratorPolicy(env))
    assert 5.0 < a.margins.gain_margin_db < 6.0


def test_the_oracle_is_an_lti_loop_at_the_fast_rate():
    env = gym.make("TipTiltMirror-v0")
    a = loop_analysis(env, OracleLQR(env), frequencies=[0.1, 5.0, 100.0])
    assert a.structure == "oracle" and a.stable
    np.testing.assert_allclose(a.complementary, np.abs(1 - a.rejection * np.exp(0j)), atol=1.0)
    assert a.rejection[0] < 0.01


def test_refusals_name_the_field():
    env = gym.make("TipTiltMirror-v0")
    with pytest.raises(InvalidInputError) as exc:
        loop_analysis(env, ZeroPolicy(env))
    assert exc.value.field == "controller"
    with pytest.raises(InvalidValueError) as exc:
        loop_analysis(env, IntegratorPolicy(env), frequencies=[600.0])
    assert exc.value.field == "frequencies"
    with pytest.raises(ValueError):
        loop_analysis(env, IntegratorPolicy(env), axis=1)


def test_a_measured_curve_matches_the_linear_loop_where_one_exists():
    # the quiet camera loop is exact: its measured curve, tone by tone at 10 px RMS open
    # loop, must agree with its analysis (0.3 Hz: amplified by the waterbed; 3.18 Hz: the
    # mirror's resonance)
    env = gym.make("TipTiltMirror-v0")
    freqs = [0.3, 3.18]
    predicted = loop_analysis(env, _quiet_camera_loop(env), frequencies=freqs).rejection
    m = measured_curve({}, _quiet_camera_loop, freqs, frames=50, from_frame=25)
    assert m.frequencies_hz.tolist() == freqs and not m.left.any()
    np.testing.assert_allclose(m.rejection, predicted, rtol=TOLERANCE)
    d = json.loads(json.dumps(m.to_dict()))
    assert d["name"] == "frame_rate" and d["output_px"] == 10.0 and len(d["rejection"]) == 2


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"frequencies": []}, "frequencies"), ({"frequencies": [-1.0]}, "frequencies"),
    ({"frequencies": [1.0], "output_px": 0.0}, "output_px"),
    ({"frequencies": [1.0], "frames": 10, "from_frame": 10}, "from_frame"),
])
def test_measured_curve_refuses_bad_input_naming_the_field(kwargs, field):
    with pytest.raises(ValueError) as err:
        measured_curve({}, ZeroPolicy, **kwargs)
    assert field in str(err.value)
