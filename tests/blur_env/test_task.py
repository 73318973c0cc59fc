"""The RL task: leaving the sensor never pays, the phase of the frame cycle is observed,
control_steps, and the registered variants."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import blur_env
from blur_env import Camera, GaussianKernel, TipTiltMirrorEnv

TWO_AXES = {"axes": 2, "camera": Camera(shape=(64, 64), kernel=GaussianKernel(3.0, 30000.0, (32, 32)))}


def episode_return(env, policy, seed):
    env.reset(seed=seed)
    total, steps = 0.0, 0
    while True:
        _, r, terminated, truncated, _ = env.step(policy(steps))
        total += r
        steps += 1
        if terminated or truncated:
            return total, terminated


@pytest.mark.parametrize("kwargs", [{}, TWO_AXES], ids=["one axis", "two axes"])
@pytest.mark.parametrize("seed", [100, 101, 102])
def test_leaving_the_sensor_never_returns_more_than_holding_still(kwargs, seed):
    env = TipTiltMirrorEnv(max_frames=3, **kwargs)
    axes = env.axes
    still, left = episode_return(env, lambda k: np.zeros(axes, np.float32), seed)
    assert not left
    for push in (1.0, -1.0):
        ret, left = episode_return(env, lambda k, p=push: np.full(axes, p, np.float32), seed)
        assert left  # full action drives the spot off the sensor
        assert ret < still
    rng = np.random.default_rng(seed)  # bang-bang at random: leaves or not, never better than the worst stay
    ret, left = episode_return(env, lambda k: rng.choice([-1.0, 1.0], axes).astype(np.float32), seed)
    if left:
        assert ret <= env.worst_step_reward * env._horizon + 1e-6 * abs(ret)


def test_the_exit_penalty_is_the_worst_step_for_every_step_left():
    env = TipTiltMirrorEnv(max_frames=2)
    env.reset(seed=0)
    worst = env.worst_step_reward
    lo, hi = env.camera.output_bounds(1)
    assert worst == pytest.approx(-max(abs(lo[0]), abs(hi[0])) ** 2 / env.reward_scale**2)
    k = 0
    while True:
        _, r, terminated, truncated, info = env.step(np.ones(1, np.float32))
        k += 1
        if terminated:
            break
    assert r <= worst * (env._horizon - k)
    assert TipTiltMirrorEnv(exit_penalty=0.0).exit_penalty == 0.0
    with pytest.raises(ValueError, match="exit_penalty"):
        TipTiltMirrorEnv(exit_penalty="never")
    with pytest.raises(ValueError, match="exit_penalty"):
        TipTiltMirrorEnv(exit_penalty=-1.0)


def test_frame_age_and_exposing_follow_the_frame_cycle():
    env = TipTiltMirrorEnv(timing=blur_env.Timing(frame_steps=10, exposure_steps=4, start_step=3, readout_steps=2))
    obs, _ = env.reset(seed=0)
    assert obs["frame_age"][0] == 0 and obs["exposing"] == 0
    ages, exposing, new = [], [], []
    for _ in range(30):
        obs, *_ = env.step(np.zeros(1, np.float32))
        assert env.observation_space.contains(obs)
        ages.append(int(obs["frame_age"][0]))
        exposing.append(obs["exposing"])
        new.append(obs["new_frame"])
    # frame 0 exposes steps 3..6 and is delivered after step 8: age 2 (the read-out delay)
    assert new.index(1) == 8 and ages[8] == 2 and ages[9] == 3
    assert ages[:8] == list(range(1, 9))  # before the first frame: steps since reset
    # the next fast step is exposed: steps 3..6, 13..16, 23..26 (obs after step k is about k + 1)
    assert [k + 1 for k, e in enumerate(exposing) if e] == [3, 4, 5, 6, 13, 14, 15, 16, 23, 24, 25, 26]


def test_control_steps_hold_the_action_and_sum_the_rewards():
    fine = TipTiltMirrorEnv(max_frames=2)
    coarse = TipTiltMirrorEnv(max_frames=2, control_steps=8)
    fine.reset(seed=3)
    coarse.reset(seed=3)
    a = np.array([0.05], np.float32)
    total = sum(fine.step(a)[1] for _ in range(8))
    obs, r, terminated, truncated, info = coarse.step(a)
    assert r == pytest.approx(total) and info["step"] == 8
    np.testing.assert_allclose(info["state"], fine.state)
    steps = 1
    while not (terminated or truncated):
        obs, r, terminated, truncated, info = coarse.step(a)
        steps += 1
    assert info["step"] == 800 and steps == 100 and truncated and not terminated
    with pytest.raises(ValueError, match="control_steps"):
        TipTiltMirrorEnv(control_steps=401)


@pytest.mark.parametrize("task", list(blur_env.TASKS))
def test_registered_tasks(task):
    env = gym.make(task)
    assert env.spec.reward_threshold == blur_env.REWARD_THRESHOLD
    if task != "TipTiltMirror-v0":
        assert env.spec.max_episode_steps == blur_env.EPISODE_STEPS
        assert env.unwrapped.disturbance is not None
    check_env(env.unwrapped)
    env.reset(seed=0)
    for _ in range(450):
        obs, r, terminated, truncated, info = env.step(env.action_space.sample())
    assert isinstance(r, float) and not terminated
    env.close()
