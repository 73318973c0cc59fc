"""The reward (issue 25): bounded in (0, 1] per fast step, ``1 / (1 + c / c0)`` with slope over
the hundreds of px a loop wanders (``reward_width``), an exit that forfeits the rest and pays at
most ``exit_penalty`` once, and a threshold per registered id that doing nothing never reaches."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import blur_env
from blur_env import Camera, GaussianKernel, Timing, TipTiltMirrorEnv, Vibration
from blur_env.step_model import EXIT_PENALTY_LIMIT
from blur_env.vector import TipTiltMirrorVectorEnv

SMALL = Timing(frame_steps=40, exposure_steps=10, start_step=5)
TWO_AXES = {"axes": 2, "camera": Camera(shape=(64, 64), kernel=GaussianKernel(3.0, 30000.0, (32, 32)))}


def run(env, policy, seed, options=None):
    """One episode: its rewards, whether it left the sensor, the fast steps taken."""
    env.reset(seed=seed, options=options)
    rewards = []
    while True:
        _, r, terminated, truncated, info = env.step(policy(len(rewards)))
        rewards.append(r)
        if terminated or truncated:
            return np.array(rewards), terminated, info["step"]


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), scale=st.floats(0.05, 1.0), penalty=st.floats(0.0, 5.0),
       two=st.booleans())
def test_every_step_on_the_sensor_earns_between_the_worst_step_and_1(seed, scale, penalty, two):
    env = TipTiltMirrorEnv(timing=SMALL, max_frames=2, action_penalty=penalty, **(TWO_AXES if two else {}))
    rng = np.random.default_rng(seed)
    rewards, left, _ = run(env, lambda k: rng.uniform(-scale, scale, env.axes).astype(np.float32), seed)
    on_sensor = rewards[:-1] if left else rewards
    assert np.all(on_sensor > 0) and np.all(on_sensor <= 1.0)
    assert np.all(on_sensor >= env.worst_step_reward)
    assert 0 < env.worst_step_reward < 1


@pytest.mark.parametrize("width", [None, 15.0, 40.0, 1e4])
def test_the_reward_is_the_mean_of_a_sharp_and_a_wide_half(width):
    env = TipTiltMirrorEnv(timing=SMALL, max_frames=1, reference=2.0, action_penalty=0.3, control_steps=1,
                           reward_width=width)
    c0 = env.step_model.cost_scale
    assert env.reward_width == pytest.approx(width if width is not None else 0.25 * (799.5 - 45.0), rel=1e-12)
    assert c0 == pytest.approx((env.reward_width / env.reward_scale) ** 2, rel=1e-12)
    env.reset(seed=0)
    for a in (0.0, 0.1, -0.4, 2.0):
        _, r, _, _, info = env.step(np.array([a], np.float32))
        a32 = min(abs(float(np.float32(a))), 1.0)  # the action as the env gets it, clipped
        c = (info["output"][0] - 2.0) ** 2 / env.reward_scale**2 + 0.3 * a32**2
        assert r == pytest.approx(0.5 / (1.0 + c) + 0.5 / (1.0 + c / c0), rel=1e-12)
        if width == 15.0:  # reward_width = reward_scale: one half, the reward before, bit for bit
            assert c0 == 1.0 and r == 1.0 / (1.0 + c)
    rest = TipTiltMirrorEnv(timing=SMALL, max_frames=1)
    rest.reset(seed=0, options={"state": [0.0, 0.0]})
    assert rest.step(np.zeros(1, np.float32))[1] == 1.0  # at rest on the reference: the best step


@pytest.mark.parametrize("kwargs", [{}, TWO_AXES], ids=["one axis", "two axes"])
@pytest.mark.parametrize("exit_penalty", ["auto", 0.0, 7.5, EXIT_PENALTY_LIMIT])
def test_the_exit_is_one_bounded_transition_and_never_pays(kwargs, exit_penalty):
    env = TipTiltMirrorEnv(max_frames=3, exit_penalty=exit_penalty, **kwargs)
    pay = 0.0 if exit_penalty == "auto" else exit_penalty
    assert env.exit_penalty == pay
    ones = np.ones(env.axes, np.float32)
    for seed in (100, 101, 102):
        still, left_still, _ = run(env, lambda k: np.zeros(env.axes, np.float32), seed)
        pushed, left, steps = run(env, lambda k: ones, seed)
        assert not left_still and left and steps < env.step_model.truncation_step
        # the exit's step: its own reward (in (0, 1]) less the penalty, no more; the largest
        # magnitude of any transition at most 100 times the best step's reward, 1
        assert -pay < pushed[-1] <= 1.0 - pay and np.max(np.abs(pushed)) <= max(1.0, pay)
        assert np.all(pushed[:-1] > 0)
        assert pushed.sum() < still.sum()
        # leaving after T steps never beats staying on from the same state with zero action
        T = steps // 2
        stay = run(env, lambda k, T=T: ones if k < T else np.zeros(env.axes, np.float32), seed)
        if not stay[1]:
            late = run(env, lambda k, T=T: ones if k < T or k >= T + 200 else np.zeros(env.axes, np.float32), seed)
            assert late[1] and late[0].sum() < stay[0].sum()


def test_the_default_width_pays_for_how_far_an_excursion_goes():
    """The reward still falls over the tens to hundreds of px a loop sees (issue 25: a spot 50 px
    and one 500 px off both earned about 0 with the width at the spot radius), its sharp half
    still pays for the spot radius."""
    env = TipTiltMirrorEnv(timing=SMALL, max_frames=1)
    c0 = env.step_model.cost_scale

    def reward(y):
        return env.step_model.score([y], 0.0)[0]

    ladder = [reward(y) for y in (0.0, 10.0, 20.0, 50.0, 100.0, 200.0, 300.0, 500.0, 750.0)]
    assert ladder[0] == 1.0 and np.all(np.diff(ladder) < 0)
    assert reward(50.0) - reward(500.0) > 0.4 and reward(200.0) - reward(500.0) > 0.15
    assert reward(100.0) / reward(300.0) > 2.5 and reward(300.0) / reward(700.0) > 3.0  # slope far out
    assert reward(15.0) == pytest.approx(0.25 + 0.5 / (1.0 + 1.0 / c0), rel=1e-12)  # the sharp half at 1/2
    sharp = TipTiltMirrorEnv(timing=SMALL, max_frames=1, reward_width=env.reward_scale)  # the reward before
    assert sharp.step_model.cost_scale == 1.0 and sharp.step_model.score([50.0], 0.0)[0] < 0.1
    assert sharp.step_model.score([50.0], 0.0)[0] - sharp.step_model.score([500.0], 0.0)[0] < 0.1  # no slope there
    worst = (800.5 / env.reward_scale) ** 2
    assert env.worst_step_reward == pytest.approx(0.5 / (1.0 + worst) + 0.5 / (1.0 + worst / c0), rel=1e-12)


@pytest.mark.parametrize("bad, kind, match", [
    (14.9, ValueError, r"reward_width must lie in \[reward_scale, 1e50 reward_scale\] = \[15, 1\.5e\+51\]"),
    (2e51, ValueError, r"reward_width must lie in"),
    (0.0, ValueError, r"reward_width must be > 0"),
    (float("nan"), ValueError, r"reward_width must be finite"),
    (True, TypeError, r"reward_width must be a real number"),
    ("wide", TypeError, r"reward_width must be a real number"),
])
def test_bad_reward_widths_are_refused_naming_the_field(bad, kind, match):
    with pytest.raises(kind, match=match) as info:
        TipTiltMirrorEnv(reward_width=bad)
    assert info.value.field == "reward_width"


@pytest.mark.parametrize("scale", [1e-50, 1e50])
def test_the_default_width_stays_in_range_at_the_scales_limits(scale):
    env = TipTiltMirrorEnv(timing=SMALL, max_frames=1, reward_scale=scale)
    assert 1.0 <= env.step_model.cost_scale <= 1e100
    env.reset(seed=0, options={"state": [0.0, 0.5]})  # y = 450 px
    assert 0.0 < env.step(np.zeros(1))[1] <= 1.0


def test_bad_exit_penalties_are_refused_naming_the_field():
    for bad, kind in ((EXIT_PENALTY_LIMIT * 1.01, ValueError), (-0.5, ValueError), ("never", ValueError),
                      (float("nan"), ValueError), (True, TypeError), ([1.0], TypeError)):
        with pytest.raises(kind, match="exit_penalty") as info:
            TipTiltMirrorEnv(exit_penalty=bad)
        assert info.value.field == "exit_penalty"


@pytest.mark.parametrize("push", [1.0, -0.5, 0.02])
def test_the_batch_pays_the_exit_as_the_single_env(push):
    kwargs = {"timing": SMALL, "max_frames": 40, "exit_penalty": 3.25, "control_steps": 3,
              "disturbance": Vibration(frequencies=(5.0,), amplitudes=(30.0,))}
    vec = TipTiltMirrorVectorEnv(1, **kwargs)
    env = TipTiltMirrorEnv(**kwargs)
    vec.reset(seed=10)
    env.reset(seed=10)
    a = np.array([push], np.float32)
    for _ in range(600):  # to the exit or the end
        _, r, terminated, truncated, _ = vec.step(a[None])
        _, ri, ti, tri, _ = env.step(a)
        # the same decisions; the reward to the rounding of one matrix product against
        # another (the step model's reward itself is the same for numbers and arrays, bit
        # for bit: test_step_model.py)
        assert (ti, tri) == (terminated[0], truncated[0]) and ri == pytest.approx(r[0], rel=1e-9, abs=1e-12)
        if ti or tri:
            break
    assert ti == (abs(push) > 0.1)
    if ti:  # the exit paid the penalty once, beside its step's own reward
        assert -3.25 < ri <= 3.0 - 3.25


@pytest.mark.slow
@pytest.mark.parametrize("task", list(blur_env.TASKS))
def test_doing_nothing_never_reaches_the_threshold(task):
    env = gym.make(task)
    threshold = env.spec.reward_threshold
    assert threshold == blur_env.REWARD_THRESHOLDS[task] and 0 < threshold < blur_env.EPISODE_STEPS
    for seed in (0, 7, 1234):
        rewards, left, steps = run(env, lambda k: np.zeros(1, np.float32), seed)
        assert not left and steps == blur_env.EPISODE_STEPS
        assert rewards.sum() < threshold
