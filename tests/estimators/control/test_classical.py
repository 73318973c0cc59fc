"""The classical baselines: margins met and verified by python-control, refusals, the policies."""

from __future__ import annotations

import dataclasses
import json

import control
import gymnasium as gym
import numpy as np
import pytest

import blur_env  # noqa: F401  (registers the tasks)
from blur_env import BandLimited, Drift, Plant, Timing, Vibration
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


@pytest.mark.filterwarnings("ignore::UserWarning", "ignore::RuntimeWarning")
def test_a_design_that_cannot_meet_the_margins_is_refused():
    """A mirror that rings up (a mode growing e-fold every 2 s) needs gain a camera loop
    cannot give within the margins; on a stable mirror the camera loop, which weighs the
    error it leaves, backs off to a gain that meets even 89 degrees and 40 dB."""
    unstable = Plant(A=np.array([[0.0, -400.0], [1.0, 1.0]]), B=np.array([[1.0], [0.0]]),
                     C=np.array([[0.0, 900.0]]), D=np.zeros((1, 1)), Bw=np.array([[1.0], [0.0]]))
    with pytest.raises(DesignError, match="meets 45 degrees"):
        design_frame_rate(gym.make("TipTiltMirror-v0", plant=unstable))
    env = gym.make("TipTiltMirror-v0")
    timid = design_frame_rate(env, min_phase_margin=89.0, min_gain_margin_db=40.0)
    assert timid.margins.meets(89.0, 40.0)
    assert timid.parameters["predicted_rms_px"] <= timid.parameters["predicted_rms_px_no_control"]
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


@pytest.mark.slow
@pytest.mark.parametrize("disturbance", [
    BandLimited(std=10.0, cutoff=1.0), BandLimited(std=10.0, cutoff=10.0),
    Vibration(frequencies=(7.0,), amplitudes=(20.0,)), Drift(offset=20.0, amplitude=40.0, frequency=0.1),
])
def test_the_frame_rate_design_weighs_the_disturbance_it_faces(disturbance):
    """Held-out disturbances (not the scenarios'): the tuned loop's predicted RMS error over an
    episode is below no control's, and tuned for this disturbance it beats the design tuned
    for the start's ringing alone on it, to the 1 % a local search leaves (its own objective)."""
    env = gym.make("TipTiltMirror-v0", disturbance=disturbance)
    d = design_frame_rate(env)
    p = d.parameters
    assert d.margins.meets(45.0, 6.0)
    assert p["predicted_rms_px"] < 0.95 * p["predicted_rms_px_no_control"]
    quiet = design_frame_rate(env, disturbance=None)
    from estimators.control.classical import _frame_episode_objective

    objective = _frame_episode_objective(env, 0, disturbance, 30, 3)
    tf = [np.asarray(v[0][0], float) for v in control.tfdata(quiet.controller)[:2]]
    assert p["predicted_rms_px"] <= 1.01 * np.sqrt(objective(*tf))  # a local search: to 1 %


def test_bad_design_windows_and_disturbances_are_refused_naming_the_field():
    env = gym.make("TipTiltMirror-v0")
    with pytest.raises(InvalidValueError, match="disturbance"):
        design_frame_rate(env, disturbance="wind")
    with pytest.raises(InvalidInputError, match="disturbance"):
        design_frame_rate(env, disturbance=3.0)
    with pytest.raises(ValueError, match="frames"):
        design_frame_rate(env, frames=1)
    with pytest.raises(ValueError, match="from_frame"):
        design_frame_rate(env, frames=5, from_frame=5)


@pytest.mark.slow
def test_the_tuned_camera_loop_beats_no_control_on_held_out_band_limited_noise():
    """Band-limited noise at 2 Hz (not a scenario's): the camera loop, designed for it, beats
    no control on the mean of 4 seeds, as its prediction says."""
    from estimators.control import ZeroPolicy

    dist = BandLimited(std=10.0, cutoff=2.0)

    def rms(make, seed):
        env = gym.make("TipTiltMirror-v0", disturbance=dist, max_frames=20)
        policy = make(env)
        policy.reset()
        obs, _ = env.reset(seed=seed)
        errors, done = [], False
        while not done:
            action, _ = policy.predict(obs)
            obs, _, term, trunc, info = env.step(action)
            assert not term
            errors.append(float(info["output"][0] ** 2))
            done = trunc
        return np.sqrt(np.mean(errors[env.unwrapped.timing.frame_start(3):]))

    zero = np.mean([rms(ZeroPolicy, s) for s in range(4)])
    loop = np.mean([rms(FrameRatePolicy, s) for s in range(4)])
    assert loop < 0.95 * zero, (loop, zero)


@pytest.mark.slow
def test_the_tuned_camera_loop_beats_no_control_under_stray_light_it_is_not_told_of():
    """A ramp of stray light (0 to 400 counts) and a blob of 2.7 times the streak's light in a
    glow, 500 px from the rest position, on the vibration task: the camera loop measures the
    streak, not the light's centroid (which the blob pulls hundreds of px: 6.8 times no
    control before), and beats no control on the mean of 3 seeds, never leaving the sensor.
    (Where stray light lies within a streak's length of it, the frames are unclear and the
    loop holds its command: :class:`~estimators.control.baselines.CentroidPolicy`.)"""
    from blur_env.kernel import StrayLight
    from blur_env.stray import Ramp
    from estimators.control import ZeroPolicy
    from estimators.experiments.closed_loop import run_episode

    vib = blur_env.TASKS["TipTiltMirrorVibration-v0"]["disturbance"]
    cam = gym.make("TipTiltMirror-v0").unwrapped.camera
    light = (Ramp(low=0.0, high=400.0).image(cam.shape) + StrayLight(peak=3000.0, center=(1300.0, 0.0), sigma=40.0)
             .image(cam.shape) + StrayLight(peak=150.0, center=(1300.0, 0.0), sigma=400.0).image(cam.shape))
    env = gym.make("TipTiltMirror-v0", disturbance=vib, camera=dataclasses.replace(cam, stray_light=light))
    rms = {"zero": [], "loop": []}
    for seed in range(3):
        for key, policy in (("zero", ZeroPolicy(env)), ("loop", FrameRatePolicy(env, DisturbanceModel(
                frequencies=vib.frequencies)))):
            ep = run_episode(policy, env, seed)
            assert not ep["left_sensor"], (key, seed)
            rms[key].append(float(np.sqrt(ep["errors"][ep["start"]:].mean())))
    assert np.mean(rms["loop"]) < np.mean(rms["zero"]), rms
