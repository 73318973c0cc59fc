"""Disturbance models: the augmented plant, estimators that track a disturbance, the wrapper
that hands it out, and the LQR that cancels it."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import blur_env  # noqa: F401
from blur_env import InvalidInputError, Plant
from estimators import IBE, MBE1, DisturbanceModel, FastStateObservation, MomentEKF
from estimators.control import LQRPolicy


def test_the_augmented_plant():
    dm = DisturbanceModel(frequencies=(5.0,), bias=True)
    assert dm.n_states == 3 and dm.labels == ["5 Hz (in phase)", "5 Hz (quadrature)", "bias"]
    np.testing.assert_array_equal(dm.h, [1.0, 0.0, 1.0])
    p = dm.augment(Plant.fsm())
    assert p.n == 5
    np.testing.assert_array_equal(p.A[:2, :2], Plant.fsm().A)
    np.testing.assert_array_equal(p.A[:2, 2:], Plant.fsm().Bw @ dm.h[None])  # w = h^T d enters through Bw
    np.testing.assert_allclose(p.A[2:4, 2:4], [[0, 2 * np.pi * 5], [-2 * np.pi * 5, 0]])
    assert p.A[4, 4] == 0 and np.all(p.B[2:] == 0) and np.all(p.C[:, 2:] == 0)
    assert DisturbanceModel(cutoff=2.0).dynamics()[0, 0] == pytest.approx(-4 * np.pi)


@pytest.mark.parametrize("kwargs, error, match", [
    ({}, ValueError, "without states"),
    ({"frequencies": (-1.0,)}, ValueError, "frequencies"),
    ({"frequencies": (1.0,) * 17}, ValueError, "at most 16"),
    ({"bias": 1}, InvalidInputError, "bias"),
    ({"bias": True, "std": 0}, ValueError, "std"),
    ({"bias": True, "rate": -1}, ValueError, "rate"),
    ({"frequencies": ("x",)}, InvalidInputError, "frequencies"),
])
def test_bad_models(kwargs, error, match):
    with pytest.raises(error, match=match):
        DisturbanceModel(**kwargs)


def test_estimators_take_a_model_and_give_it_a_prior():
    env = gym.make("TipTiltMirrorVibration-v0")
    est = MomentEKF.from_env(env, order=2, disturbance=DisturbanceModel(bias=True, std=30.0, rate=10.0))
    assert est.nx == 3 and list(est.plant_index) == [0, 1] and list(est.disturbance_index) == [2]
    P0 = est.default_P0()
    assert P0[2, 2] == 900.0 and P0[0, 2] == 0.0
    np.testing.assert_allclose(est.default_Q(P0)[2, 2], (10.0 * 0.4) ** 2)
    np.testing.assert_allclose(est.disturbance_input([0.0, 0.0, 7.0]), [7.0])
    with pytest.raises(InvalidInputError, match="DisturbanceModel"):
        IBE.from_env(env, disturbance={"bias": True})
    with pytest.raises(ValueError, match="not observable"):  # one moment cannot see a tone
        MBE1.from_env(env, disturbance=DisturbanceModel(frequencies=(5.0,)))


def _frames(env_id, frames, seed=0):
    env = gym.make(env_id)
    obs, info = env.reset(seed=seed)
    images, inputs, states = [], [], [info["state"]]
    N = env.unwrapped.timing.frame_steps
    for _ in range(frames * N):
        obs, _, _, _, info = env.step(np.zeros(1, np.float32))
        inputs.append(info["input"])
        states.append(info["state"])
        if info["frame_ready"]:
            images.append(obs["image"].astype(float))
    return env, np.array(images), np.array(inputs).reshape(frames, N, 1), np.array(states)


def test_the_ibe_tracks_tones_above_the_cameras_nyquist_rate():
    """5 and 12 Hz, seen every 400 ms: the plain IBE misses them between frames, the
    disturbance-aware one recovers their amplitudes and the fast-rate output."""
    env, images, inputs, states = _frames("TipTiltMirrorVibration-v0", 8)
    C = np.array([0.0, 900.0])
    errors = {}
    for label, model in (("plain", None), ("tones", DisturbanceModel(frequencies=(5.0, 12.0)))):
        est = IBE.from_env(env, disturbance=model)
        res = est.run(images, inputs)
        err = (res.trajectory[: 8 * 400, :2] - states[: 8 * 400]) @ C
        errors[label] = float(np.sqrt(np.mean(err[3 * 400:] ** 2)))
        if model is not None:
            d = res.x_post[-1, 2:]
            amplitudes = np.hypot(d[0::2], d[1::2])
            np.testing.assert_allclose(amplitudes, [26.0, 117.0], rtol=0.15)
    assert errors["tones"] < 1.5 and errors["plain"] > 10 * errors["tones"]


def test_the_wrapper_says_which_state_is_which():
    env = gym.make("TipTiltMirrorDrift-v0", max_frames=3)
    wrapped = FastStateObservation(env, MomentEKF.from_env(env, order=2, disturbance=DisturbanceModel(bias=True)))
    assert set(wrapped.observation_space.spaces) == {"plant", "disturbance"}
    assert wrapped.observation_space["plant"].shape == (2,) and wrapped.observation_space["disturbance"].shape == (1,)
    with warnings.catch_warnings():  # the checker would rather see the raw env: it is the wrapper we check
        warnings.filterwarnings("ignore", message=".*different from the unwrapped")
        check_env(wrapped, skip_render_check=True)
    obs, _ = wrapped.reset(seed=0)
    for _ in range(500):
        obs, *_ = wrapped.step(np.zeros(1, np.float32))
        assert wrapped.observation_space.contains(obs)


def test_the_lqr_cancels_the_estimated_disturbance():
    env = gym.make("TipTiltMirrorDrift-v0")
    # the cancellation's arithmetic: the trust gate off (it waits for frames)
    policy = LQRPolicy(env, MomentEKF.from_env(env, order=2, disturbance=DisturbanceModel(bias=True)), gate=False)
    scale = env.unwrapped.action_scale
    x = np.array([0.01, 0.02])
    plain = policy.act(x)
    with_w = policy.act({"plant": x, "disturbance": np.array([5.0])})
    np.testing.assert_allclose((with_w - plain) * scale, [-5.0])  # Bw = B: u cancels w one for one


def test_a_slow_tone_and_a_bias_start_from_one_frame_and_separate_later():
    """The drift (a DC offset plus a 0.2 Hz swing): over one exposure the tone is a constant
    input like the bias. The start-up holds the tone at zero (the bias takes the offset) and
    gives it back its prior variance; the frames that follow tell the two apart, and the
    fast-rate output between frames follows the swing, which a bias alone cannot."""
    env, images, inputs, states = _frames("TipTiltMirrorDrift-v0", 16)
    model = DisturbanceModel(frequencies=(0.2,), bias=True)
    est = IBE.from_env(env, disturbance=model)
    assert list(est._held) == [2, 3]  # the tone's two states: 2 pi 0.2 Hz 0.1 s < 1 rad
    est.reset()
    est.update(images[0], inputs[0])
    d = est.diagnostics
    assert d.reason == "start-up" and d.chi_square < 1.5 * d.expected_chi_square
    prior = np.diag(est.default_P0())[2:4]
    assert np.all(np.abs(est.x_post[2:4]) < 1e-2 * np.sqrt(prior))
    np.testing.assert_allclose(np.diag(est.P_post)[2:4], prior)
    assert np.all(est.P_post[2:4, [0, 1, 4]] == 0)
    C = np.array([0.0, 900.0])
    errors = {}
    for label, m in (("tone and bias", model), ("bias", DisturbanceModel(bias=True, rate=60.0))):
        res = IBE.from_env(env, disturbance=m).run(images, inputs)
        err = (res.trajectory[: 16 * 400, :2] - states[: 16 * 400]) @ C
        errors[label] = float(np.sqrt(np.mean(err[8 * 400:] ** 2)))  # 0.9 and 25 px
    assert errors["tone and bias"] < 3.0 and errors["tone and bias"] < 0.2 * errors["bias"]


def test_two_axes_with_a_disturbance_model_build_and_run():
    # the second axis' prior once read the first axis' disturbance std as the kernel's widths
    import gymnasium as gym

    from blur_env import Camera, GaussianKernel
    from estimators import IBE, MomentEKF

    env = gym.make("TipTiltMirror-v0", axes=2,
                   camera=Camera(shape=(96, 96), kernel=GaussianKernel((2.5, 3.0), 30000.0, (48, 48))))
    model = DisturbanceModel(frequencies=(5.0,))
    for cls in (IBE, MomentEKF):
        est = cls.from_env(env, disturbance=model)
        P0 = est.default_P0()
        assert P0.shape == (est.nx, est.nx) and np.all(np.isfinite(P0))
        assert np.all(np.linalg.eigvalsh(P0) > 0)
