"""The supervisor's safety rules: the streak told apart from stray light, the unwinding zero
mode, the rules that hold a loop back, and loops that must not leave the sensor."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import blur_env
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.kernel import StrayLight
from blur_env.stray import Changing
from estimators.control import Supervisor, SupervisorSettings, ZeroPolicy, exposure_error
from estimators.control.baselines import IntegratorPolicy
from estimators.control.supervisor import FLUX_BAND, StreakTracker, unwind_gain
from estimators.experiments.closed_loop import make_policy, run_episode
from estimators.experiments.scenarios import MODELS

VIB = blur_env.TASKS["TipTiltMirrorVibration-v0"]["disturbance"]
X = np.arange(1600, dtype=float)
SPOT = 3000.0 * np.sqrt(2 * np.pi) * 15.0  # the light of a static spot of peak 3000, sigma 15


def _gauss(at: float, peak: float, sigma: float) -> np.ndarray:
    return peak * np.exp(-0.5 * ((X - at) / sigma) ** 2)


def _noisy(profile: np.ndarray, seed: int = 0) -> np.ndarray:
    """The profile as a frame (1, 1600) with read noise of 5 counts."""
    return (profile + np.random.default_rng(seed).normal(0.0, 5.0, profile.shape))[None, :]


def _frame(streak_at: float, *stray: tuple, seed: int = 0) -> np.ndarray:
    """A frame (1, 1600): a static spot at ``streak_at``, an offset of 100, the stray humps."""
    image = 100.0 + _gauss(streak_at, 3000.0, 15.0)
    for at, peak, sigma in stray:
        image = image + _gauss(at, peak, sigma)
    return _noisy(image, seed)


# --- the streak apart from stray light ----------------------------------------------------------


@pytest.mark.parametrize("blob_at", [300.0, 450.0, 1200.0])
def test_the_streak_is_told_from_a_blob_of_its_light_in_a_glow(blob_at):
    # a blob of 1.3 times the streak's light on a glow of 150 counts, sigma 400 px, under both:
    # the plain search joins them into one run; the opening takes the glow for background
    image = _frame(830.0, (blob_at, 1.3 * 3000.0 * 15.0 / 40.0, 40.0), (blob_at, 150.0, 400.0))
    got = exposure_error(image, np.array([800.0]), np.zeros(1), np.array([225.0]), near=np.zeros(1), light=SPOT)
    assert got[2][0] == pytest.approx(30.0, abs=1.0)  # the streak's mean, 30 px from the centre
    assert got[4][0] == pytest.approx(SPOT, rel=0.05)


def test_without_a_glow_the_plain_search_is_kept():
    # (the opening would eat the middle of a streak wider than its window)
    wide = 100.0 + sum(_gauss(x, 300.0, 15.0) for x in np.linspace(500.0, 1100.0, 61))  # a 600 px streak
    image = _noisy(wide)
    light = float(np.sum(wide - 100.0))
    got = exposure_error(image, np.array([800.0]), np.zeros(1), np.array([225.0]), near=np.zeros(1), light=light)
    assert got[2][0] == pytest.approx(0.0, abs=1.0) and got[4][0] == pytest.approx(light, rel=0.02)
    assert got[3][0] == pytest.approx(np.std(np.linspace(500.0, 1100.0, 61)), rel=0.05)


def test_a_blob_on_the_streak_makes_the_frame_unclear_and_the_next_clear_one_is_found_again():
    env = gym.make("TipTiltMirror-v0")
    tracker = StreakTracker(env)
    got, unclear = tracker.measure(_frame(810.0))
    assert not unclear and got[2][0] == pytest.approx(10.0, abs=0.5)
    flux = tracker.flux
    # a blob of the streak's light on it: twice the light, a blend's mean
    got, unclear = tracker.measure(_frame(820.0, (860.0, 3000.0, 15.0)))
    assert unclear and got[4][0] > FLUX_BAND * flux / 1.3
    assert tracker.flux == flux  # neither the flux nor the place looked at moved
    # the blob moves on, 200 px off: the streak near the last clear one is taken, not the blob
    got, unclear = tracker.measure(_frame(815.0, (1010.0, 3000.0, 15.0)))
    assert not unclear and got[2][0] == pytest.approx(15.0, abs=0.5)


def test_the_tracker_learns_a_brighter_spot():
    env = gym.make("TipTiltMirror-v0")
    tracker = StreakTracker(env)
    bright = 100.0 + _gauss(800.0, 1.5 * tracker.light / (np.sqrt(2 * np.pi) * 15.0), 15.0)
    for _ in range(5):
        got, unclear = tracker.measure(_noisy(bright))
        assert not unclear
    assert tracker.flux == pytest.approx(1.5 * tracker.light, rel=0.02)


def test_the_camera_loops_centroid_is_the_streaks_not_the_stray_lights():
    env = gym.make("TipTiltMirror-v0")
    loop = IntegratorPolicy(env)
    tracker_light = loop.streak.light
    peak = tracker_light / (np.sqrt(2 * np.pi) * 15.0)
    image = _noisy(100.0 + _gauss(840.0, peak, 15.0) + _gauss(300.0, 1500.0, 40.0) + _gauss(300.0, 150.0, 400.0))
    assert loop.centroid(image)[0] == pytest.approx(40.0, abs=1.0)
    # a plain centroid of the light above the background would be pulled hundreds of px
    w = np.clip(image[0] - 100.0, 0.0, None)
    assert abs(float(w @ X / w.sum()) - 800.0 - 40.0) > 100.0


# --- the unwinding zero mode ------------------------------------------------------------------


def test_the_unwinding_takes_back_a_ring_the_loop_put_into_the_mirror():
    env = gym.make("TipTiltMirror-v0", disturbance=VIB)
    sup = Supervisor(ZeroPolicy(env), env)
    A, B, C, _ = sup._plant
    scale = np.asarray(env.unwrapped.action_scale, float)
    K = unwind_gain(A, B, C, scale, sup._room)
    x = np.array([20.0 * 400.0 / 900.0, 0.0])  # a ring of 400 px amplitude, at its zero crossing
    free, unwound = x.copy(), x.copy()
    peaks_free, peaks = [], []
    for _ in range(400):
        a = np.clip(-(K @ unwound), -1.0, 1.0)
        unwound = A @ unwound + B @ (a * scale)
        free = A @ free
        peaks.append(abs(float((C @ unwound)[0])))
        peaks_free.append(abs(float((C @ free)[0])))
    assert max(peaks_free[200:]) > 300.0  # the mirror alone rings on (damping 0.015)
    assert max(peaks[200:]) < 0.03 * 400.0 and peaks[-1] < 1.0  # 3 % left after 200 ms, under 1 px at 400


def test_the_zero_mode_holds_exactly_zero_until_the_loop_acted_and_with_unwind_off():
    env = gym.make("TipTiltMirror-v0")
    sup = Supervisor(ZeroPolicy(env), env)
    sup.mode = "zero"
    assert np.array_equal(sup.act(None), np.zeros(1)) and not np.signbit(sup.act(None)).any()
    sup._xu = np.array([0.0, 0.3])  # the loop's inputs left a 270 px offset
    assert sup.act(None)[0] < -0.1
    off = Supervisor(ZeroPolicy(env), env, SupervisorSettings(unwind=False))
    off.mode, off._xu = "zero", np.array([0.0, 0.3])
    assert np.array_equal(off.act(None), np.zeros(1))


@pytest.mark.parametrize(("field", "value", "error"), [
    ("unwind", 1, InvalidInputError), ("unwind", "yes", InvalidInputError),
    ("resume_misfit", 0.0, InvalidValueError), ("resume_misfit", float("nan"), InvalidValueError),
    ("implied", 0.5, InvalidValueError), ("implied", "x", InvalidInputError),
])
def test_bad_safety_settings_are_refused_naming_the_field(field, value, error):
    with pytest.raises(error) as info:
        SupervisorSettings(**{field: value})
    assert info.value.field == f"SupervisorSettings.{field}"


# --- the rules that hold a loop back --------------------------------------------------------------


def _down(sup: Supervisor) -> None:
    """The ladder at zero after a loop worse than it."""
    for j, (e, mode) in enumerate([(50.0, "zero"), (50.0, "zero"), (100.0, "full"), (100.0, "full"),
                                   (100.0, "full")]):
        sup.observe(j, (e, e), 1.0, mode)
    assert sup.mode == "zero"


def test_no_trial_up_while_the_model_misfits_the_frames():
    sup = Supervisor(ZeroPolicy(gym.make("TipTiltMirror-v0")), gym.make("TipTiltMirror-v0"))
    _down(sup)
    for j in range(5, 30):
        sup.observe(j, (50.0, 50.0), 5.0, "zero")  # misfit 5 > resume_misfit 3
    assert sup.mode == "zero" and sup.reason == "worse than zero"
    for j in range(30, 33):
        sup.observe(j, (50.0, 50.0), 1.0, "zero")
    assert sup.mode != "zero" and sup.reason == "trial up"


def test_no_trial_up_on_unclear_frames_and_unclear_errors_count_for_no_mode():
    sup = Supervisor(ZeroPolicy(gym.make("TipTiltMirror-v0")), gym.make("TipTiltMirror-v0"))
    _down(sup)
    zero_records = len(sup._records["zero"])
    for j in range(5, 30):
        sup.observe(j, (50.0, 50.0), 1.0, "zero", unclear=j % 2 == 0)  # every other frame unclear
    assert sup.mode == "zero" and len(sup._records["zero"]) == zero_records + 13
    assert [h["unclear"] for h in sup.history[-2:]] == [True, False]


# --- loops on hard scenes: never off the sensor, not worse than no control ------------------------


def _blob_in_glow(at: float) -> tuple:
    return (StrayLight(peak=1500.0, center=(at, 0.0), sigma=40.0), StrayLight(peak=150.0, center=(at, 0.0),
                                                                               sigma=400.0))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["mbe1_lqr", "ekf_classical", "ekf_lqr_d"])
def test_a_loop_under_moving_stray_light_never_leaves_and_is_no_worse_than_no_control(name):
    # a blob in a glow that crosses the streak's place at 25 px a frame (seed 3: a start
    # ringing 500 px, where the EKF's first estimate takes the streak the wrong way)
    cam = gym.make("TipTiltMirror-v0").unwrapped.camera
    light = Changing(light=_blob_in_glow(800.0 - 450.0), velocity=(25.0, 0.0))
    env = gym.make("TipTiltMirror-v0", disturbance=VIB, camera=dataclasses.replace(cam, stray_light=light))
    for seed in (3, 5):
        zero = run_episode(ZeroPolicy(env), env, seed)
        loop = run_episode(make_policy(name, env, MODELS["vibration"]), env, seed)
        assert not zero["left_sensor"] and not loop["left_sensor"], (name, seed)
        start = zero["start"]
        assert np.sqrt(loop["errors"][start:].mean()) <= 1.1 * np.sqrt(zero["errors"][start:].mean()), (name, seed)


def test_a_loop_a_little_worse_than_the_open_loop_frame_after_frame_is_caught_by_the_cusum():
    env = gym.make("TipTiltMirror-v0")
    sup = Supervisor(ZeroPolicy(env), env)
    # 1.3 times the open loop's floor on every frame, a model that explains the frames: no
    # single rule's window shows it (1.3 < worse = 1.5); the CUSUM adds ln(1.3 / 1.1) a frame
    frames = 0
    for j in range(30):
        sup.observe(j, (39.0, 39.0), 1.0, sup.mode, floor=30.0)
        frames += 1
        if sup.mode != "full":
            break
    assert sup.mode == "zero" and sup.reason == "trial down: drift"
    assert frames == int(np.floor(1.5 / np.log(1.3 / 1.1))) + 1  # the first frame S passes drift = 1.5
    # the open loop does better than 1/1.1 of the loop: it stays down
    for j in range(frames, frames + 2):
        sup.observe(j, (30.0, 30.0), 1.0, "zero", floor=30.0)
    assert sup.mode == "zero" and sup.reason.startswith("trial down: full")
    # a loop within 1.1 of the open loop is given back
    sup2 = Supervisor(ZeroPolicy(env), env)
    for j in range(frames):
        sup2.observe(j, (39.0, 39.0), 1.0, sup2.mode, floor=30.0)
    for j in range(frames, frames + 2):
        sup2.observe(j, (37.0, 37.0), 1.0, "zero", floor=37.0)
    assert sup2.mode == "full" and sup2.reason == "trial down: the loop is not worse"


@pytest.mark.slow
def test_a_trial_up_that_ruins_its_first_frames_under_moving_light_is_given_back_at_once():
    # the blob in its glow crossing the streak's place at 40 px a frame (``loop_robustness``'s
    # ``stray_moving``), seed 1: the IBE loop tried again at frame 21 misfits its next frame
    # 24.5x the noise; given back then, 53 px from frame 3 (1.54x no control), where it ran on
    # to 362 px and 68 px (1.98x) before a step's check opened it
    cam = gym.make("TipTiltMirror-v0").unwrapped.camera
    light = Changing(light=_blob_in_glow(800.0 - 600.0), velocity=(40.0, 0.0))
    env = gym.make("TipTiltMirror-v0", disturbance=VIB, camera=dataclasses.replace(cam, stray_light=light))
    zero = run_episode(ZeroPolicy(env), env, 1)
    policy = make_policy("ibe_lqr_d", env, MODELS["vibration"])
    loop = run_episode(policy, env, 1)
    assert not loop["left_sensor"]
    assert any("given back at once" in r for _, _, r in policy.summary()["switches"])
    start = zero["start"]
    assert np.sqrt(loop["errors"][start:].mean()) <= 1.75 * np.sqrt(zero["errors"][start:].mean())
