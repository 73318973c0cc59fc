"""``blur-env train``: a stable-baselines3 agent on an estimator's fast-rate state.

The agent sees ``FastStateObservation(env, IBE.from_env(env))`` (the IBE's fast-rate state;
with a disturbance model for the scenario, its disturbance estimate too), acts every
``control_steps`` fast steps (default 10: 1200 decisions per 12 s episode), on
``n_envs`` copies in SB3's ``DummyVecEnv`` with ``VecNormalize`` (observations and
rewards). ``gamma = 0.99`` at 10 ms per decision looks 1 s ahead, three of the mirror's
0.31 s oscillations. The run directory holds ``model.zip``, ``vecnormalize.pkl`` (the
normalization statistics), ``config.json`` (what :class:`TrainedPolicy` needs to rebuild
the observation) and TensorBoard logs under ``tb/``.
"""

from __future__ import annotations

import json
import os
import time

import gymnasium as gym
import numpy as np

import blur_env
from blur_env.files import atomic_write_text

from ..control.policy import Policy
from ..ekf import MomentEKF
from ..ibe import IBE
from ..mbe import MBE1
from ..wrappers import FastStateObservation
from .closed_loop import MODELS, SCENARIOS
from .runner import check_names

__all__ = ["ALGOS", "TrainedPolicy", "estimator_observation", "make_training_env", "train"]

ALGOS = ("ppo", "sac")
TRAIN_ESTIMATORS = {"ibe": IBE, "ekf": MomentEKF, "mbe1": MBE1}
DEFAULT_CONTROL_STEPS = 10
DEFAULT_GAMMA = 0.99


def make_training_env(scenario: str = "vibration", estimator: str = "ibe", control_steps: int = DEFAULT_CONTROL_STEPS,
                      max_frames: int = 30) -> gym.Env:
    """One env as the agent sees it: the scenario's disturbance, the estimator's state."""
    env = gym.make("TipTiltMirror-v0", disturbance=SCENARIOS[scenario], control_steps=control_steps,
                   max_frames=max_frames)
    return estimator_observation(env, scenario, estimator)


def estimator_observation(env: gym.Env, scenario: str, estimator: str) -> FastStateObservation:
    """``env`` seen through ``estimator`` (a key of ``TRAIN_ESTIMATORS``), with the scenario's
    disturbance model where the estimator takes one (MBE1 does not)."""
    model = MODELS[scenario] if estimator in ("ibe", "ekf") else None
    kwargs = {"order": 2} if estimator == "ekf" else {}
    return FastStateObservation(env, TRAIN_ESTIMATORS[estimator].from_env(env, disturbance=model, **kwargs))


DEFAULT_STEPS = 20_000  # agent steps: a few minutes on 2 cores (the README gives the measured time)


def train(algo: str = "ppo", steps: int = DEFAULT_STEPS, out: str = "train", *, scenario: str = "vibration",
          estimator: str = "ibe", n_envs: int = 4, control_steps: int = DEFAULT_CONTROL_STEPS,
          seed: int = 0, progress: bool = False, max_frames: int = 30) -> dict:
    """Train and save an agent (module docstring).

    Returns:
        The run's configuration and ``seconds`` and ``fps`` (agent steps per second).

    Raises:
        ValueError: an unknown algorithm, scenario or estimator.
        ImportError: stable-baselines3 is missing (``pip install 'blur-env[rl]'``).
    """
    (algo,) = check_names([algo], ALGOS, "algo", "algorithm")
    (scenario,) = check_names([scenario], SCENARIOS, "scenario", "scenario")
    (estimator,) = check_names([estimator], TRAIN_ESTIMATORS, "estimator")
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    def make():
        return make_training_env(scenario, estimator, control_steps, max_frames)

    venv = VecNormalize(make_vec_env(make, n_envs=n_envs, seed=seed), gamma=DEFAULT_GAMMA)
    policy = "MultiInputPolicy" if isinstance(venv.observation_space, gym.spaces.Dict) else "MlpPolicy"
    os.makedirs(out, exist_ok=True)
    common = {"gamma": DEFAULT_GAMMA, "seed": seed, "verbose": 0, "tensorboard_log": os.path.join(out, "tb")}
    if algo == "ppo":
        model = PPO(policy, venv, n_steps=max(64, 1024 // n_envs), batch_size=256, **common)
    else:
        model = SAC(policy, venv, buffer_size=min(steps, 200_000), learning_starts=min(1000, steps // 2), **common)
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, progress_bar=progress)
    seconds = time.perf_counter() - t0
    model.save(os.path.join(out, "model.zip"))
    venv.save(os.path.join(out, "vecnormalize.pkl"))
    config = {
        "blur_env_version": blur_env.__version__, "algo": algo, "steps": int(steps), "scenario": scenario,
        "estimator": estimator, "n_envs": int(n_envs), "control_steps": int(control_steps), "seed": int(seed),
        "gamma": DEFAULT_GAMMA, "max_frames": int(max_frames), "policy": policy,
        "seconds": round(seconds, 2), "fps": round(steps / seconds, 1),
    }
    atomic_write_text(os.path.join(out, "config.json"), json.dumps(config, indent=2) + "\n")
    venv.close()
    return config


class TrainedPolicy(Policy):
    """A saved agent (``blur-env train``'s directory) behind the same interface as the baselines.

    It rebuilds the observation it was trained on (the estimator's wrapper) and normalizes
    it with the saved statistics; actions hold for ``control_steps`` fast steps, so it
    acts on every ``control_steps``-th fast step of a fine-grained env and holds between.
    """

    def __init__(self, env: gym.Env, run_dir: str):
        from stable_baselines3 import PPO, SAC
        from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

        path = run_dir if os.path.isdir(run_dir) else os.path.dirname(run_dir)
        with open(os.path.join(path, "config.json")) as f:
            self.config = json.load(f)
        self.name = f"policy:{os.path.basename(os.path.normpath(path))}"
        cls = PPO if self.config["algo"] == "ppo" else SAC
        self.model = cls.load(os.path.join(path, "model.zip"), device="cpu")
        dummy = DummyVecEnv([lambda: make_training_env(self.config["scenario"], self.config["estimator"],
                                                       self.config["control_steps"], 2)])
        self.norm = VecNormalize.load(os.path.join(path, "vecnormalize.pkl"), dummy)
        self.norm.training = False
        self._estimator_name = self.config["estimator"]
        self._scenario = self.config["scenario"]
        self._every = int(self.config["control_steps"])
        self._k, self._last = 0, None

    def wrap(self, env: gym.Env) -> gym.Env:
        return estimator_observation(env, self._scenario, self._estimator_name)

    def reset(self) -> None:
        self._k, self._last = 0, None

    def act(self, obs) -> np.ndarray:
        if self._last is None or self._k % self._every == 0:
            batch = {k: np.asarray(v)[None] for k, v in obs.items()} if isinstance(obs, dict) else np.asarray(obs)[None]
            action, _ = self.model.predict(self.norm.normalize_obs(batch), deterministic=True)
            self._last = np.asarray(action[0], dtype=np.float32)
        self._k += 1
        return self._last
