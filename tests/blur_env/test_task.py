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
    rng = np.random.default_rng(seed)  # bang-bang at random: leaves or not, each step earns at most 1
    ret, left = episode_return(env, lambda k: rng.choice([-1.0, 1.0], axes).astype(np.float32), seed)
    if left:
        assert ret <= env.fast_steps < env.step_model.truncation_step


def test_the_exit_forfeits_the_steps_left_in_one_bounded_transition():
    env = TipTiltMirrorEnv(max_frames=2)
    env.reset(seed=0)
    worst = env.worst_step_reward
    lo, hi = env.camera.output_bounds(1)
    c = max(abs(lo[0]), abs(hi[0])) ** 2 / env.reward_scale**2  # the reward's two halves (the env card)
    assert worst == pytest.approx(0.5 / (1.0 + c) + 0.5 / (1.0 + c / env.step_model.cost_scale))
    while True:
        _, r, terminated, truncated, info = env.step(np.ones(1, np.float32))
        if terminated:
            break
    assert 0.0 < r <= 1.0 and env.exit_penalty == 0.0  # "auto": its step's own reward, nothing more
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
    assert env.spec.reward_threshold == blur_env.REWARD_THRESHOLDS[task]
    # every id: the env's own 30 frames (the variants' comparable length), no TimeLimit
    assert env.spec.max_episode_steps == blur_env.EPISODE_STEPS == env.unwrapped.episode_steps
    assert gym.spec(task).max_episode_steps is None
    if task != "TipTiltMirror-v0":
        assert env.unwrapped.disturbance is not None
    check_env(env.unwrapped)
    env.reset(seed=0)
    for _ in range(450):
        obs, r, terminated, truncated, info = env.step(env.action_space.sample())
    assert isinstance(r, float) and not terminated
    env.close()


# --- the env's own arguments decide the episode; the spec tells its length ------------------------


def _run_out(env, seed=0):
    """Step with zero action until the episode ends: (agent steps, frames delivered, last info, flags)."""
    env.reset(seed=seed)
    steps = frames = 0
    zero = np.zeros(env.action_space.shape, np.float32)
    while True:
        obs, _, terminated, truncated, info = env.step(zero)
        steps += 1
        frames += int(obs["new_frame"])
        if terminated or truncated:
            return steps, frames, info, (terminated, truncated)


@pytest.mark.parametrize("task", list(blur_env.TASKS))
def test_max_frames_decides_the_episode_on_every_registered_id(task):
    # the registered time limit (12 000 steps) used to stop this at frame 29
    env = gym.make(task, max_frames=60)
    assert env.spec.max_episode_steps == env.unwrapped.spec.max_episode_steps == 24000
    steps, frames, info, (terminated, truncated) = _run_out(env)
    assert (steps, frames, info["frame_index"], info["step"]) == (24000, 60, 59, 24000)
    assert truncated and not terminated
    assert gym.spec(task).max_episode_steps is None  # make() did not change the registry's spec
    env.close()


@pytest.mark.parametrize(("control_steps", "agent_steps"), [(10, 1200), (7, 1715), (400, 30)])
def test_the_spec_counts_agent_steps_and_the_episode_ends_there(control_steps, agent_steps):
    env = gym.make("TipTiltMirrorVibration-v0", control_steps=control_steps)
    assert env.unwrapped.episode_steps == env.spec.max_episode_steps == agent_steps  # ceil(12000 / M)
    steps, frames, info, (terminated, truncated) = _run_out(env)
    assert (steps, frames, info["step"]) == (agent_steps, 30, 12000) and truncated and not terminated
    env.close()


def test_the_spec_follows_the_timing_and_no_truncation_says_none():
    timing = blur_env.Timing(frame_steps=50, exposure_steps=10, start_step=30)
    env = gym.make("TipTiltMirror-v0", timing=timing, max_frames=4, control_steps=3)
    assert env.spec.max_episode_steps == 77  # ceil((30 + 4 * 50) / 3)
    assert _run_out(env)[0] == 77
    assert gym.make("TipTiltMirror-v0", max_frames=None).spec.max_episode_steps is None
    assert TipTiltMirrorEnv(control_steps=10).spec is None  # built without make: no spec, as gymnasium's


def test_an_explicit_max_episode_steps_still_truncates_first():
    env = gym.make("TipTiltMirrorDrift-v0", control_steps=10, max_episode_steps=50)
    assert env.spec.max_episode_steps == 50  # the TimeLimit's spec
    assert env.unwrapped.spec.max_episode_steps == 1200  # the env's own length
    steps, _, info, (terminated, truncated) = _run_out(env)
    assert (steps, info["step"]) == (50, 500) and truncated and not terminated
    # a longer limit never outlasts the env's own end
    env = gym.make("TipTiltMirror-v0", max_frames=2, max_episode_steps=10**6)
    assert _run_out(env)[0] == 800
    # -1: no TimeLimit at all, the env still ends itself
    env = gym.make("TipTiltMirror-v0", max_frames=2, max_episode_steps=-1)
    assert not isinstance(env, gym.wrappers.TimeLimit) and _run_out(env)[0] == 800


@pytest.mark.parametrize("kwargs", [{"max_frames": 3, "control_steps": 10}, {"max_frames": 2}])
def test_make_from_the_spec_recreates_the_same_env(kwargs):
    env = gym.make("TipTiltMirrorVibration-v0", **kwargs)
    again = gym.make(env.spec)
    assert again.spec == env.spec
    assert again.unwrapped.spec.kwargs == env.unwrapped.spec.kwargs
    a, b = _run_out(env, seed=4), _run_out(again, seed=4)
    assert a[:2] == b[:2] and a[3] == b[3]
    for key in ("state", "output", "frame_index", "step"):
        np.testing.assert_array_equal(a[2][key], b[2][key])
    assert a[0] == env.spec.max_episode_steps


@pytest.mark.parametrize("task", list(blur_env.TASKS))
def test_the_checkers_pass_with_the_env_deciding_its_length(task):
    import warnings

    from gymnasium.utils import env_checker

    for kwargs in ({"max_frames": 60}, {"control_steps": 10}):
        env = gym.make(task, **kwargs)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            env_checker.check_env(env.unwrapped)
        env.close()


def test_make_vec_reports_and_keeps_the_env_length():
    vec = gym.make_vec("TipTiltMirrorVibration-v0", num_envs=2, vectorization_mode="vector_entry_point",
                       max_frames=60, control_steps=10)
    assert vec.max_episode_steps is None and vec.spec.max_episode_steps == vec.episode_steps == 2400
    vec.reset(seed=0)
    zero = np.zeros((2, 1))
    steps, terminated, truncated = 0, np.zeros(2, bool), np.zeros(2, bool)
    while not (truncated.any() or terminated.any()) and steps < 3000:
        _, _, terminated, truncated, info = vec.step(zero)
        steps += 1
    assert steps == 2400 and truncated.all() and not terminated.any()
    np.testing.assert_array_equal(info["step"], 24000)
    vec.close()
    # an explicit limit: the shorter one, reported
    vec = gym.make_vec("TipTiltMirror-v0", num_envs=2, vectorization_mode="vector_entry_point",
                       control_steps=10, max_episode_steps=30)
    assert vec.spec.max_episode_steps == vec.episode_steps == 30
    vec.close()
    # synchronous: each sub-env is gym.make's, with the real length
    vec = gym.make_vec("TipTiltMirrorDrift-v0", num_envs=2, vectorization_mode="sync", max_frames=60)
    assert [e.spec.max_episode_steps for e in vec.envs] == [24000, 24000]
    vec.close()
