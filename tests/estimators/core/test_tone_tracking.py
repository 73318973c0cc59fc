"""Tones that move: frequency tracking of a DisturbanceModel (estimators.core.base)."""

import gymnasium as gym
import numpy as np
import pytest

import blur_env  # noqa: F401  (registers the envs)
from blur_env import Vibration
from blur_env.errors import InvalidValueError
from estimators import IBE, MomentEKF
from estimators.core.disturbance_model import MAX_PHASE_CYCLES, DisturbanceModel

TONES = (5.0, 12.0)


def _env(freqs=TONES, frames=30):
    return gym.make("TipTiltMirror-v0", disturbance=Vibration(tuple(freqs), (26.0, 117.0)), max_frames=frames)


def _frames(env, count, seed=0):
    """``count`` frames of an open-loop episode (zero input) and the input of each period."""
    env.reset(seed=seed)
    base = env.unwrapped
    out = []
    for _ in range(count):
        for _ in range(base.timing.frame_steps):
            obs, *_ = env.step(np.zeros(base.axes))
        out.append(obs["image"] if isinstance(obs, dict) else obs)
    return out, np.zeros((base.timing.frame_steps, base.axes))


# the model ---------------------------------------------------------------------------------
def test_default_is_exact_and_tracking_is_opt_in():
    assert not DisturbanceModel(frequencies=TONES).tracks_frequencies
    assert not DisturbanceModel(frequencies=TONES, frequency_std=0).tracks_frequencies
    m = DisturbanceModel(frequencies=TONES, frequency_std=0.03)
    assert m.tracks_frequencies
    np.testing.assert_allclose(m.frequency_prior_std, [0.15, 0.36])
    assert not DisturbanceModel(bias=True, frequency_std=0.03).tracks_frequencies  # no tones


@pytest.mark.parametrize("field, value", [("frequency_std", -0.01), ("frequency_std", 2.0),
                                          ("frequency_drift", -1.0), ("frequency_drift", np.inf)])
def test_bad_frequency_prior_names_the_field(field, value):
    with pytest.raises(ValueError) as e:
        DisturbanceModel(frequencies=TONES, **{field: value})
    assert f"DisturbanceModel.{field}" in str(e.value)


def test_a_prior_the_frames_cannot_resolve_is_refused():
    # 40 Hz at 4 %: 1.6 Hz one sigma, 0.64 cycles per 400 ms frame period
    model = DisturbanceModel(frequencies=(40.0,), frequency_std=0.04)
    with pytest.raises(InvalidValueError) as e:
        model.check_frame_period(0.4)
    assert e.value.field == "DisturbanceModel.frequency_std"
    DisturbanceModel(frequencies=(40.0,), frequency_std=MAX_PHASE_CYCLES / (40.0 * 0.4)).check_frame_period(0.4)
    with pytest.raises(InvalidValueError):
        MomentEKF.from_env(_env(), order=2, disturbance=model)


def test_dynamics_at_other_frequencies():
    m = DisturbanceModel(frequencies=TONES)
    np.testing.assert_array_equal(m.dynamics(), m.dynamics(TONES))
    A = m.dynamics((6.0, 11.0))
    assert A[0, 1] == pytest.approx(2 * np.pi * 6.0) and A[2, 3] == pytest.approx(2 * np.pi * 11.0)
    with pytest.raises(InvalidValueError):
        m.dynamics((6.0,))


# the estimators ----------------------------------------------------------------------------
@pytest.mark.parametrize("std", [None, 0.0])
def test_exact_frequencies_are_the_old_model_bit_for_bit(std):
    env = _env(frames=4)
    frames, us = _frames(env, 3)
    plain = MomentEKF.from_env(env, order=2, disturbance=DisturbanceModel(frequencies=TONES))
    other = MomentEKF.from_env(env, order=2, disturbance=DisturbanceModel(frequencies=TONES, frequency_std=std))
    assert other.tone_frequencies is None
    for Y in frames:
        np.testing.assert_array_equal(plain.update(Y, us), other.update(Y, us))
        np.testing.assert_array_equal(plain.P_next, other.P_next)


def test_retune_is_the_model_made_at_those_frequencies():
    env = _env()
    est = MomentEKF.from_env(env, order=2, disturbance=DisturbanceModel(frequencies=TONES, frequency_std=0.03))
    f = np.array([[5.1, 11.7]])
    est.retune(f)
    fresh = MomentEKF.from_env(env, order=2, disturbance=DisturbanceModel(frequencies=(5.1, 11.7)))
    for name in ("As", "Bs", "O", "G"):
        np.testing.assert_array_equal(getattr(est.lifted, name), getattr(fresh.lifted, name))
    np.testing.assert_array_equal(est.ekf.F, fresh.ekf.F)
    est.reset()  # back at the prior: the model's frequencies
    np.testing.assert_array_equal(est.tone_frequencies, [TONES])
    np.testing.assert_array_equal(est.lifted.As, MomentEKF.from_env(
        env, order=2, disturbance=DisturbanceModel(frequencies=TONES)).lifted.As)
    with pytest.raises(InvalidValueError):
        est.retune([[5.0, -1.0]])
    with pytest.raises(RuntimeError):
        fresh.retune(f)


def test_the_jacobian_is_the_derivative_of_the_lifted_transition():
    env = _env()
    est = MomentEKF.from_env(env, order=2, disturbance=DisturbanceModel(frequencies=TONES, frequency_std=0.03))
    h = 1e-5
    for k, (a, i) in enumerate([(0, 0), (0, 1)]):
        f = np.array([list(TONES)])
        f[a, i] += h
        est.retune(f)
        up = np.array(est.lifted.As)
        f[a, i] -= 2 * h
        est.retune(f)
        down = np.array(est.lifted.As)
        est.retune([TONES])
        np.testing.assert_allclose(est._tone_dAs[k], (up - down) / (2 * h), rtol=1e-5, atol=1e-6 * np.abs(up).max())


def test_the_ibe_finds_a_tone_off_its_model_open_loop():
    # the world's tones 3 % above the model's: from the frames alone (no loop) the IBE's
    # estimate of the 12 Hz tone lands within 0.05 Hz of it; the 5 Hz one (2 cycles a frame
    # period: the frames see it at one phase) moves the right way, but overshoots (5.31 Hz
    # at frame 8 for 5.15: a known limit, docs/estimators.md "Tones that move")
    world = np.array(TONES) * 1.03
    env = _env(world, frames=9)
    frames, us = _frames(env, 8)
    est = IBE.from_env(env, disturbance=DisturbanceModel(frequencies=TONES, frequency_std=0.03))
    for Y in frames:
        est.update(Y, us)
    f = est.tone_frequencies[0]
    assert abs(f[1] - world[1]) < 0.05
    assert TONES[0] < f[0] < TONES[0] + 0.5
    # the model follows the estimate (re-lifted), and the frequencies' covariance shrank
    assert np.max(np.abs(est._tone_lifted - est.tone_frequencies)) * 2 * np.pi * 0.4 <= est.RETUNE_PHASE
    assert np.all(np.sqrt(np.diag(est.tone_frequency_cov)) < 0.2 * np.array([0.15, 0.36]))
    assert est.model.lifted is est.lifted and np.array_equal(est._F[: est.nx, : est.nx], est.lifted.As)


def test_take_over_carries_the_frequencies():
    world = np.array(TONES) * 1.03
    env = _env(world, frames=5)
    frames, us = _frames(env, 4)
    model = DisturbanceModel(frequencies=TONES, frequency_std=0.03)
    a, b = IBE.from_env(env, disturbance=model), IBE.from_env(env, disturbance=model)
    for Y in frames[:3]:
        a.update(Y, us)
    b.take_over(a)
    np.testing.assert_array_equal(b.tone_frequencies, a.tone_frequencies)
    np.testing.assert_array_equal(b.lifted.As, a.lifted.As)
    np.testing.assert_array_equal(b.update(frames[3], us), a.update(frames[3], us))
    with pytest.raises(InvalidValueError):
        IBE.from_env(env, disturbance=DisturbanceModel(frequencies=TONES)).take_over(a)


def test_the_wrapper_propagates_with_the_current_frequencies():
    # FastStateObservation's fast propagation between frames follows the estimator's
    # re-lifted model: after frames that moved the frequencies, its propagation is the
    # current lifting's A, B (not the model's nominal one)
    from estimators import FastStateObservation

    env = _env(np.array(TONES) * 1.03, frames=6)
    est = MomentEKF.from_env(env, order=2, disturbance=DisturbanceModel(frequencies=TONES, frequency_std=0.03))
    nominal = np.array(est.lifted.A)
    wrapped = FastStateObservation(env, est)
    wrapped.reset(seed=0)
    base = env.unwrapped
    for _ in range(4 * base.timing.frame_steps // base.control_steps):
        wrapped.step(np.zeros(base.axes))
    assert est.frame >= 2 and not np.array_equal(est.tone_frequencies, [TONES])
    prop = wrapped._track.propagation
    assert not np.array_equal(est.lifted.A, nominal)
    np.testing.assert_array_equal(prop.AB, np.hstack([est.lifted.A, est.lifted.B]))


def test_predict_adds_the_frequencies_phase_diffusion():
    # a missed frame: P_next = As P As^T + Q + J P_ff J^T + As C J^T + J C^T As^T, with
    # J = [dAs/df_k x], and C <- As C + J P_ff, P_ff grows by its random walk
    env = _env(frames=3)
    frames, us = _frames(env, 2)
    est = MomentEKF.from_env(env, order=2, disturbance=DisturbanceModel(frequencies=TONES, frequency_std=0.03))
    for Y in frames:
        est.update(Y, us)
    x, P, C, Pff = est.x_next.copy(), est.P_next.copy(), est._tone_cross.copy(), est.tone_frequency_cov.copy()
    est.predict(us)
    As = est.lifted.As
    J = np.einsum("kij,j->ik", est._tone_dAs, x)
    AC = As @ C
    expected = As @ P @ As.T + est.Q + J @ Pff @ J.T + AC @ J.T + J @ AC.T
    tol = 1e-10 * np.abs(expected).max()
    np.testing.assert_allclose(est.P_next, 0.5 * (expected + expected.T), rtol=1e-10, atol=tol)
    np.testing.assert_allclose(est._tone_cross, AC + J @ Pff, rtol=1e-12)
    assert np.all(np.diag(est.tone_frequency_cov) > np.diag(Pff))
    np.testing.assert_array_equal(est.ekf.P, est.P_next)  # the filter left at the new prior
