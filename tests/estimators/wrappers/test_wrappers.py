"""FastStateObservation: causal, equal to the array interface, checker-clean."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import blur_env  # noqa: F401
from blur_env import Camera, StrayLight, Timing
from blur_env.errors import InvalidInputError
from estimators import IBE, MBE1, FastStateObservation


class SpyIBE(IBE):
    """Records every image it is given, and the env step at which it got it."""

    def __init__(self, *args, clock=None, **kwargs):
        super().__init__(*args, **kwargs)
        self.seen = []
        self.clock = clock

    def update(self, image, inputs):
        self.seen.append((self.clock(), np.array(image), np.array(inputs)))
        return super().update(image, inputs)


@pytest.mark.parametrize(
    "timing", [Timing(), Timing(start_step=150, readout_steps=120), Timing(readout_steps=450)]
)
def test_causal_and_equal_to_array_interface(timing):
    env = gym.make("TipTiltMirror-v0", timing=timing, max_frames=6)
    base = env.unwrapped
    est = SpyIBE.from_env(env, clock=lambda: base.fast_steps - 1)
    wrapped = FastStateObservation(env, est)
    obs, info = wrapped.reset(seed=4)
    delivered = {}
    rng = np.random.default_rng(0)
    done = False
    while not done:
        obs, _, term, trunc, info = wrapped.step(rng.uniform(-0.05, 0.05, size=1).astype(np.float32))
        done = term or trunc
        assert obs.dtype == np.float32 and obs.shape == (2,)
        if info["frame_ready"]:
            delivered[info["frame_index"]] = info["step"] - 1
    # every update used a frame no earlier than the env delivered it, and in order
    assert len(est.seen) == len(delivered) > 0
    for j, (step, _, _) in enumerate(est.seen):
        assert step == delivered[j] == timing.delivery_step(j)
    # the inputs handed over are never from after the delivery step (zeros there)
    for j, (step, _, us) in enumerate(est.seen):
        offset = step - timing.frame_start(j)
        if offset < timing.frame_steps - 1:
            assert np.all(us[offset + 1 :] == 0.0)


def test_estimate_tracks_truth_after_two_frames():
    env = gym.make("TipTiltMirror-v0", max_frames=5)
    wrapped = FastStateObservation(env, IBE.from_env(env))
    obs, info = wrapped.reset(seed=11)
    errors = []
    done = False
    while not done:
        obs, _, term, trunc, info = wrapped.step(np.zeros(1, np.float32))
        done = term or trunc
        if info["frame_index"] >= 1:
            errors.append(np.abs(obs - info["state"]).max() / np.abs(info["state"]).max())
        assert set(info) >= {"state", "output", "input", "frame_index", "frame_ready", "estimator"}
    assert np.median(errors) < 0.02


def test_matches_array_interface_exactly():
    """Same frames, same inputs: the wrapper's a posteriori states are the array estimator's."""
    env = gym.make("TipTiltMirror-v0", max_frames=4)
    est = IBE.from_env(env)
    wrapped = FastStateObservation(env, est)
    wrapped.reset(seed=2, options={"estimate": [0.0, 0.0]})
    images, posts, inputs = [], [], []
    period = []
    done = False
    while not done:
        obs, _, term, trunc, info = wrapped.step(np.full(1, 0.01, np.float32))
        period.append(info["input"])
        done = term or trunc
        if info["frame_ready"]:
            images.append(wrapped.env.unwrapped.frame)
            posts.append(est.x_post.copy())
        if len(period) == 400:
            inputs.append(np.array(period))
            period = []
    ref = IBE.from_env(env)
    ref.reset(x0=[0.0, 0.0])
    for img, us, post in zip(images, inputs, posts):
        np.testing.assert_allclose(ref.update(img, us), post, rtol=1e-10, atol=1e-12)


def test_checkers_pass():
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = gym.make("TipTiltMirror-v0", max_frames=3)
    wrapped = FastStateObservation(env, IBE.from_env(env))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(wrapped, skip_render_check=True)
    # check_env always says a wrapper differs from its unwrapped env; nothing else may warn
    other = [w for w in caught if "different from the unwrapped" not in str(w.message)]
    assert not other, [str(w.message) for w in other]
    sb3_check(FastStateObservation(gym.make("TipTiltMirror-v0", max_frames=3),
                                   IBE.from_env(gym.make("TipTiltMirror-v0"))))


def test_mismatched_estimator_raises():
    env = gym.make("TipTiltMirror-v0")
    with pytest.raises(ValueError, match="timing"):
        FastStateObservation(env, IBE(timing=Timing(frame_steps=200)))
    with pytest.raises(TypeError, match="estimator"):
        FastStateObservation(env, object())


def test_an_env_that_is_not_the_mirror_is_refused_by_its_class():
    est = MBE1.from_env(gym.make("TipTiltMirror-v0"))
    with pytest.raises(InvalidInputError, match="FastStateObservation needs a TipTiltMirrorEnv .*CartPole"):
        FastStateObservation(gym.make("CartPole-v1"), est)
    # attributes of the same names do not make an env the mirror (the check is its class)
    lookalike = gym.make("CartPole-v1")
    mirror = gym.make("TipTiltMirror-v0").unwrapped
    for name in ("timing", "camera", "axes", "control_steps", "plants"):
        setattr(lookalike.unwrapped, name, getattr(mirror, name))
    with pytest.raises(InvalidInputError, match="needs a TipTiltMirrorEnv"):
        FastStateObservation(lookalike, est)


@pytest.mark.parametrize("name", ["MBE1", "MomentEKF"])
def test_moment_estimators_run_in_the_wrapper(name):
    import estimators

    env = gym.make("TipTiltMirror-v0", timing=Timing(readout_steps=30), max_frames=6)
    est = getattr(estimators, name).from_env(env)
    wrapped = FastStateObservation(env, est)
    obs, info = wrapped.reset(seed=5, options={"estimate": [0.0, 0.0]})
    done, frames = False, 0
    while not done:
        obs, _, term, trunc, info = wrapped.step(np.zeros(1, np.float32))
        done = term or trunc
        frames += info["frame_ready"]
        assert np.all(np.isfinite(obs))
    assert frames == est.frame + 1 == 6
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        small = gym.make("TipTiltMirror-v0", max_frames=3)
        check_env(FastStateObservation(small, getattr(estimators, name).from_env(small)),
                  skip_render_check=True)
    assert not [w for w in caught if "different from the unwrapped" not in str(w.message)]


def test_camera_models_compare_by_value():
    env = gym.make("TipTiltMirror-v0", camera=Camera(stray_light=StrayLight(peak=40.0)))
    assert FastStateObservation(env, IBE.from_env(env), strict=True).camera_matches
    wrong = MBE1(camera=Camera(background=250.0))
    w = FastStateObservation(env, wrong)  # a mismatch study: allowed, and said
    assert not w.camera_matches
    with pytest.raises(ValueError, match="strict"):
        FastStateObservation(env, wrong, strict=True)


def test_check_camera_is_the_bookkeepings_and_single_does_not_re_export_it():
    import estimators.wrappers as wrappers
    from estimators.wrappers import bookkeeping, single

    assert wrappers.check_camera is bookkeeping.check_camera
    assert single.__all__ == ["FastStateObservation"] and not hasattr(single, "check_camera")
