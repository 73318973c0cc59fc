"""The agents' envs and a saved agent behind the baselines' interface, below
:mod:`~estimators.experiments.training` and :mod:`~estimators.experiments.closed_loop` (which
evaluates a ``blur-env train`` directory as the controller ``"policy"``), so neither imports
the other.

- :func:`make_training_env` / :func:`make_training_vec_env`: one env or a batch as the
  project's tuned agent sees it (the scenario's disturbance, the estimator's fast-rate state);
- :data:`STATE_IDS` / :func:`state_observation`: the registered state ids SB3's defaults and
  the RL Zoo train on (``estimators.wrappers.registration``);
- :class:`TrainedPolicy`: a run directory as a :class:`~estimators.control.policy.Policy`.
"""

from __future__ import annotations

import json
import os

import gymnasium as gym
import numpy as np

from ..control.policy import Policy
from ..ibe.estimator import IBE
from ..moments.ekf import MomentEKF
from ..moments.mbe import MBE1
from ..wrappers.registration import NormalizedStateObservation, disturbance_model
from ..wrappers.registration import state_id as registered_state_id
from ..wrappers.single import FastStateObservation
from ..wrappers.vector import VectorFastStateObservation
from .scenarios import MODELS, SCENARIOS

__all__ = ["ALGOS", "DEFAULT_CONTROL_STEPS", "DEFAULT_ESTIMATOR", "DEFAULT_GAMMA", "DEFAULT_N_ENVS",
           "SCENARIO_TASKS", "STATE_IDS", "TRAIN_ESTIMATORS", "ZOO_ALGOS", "TrainedPolicy", "action_fraction",
           "estimator_observation", "make_estimator", "make_training_env", "make_training_vec_env", "sb3_class",
           "state_id", "state_observation"]

ALGOS = ("ppo", "sac")
TRAIN_ESTIMATORS = {"ibe": IBE, "ekf": MomentEKF, "mbe1": MBE1}
DEFAULT_CONTROL_STEPS = 10
DEFAULT_GAMMA = 0.99
#: The training estimator and batch: the moment EKF on 16 envs trains 3.6x faster than the
#: IBE on 4, its agents beat the baselines on the task as the IBE's do, and under stray light
#: the model lacks they lose to no control where the IBE's at times leave the sensor (docs/control.md,
#: "An RL baseline"); 16 batched envs cost little more than 4 (one batched step each).
DEFAULT_ESTIMATOR = "ekf"
DEFAULT_N_ENVS = 16
#: The scenarios with a registered task, whose state id (``estimators.wrappers.registration``:
#: the task's env behind the moment EKF, a flat observation of order one) ``defaults`` trains on
#: and the RL Zoo's files (examples/zoo) name.
SCENARIO_TASKS = {"none": "TipTiltMirror-v0", "vibration": "TipTiltMirrorVibration-v0",
                  "drift": "TipTiltMirrorDrift-v0"}
STATE_IDS = {scenario: registered_state_id(task) for scenario, task in SCENARIO_TASKS.items()}


def state_id(scenario: str) -> str:
    """The registered state id of ``scenario`` (:data:`STATE_IDS`).

    Raises:
        ValueError: a scenario without one (``band_limited``).
    """
    if scenario not in STATE_IDS:
        raise ValueError(f"scenario: {scenario!r} has no registered state id; those with one: "
                         f"{', '.join(STATE_IDS)}")
    return STATE_IDS[scenario]


def action_fraction(scenario: str) -> list[float]:
    """A state id's full-scale input as a share of its task's, per axis: the state id's action
    ``a`` is the task's action ``a * fraction`` (what :class:`TrainedPolicy` applies on the
    benchmark's env)."""
    state = gym.make(state_id(scenario), max_frames=1).unwrapped.action_scale
    task = gym.make(SCENARIO_TASKS[scenario], max_frames=1).unwrapped.action_scale
    return (np.asarray(state, float) / np.asarray(task, float)).ravel().tolist()


def state_observation(env: gym.Env) -> gym.Env:
    """``env`` (a fast-step env of a registered task) seen as its state id's agent sees it:
    ``NormalizedStateObservation(FastStateObservation(env, MomentEKF.from_env(env, order=2,
    disturbance=disturbance_model(env's disturbance))))``, the wrappers of
    :func:`~estimators.wrappers.registration.make_state_env`."""
    model = disturbance_model(env.unwrapped.disturbance)
    return NormalizedStateObservation(FastStateObservation(env, MomentEKF.from_env(env, order=2, disturbance=model)))


def make_training_env(scenario: str = "vibration", estimator: str = DEFAULT_ESTIMATOR,
                      control_steps: int = DEFAULT_CONTROL_STEPS, max_frames: int = 30) -> gym.Env:
    """One env as the agent sees it: the scenario's disturbance, the estimator's state (with a
    disturbance estimate, ``{"plant", "disturbance"}`` flattened into one vector, so SB3 runs
    its plain MLP policy rather than the slower multi-input one)."""
    env = gym.make("TipTiltMirror-v0", disturbance=SCENARIOS[scenario], control_steps=control_steps,
                   max_frames=max_frames)
    wrapped = estimator_observation(env, scenario, estimator)
    if isinstance(wrapped.observation_space, gym.spaces.Dict):
        return gym.wrappers.FlattenObservation(wrapped)
    return wrapped


def make_estimator(env: gym.Env, scenario: str, estimator: str):
    """The training estimator for ``env``: ``estimator`` (a key of ``TRAIN_ESTIMATORS``)
    with the scenario's disturbance model where it takes one (MBE1 does not)."""
    model = MODELS[scenario] if estimator in ("ibe", "ekf") else None
    kwargs = {"order": 2} if estimator == "ekf" else {}
    return TRAIN_ESTIMATORS[estimator].from_env(env, disturbance=model, **kwargs)


def estimator_observation(env: gym.Env, scenario: str, estimator: str) -> FastStateObservation:
    """``env`` seen through the training estimator (:func:`make_estimator`)."""
    return FastStateObservation(env, make_estimator(env, scenario, estimator))


def make_training_vec_env(scenario: str = "vibration", estimator: str = DEFAULT_ESTIMATOR, n_envs: int = DEFAULT_N_ENVS,
                          control_steps: int = DEFAULT_CONTROL_STEPS, max_frames: int = 30):
    """``n_envs`` training envs as one batch: :class:`blur_env.vector.TipTiltMirrorVectorEnv`
    (restarting an ended env within the step, as SB3 wants) seen through
    :class:`~estimators.wrappers.vector.VectorFastStateObservation`, flattened like
    :func:`make_training_env`'s."""
    from blur_env.vector import TipTiltMirrorVectorEnv

    vec = TipTiltMirrorVectorEnv(n_envs, autoreset_mode="SameStep", disturbance=SCENARIOS[scenario],
                                 control_steps=control_steps, max_frames=max_frames)
    return VectorFastStateObservation(vec, lambda: make_estimator(vec.env, scenario, estimator), flatten=True)




#: The RL Zoo's algorithms a Zoo run may use here (examples/zoo/*.yml), by its --algo name.
ZOO_ALGOS = ("ppo", "sac", "td3", "a2c")


def sb3_class(algo: str):
    """The stable-baselines3 class of ``algo`` (``"ppo"`` -> ``PPO``)."""
    import stable_baselines3

    return getattr(stable_baselines3, algo.upper())



class TrainedPolicy(Policy):
    """A saved agent (``blur-env train``'s directory) behind the same interface as the baselines.

    It rebuilds the observation it was trained on (the estimator's wrapper) and normalizes
    it with the saved statistics; actions hold for ``control_steps`` fast steps, so it
    acts on every ``control_steps``-th fast step of a fine-grained env and holds between.
    """

    def __init__(self, env: gym.Env, run_dir: str):
        from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

        path = run_dir if os.path.isdir(run_dir) else os.path.dirname(run_dir)
        with open(os.path.join(path, "config.json")) as f:
            self.config = json.load(f)
        self.name = f"policy:{os.path.basename(os.path.normpath(path))}"
        self.model = sb3_class(self.config["algo"]).load(os.path.join(path, "model.zip"), device="cpu")
        self._env_id = self.config.get("env_id")  # a run on a registered state id (train's defaults)
        if self._env_id:
            dummy = DummyVecEnv([lambda: gym.make(self._env_id, max_frames=2)])
        else:
            dummy = DummyVecEnv([lambda: make_training_env(self.config["scenario"], self.config["estimator"],
                                                           self.config["control_steps"], 2)])
        self.norm = VecNormalize.load(os.path.join(path, "vecnormalize.pkl"), dummy)
        self.norm.training = False
        self._estimator_name = self.config["estimator"]
        self._scenario = self.config["scenario"]
        self._every = int(self.config["control_steps"])
        # a state id's action a is a * action_fraction of the task's full scale, which the
        # benchmark's env has (1.0: the training env's action is the task's)
        fraction = self.config.get("action_fraction", [1.0]) if self._env_id else [1.0]
        self._fraction = np.asarray(fraction, dtype=np.float32)
        self._k, self._last = 0, None
        self._space = None

    def wrap(self, env: gym.Env) -> gym.Env:
        if self._env_id:
            wrapped = state_observation(env)
        else:
            wrapped = estimator_observation(env, self._scenario, self._estimator_name)
        self._space = wrapped.observation_space
        return wrapped

    def reset(self) -> None:
        self._k, self._last = 0, None

    def act(self, obs) -> np.ndarray:
        if self._last is None or self._k % self._every == 0:
            if isinstance(obs, dict):  # flattened as in training (make_training_env)
                obs = gym.spaces.flatten(self._space, obs)
            batch = np.asarray(obs, dtype=np.float32)[None]
            action, _ = self.model.predict(self.norm.normalize_obs(batch), deterministic=True)
            self._last = np.asarray(np.clip(action[0], -1.0, 1.0) * self._fraction, dtype=np.float32)
        self._k += 1
        return self._last
