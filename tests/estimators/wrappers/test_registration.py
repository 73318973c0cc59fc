"""The registered state ids (estimators.wrappers.registration): the task seen through the
moment EKF, a flat O(1) observation, the task's reward and threshold, and the checkers."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import blur_env
from blur_env import BandLimited, Drift, InvalidInputError, InvalidValueError, TipTiltMirrorEnv, Vibration, White
from estimators import DisturbanceModel, FastStateObservation, MomentEKF
from estimators.wrappers import registration
from estimators.wrappers.registration import (
    ACTION_FRACTION,
    CONTROL_STEPS,
    OBSERVATION_LIMIT,
    STATE_IDS,
    STATE_REWARD_THRESHOLDS,
    NormalizedStateObservation,
    disturbance_model,
    make_state_env,
    state_id,
)

NAMES = {"TipTiltMirrorState-v0": "TipTiltMirror-v0",
         "TipTiltMirrorVibrationState-v0": "TipTiltMirrorVibration-v0",
         "TipTiltMirrorDriftState-v0": "TipTiltMirrorDrift-v0"}


def test_every_task_has_a_state_id_with_its_threshold():
    assert STATE_IDS == NAMES  # the names other tools (Zoo files, scripts) use
    for sid, task in STATE_IDS.items():
        spec = gym.spec(sid)
        # its own: the oracle acting every 10 fast steps at 0.3 of full scale reaches less than
        # the task's at the fast rate, and doing nothing never reaches either
        assert spec.reward_threshold == STATE_REWARD_THRESHOLDS[sid]
        assert 0 < spec.reward_threshold <= gym.spec(task).reward_threshold == blur_env.REWARD_THRESHOLDS[task]
        assert spec.kwargs == {"task": task} and spec.max_episode_steps is None
    assert state_id("TipTiltMirrorDrift-v0") == "TipTiltMirrorDriftState-v0"
    with pytest.raises(InvalidValueError, match="task must be one of") as info:
        state_id("CartPole-v1")
    assert info.value.field == "task"
    with pytest.raises(InvalidValueError, match="task"):
        make_state_env("TipTiltMirrorNope-v0")


def test_the_disturbance_model_is_the_tasks_structure():
    assert disturbance_model(blur_env.TASKS["TipTiltMirrorVibration-v0"]["disturbance"]) == DisturbanceModel(
        frequencies=(5.0, 12.0))
    assert disturbance_model(blur_env.TASKS["TipTiltMirrorDrift-v0"]["disturbance"]) == DisturbanceModel(
        frequencies=(0.2,), bias=True)
    assert disturbance_model(Vibration(frequencies=7.5, amplitudes=3.0)) == DisturbanceModel(frequencies=(7.5,))
    assert disturbance_model(Drift(offset=1.0, amplitude=2.0, frequency=0.1)).frequencies == (0.1,)
    for none in (None, White(std=1.0), BandLimited(std=1.0, cutoff=5.0)):
        assert disturbance_model(none) is None
    with pytest.raises(InvalidInputError, match="disturbance must be") as info:
        disturbance_model("vibration")
    assert info.value.field == "disturbance"


@pytest.mark.parametrize("sid", list(NAMES))
def test_the_state_env_is_the_task_through_the_ekf(sid):
    env = gym.make(sid, max_frames=2)
    base = env.unwrapped
    task = NAMES[sid]
    assert isinstance(base, TipTiltMirrorEnv) and base.control_steps == CONTROL_STEPS
    assert env.spec.id == sid and env.spec.max_episode_steps == base.episode_steps == 80
    assert env.spec.reward_threshold == STATE_REWARD_THRESHOLDS[sid]
    assert base.disturbance == blur_env.TASKS[task].get("disturbance")
    fast = env.get_wrapper_attr("estimator")
    assert isinstance(fast, MomentEKF) and fast.disturbance_model == disturbance_model(base.disturbance)
    space = env.observation_space
    assert isinstance(space, gym.spaces.Box) and space.dtype == np.float32 and space.shape == (fast.nx,)
    assert np.all(space.high == OBSERVATION_LIMIT) and np.all(space.low == -OBSERVATION_LIMIT)
    obs, _ = env.reset(seed=3)
    for _ in range(50):
        obs, r, terminated, truncated, info = env.step(np.array([0.02], np.float32))
        assert space.contains(obs) and 0.0 < r <= CONTROL_STEPS and not terminated
    env.close()


def test_the_observation_is_the_estimate_in_prior_standard_deviations():
    base = TipTiltMirrorEnv(**blur_env.TASKS["TipTiltMirrorVibration-v0"], control_steps=CONTROL_STEPS, max_frames=3)
    ekf = MomentEKF.from_env(base, order=2, disturbance=DisturbanceModel(frequencies=(5.0, 12.0)))
    raw = FastStateObservation(base, ekf)
    norm = NormalizedStateObservation(raw)
    std = np.sqrt(np.diag(ekf.P0))
    norm.reset(seed=0)
    seen = 0
    for _ in range(100):  # past frame 0's and frame 1's updates
        obs, *_ = norm.step(np.zeros(1, np.float32))
        state = raw._observation()
        x = np.concatenate([state["plant"], state["disturbance"]])
        index = np.concatenate([ekf.plant_index, ekf.disturbance_index])
        want = np.clip(x / std[index], -OBSERVATION_LIMIT, OBSERVATION_LIMIT).astype(np.float32)
        np.testing.assert_allclose(obs, want, rtol=1e-6)
        seen += bool(np.any(obs != 0))
    assert seen > 0 and np.max(np.abs(obs)) < 3.0  # O(1): a few prior standard deviations at most
    far = norm.observation({"plant": np.full(2, 1e30, np.float32), "disturbance": np.zeros(4, np.float32)})
    assert np.all(far[:2] == OBSERVATION_LIMIT)  # a diverged estimate is clipped, never inf
    with pytest.raises(InvalidInputError, match="needs a FastStateObservation"):
        NormalizedStateObservation(base)


def test_the_rewards_and_the_episode_are_the_tasks(lockstep):
    """The state id steps the task's env: the same seed and actions, the same rewards bit for bit."""
    env = gym.make("TipTiltMirrorDriftState-v0", max_frames=2)
    task = gym.make("TipTiltMirrorDrift-v0", max_frames=2, control_steps=CONTROL_STEPS)
    # the state id's full scale is ACTION_FRACTION of the task's (its action a is the task's 0.3 a)
    assert ACTION_FRACTION == 0.3
    np.testing.assert_allclose(env.unwrapped.action_scale, ACTION_FRACTION * task.unwrapped.action_scale, rtol=1e-15)
    plain = gym.make("TipTiltMirrorDrift-v0", max_frames=2, control_steps=CONTROL_STEPS,
                     action_scale=env.unwrapped.action_scale)
    for (_, r, terminated, truncated, info), (_, r0, terminated0, truncated0, info0) in lockstep(env, plain, seed=5):
        assert (r, terminated, truncated) == (r0, terminated0, truncated0)
        np.testing.assert_array_equal(info["state"], info0["state"])
    assert truncated and info["step"] == 800


def test_arguments_pass_to_the_env():
    env = gym.make("TipTiltMirrorVibrationState-v0", control_steps=4, max_frames=1, disturbance=None)
    assert env.unwrapped.control_steps == 4 and env.unwrapped.disturbance is None
    assert gym.make("TipTiltMirrorState-v0", action_scale=12.5).unwrapped.action_scale.tolist() == [12.5]
    assert env.get_wrapper_attr("estimator").disturbance_model is None  # the model follows the disturbance
    assert env.observation_space.shape == (2,) and env.spec.max_episode_steps == 100
    with pytest.raises(ValueError, match="control_steps"):
        gym.make("TipTiltMirrorState-v0", control_steps=0)


@pytest.mark.parametrize("sid", list(NAMES))
def test_gymnasium_and_sb3_checkers_pass(sid):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = make_state_env(NAMES[sid], max_frames=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        # the checkers' one remark: it is a wrapped env (the wrappers are the id's point)
        warnings.filterwarnings("ignore", message=".*is different from the unwrapped version")
        check_env(env, skip_render_check=True)
        sb3_check_env(env)


def _run(code: str) -> str:
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_import_estimators_registers_the_ids_where_gymnasium_is_loaded():
    # the RL Zoo's way: gymnasium first, then the package named in the id
    out = _run("import gymnasium as gym\n"
               "env = gym.make('estimators:TipTiltMirrorVibrationState-v0', max_frames=1)\n"
               "print(env.spec.id, env.observation_space.shape)\n"
               "for sid in ('TipTiltMirrorState-v0', 'TipTiltMirrorVibrationState-v0', 'TipTiltMirrorDriftState-v0'):\n"
               "    print(gym.spec(sid).reward_threshold)\n")
    first, *thresholds = out.split("\n")[:4]
    assert first == "TipTiltMirrorVibrationState-v0 (6,)"
    assert [float(v) for v in thresholds] == [STATE_REWARD_THRESHOLDS[sid] for sid in NAMES]
    # the package alone loads neither gymnasium nor the simulator (blur-env --help), so its
    # ids then come with the module that registers them
    out = _run("import sys\n"
               "import estimators\n"
               "assert 'gymnasium' not in sys.modules and 'blur_env' not in sys.modules\n"
               "import gymnasium as gym\n"
               "env = gym.make('estimators.wrappers.registration:TipTiltMirrorDriftState-v0', max_frames=1)\n"
               "print(env.spec.id)\n")
    assert out.strip() == "TipTiltMirrorDriftState-v0"


def test_registering_twice_changes_nothing():
    before = {sid: gym.spec(sid) for sid in STATE_IDS}
    registration.register_state_envs()
    assert {sid: gym.spec(sid) for sid in STATE_IDS} == before


def _return(env, policy, seed):
    """One episode's return and whether it left the sensor (the policy's own wrapper)."""
    loop = policy.wrap(env) if policy is not None else env
    if policy is not None:
        policy.reset()
    obs, _ = loop.reset(seed=seed)
    total, done = 0.0, False
    while not done:
        action = policy.predict(obs)[0] if policy is not None else np.zeros(1, np.float32)
        obs, r, terminated, truncated, _ = loop.step(action)
        total, done = total + r, terminated or truncated
    return total, terminated


@pytest.mark.slow
@pytest.mark.parametrize("name", [*NAMES.values(), *NAMES])
def test_doing_nothing_misses_every_threshold_and_the_oracle_reaches_it(name):
    """Seeds apart from the 60 that set the thresholds (docs/task.md): zero action stays below
    each id's threshold, ``OracleLQR`` on the true state, acting as the id acts, reaches it."""
    from estimators.control import OracleLQR

    threshold = gym.spec(name).reward_threshold
    task = NAMES.get(name, name)
    if name in NAMES:  # the state id's dynamics: every 10 fast steps, 0.3 of full scale
        scale = ACTION_FRACTION * gym.make(task, max_frames=1).unwrapped.action_scale
        make = lambda: gym.make(task, control_steps=CONTROL_STEPS, action_scale=scale)  # noqa: E731
    else:
        make = lambda: gym.make(task)  # noqa: E731
    for seed in (70, 71):
        zero, left = _return(make(), None, seed)
        assert not left and zero < threshold
        env = make()
        oracle, left = _return(env, OracleLQR(env), seed)
        assert not left and oracle >= threshold > zero
