"""The LQR gain, the policies' interface, and the baselines on their own."""

import gymnasium as gym
import numpy as np
import pytest

import blur_env  # noqa: F401
from estimators import IBE, DisturbanceModel
from estimators.control import (
    FrameRatePolicy,
    IntegratorPolicy,
    LQRPolicy,
    OracleLQR,
    ZeroPolicy,
    dlqr,
    pointing_weights,
)


def riccati_by_iteration(A, B, Q, R, steps=20000):
    P = Q.copy()
    for _ in range(steps):
        P = A.T @ P @ A - A.T @ P @ B @ np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A) + Q
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)


def test_dlqr_is_the_riccati_gain_and_stabilizes():
    A = np.array([[1.0, 0.1], [0.0, 1.0]])  # a double integrator
    B = np.array([[0.005], [0.1]])
    Q, R = np.eye(2), np.array([[0.1]])
    K = dlqr(A, B, Q, R)
    np.testing.assert_allclose(K, riccati_by_iteration(A, B, Q, R), rtol=1e-8)
    assert np.max(np.abs(np.linalg.eigvals(A - B @ K))) < 1
    with pytest.raises(ValueError, match="no stabilizing solution"):
        dlqr(np.array([[2.0]]), np.array([[0.0]]), np.eye(1), np.eye(1))  # unstable, uncontrollable


def test_the_mirror_loop_is_stable_and_the_weights_follow_the_reward():
    env = gym.make("TipTiltMirror-v0")
    A, B, Q, R = pointing_weights(env)
    assert Q[1, 1] == pytest.approx(900.0**2 / 15.0**2)
    K = dlqr(A, B, Q, R)
    assert np.max(np.abs(np.linalg.eigvals(A - B @ K))) < 1


@pytest.mark.parametrize(
    "make", [ZeroPolicy, OracleLQR, FrameRatePolicy, lambda env: LQRPolicy(env, IBE.from_env(env))],
    ids=["zero", "oracle", "frame_rate", "ibe_lqr"],
)
def test_every_policy_speaks_sb3s_predict(make):
    env = gym.make("TipTiltMirror-v0", max_frames=2)
    policy = make(env)
    loop = policy.wrap(env)
    policy.reset()
    obs, _ = loop.reset(seed=0)
    for _ in range(500):
        action, state = policy.predict(obs)
        assert state is None and action.dtype == np.float32 and env.action_space.contains(action)
        obs, *_ = loop.step(action)


def test_the_plain_camera_loop_measures_the_centroid_and_integrates_it():
    env = gym.make("TipTiltMirror-v0")
    policy = IntegratorPolicy(env, gain=0.5)
    cam = env.unwrapped.camera
    y = np.full((100, 1), 40.0)  # the spot 40 px right of eta0 during the exposure
    image = cam.expected(y, 1e-3)
    np.testing.assert_allclose(policy.centroid(image), [40.0], atol=1e-6)
    a1 = policy.act({"image": image, "new_frame": 1})
    a2 = policy.act({"image": image, "new_frame": 0})  # held between frames
    np.testing.assert_allclose(a1, a2)
    u = a1 * env.unwrapped.action_scale
    np.testing.assert_allclose(u * env.unwrapped.plants[0].dc_gain(), [-20.0])  # half the offset, back
    assert policy.centroid(np.full(cam.shape, cam.background)) is None
    policy.reset()
    np.testing.assert_allclose(policy.c, 0.0)


def test_the_estimate_loop_acts_only_on_an_update_it_can_trust():
    """LQRPolicy holds the actuator at zero until its estimator has used ``settle_frames``
    frames, and after an update that did not converge, misfits its frame by more than
    ``max_misfit`` or opened a start-up contest; it acts on the others."""
    env = gym.make("TipTiltMirror-v0")
    plain = LQRPolicy(env, IBE.from_env(env))  # a plant-only start-up is well posed: no gate
    assert not plain.gate and plain.trusted()
    est = IBE.from_env(env, disturbance=DisturbanceModel(frequencies=(5.0, 12.0)))
    policy = LQRPolicy(env, est)
    assert policy.gate and (policy.settle_frames, policy.max_misfit) == (2, 3.0)
    x = {"plant": np.array([0.0, 0.05], np.float32), "disturbance": np.zeros(4, np.float32)}
    acting = -(policy.K @ x["plant"]) / policy._scale  # the spot 45 px off: the LQR pushes back
    assert np.all(np.abs(acting) > 0)

    def update(frame, **diag):
        est.frame = frame
        d = est.diagnostics
        d.converged, d.chi_square, d.expected_chi_square = True, 1600.0, 1600.0
        d.extra = {}
        for key, value in diag.items():
            if key == "extra":
                d.extra = value
            else:
                setattr(d, key, value)

    assert est.frame == -1 and not policy.trusted()  # no frame yet
    np.testing.assert_array_equal(policy.act(x), 0.0)
    update(0)
    assert not policy.trusted()  # one frame: its start-up's hypotheses are not decided
    update(1)
    assert policy.trusted()
    np.testing.assert_allclose(policy.act(x), acting)
    for bad in ({"converged": False}, {"chi_square": 3.01 * 1600.0}, {"extra": {"contest": True}}):
        update(5, **bad)
        assert not policy.trusted(), bad
        np.testing.assert_array_equal(policy.act(x), 0.0)
    update(5, chi_square=2.99 * 1600.0, extra={"hypotheses": 3})  # a contest decided: acted on
    assert policy.trusted()
    update(5, chi_square=None, expected_chi_square=None)  # an estimator without a misfit
    assert policy.trusted()
    eager = LQRPolicy(env, IBE.from_env(env, disturbance=est.disturbance_model), settle_frames=0)
    assert eager.trusted()  # asked to act on the prior before any frame
    np.testing.assert_allclose(eager.act(x), acting)


@pytest.mark.parametrize(("kwargs", "match"), [({"settle_frames": -1}, "settle_frames"),
                                               ({"settle_frames": 1.5}, "settle_frames"),
                                               ({"max_misfit": 0.0}, "max_misfit"),
                                               ({"max_misfit": float("nan")}, "max_misfit"),
                                               ({"gate": "yes"}, "gate")])
def test_bad_trust_settings_raise_naming_them(kwargs, match):
    env = gym.make("TipTiltMirror-v0")
    with pytest.raises((ValueError, TypeError), match=match) as exc:
        LQRPolicy(env, IBE.from_env(env), **kwargs)
    assert exc.value.field == match


@pytest.mark.parametrize("rho", [0.0, -1.0, float("nan"), float("inf")])
def test_a_bad_control_weight_is_refused_naming_rho(rho):
    """Else the Riccati solver fails later with a message that does not name the weight."""
    env = gym.make("TipTiltMirror-v0")
    for make in (lambda: OracleLQR(env, rho=rho), lambda: LQRPolicy(env, IBE.from_env(env), rho=rho)):
        with pytest.raises(ValueError, match="rho") as exc:
            make()
        assert exc.value.field == "rho"
