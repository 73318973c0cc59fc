"""The episode's predicted mean-square error: the disturbance's states against the env's
samplers, the fast cost against the periodic loop's recursion, the stationary limit against
the white-noise RMS, and the prediction against the env's closed loop from a known start."""

from __future__ import annotations

import control
import gymnasium as gym
import numpy as np
import pytest

import blur_env  # noqa: F401  (registers the tasks)
from blur_env import BandLimited, Drift, Timing, Vibration, White
from blur_env.errors import InvalidInputError
from estimators.control import FrameRatePolicy
from estimators.control.loop_model import (
    FrameEpisodeCost,
    disturbance_states,
    episode_mean_square,
    periodic_loop,
    white_noise_rms,
)

TF = 1e-3


def _controller(seed: int, Ts: float = 0.4) -> control.StateSpace:
    """A stable random frame-rate controller of small gain (a stable closed loop)."""
    rng = np.random.default_rng(seed)
    A = np.diag(rng.uniform(-0.6, 0.9, 3))
    return control.ss(A, rng.normal(size=(3, 1)), 1e-4 * rng.normal(size=(1, 3)), [[-1e-4 * rng.uniform()]], Ts)


def test_the_disturbance_states_carry_the_samplers_second_moments():
    """BandLimited: the stationary variance and the one-step correlation of the env's
    sampler; a tone of random phase: a^2 / 2 per state; the drift's offset: its square."""
    bl = BandLimited(std=3.0, cutoff=5.0)
    st = disturbance_states(bl, TF)
    rng = np.random.default_rng(0)
    w, _ = bl.sample(bl.init(rng, 1, TF), rng, 400_000)
    w = w[:, 0]
    assert st.n == 1 and st.P0[0, 0] == pytest.approx(9.0)
    assert np.var(w) == pytest.approx(st.P0[0, 0], rel=0.05)
    assert np.mean(w[1:] * w[:-1]) / np.var(w) == pytest.approx(st.A[0, 0], abs=0.01)
    assert st.B[0] ** 2 == pytest.approx((1 - st.A[0, 0] ** 2) * 9.0)
    vib = disturbance_states(Vibration(frequencies=(5.0, 12.0), amplitudes=(2.0, 3.0)), TF)
    np.testing.assert_allclose(np.diag(vib.P0), [2.0, 2.0, 4.5, 4.5])
    # w = C d follows the tone: d(k) = a (sin, cos)(omega k + phi)
    d = np.array([2 * np.sin(0.3), 2 * np.cos(0.3), 0.0, 0.0])
    for k in range(5):
        assert vib.C @ d == pytest.approx(2 * np.sin(2 * np.pi * 5.0 * TF * k + 0.3))
        d = vib.A @ d
    drift = disturbance_states(Drift(offset=4.0, amplitude=1.0, frequency=0.2), TF)
    assert drift.n == 3 and drift.P0[0, 0] == 16.0 and drift.A[0, 0] == 1.0
    assert disturbance_states(White(std=2.0), TF).white == 2.0
    assert disturbance_states(None, TF).n == 0
    with pytest.raises(InvalidInputError, match="disturbance"):
        disturbance_states("wind", TF)


@pytest.mark.parametrize("readout", [0, 350])
@pytest.mark.parametrize("dist", [None, White(std=2.0), BandLimited(std=10.0, cutoff=5.0),
                                  Vibration(frequencies=(5.0, 12.0), amplitudes=(26.0, 117.0)),
                                  Drift(offset=30.0, amplitude=60.0, frequency=0.2)])
def test_the_fast_cost_is_the_periodic_loops_recursion(readout, dist):
    env = gym.make("TipTiltMirror-v0", timing=Timing(readout_steps=readout))
    base = env.unwrapped
    st = disturbance_states(dist, base.timing.tf)
    cost = FrameEpisodeCost(env, 0, st, base._init_cov[0], 30, 3)
    for seed in range(3):
        ctl = _controller(seed)
        slow = episode_mean_square(periodic_loop(env, frame_controller=ctl), base._init_cov[0], st, 30, 3)
        fast = cost(*(np.asarray(m) for m in control.ssdata(ctl)))
        assert fast == pytest.approx(slow, rel=1e-9)


def test_a_long_window_under_white_noise_is_the_stationary_rms():
    env = gym.make("TipTiltMirror-v0")
    loop = periodic_loop(env, frame_controller=_controller(1))
    J = episode_mean_square(loop, np.zeros((2, 2)), disturbance_states(White(std=3.0), TF), 600, 300)
    assert np.sqrt(J) == pytest.approx(3.0 * white_noise_rms(loop), rel=2e-3)


@pytest.mark.parametrize("readout", [0, 350])
def test_the_prediction_is_the_envs_closed_loop_from_a_known_start(readout):
    """No disturbance, a fixed x(0): the predicted mean-square error from frame 3 is the
    env's under the tuned camera loop (the second moment of a fixed start is x0 x0^T)."""
    env = gym.make("TipTiltMirror-v0", timing=Timing(readout_steps=readout), max_frames=12)
    policy = FrameRatePolicy(env, disturbance=None)
    base = env.unwrapped
    x0 = np.array([2.0, -0.05])  # about 100 px of ringing
    policy.reset()
    obs, _ = env.reset(seed=0, options={"state": x0})
    errors, done = [], False
    while not done:
        action, _ = policy.predict(obs)
        obs, _, term, trunc, info = env.step(action)
        assert np.all(np.abs(action) < 1)  # linear: nothing clipped
        errors.append(float(info["output"][0] ** 2))
        done = term or trunc
    measured = np.mean(errors[base.timing.frame_start(3):])
    loop = periodic_loop(env, frame_controller=policy.controllers[0])
    predicted = episode_mean_square(loop, np.outer(x0, x0), disturbance_states(None, TF), 12, 3)
    assert measured == pytest.approx(predicted, rel=0.03)
