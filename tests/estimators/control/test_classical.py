"""The classical baselines: margins met and verified by python-control, refusals, the policies."""

from __future__ import annotations

import json

import control
import gymnasium as gym
import numpy as np
import pytest

import blur_env  # noqa: F401  (registers the tasks)
from blur_env import Timing
from blur_env.errors import InvalidInputError, InvalidValueError
from estimators import DisturbanceModel, MomentEKF
from estimators.control import (
    DesignError,
    FastClassicalPolicy,
    FrameRatePolicy,
    IntegratorPolicy,
    design_fast_rate,
    design_frame_rate,
)
from estimators.control.classical import notch_frequencies
from estimators.control.loop_model import frame_plant


def _margins_by_python_control(L):
    """Every crossover on a dense frequency response, independently of loop_margins."""
    w = np.geomspace(1e-4, np.pi / L.dt * 0.9999, 30000)
    gm, pm, *_ = control.stability_margins(control.frd(L, w), returnall=True)
    gm = np.atleast_1d(gm)
    gm = gm[np.isfinite(gm) & (gm > 0)]
    return (np.min(np.abs(20 * np.log10(gm))) if gm.size else np.inf,
            np.min(np.abs(np.atleast_1d(pm))) if np.size(pm) else np.inf)


@pytest.mark.parametrize(("readout", "model"), [(0, None), (0, DisturbanceModel(frequencies=(5.0, 12.0))),
                                               (350, None)])
def test_the_frame_rate_design_meets_45_degrees_and_6_db_with_the_cameras_delay(readout, model):
    env = gym.make("TipTiltMirror-v0", timing=Timing(readout_steps=readout))
    d = design_frame_rate(env, model)
    assert d.margins.meets(45.0, 6.0)
    gm_db, pm = _margins_by_python_control(d.controller * frame_plant(env))
    assert gm_db >= 6.0 - 1e-3 and pm >= 45.0 - 1e-3
    assert np.all(np.abs(control.poles(control.feedback(d.loop, 1))) < 1)
    assert json.loads(json.dumps(d.to_dict()))["margins"]["stable"] is True
    if model is not None:  # 5 Hz aliases to DC at 2.5 frames/s, 12 Hz to 0.5 Hz: both notched
        assert d.notches == (0.0, 0.5)
        z = np.exp(2j * np.pi * np.array([1e-9, 0.5]) * 0.4)
        assert np.all(np.abs(np.asarray(d.controller(z)).ravel()) < 1e-6)


def test_notches_only_where_the_camera_cannot_act():
    m = DisturbanceModel(frequencies=(0.2, 3.0, 5.0))
    assert notch_frequencies(m, 0.4) == pytest.approx((0.5, 0.0))  # 0.2 Hz is in the camera's band
    assert notch_frequencies(None, 0.4) == ()


def test_the_fast_rate_design_meets_its_margins():
    env = gym.make("TipTiltMirror-v0")
    d = design_fast_rate(env)
    assert d.rate == "fast" and d.margins.meets()
    gm_db, pm = _margins_by_python_control(d.loop)
    assert gm_db >= 6.0 - 1e-3 and pm >= 45.0 - 1e-3
    assert d.margins.crossover_hz[0] > 3.2  # above the mirror's resonance


def test_a_design_that_cannot_meet_the_margins_is_refused():
    env = gym.make("TipTiltMirror-v0")
    with pytest.raises(DesignError, match="meets 89 degrees"):
        design_frame_rate(env, min_phase_margin=89.0, min_gain_margin_db=40.0)
    with pytest.raises(ValueError, match="min_phase_margin"):
        design_frame_rate(env, min_phase_margin=95.0)
    with pytest.raises(InvalidInputError):
        design_frame_rate(env, model="tones")


def test_integrator_policy_is_the_plain_camera_loop():
    """c(j) = c(j-1) - g m(j) / (G0 s), held between frames."""
    env = gym.make("TipTiltMirror-v0", max_frames=5)
    pol = IntegratorPolicy(env, gain=0.2)
    base = env.unwrapped
    k = 0.2 / (base.plants[0].dc_gain() * float(np.asarray(base.action_scale).ravel()[0]))
    obs, _ = env.reset(seed=1)
    pol.reset()
    c = 0.0
    for _ in range(5 * 400):
        if obs["new_frame"]:
            c = c - k * pol.centroid(obs["image"])[0]
        action, _ = pol.predict(obs)
        assert float(action[0]) == pytest.approx(np.clip(c, -1, 1), rel=1e-6, abs=1e-9)  # the action is float32
        obs, *_ = env.step(action)
    with pytest.raises(InvalidValueError):
        IntegratorPolicy(env, gain=0.0)


def test_frame_rate_policy_runs_its_design_on_the_centroid():
    env = gym.make("TipTiltMirror-v0", max_frames=4)
    pol = FrameRatePolicy(env)
    A, B, C, D = (np.asarray(m) for m in control.ssdata(pol.designs[0].state_space()))
    obs, _ = env.reset(seed=0)
    pol.reset()
    xc, c = np.zeros(A.shape[0]), 0.0
    for _ in range(4 * 400):
        if obs["new_frame"]:
            m = pol.centroid(obs["image"])[0]
            c = float(C[0] @ xc + D[0, 0] * m)
            xc = A @ xc + B[:, 0] * m
        action, _ = pol.predict(obs)
        assert float(action[0]) == pytest.approx(np.clip(c, -1, 1), rel=1e-6, abs=1e-9)  # the action is float32
        obs, *_ = env.step(action)


def test_fast_classical_policy_acts_on_the_estimators_output():
    env = gym.make("TipTiltMirror-v0", max_frames=3)
    pol = FastClassicalPolicy(env, MomentEKF.from_env(env, order=2))
    loop = pol.wrap(env)
    obs, _ = loop.reset(seed=0)
    pol.reset()
    for _ in range(3 * 400):
        action, _ = pol.predict(obs)
        obs, _, term, trunc, info = loop.step(action)
        assert np.all(np.isfinite(action))
    with pytest.raises(InvalidInputError):
        FastClassicalPolicy(env, "ekf")
