"""The loop's linear pieces: the lifted frame-rate plant against a fast-rate simulation, the
periodic loop against the design's ``K M``, the white-noise RMS against the step-by-step
covariance recursion, the estimator's linearization."""

from __future__ import annotations

import control
import gymnasium as gym
import numpy as np
import pytest
from scipy.linalg import solve_discrete_lyapunov

import blur_env  # noqa: F401  (registers the tasks)
from blur_env import Timing
from blur_env.errors import InvalidValueError
from estimators import IBE, MBE1, DisturbanceModel, MomentEKF
from estimators.control import IntegratorPolicy
from estimators.control.analysis import camera_loop
from estimators.control.loop_model import (
    command_delay,
    fast_plant,
    frame_plant,
    linear_estimator,
    periodic_loop,
    steady_kalman_gain,
    white_noise_rms,
)

READOUTS = (0, 150, 350)  # within the period, late in it, and into the next one (q = 1)


def _env(readout: int = 0):
    return gym.make("TipTiltMirror-v0", timing=Timing(readout_steps=readout))


@pytest.mark.parametrize("readout", READOUTS)
def test_frame_plant_is_the_held_command_seen_through_the_exposure(readout):
    """M(z)'s response to a command sequence equals the fast plant's exposure means with each
    command held from step Ne + r after its frame's start."""
    env = _env(readout)
    tm = env.unwrapped.timing
    N, Ne = tm.frame_steps, tm.exposure_steps
    rng = np.random.default_rng(3)
    J = 12
    c = rng.normal(size=J)
    M = frame_plant(env)
    m_model = np.asarray(control.forced_response(M, T=np.arange(J) * M.dt, U=c).outputs).ravel()
    A, B, C, D = (np.asarray(x, float) for x in control.ssdata(fast_plant(env)))
    q, p = command_delay(tm)
    assert q * N + p == Ne + readout
    u = np.zeros(J * N)
    for j in range(J):  # c(j) holds from step jN + Ne + r on
        u[j * N + Ne + readout:] = c[j]
    x = np.zeros(A.shape[0])
    y = np.empty(J * N)
    for k in range(J * N):
        y[k] = (C @ x)[0] + D[0, 0] * u[k]
        x = A @ x + B[:, 0] * u[k]
    m_sim = y.reshape(J, N)[:, :Ne].mean(axis=1)
    np.testing.assert_allclose(m_model, m_sim, rtol=1e-9, atol=1e-9 * np.abs(m_sim).max())


@pytest.mark.parametrize("readout", READOUTS)
def test_the_periodic_loop_broken_at_the_camera_is_K_times_M(readout):
    env = _env(readout)
    pol = IntegratorPolicy(env, gain=0.1)
    loop = periodic_loop(env, frame_controller=pol.controllers[0])
    L, closed = camera_loop(loop, env.unwrapped.timing.frame_period)
    K = -control.tf(pol.controllers[0])
    z = np.exp(2j * np.pi * np.array([0.01, 0.2, 0.6, 1.1]) * env.unwrapped.timing.frame_period)
    np.testing.assert_allclose(np.asarray(L(z)).ravel(), np.asarray((K * frame_plant(env))(z)).ravel(), rtol=1e-8)
    # closing v = m is the period's closed-loop map
    A, B, C, _ = (np.asarray(x) for x in control.ssdata(-L))
    np.testing.assert_allclose(A + B @ C, closed, atol=1e-10)


def _rms_step_by_step(loop) -> float:
    Phi, Gw, Hy = loop.Phi, loop.Gw, loop.Hy
    P = np.zeros(Phi.shape[1:])
    for i in range(loop.N):
        P = Phi[i] @ P @ Phi[i].T + np.outer(Gw[i], Gw[i])
    P = solve_discrete_lyapunov(loop.lifted(), P)
    acc = 0.0
    for i in range(loop.N):
        acc += Hy[i] @ P @ Hy[i]
        P = Phi[i] @ P @ Phi[i].T + np.outer(Gw[i], Gw[i])
    return float(np.sqrt(acc / loop.N))


@pytest.mark.parametrize("readout", READOUTS)
@pytest.mark.parametrize("gain", [0.05, 0.2])
def test_white_noise_rms_equals_the_step_by_step_recursion(readout, gain):
    env = _env(readout)
    loop = periodic_loop(env, frame_controller=IntegratorPolicy(env, gain=gain).controllers[0])
    assert white_noise_rms(loop) == pytest.approx(_rms_step_by_step(loop), rel=1e-8)


def test_white_noise_rms_of_an_unstable_loop_is_inf():
    env = _env()
    loop = periodic_loop(env, frame_controller=IntegratorPolicy(env, gain=3.0).controllers[0])
    assert np.max(np.abs(np.linalg.eigvals(loop.lifted()))) > 1
    assert white_noise_rms(loop) == np.inf


def test_linear_estimator_mbe1_is_exact_and_the_others_a_kalman_gain():
    env = _env()
    mbe = linear_estimator(MBE1.from_env(env))
    assert mbe.exact and mbe.name == "MBE1"
    np.testing.assert_array_equal(mbe.Lpost, np.asarray(MBE1.from_env(env).Lpost)[:, 0])
    for est in (IBE.from_env(env), MomentEKF.from_env(env, order=2)):
        lin = linear_estimator(est)
        assert not lin.exact and lin.n == est.nx
        lf = est.lifted
        F = lf.As @ (np.eye(est.nx) - lin.Lpost[:, None] @ lf.Cs)
        assert np.max(np.abs(np.linalg.eigvals(F))) < 1.0


def test_a_tone_at_a_multiple_of_the_frame_rate_is_not_detectable_from_the_centroid():
    """Its two states look alike in every frame's centroid; the exposure's path (its mean and
    harmonics) tells them apart."""
    env = _env()
    est = MomentEKF.from_env(env, order=2, disturbance=DisturbanceModel(frequencies=(5.0,)))  # 2 cycles a frame
    with pytest.raises(ValueError, match="not detectable from the frame centroid"):
        linear_estimator(est)
    lin = linear_estimator(est, measurement="path")
    assert lin.path is not None and lin.Lpost.shape == (est.lifted.n, lin.path.k)
    with pytest.raises(InvalidValueError) as exc:
        linear_estimator(est, measurement="streak")
    assert exc.value.field == "measurement"


def test_the_path_features_are_the_least_squares_coefficients_of_the_exposures_path():
    """s = sum_i G^(Ne-1-i) c y_i accumulated step by step, z = Sinv s: a path in the basis
    comes back as its coefficients, the first the path's mean (the centroid)."""
    from estimators.control.loop_model import path_features

    f = path_features(100)
    rng = np.random.default_rng(0)
    coef = rng.normal(size=f.k)
    y = f.basis @ coef
    s = np.zeros(f.k)
    for yi in y:
        s = f.G @ s + f.c * yi
    np.testing.assert_allclose(f.Sinv @ s, coef, atol=1e-10)
    assert (f.Sinv @ s)[0] == pytest.approx(y.mean())
    with pytest.raises(InvalidValueError):
        path_features(4, harmonics=2)


def test_steady_kalman_gain_refuses_an_undetectable_model():
    with pytest.raises(ValueError, match="no stabilizing solution|not detectable"):
        steady_kalman_gain(np.eye(2), np.array([[1.0, 0.0]]), np.eye(2) * 1e-4, np.eye(1))


def test_periodic_loop_errors_name_the_field():
    env = _env()
    with pytest.raises(InvalidValueError) as exc:
        periodic_loop(env)
    assert exc.value.field == "controller"
    with pytest.raises(InvalidValueError) as exc:
        periodic_loop(env, frame_controller=control.ss([[1.0]], [[1.0]], [[1.0]], [[0.0]], 1e-3))
    assert exc.value.field == "frame_controller"
    late = _env(350)
    with pytest.raises(InvalidValueError) as exc:
        periodic_loop(late, estimator=linear_estimator(MBE1.from_env(late)), gain=np.zeros(2))
    assert exc.value.field == "readout_steps"
    with pytest.raises(ValueError):
        fast_plant(env, axis=1)
