"""Tones that move: frequency tracking of a DisturbanceModel (estimators.core.base)."""

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import blur_env  # noqa: F401  (registers the envs)
from blur_env import Vibration
from blur_env.errors import InvalidValueError
from estimators import IBE, MomentEKF
from estimators.core.disturbance_model import (
    MAX_PHASE_CYCLES,
    DisturbanceModel,
    phase_diffusion,
    phase_lock_update,
    tone_phases,
)

TONES = (5.0, 12.0)


def _env(freqs=TONES, frames=30):
    return gym.make("TipTiltMirror-v0", disturbance=Vibration(tuple(freqs), (26.0, 117.0)), max_frames=frames)


def _frames(env, count, seed=0, us=None):
    """``count`` frames of an episode under the input ``us`` of each period (None: zero, open
    loop) and that input."""
    env.reset(seed=seed)
    base = env.unwrapped
    us = np.zeros((base.timing.frame_steps, base.axes)) if us is None else np.asarray(us, float)
    out = []
    for _ in range(count):
        for k in range(base.timing.frame_steps):
            obs, *_ = env.step(us[k] / np.asarray(base.action_scale, float))
        out.append(obs["image"] if isinstance(obs, dict) else obs)
    return out, us


def _tone_input(env, f=8.0, amplitude=30.0):
    """A known input over a frame period: a tone of its own (the loop acting), (N, axes)."""
    base = env.unwrapped
    t = np.arange(base.timing.frame_steps) * base.timing.tf
    return np.repeat((amplitude * np.sin(2 * np.pi * f * t))[:, None], base.axes, axis=1)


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


# the phase lock's math ----------------------------------------------------------------------
def test_tone_phases_of_a_phasor():
    # (I, Q) = A (cos phi, -sin phi) moves by tau dphi (tau = (Q, -I)): a covariance
    # s^2 tau tau^T is a phase variance s^2
    A, phi, s = 3.0, 0.7, 0.1
    d = np.array([[A * np.cos(phi), -A * np.sin(phi), 0.5]])
    tau = np.array([d[0, 1], -d[0, 0]])
    P = np.zeros((1, 3, 3))
    P[0, :2, :2] = s**2 * np.outer(tau, tau)
    P[0, 2, 2] = 9.0  # another state's variance does not enter
    got_phi, a2, var = tone_phases(d, P, 1)
    assert got_phi[0, 0] == pytest.approx(phi) and a2[0, 0] == pytest.approx(A * A)
    assert var[0, 0] == pytest.approx(s**2)
    assert np.isinf(tone_phases(np.zeros((1, 2)), np.eye(2)[None], 1)[2][0, 0])  # no amplitude, no phase


@settings(max_examples=60, deadline=None)
@given(st.floats(-3.0, 3.0), st.floats(1e-4, 1.0), st.floats(1e-4, 4.0), st.floats(0.05, 1.0))
def test_phase_lock_update_is_a_scalar_kalman_step(dphi, freq_var, phase_var, period):
    # nu = f_model + dphi / w - f, S = var(f) + phase_var / w^2: f moves by var(f)/S nu and
    # its variance shrinks by the same factor; a step beyond the gate changes nothing
    f, fm = np.array([12.0]), np.array([12.01])
    w = 2 * np.pi * period
    nu = fm + dphi / w - f
    S = freq_var + phase_var / w**2
    new_f, new_var, ok = phase_lock_update(np.array([dphi]), f, fm, np.array([freq_var]), np.array([phase_var]),
                                           period, 3.0)
    if abs(nu[0]) <= 3.0 * np.sqrt(S):
        assert ok[0]
        np.testing.assert_allclose(new_f, f + freq_var / S * nu, rtol=1e-12)
        np.testing.assert_allclose(new_var, (1 - freq_var / S) * freq_var, rtol=1e-12)
        assert 0 <= new_var[0] <= freq_var
    else:
        assert not ok[0] and new_f[0] == f[0] and new_var[0] == freq_var


def test_phase_lock_reads_a_phase_step_as_its_frequency():
    # a tone 0.3 Hz above the model turns 2 pi 0.3 Ts further per period: with a wide prior
    # and a sharp phase one step finds it
    Ts, df = 0.4, 0.3
    f, var, ok = phase_lock_update(np.array([2 * np.pi * df * Ts]), np.array([12.0]), np.array([12.0]),
                                   np.array([0.36**2]), np.array([1e-6]), Ts, 3.0)
    assert ok[0] and f[0] == pytest.approx(12.3, abs=1e-4) and var[0] < 1e-5
    assert phase_diffusion(np.array([0.01**2]), Ts)[0] == pytest.approx((2 * np.pi * Ts * 0.01) ** 2)


# the estimators' phase lock --------------------------------------------------------------
def test_open_loop_frames_hold_the_frequencies():
    # without input a frame cannot tell a tone from its time-reversed reading: the frames of
    # an open loop leave the frequencies at their prior and add no phase diffusion (the
    # prior is the rigid model's at the prior frequencies)
    world = np.array(TONES) * 1.03
    env = _env(world, frames=6)
    frames, us = _frames(env, 5)
    model = DisturbanceModel(frequencies=TONES, frequency_std=0.03)
    est = IBE.from_env(env, disturbance=model)
    fixed = IBE.from_env(env, disturbance=DisturbanceModel(frequencies=TONES))
    for Y in frames:
        est.update(Y, us)
        fixed.update(Y, us)
        assert not est._tone_signed
    np.testing.assert_array_equal(est.tone_frequencies, [TONES])
    np.testing.assert_array_equal(est.lifted.As, fixed.lifted.As)
    np.testing.assert_allclose(est.x_next, fixed.x_next, rtol=1e-9, atol=1e-9 * np.abs(fixed.x_next).max())


def test_a_frame_under_input_moves_the_frequencies():
    # the loop acting (a known input over the exposure) and a long leftover streak: the
    # frame is signed and the phase lock moves the frequencies; the model follows (re-lifted)
    world = np.array(TONES) * 1.03
    env = _env(world, frames=6)
    frames, us = _frames(env, 5, us=_tone_input(_env()))
    est = IBE.from_env(env, disturbance=DisturbanceModel(frequencies=TONES, frequency_std=0.03))
    signed = []
    for Y in frames:
        est.update(Y, us)
        signed.append(est._tone_signed)
    assert all(signed)
    assert not np.array_equal(est.tone_frequencies, [TONES])
    assert np.all(np.diag(est.tone_frequency_cov) < np.diag(est._tone_var0))
    assert np.max(np.abs(est._tone_lifted - est.tone_frequencies)) * 2 * np.pi * 0.4 <= est.RETUNE_PHASE
    assert est.model.lifted is est.lifted and np.array_equal(est._F[: est.nx, : est.nx], est.lifted.As)


def _tracking_ekf_after_two_frames():
    """A moment EKF tracking the task's tones (3 % prior) after two open-loop frames, and the
    period's inputs."""
    env = _env(frames=3)
    frames, us = _frames(env, 2)
    est = MomentEKF.from_env(env, order=2, disturbance=DisturbanceModel(frequencies=TONES, frequency_std=0.03))
    for Y in frames:
        est.update(Y, us)
    return est, us


def test_predict_adds_phase_diffusion_only_after_a_signed_frame():
    # a missed frame after an unsigned (open-loop) one: the rigid model's P_next; after a
    # signed one: plus (2 pi Ts)^2 P_ff along each tone's phase direction tau = (Q, -I)
    est, us = _tracking_ekf_after_two_frames()
    assert not est._tone_signed
    P, Pff = est.P_next.copy(), est.tone_frequency_cov.copy()
    est.predict(us)
    As = est.lifted.As
    expected = As @ P @ As.T + est.Q
    np.testing.assert_allclose(est.P_next, 0.5 * (expected + expected.T), rtol=1e-10,
                               atol=1e-10 * np.abs(expected).max())
    np.testing.assert_allclose(est.tone_frequency_cov, Pff + est._tone_walk, rtol=1e-12)
    est._tone_signed = True
    P, Pff = est.P_next.copy(), np.diag(est.tone_frequency_cov)
    est.predict(us)
    plain = As @ P @ As.T + est.Q
    idx = est.disturbance_index
    d = est.x_next[idx]
    dP = np.zeros_like(plain)
    for k in range(len(TONES)):
        tau = np.array([d[2 * k + 1], -d[2 * k]])
        rows = idx[[2 * k, 2 * k + 1]]
        dP[np.ix_(rows, rows)] = np.outer(tau, tau) * (2 * np.pi * 0.4) ** 2 * Pff[k]
    expected = plain + dP
    np.testing.assert_allclose(est.P_next, 0.5 * (expected + expected.T), rtol=1e-9,
                               atol=1e-10 * np.abs(expected).max())
    np.testing.assert_array_equal(est.ekf.P, est.P_next)  # the filter left at the new prior


def test_tone_gain_is_the_mean_cosine_of_the_phase_error():
    # exp(-var(phi)/2) over the coming period: 1 for a sharp phase and frequency, below 1 and
    # falling as the frequency's variance grows
    est, us = _tracking_ekf_after_two_frames()
    g = est.tone_gain.copy()
    assert g.shape == (1, 2) and np.all((g > 0) & (g <= 1))
    est.tone_frequency_cov = 4 * est.tone_frequency_cov
    est.predict(us)
    assert np.all(est.tone_gain < g)


def test_the_lqr_cancels_each_tone_by_its_gain():
    # LQRPolicy's feedforward: h^T d with each tone's in-phase state weighted by the
    # estimator's tone_gain; the plain h^T d for exact frequencies
    from estimators.control.lqr import LQRPolicy

    env = _env(frames=3)
    tracked = LQRPolicy(env, MomentEKF.from_env(env, order=2, disturbance=DisturbanceModel(
        frequencies=TONES, frequency_std=0.03)))
    fixed = LQRPolicy(env, MomentEKF.from_env(env, order=2, disturbance=DisturbanceModel(frequencies=TONES)))
    d = np.array([[2.0, 5.0, -3.0, 7.0]])
    assert fixed._disturbance_input(d)[0] == 2.0 - 3.0
    tracked.estimator.tone_gain = np.array([[0.5, 0.25]])
    assert tracked._disturbance_input(d)[0] == pytest.approx(0.5 * 2.0 - 0.25 * 3.0)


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
    u = _tone_input(env)  # the loop acting: frames that tell the sign of their motion
    for k in range(4 * base.timing.frame_steps // base.control_steps):
        wrapped.step(u[(k * base.control_steps) % len(u)] / np.asarray(base.action_scale, float))
    assert est.frame >= 2 and not np.array_equal(est.tone_frequencies, [TONES])
    prop = wrapped._track.propagation
    assert not np.array_equal(est.lifted.A, nominal)
    np.testing.assert_array_equal(prop.AB, np.hstack([est.lifted.A, est.lifted.B]))


# the IBE's window fit of the frequencies ---------------------------------------------------
def test_the_window_fit_replaces_the_phase_lock_only_from_three_frames():
    env = _env(frames=3)
    model = DisturbanceModel(frequencies=TONES, frequency_std=0.03)
    assert IBE.from_env(env, disturbance=model)._locks_phase()  # horizon 1: the phase lock
    assert IBE.from_env(env, disturbance=model, horizon=2)._locks_phase()
    assert not IBE.from_env(env, disturbance=model, horizon=3)._locks_phase()
    assert not IBE.from_env(env, disturbance=DisturbanceModel(frequencies=TONES), horizon=3)._profiles_tones()


@pytest.mark.parametrize("world", [(5.0, 12.0 * 1.03), TONES, (5.0 * 0.98, 12.0)])
def test_a_window_of_three_frames_finds_the_frequencies(world):
    # the loop acting (a known input) on tones off the model (or not): the window's fit
    # moves the frequencies to the world's within a few frames, the model re-lifted there
    env = _env(world, frames=7)
    frames, us = _frames(env, 6, us=_tone_input(_env()))
    est = IBE.from_env(env, disturbance=DisturbanceModel(frequencies=TONES, frequency_std=0.03), horizon=3)
    for Y in frames:
        est.update(Y, us)
    np.testing.assert_allclose(est.tone_frequencies[0], world, atol=0.05)
    assert np.all(np.diag(est.tone_frequency_cov) < np.diag(est._tone_var0))
    # the model is lifted at the estimate where it lies more than a sigma off the model's
    # frequency, at the model's own elsewhere (IBE._significant)
    np.testing.assert_array_equal(est._tone_lifted, est._tone_model_frequencies())
    sigma = np.sqrt(np.diag(est.tone_frequency_cov))
    off = np.abs(est.tone_frequencies - est._tone_f0) > est.PROFILE_SIGNIFICANCE * sigma
    np.testing.assert_array_equal(est._tone_lifted, np.where(off, est.tone_frequencies, est._tone_f0))
    assert est.model.lifted is est.lifted and np.array_equal(est._F[: est.nx, : est.nx], est.lifted.As)


def test_a_step_the_window_refutes_is_not_taken(monkeypatch):
    # a frequency step that raises the window's cost, halved too: the frequencies and the
    # model stay where they were
    env = _env(frames=7)
    frames, us = _frames(env, 5, us=_tone_input(_env()))
    est = IBE.from_env(env, disturbance=DisturbanceModel(frequencies=TONES, frequency_std=0.03), horizon=3)
    sigma = np.sqrt(np.diag(est._tone_var0))
    steps, retuned = [], []
    monkeypatch.setattr(IBE, "_frequency_step",
                        lambda self, fit, window, f: steps.append(f) or (3.0 * sigma, np.diag(1e-6 * sigma)))
    retune = IBE.retune
    monkeypatch.setattr(IBE, "retune", lambda self, f: retuned.append(np.array(f)) or retune(self, f))
    for Y in frames:
        est.update(Y, us)
    assert len(steps) >= 3 and len(retuned) >= 3 * len(steps)  # each step tried, halved, undone
    np.testing.assert_array_equal(est.tone_frequencies, [TONES])
    np.testing.assert_array_equal(est._tone_lifted, [TONES])
