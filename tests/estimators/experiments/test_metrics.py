"""Eq. 33's normalized errors, the cost per frame, the steady state."""

import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from blur_env import Camera, Plant, Timing
from estimators import lift
from estimators.experiments.metrics import (
    frame_costs,
    normalized_errors,
    period_trajectories,
    state_names,
    steady_state,
)

N, n = 8, 2
finite = st.floats(-1e3, 1e3, allow_nan=False)


@settings(max_examples=40, deadline=None)
@given(true=arrays(float, (3 * N, 2 * n), elements=finite), guess=arrays(float, (N, 2 * n), elements=finite),
       scale=st.floats(0.1, 10))
def test_normalized_errors_identities(true, guess, scale):
    """The guess itself scores 1 on period 0, the truth 0 everywhere, errors scale linearly."""
    d0 = true[:N] - guess
    if np.any(np.sqrt((d0.reshape(N, 2, n) ** 2).sum(axis=(0, 1))) == 0):
        with pytest.raises(ValueError, match="which is zero on some state"):
            normalized_errors(true, true, guess, N, n)
        return
    e = normalized_errors(true, np.concatenate([guess, true[N:]]), guess, N, n)
    assert e.shape == (n, 3)
    np.testing.assert_allclose(e[:, 0], 1.0)
    np.testing.assert_allclose(e[:, 1:], 0.0, atol=1e-12)
    np.testing.assert_allclose(normalized_errors(true, true, guess, N, n), 0.0, atol=1e-12)
    shifted = true + scale * (true - np.concatenate([guess] * 3))
    np.testing.assert_allclose(normalized_errors(true, shifted, guess, N, n)[:, 0], scale, rtol=1e-6)


def test_normalized_errors_norm_over_steps_and_axes():
    true = np.zeros((2 * N, 2 * n))
    guess = np.ones((N, 2 * n))  # error 1 on every step of both axes: norm sqrt(2 N)
    est = np.zeros_like(true)
    est[N:, 0] = 2.0  # state 0 of axis 0 off by 2 over period 1: norm 2 sqrt(N)
    e = normalized_errors(true, est, guess, N, n)
    np.testing.assert_allclose(e[:, 1], [2 * np.sqrt(N) / np.sqrt(2 * N), 0.0])


def test_normalized_errors_bad_shapes():
    with pytest.raises(ValueError, match="J >= 1"):
        normalized_errors(np.zeros((N - 1, 2)), np.zeros((N - 1, 2)), np.ones((N, 2)), N, 2)
    with pytest.raises(ValueError):
        normalized_errors(np.zeros((N, 2)), np.zeros((N, 3)), np.ones((N, 2)), N, 2)


def test_frame_costs_zero_at_the_truth_on_a_noise_free_camera():
    cam = Camera(read_noise=0.0, gain=None, bits=None)
    lifted = lift(Plant.fsm(), Timing(), 1)
    rng = np.random.default_rng(0)
    starts = rng.normal(0, 0.05, (3, 2))
    inputs = rng.normal(0, 1, (3, 400, 1))
    frames = cam.expected(lifted.exposure_outputs(starts, inputs), 1e-3)
    np.testing.assert_allclose(frame_costs(lifted, cam, starts, frames, inputs), 0.0, atol=1e-9)
    off = frames.copy()
    off[1, 0, 5] += 3.0
    off[2] = np.nan
    cost = frame_costs(lifted, cam, starts, off, inputs)
    np.testing.assert_allclose(cost[:2], [0.0, 9.0], atol=1e-9)
    assert np.isnan(cost[2])


def test_period_trajectories_continue_each_start():
    lifted = lift(Plant.fsm(), Timing(frame_steps=10, exposure_steps=4), 1)
    starts = np.array([[1.0, 0.1], [0.0, -0.2]])
    traj = period_trajectories(lifted, starts, np.zeros((2, 10, 1)))
    assert traj.shape == (20, 2)
    np.testing.assert_allclose(traj[[0, 10]], starts)
    np.testing.assert_allclose(traj[1], lifted.A @ starts[0])


def test_steady_state_from_frame_3():
    e = np.arange(10.0)[None].repeat(2, 0)
    np.testing.assert_allclose(steady_state(e), np.mean(np.arange(3.0, 10.0)))
    np.testing.assert_allclose(steady_state(np.array([1.0, 2.0])), 1.5)  # too short: all frames


def test_state_names_of_the_papers_mirror():
    """docs/conventions.md: A = [[0, -400], [1, -0.6]], C = [0, 900]: x2 carries the output,
    x1 is its rate (dx2/dt = x1 - 0.6 x2); one name per state, the same for two equal axes."""
    rate, output = state_names(Plant.fsm())
    assert rate == "x1, the rate (dx2/dt = x1 - 0.6 x2)"
    assert output == "x2, the output's state (y = 900 x2 px)"
    assert state_names([Plant.fsm(), Plant.fsm()]) == [rate, output]


@settings(max_examples=40, deadline=None)
@given(a=st.floats(-1e3, 1e3).filter(lambda v: v != 0), d=st.floats(-1e3, 1e3), c=st.floats(-1e3, 1e3).filter(
    lambda v: v != 0), k=st.sampled_from([0, 1]))
def test_state_names_read_the_output_state_and_its_rate_off_the_matrices(a, d, c, k):
    """Whichever state carries the output, the other is named by that state's equation."""
    A = np.zeros((2, 2))
    A[k, 1 - k], A[k, k] = a, d
    C = np.zeros((1, 2))
    C[0, k] = c
    with warnings.catch_warnings():  # an unstable or uncontrollable plant is legal: only its names matter
        warnings.simplefilter("ignore")
        names = state_names(Plant(A=A, B=[[1.0], [0.0]], C=C))
    assert names[k] == f"x{k + 1}, the output's state (y = {c:g} x{k + 1} px)"
    assert names[1 - k].startswith(f"x{2 - k}, the rate (dx{k + 1}/dt = ")
    assert f"x{2 - k}" in names[1 - k].split("=")[1]


def test_state_names_fall_back_to_plain_names():
    both = Plant(A=[[0.0, 1.0], [-1.0, 0.0]], B=[[0.0], [1.0]], C=[[1.0, 1.0]])  # no single output state
    assert state_names(both) == ["x1", "x2"]
    other = Plant(A=[[0.0, 1.0], [-4.0, -1.0]], B=[[0.0], [1.0]], C=[[2.0, 0.0]])
    assert state_names([Plant.fsm(), other]) == ["x1", "x2"]  # axes that disagree
    assert state_names(Plant(A=[[-1.0]], B=[[1.0]], C=[[3.0]])) == ["x1, the output's state (y = 3 x1 px)"]
