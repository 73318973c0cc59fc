"""The supervisor: its evidence (the streak's moments), its mode ladder and its loops."""

from __future__ import annotations

import dataclasses

import gymnasium as gym
import numpy as np
import pytest

import blur_env
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.stray import Ramp
from estimators.control import (
    LQRPolicy,
    Policy,
    Supervisor,
    SupervisorSettings,
    TrueStateObservation,
    ZeroPolicy,
    exposure_error,
)
from estimators.experiments.closed_loop import make_policy, run_episode
from estimators.experiments.scenarios import MODELS, SCENARIOS
from estimators.moments.ekf import MomentEKF

VIB = blur_env.TASKS["TipTiltMirrorVibration-v0"]["disturbance"]
_VIB_ENV = gym.make("TipTiltMirror-v0", disturbance=VIB)


class _Amplifier(Policy):
    """A loop that makes things worse: positive velocity feedback on the true state (the
    mirror's damping turned negative, about x1.6 in amplitude per frame period)."""

    name = "amplifier"

    def __init__(self, env: gym.Env, gain: float = 3.0):
        self._scale = float(np.asarray(env.unwrapped.action_scale, float)[0])
        self.gain = gain

    def wrap(self, env: gym.Env) -> gym.Env:
        return TrueStateObservation(env)

    def act(self, obs) -> np.ndarray:
        return np.array([self.gain * float(obs[0]) / self._scale])


def _episode(policy: Policy, env: gym.Env, seed: int):
    loop = policy.wrap(env)
    policy.reset()
    obs, info = loop.reset(seed=seed)
    base = env.unwrapped
    N, E = base.timing.frame_steps, base.timing.exposure_steps
    ys, infos, terminated, truncated = [], [], False, False
    while not (terminated or truncated):
        action, _ = policy.predict(obs)
        obs, _, terminated, truncated, info = loop.step(action)
        ys.append(np.asarray(info["output"], float) - base.reference)
        infos.append(info)
    y = np.array(ys)
    exposure = [float(np.sqrt(np.mean(np.sum(y[j * N:j * N + E] ** 2, axis=1)))) for j in range(len(y) // N)]
    return exposure, terminated, infos


def _supervisor(env=None, **settings) -> Supervisor:
    env = gym.make("TipTiltMirror-v0") if env is None else env
    return Supervisor(ZeroPolicy(env), env, SupervisorSettings(**settings))


# --- the evidence ---------------------------------------------------------------------------


@pytest.mark.parametrize("camera", ["default", "stray"])
def test_exposure_error_matches_the_true_exposure_rms(camera):
    kwargs = {"disturbance": VIB}
    if camera == "stray":  # a ramp and a bright blob the supervisor is not told of
        cam = gym.make("TipTiltMirror-v0").unwrapped.camera
        x = np.arange(cam.shape[1], dtype=float)[None, :]
        # a blob brighter than the streak's peak, 500 px off: the streak is told from it
        light = Ramp(low=0.0, high=400.0).image(cam.shape) + 3000.0 * np.exp(-0.5 * ((x - 1300.0) / 40.0) ** 2)
        kwargs["camera"] = dataclasses.replace(cam, stray_light=light)
    env = gym.make("TipTiltMirror-v0", **kwargs)
    sup = Supervisor(ZeroPolicy(env), env)
    truth, _, _ = _episode(sup, env, seed=0)
    measured = np.array([h["error_px"] for h in sup.history])
    # the streak's moments give the RMS over the exposure within a px or 2 %
    assert np.all(np.abs(measured - truth[:len(measured)]) <= np.maximum(1.0, 0.02 * np.asarray(truth)))


def test_the_streak_is_told_from_a_blob_of_other_light_even_where_it_passes_it():
    from estimators.control.supervisor import streak_profile_moments

    x = np.arange(1600, dtype=float)
    streak = 3000.0 * np.exp(-0.5 * ((x - 700.0) / 15.0) ** 2)  # light 3000 sqrt(2 pi) 15
    blob = 3000.0 * np.exp(-0.5 * ((x - 1000.0) / 40.0) ** 2)  # 2.7 times the light
    profile = 100.0 + streak + blob + np.random.default_rng(1).normal(0.0, 5.0, x.size)
    light = 3000.0 * np.sqrt(2 * np.pi) * 15.0
    # asked for near the blob (the last frame's streak passed it), the light picks the streak
    mu, s2, got = streak_profile_moments(profile, 5.0, 45.0, near=1000.0, light=light)
    assert mu == pytest.approx(700.0, abs=0.2) and np.sqrt(s2) == pytest.approx(15.0, rel=0.03)
    assert got == pytest.approx(light, rel=0.02)
    # without the light the nearest run wins: the blob
    assert streak_profile_moments(profile, 5.0, 45.0, near=1000.0)[0] == pytest.approx(1000.0, abs=1.0)
    # a lone run is the streak whatever its light (the streak half off the sensor, a brighter world)
    alone = 100.0 + 2.0 * streak + np.random.default_rng(2).normal(0.0, 5.0, x.size)
    assert streak_profile_moments(alone, 5.0, 45.0, near=1000.0, light=light / 3)[0] == pytest.approx(700.0, abs=0.2)


def test_exposure_error_of_a_frame_without_light_is_none():
    env = gym.make("TipTiltMirror-v0").unwrapped
    cam = env.camera
    image = np.full(cam.shape, 100.0) + np.random.default_rng(0).normal(0.0, 5.0, cam.shape)
    assert exposure_error(image, np.array([800.0]), np.zeros(1), np.array([225.0])) is None


def test_exposure_error_of_a_static_spot_is_its_offset():
    env = gym.make("TipTiltMirror-v0").unwrapped
    x = np.arange(1600, dtype=float)[None, :]
    image = 100.0 + 3000.0 * np.exp(-0.5 * ((x - 830.0) / 15.0) ** 2)
    e, reach, mu, _, light = exposure_error(image, np.array([800.0]), np.zeros(1), np.array([225.0]))
    assert e == pytest.approx(30.0, abs=0.05) and reach == pytest.approx(30.0, abs=0.5)
    assert mu[0] == pytest.approx(30.0, abs=0.05)
    assert light[0] == pytest.approx(3000.0 * np.sqrt(2 * np.pi) * 15.0, rel=1e-3)  # the spot's light above its flanks
    assert env.reference[0] == 0.0


# --- the ladder on constructed evidence -----------------------------------------------------


def _feed(sup: Supervisor, errors, misfit=1.0, mode=None, start=0):
    for j, e in enumerate(errors, start):
        sup.observe(j, None if e is None else (e, e), misfit, sup.mode if mode is None else mode)
    return sup.mode


def test_a_loop_at_or_under_the_open_loops_floor_is_never_stepped_down():
    sup = _supervisor()
    _feed(sup, [50.0, 50.0], mode="zero")
    # worse than the open loop's measured level and misfitting, but no worse than what the
    # open loop would have shown on the same frames: left alone
    for j, e in enumerate([90.0, 95.0, 100.0, 120.0, 150.0, 200.0], 2):
        sup.observe(j, (e, e), 5.0, sup.mode, floor=e / 1.05)
    assert sup.mode == "full" and sup.summary()["switches"] == []
    # between floor and worse times the floor: a direct step down (the lower mode measured
    # better), but no trial, whose transients cost the loop
    sup = _supervisor()
    for j, e in enumerate([40.0, 45.0, 50.0, 48.0, 52.0], 0):
        sup.observe(j, (e, e), 5.0, sup.mode, floor=e / 1.3)
    assert sup.mode == "full"
    for j, e in enumerate([40.0, 45.0, 50.0], 5):
        sup.observe(j, (e, e), 5.0, sup.mode, floor=e / 2.0)  # now twice its floor: tried
    # (by the CUSUM of its frames against their floors, before the misfit rule's window fills)
    assert sup.mode == "zero" and sup.reason in ("trial down: misfit", "trial down: drift")


def test_an_estimate_that_disagrees_with_the_frame_opens_the_loop_until_it_agrees():
    sup = _supervisor(hold=2)
    sup.observe(0, (30.0, 30.0), 1.0, "full", consistent=False)
    assert sup.mode == "zero" and sup.reason == "danger: the estimate disagrees with the frame"
    _feed(sup, [30.0, 30.0], start=1)  # consistent unknown (None): held, then tried after the hold
    # the estimate's danger said nothing of the mode: its trial goes back to the one it opened
    assert sup.mode == "full" and sup.reason == "trial up"
    sup = _supervisor(hold=2)
    sup.observe(0, (30.0, 30.0), 1.0, "full", consistent=False)
    for j in range(1, 6):  # disagreeing every frame: never tried up
        sup.observe(j, (30.0, 30.0), 1.0, sup.mode, consistent=False)
    assert sup.mode == "zero"
    sup.observe(6, (30.0, 30.0), 1.0, sup.mode, consistent=True)
    assert sup.mode == "zero"  # the last `trial` frames must all agree
    sup.observe(7, (30.0, 30.0), 1.0, sup.mode, consistent=True)
    assert sup.mode == "full"


def test_a_danger_of_the_estimate_resumes_its_mode_once_and_then_climbs_a_rung_at_a_time():
    sup = _supervisor(hold=2)
    sup.observe(0, (30.0, 30.0), 1.0, "full", floor=30.0, consistent=False)
    assert sup.mode == "zero" and sup._resume == "full"
    for j in (1, 2):
        sup.observe(j, (30.0, 30.0), 1.0, sup.mode, floor=30.0, consistent=True)
    assert sup.mode == "full" and sup.reason == "trial up" and sup._resume is None
    for j in (3, 4):  # worse than zero's frames, twice their floor: given back
        sup.observe(j, (60.0, 60.0), 1.0, sup.mode, floor=30.0, consistent=True)
    assert sup.mode == "zero" and sup.reason.startswith("trial up: full")
    for j in range(5, 11):
        sup.observe(j, (30.0, 30.0), 1.0, sup.mode, floor=30.0, consistent=True)
    assert sup.mode == "reduced" and sup.reason.startswith("trial up")  # the resume is spent: a rung
    # a streak near the edge (the loop's own doing) or no light resumes nothing
    for got in (None, (300.0, 650.0)):
        sup = _supervisor(hold=2)
        sup.observe(0, got, 1.0, "full")
        assert sup.mode == "zero" and sup._resume is None


def test_a_trial_up_that_is_not_better_than_the_mode_below_nor_under_the_floor_is_given_back():
    sup = _supervisor(hold=2)
    sup.observe(0, None, 1.0, "full")  # -> zero
    _feed(sup, [30.0, 30.0], start=1)
    assert sup.mode == "reduced"
    for j in (3, 4):  # 10 % worse than zero's frames, 1.2 times its floor: back to zero
        sup.observe(j, (33.0, 33.0), 1.0, sup.mode, floor=27.5)
    assert sup.mode == "zero" and sup.reason.startswith("trial up: reduced")
    sup = _supervisor(hold=2)
    sup.observe(0, None, 1.0, "full")
    _feed(sup, [30.0, 30.0], start=1)
    for j in (3, 4):  # as much worse, but under its floor: kept
        sup.observe(j, (33.0, 33.0), 1.0, sup.mode, floor=32.0)
    assert sup.mode == "reduced" and sup.reason == "trial up: reduced kept"


def test_the_floor_bounds_the_open_loop_from_below_on_every_frame():
    off = blur_env.Vibration(frequencies=tuple(1.02 * f for f in VIB.frequencies), amplitudes=VIB.amplitudes)
    env = gym.make("TipTiltMirror-v0", disturbance=off)  # tones 2 % off the model: the loop acts, imperfectly
    zero, _, _ = _episode(ZeroPolicy(env), env, seed=3)
    sup = make_policy("ekf_lqr_d", env, MODELS["vibration"])
    _episode(sup, env, seed=3)
    floors = np.array([h["zero_floor"] for h in sup.history])
    # the same seed's uncontrolled episode: the floor never above it (the streak's moments
    # measure within a px or 2 %), and not vacuous either
    assert np.all(floors <= np.maximum(1.05 * np.asarray(zero[:len(floors)]), np.asarray(zero[:len(floors)]) + 1.5))
    assert np.mean(floors) > 0.3 * np.mean(zero)


def test_a_loop_whose_frames_are_small_is_never_touched():
    sup = _supervisor()
    assert _feed(sup, [60.0, 50.0] + [1.0] * 28, misfit=1.0, mode=None) == "full"
    assert sup.summary()["switches"] == []


def test_a_loop_worse_than_zero_goes_to_zero():
    sup = _supervisor()
    _feed(sup, [50.0, 50.0], mode="zero")  # the trust gate held the loop open
    _feed(sup, [90.0, 95.0], start=2)
    assert sup.mode == "full"  # not yet window frames
    _feed(sup, [100.0], start=4)
    assert sup.mode == "zero" and sup.reason == "worse than zero"


def test_a_lower_modes_level_on_other_frames_is_compared_in_units_of_the_floor():
    # the open loop measured small on frames 0-1; the disturbance then grows (a band-limited
    # noise's envelope): the loop at 1.2 times the floor of its own frames is not worse than
    # no control, though three times the open loop's old level
    sup = _supervisor()
    for j in (0, 1):
        sup.observe(j, (20.0, 20.0), 1.0, "zero", floor=20.0)
    for j in (2, 3, 4, 5):
        sup.observe(j, (60.0, 60.0), 1.0, sup.mode, floor=50.0)
    assert sup.mode == "full" and sup.summary()["switches"] == []
    # worse in units of the floor too (the open loop's frames at theirs): worse than zero
    sup.observe(6, (100.0, 100.0), 1.0, sup.mode, floor=50.0)
    assert sup.mode == "zero" and sup.reason == "worse than zero"
    # without the frames' floors the levels alone decide, as before (1.5 x 20 px)
    sup = _supervisor()
    _feed(sup, [20.0, 20.0], mode="zero")
    _feed(sup, [60.0, 60.0, 60.0], start=2)
    assert sup.mode == "zero" and sup.reason == "worse than zero"


@pytest.mark.parametrize(("name", "seed"), [("ekf_classical", 2)])
def test_a_supervised_loop_on_band_limited_noise_is_not_worse_than_no_control(name, seed):
    # the loop halves the pointing error while the noise's envelope swells (frames 15-19); the
    # open loop's level measured ten frames before, under a calmer stretch, must not send it
    # to zero, where it would stay
    env = gym.make("TipTiltMirror-v0", disturbance=SCENARIOS["band_limited"])
    zero = run_episode(ZeroPolicy(env), env, seed)
    loop = run_episode(make_policy(name, env, MODELS["band_limited"]), env, seed)
    start = zero["start"]
    assert not loop["left_sensor"]
    assert np.sqrt(loop["errors"][start:].mean()) <= np.sqrt(zero["errors"][start:].mean())


def test_growth_trials_zero_and_stays_there_when_zero_is_better():
    sup = _supervisor()
    _feed(sup, [20.0, 40.0, 30.0, 60.0])  # rising and falling: noise, not growth
    assert sup.mode == "full"
    _feed(sup, [90.0, 140.0], start=4)  # 30, 60, 90, 140: rising each frame, 1.67x a frame
    assert sup.mode == "zero" and sup.reason == "trial down: growth"
    _feed(sup, [70.0, 60.0], start=6)
    assert sup.mode == "zero" and sup.reason.startswith("trial down: full")


def test_a_trial_down_that_finds_the_loop_better_goes_back_and_is_not_repeated_at_once():
    sup = _supervisor()
    _feed(sup, [40.0, 45.0, 50.0], misfit=5.0)
    assert sup.mode == "zero" and sup.reason == "trial down: misfit"  # no open-loop level yet: zero first
    _feed(sup, [90.0, 95.0], misfit=5.0, start=3)
    assert sup.mode == "full" and sup.reason == "trial down: the loop is not worse"
    _feed(sup, [48.0, 50.0, 47.0], misfit=5.0, start=5)
    assert sup.mode == "full"  # vetted for `memory` frames


def test_a_trial_down_that_finds_the_loop_barely_better_may_be_repeated_after_a_window():
    # the loop's 45 px against the trial's 50: within `worse`, two frames under another
    # stretch of the disturbance; the loop is cleared for `window` frames only
    sup = _supervisor()
    _feed(sup, [40.0, 45.0, 50.0], misfit=5.0)
    assert sup.mode == "zero" and sup.reason == "trial down: misfit"
    _feed(sup, [50.0, 50.0], misfit=5.0, start=3)
    assert sup.mode == "full" and sup.reason == "trial down: the loop is not worse"
    w = sup.settings.window
    _feed(sup, [48.0] * (w - 1), misfit=5.0, start=5)
    assert sup.mode == "full"
    _feed(sup, [48.0], misfit=5.0, start=5 + w - 1)  # (the open loop's level known: the next mode down)
    assert sup.mode == sup.ladder[1] and sup.reason == "trial down: misfit"


def test_a_well_fitting_model_is_not_tried_down():
    sup = _supervisor()
    assert _feed(sup, [40.0] * 10, misfit=1.0) == "full"


def test_without_a_misfit_only_a_large_error_is_tried_down():
    sup = _supervisor()
    assert _feed(sup, [40.0] * 10, misfit=None) == "full"  # below blind_suspect (4 spot radii)
    assert _feed(sup, [70.0] * 3, misfit=None, start=10) == "zero"


def test_a_trial_down_to_a_better_mode_with_the_open_loop_known_tries_the_next_mode():
    sup = Supervisor(LQRPolicy(_VIB_ENV, MomentEKF.from_env(_VIB_ENV, order=2, disturbance=MODELS["vibration"])),
                     _VIB_ENV)
    _feed(sup, [60.0, 60.0], mode="zero")
    _feed(sup, [50.0, 50.0, 50.0], misfit=4.0, start=2)
    assert sup.mode == "no_feedforward" and sup.reason == "trial down: misfit"
    _feed(sup, [20.0, 20.0], misfit=4.0, start=5)
    assert sup.mode == "no_feedforward" and sup.reason.startswith("trial down: full")


def test_danger_opens_the_loop_at_once():
    sup = _supervisor()
    sup.observe(0, (5.0, 650.0), 1.0, "full")  # the streak reaches 650 of the 800 px of room
    assert sup.mode == "zero" and sup.reason.startswith("danger")
    sup2 = _supervisor()
    sup2.observe(0, None, 1.0, "full")
    assert sup2.mode == "zero" and sup2.reason == "danger: no light"


def test_a_streak_near_the_edge_that_shows_the_open_loop_leaves_the_loop_closed():
    # the disturbance itself reaches 650 of the 800 px of room: the frame's error is its
    # floor (what no control shows), and opening the loop would take none of it back
    sup = _supervisor()
    sup.observe(0, (300.0, 650.0), 1.0, "full", floor=300.0)
    assert sup.mode == "full" and sup.reason == "start"
    # ... but a loop worse than that floor near the edge is opened at once
    sup.observe(1, (400.0, 650.0), 1.0, "full", floor=300.0)
    assert sup.mode == "zero" and sup.reason == "danger: near the sensor's edge"
    assert sup._hold == sup.settings.hold
    # (an unknown floor is no evidence: opened too)
    sup2 = _supervisor()
    sup2.observe(0, (300.0, 650.0), 1.0, "full")
    assert sup2.mode == "zero"


def test_a_danger_on_a_frame_of_the_open_loop_tries_the_loop_again_once_it_agrees():
    # the start-up's first estimate disagreed with a frame the loop did not act on: it is
    # tried again as soon as `trial` frames agree, not after the whole hold
    sup = _supervisor(hold=4)
    sup.observe(0, (300.0, 300.0), 4.5, "full", floor=300.0, consistent=False)
    assert sup.mode == "zero" and sup._hold == 4  # a model that misfits the frame: the whole hold
    sup = _supervisor(hold=4)
    sup.observe(0, (300.0, 300.0), 1.0, "full", floor=300.0, consistent=False)
    assert sup.mode == "zero" and sup._hold == sup.settings.trial
    sup.observe(1, (300.0, 300.0), 1.0, sup.mode, floor=300.0, consistent=True)
    assert sup.mode == "zero"
    sup.observe(2, (300.0, 300.0), 1.0, sup.mode, floor=300.0, consistent=True)
    assert sup.mode == "full" and sup.reason == "trial up"
    for j in (3, 4):
        sup.observe(j, (5.0, 5.0), 1.0, sup.mode, floor=250.0, consistent=True)
    assert sup.mode == "full" and sup.reason == "trial up: full kept"


def test_probing_up_after_the_hold_and_a_failed_try_doubles_it():
    sup = _supervisor(hold=2)
    sup.observe(0, None, 1.0, "full")  # -> zero
    _feed(sup, [30.0, 30.0], start=1)
    assert sup.mode == "reduced" and sup.reason == "trial up"
    _feed(sup, [60.0, 60.0], start=3)
    assert sup.mode == "zero" and sup.reason.startswith("trial up: reduced")
    assert sup._hold == 4
    _feed(sup, [30.0] * 3, start=5)
    assert sup.mode == "zero"
    _feed(sup, [30.0], start=8)
    assert sup.mode == "reduced"
    _feed(sup, [10.0, 10.0], start=9)
    assert sup.mode == "reduced" and sup.reason == "trial up: reduced kept"


@pytest.mark.parametrize("error,misfit,given_back", [
    (300.0, 1.0, True),   # ten times the lower mode's level on the trial's first frame
    (35.0, 10.0, True),   # its model no longer explains the frames
    (60.0, 1.0, False),   # worse, within worse^2 of the lower mode: judged on its two frames
    (35.0, 2.5, False),   # a misfit within resume_misfit
])
def test_a_trial_up_that_ruins_its_first_frame_is_given_back_at_once(error, misfit, given_back):
    sup = _supervisor(hold=2)
    sup.observe(0, None, 1.0, "full")  # -> zero
    _feed(sup, [30.0, 30.0], start=1)
    assert sup.mode == "reduced" and sup.reason == "trial up" and sup._hold == 2
    _feed(sup, [error], misfit=misfit, start=3)
    if given_back:
        assert sup.mode == "zero" and sup.reason.startswith("trial up: reduced given back at once")
        assert sup._hold == 4 and sup._trial is None
    else:
        assert sup.mode == "reduced" and sup._trial is not None


def test_the_ladder_has_no_feedforward_only_where_the_loop_cancels_a_disturbance():
    env = gym.make("TipTiltMirror-v0", disturbance=VIB)
    plain = Supervisor(LQRPolicy(env, MomentEKF.from_env(env, order=2)), env)
    aware = Supervisor(LQRPolicy(env, MomentEKF.from_env(env, order=2, disturbance=MODELS["vibration"])), env)
    assert plain.ladder == ("full", "reduced", "zero")
    assert aware.ladder == ("full", "no_feedforward", "reduced", "zero")


def test_an_estimate_beyond_the_room_opens_the_loop_at_that_step():
    est = MomentEKF.from_env(_VIB_ENV, order=2, disturbance=MODELS["vibration"])
    sup = Supervisor(LQRPolicy(_VIB_ENV, est, gate=False), _VIB_ENV)
    d = np.zeros(est.disturbance_model.n_states)
    near = {"plant": np.array([0.0, 0.1]), "disturbance": d}  # C x = 90 px: acted on
    assert np.any(sup.act(near) != 0.0) and sup.mode == "full"
    far = {"plant": np.array([0.0, 0.7]), "disturbance": d}  # 630 px of the 800 px of room
    assert np.all(sup.act(far) == 0.0)
    assert sup.mode == "zero" and sup.reason == "danger: the estimate leaves the room"
    # recorded with its step (no frame seen yet)
    assert sup.summary()["step_openings"] == [(-1, 0, "the estimate leaves the room")]
    # a danger of the estimate the loop was about to act on, not of a frame the loop made:
    # the next frame that agrees with the estimate, and that its model explains, tries the
    # loop again (the check repeats at every step), not the whole hold, in the mode it opened
    assert sup._hold == 1 < sup.settings.hold
    sup.observe(0, (300.0, 300.0), 1.0, "zero", floor=300.0, consistent=True)
    assert sup.mode == "full" and sup.reason == "trial up"
    # the frame's history shows the mode tried again only; the summary keeps the opening
    assert sup.history[-1]["mode"] == "full" and len(sup.summary()["step_openings"]) == 1
    # ... but not one whose model misfits the frames
    sup = Supervisor(LQRPolicy(_VIB_ENV, est, gate=False), _VIB_ENV)
    sup.act(far)
    sup.observe(0, (300.0, 300.0), 5.0, "zero", floor=300.0, consistent=True)
    assert sup.mode == "zero"


@pytest.mark.parametrize("confirmed,misfit,opens", [
    (False, 1.0, True),   # no frame under the loop has shown the estimate right yet
    (True, 1.0, False),   # shown right and explaining the latest frame: a ring that builds up
    (True, 5.0, True),    # shown right once, but its model no longer explains the frames
    (True, None, True),   # no misfit to go by
])
def test_an_estimate_implying_more_than_the_open_loop_showed_opens_the_loop_unless_confirmed(confirmed, misfit, opens):
    est = MomentEKF.from_env(_VIB_ENV, order=2, disturbance=MODELS["vibration"])
    sup = Supervisor(LQRPolicy(_VIB_ENV, est, gate=False), _VIB_ENV)
    sup._open = 50.0  # the largest reach the open loop's frames showed, px
    sup._confirmed, sup._misfits = confirmed, [misfit]
    d = np.zeros(est.disturbance_model.n_states)
    # C x = 360 px: within 3/4 of the 799 px room, beyond 3 x 50 + 4 spot radii (210 px)
    obs = {"plant": np.array([0.0, 0.4]), "disturbance": d}
    u = sup.act(obs)
    if opens:
        assert np.all(u == 0.0) and sup.mode == "zero"
        assert sup.reason == "danger: the estimate implies a pointing no control showed"
    else:
        assert np.any(u != 0.0) and sup.mode == "full"


# --- bad settings ---------------------------------------------------------------------------


@pytest.mark.parametrize("field,value,error", [
    ("window", 0, InvalidValueError), ("window", 2.0, InvalidInputError), ("worse", 1.0, InvalidValueError),
    ("growth", 0.9, InvalidValueError), ("suspect", 0.0, InvalidValueError), ("max_misfit", -1.0, InvalidValueError),
    ("danger", 1.0, InvalidValueError), ("trial", 0, InvalidValueError), ("hold", 0, InvalidValueError),
    ("memory", 0, InvalidValueError), ("zero_share", 1.5, InvalidValueError), ("gain_scale", 0.0, InvalidValueError),
    ("threshold", float("nan"), InvalidValueError), ("worse", "2", InvalidInputError),
    ("floor", 0.99, InvalidValueError), ("mismatch", 0.0, InvalidValueError), ("floor", None, InvalidInputError),
])
def test_bad_settings_raise_naming_the_field(field, value, error):
    with pytest.raises(error) as info:
        SupervisorSettings(**{field: value})
    assert info.value.field == f"SupervisorSettings.{field}"


def test_bad_arguments_raise_naming_the_field():
    env = gym.make("TipTiltMirror-v0")
    with pytest.raises(InvalidInputError) as info:
        Supervisor("lqr", env)
    assert info.value.field == "policy"
    with pytest.raises(InvalidInputError) as info:
        Supervisor(ZeroPolicy(env), env, {"window": 3})
    assert info.value.field == "settings"
    with pytest.raises(InvalidInputError) as info:
        Supervisor(ZeroPolicy(env), env, feedforward=1)
    assert info.value.field == "feedforward"
    with pytest.raises(InvalidValueError) as info:
        _supervisor().observe(0, (1.0, 1.0), None, "no_feedforward")  # not on a plain loop's ladder
    assert info.value.field == "mode"


# --- closed loops ---------------------------------------------------------------------------


def test_a_loop_that_amplifies_is_backed_off_within_a_few_frames_and_never_leaves():
    env = gym.make("TipTiltMirror-v0")
    truth, left, _ = _episode(_Amplifier(env), env, seed=0)
    assert left  # unsupervised, the loop drives the spot off the sensor
    sup = Supervisor(_Amplifier(env), env)
    truth_sup, left_sup, infos = _episode(sup, env, seed=0)
    assert not left_sup
    first_down = next(h["frame"] for h in sup.history if h["mode"] != "full")
    doubled = next(j for j, e in enumerate(truth) if e > 2 * truth[0])
    assert first_down <= doubled + 2  # within 3 frames of the error doubling,
    assert first_down < len(truth) - 1  # and frames before the unsupervised loop left
    assert infos[-1]["supervisor"]["mode"] in sup.ladder
    # once backed off, the amplifying top mode is not given the loop for long again
    assert sum(h["mode"] == "full" for h in sup.history if h["frame"] > first_down) <= 4
    with pytest.raises(InvalidValueError) as info:
        SupervisorSettings(hold=8, max_hold=4)
    assert info.value.field == "SupervisorSettings.max_hold"


def test_a_loop_on_a_wrong_estimate_under_stray_light_never_leaves():
    # MBE1 reads the stray light as the spot: unsupervised its first action drives the spot
    # off the sensor before the next frame; the supervisor sees the estimate disagree with
    # the first frame and holds the actuator at zero
    cam = gym.make("TipTiltMirror-v0").unwrapped.camera
    x = np.arange(cam.shape[1], dtype=float)[None, :]
    light = Ramp(low=0.0, high=400.0).image(cam.shape) + 3000.0 * np.exp(-0.5 * ((x - 1300.0) / 40.0) ** 2)
    world = gym.make("TipTiltMirror-v0", disturbance=VIB, camera=dataclasses.replace(cam, stray_light=light))
    nominal = gym.make("TipTiltMirror-v0", disturbance=VIB)
    _, left, _ = _episode(make_policy("mbe1_lqr", nominal, MODELS["vibration"]).policy, world, seed=0)
    assert left
    sup = make_policy("mbe1_lqr", nominal, MODELS["vibration"])
    truth, left, _ = _episode(sup, world, seed=0)
    zero, _, _ = _episode(ZeroPolicy(world), world, seed=0)
    assert not left and sup.history[0]["reason"] == "danger: the estimate disagrees with the frame"
    assert np.sqrt(np.mean(np.square(truth[3:]))) <= 1.1 * np.sqrt(np.mean(np.square(zero[3:])))


class _PathEstimator:
    """An estimator stand-in whose last frame's fitted path over the exposure and misfit
    (chi-square over its expectation) are given."""

    def __init__(self, path, misfit: float = 1.0):
        self.path = None if path is None else np.asarray(path, float)
        self.frame = 0
        self.diagnostics = dataclasses.make_dataclass("D", ["reinitialized", "chi_square", "expected_chi_square"])(
            False, misfit, 1.0)

    def exposure_path(self):
        if self.path is None:
            raise RuntimeError("exposure_path() needs an update() first")
        return self.path


class _OnEstimate(ZeroPolicy):
    def __init__(self, env, estimator):
        super().__init__(env)
        self.estimator = estimator


@pytest.mark.parametrize("path, agrees", [
    # a path that dwelt at 450 px and ran to -4 px in the exposure's last 15 ms (the loop
    # driving it through part of a fast tone's cycle): its end lies far beyond two of its
    # standard deviations from its mean
    (np.concatenate([np.full(85, 450.0), np.linspace(450.0, -4.0, 16)[1:]])[:, None], None),
    (None, False),  # no fitted path: the end alone decides
])
def test_an_estimate_whose_fitted_path_has_the_streaks_moments_agrees_with_it(path, agrees):
    env = gym.make("TipTiltMirror-v0")
    if path is not None:  # the streak's moments are the path's own
        got = (0.0, 0.0, path.mean(axis=0), path.std(axis=0))
    else:
        got = (0.0, 0.0, np.array([400.0]), np.array([150.0]))
    sup = Supervisor(_OnEstimate(env, _PathEstimator(path)), env)
    obs = np.array([0.0, -4.0 / sup._C[0, 1]])  # C x_hat = -4 px
    assert abs(float(sup._pointing(obs)[0]) + 4.0) < 1e-9
    assert abs(-4.0 - float(got[2][0])) > 2 * float(got[3][0]) + sup.settings.mismatch * sup._radius
    assert sup._agrees(obs, got, sup.estimator.diagnostics.chi_square) is (True if agrees is None else agrees)
    if path is not None:
        # ... but not where its model misfits the frame (a moment filter's path has the
        # streak's moments whatever its misfit)
        sup.estimator.diagnostics.chi_square = 2 * sup.settings.max_misfit
        assert sup._agrees(obs, got, sup.estimator.diagnostics.chi_square) is False
        # nor a path whose mean is off the streak's by more than the mismatch
        sup.estimator.diagnostics.chi_square = 1.0
        sup.estimator.path = path + 3 * sup.settings.mismatch * sup._radius
        assert sup._agrees(obs, got, sup.estimator.diagnostics.chi_square) is False


@pytest.mark.parametrize("misfit, unclear, consistent", [
    (1.0, True, None),  # an unclear streak cannot overrule a model that explains the frame
    (5.0, True, False),  # ... but still catches one that does not
    (1.0, False, False),  # a clear streak judges every estimate
])
def test_an_unclear_streak_judges_only_an_estimate_whose_model_misfits(misfit, unclear, consistent):
    env = gym.make("TipTiltMirror-v0")
    sup = Supervisor(_OnEstimate(env, _PathEstimator(None, misfit)), env)
    far = np.array([0.0, 600.0 / sup._C[0, 1]])  # C x_hat = 600 px; the streak's at 0 +- 1
    seen = []
    sup.observe = lambda j, got, m, mode, **kw: seen.append(kw["consistent"])
    sup.streak.measure = lambda image: ((30.0, 30.0, np.array([0.0]), np.array([1.0]), 1.0), unclear)
    sup._on_frame(0, np.zeros((1, 1)), far)
    assert seen == [consistent]


def test_make_policy_supervises_the_estimator_loops():
    env = gym.make("TipTiltMirror-v0", disturbance=SCENARIOS["vibration"])
    for name in ("ekf_lqr_d", "mbe1_lqr"):
        assert isinstance(make_policy(name, env, MODELS["vibration"]), Supervisor)
    for name in ("zero", "oracle_lqr"):
        assert not isinstance(make_policy(name, env, MODELS["vibration"]), Supervisor)


@pytest.mark.slow
def test_make_policy_supervises_the_classical_loop_on_the_estimator_not_the_camera_loop():
    env = gym.make("TipTiltMirror-v0", disturbance=SCENARIOS["vibration"])  # (designs take seconds)
    assert isinstance(make_policy("ekf_classical", env, MODELS["vibration"]), Supervisor)
    assert not isinstance(make_policy("frame_rate", env, MODELS["vibration"]), Supervisor)


def test_an_exact_loop_on_the_registered_task_is_not_backed_off_ekf():
    env = gym.make("TipTiltMirror-v0", disturbance=SCENARIOS["vibration"])
    sup = make_policy("ekf_lqr_d", env, MODELS["vibration"])
    _episode(sup, env, seed=0)
    assert sup.summary()["switches"] == []


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("name", ["ibe_lqr_d", "ekf_lqr_d"])
def test_an_exact_loop_on_the_registered_task_is_never_backed_off_where_it_works(name, seed):
    env = gym.make("TipTiltMirror-v0", disturbance=SCENARIOS["vibration"])
    sup = make_policy(name, env, MODELS["vibration"])
    truth, left, _ = _episode(sup, env, seed=seed)
    alone, _, _ = _episode(make_policy(name, env, MODELS["vibration"]).policy, env, seed=seed)
    zero, _, _ = _episode(ZeroPolicy(env), env, seed=seed)
    rms = {k: float(np.sqrt(np.mean(np.square(v[3:])))) for k, v in (("sup", truth), ("alone", alone), ("zero", zero))}
    assert not left and rms["sup"] <= 1.1 * rms["alone"]  # never worse than the loop alone
    if rms["alone"] <= 0.2 * rms["zero"]:  # where the loop works, the supervisor costs nothing
        assert sup.summary()["switches"] == []
    else:  # (ekf_lqr_d seed 3 locks at 106 px from a 280 px start; backed off, 75 px)
        assert rms["sup"] <= max(rms["alone"], 1.1 * rms["zero"])
