"""``blur-env train``: a stable-baselines3 agent on an estimator's fast-rate state.

The agent sees ``FastStateObservation(env, MomentEKF.from_env(env, order=2))`` by default
(the estimator's fast-rate state; with a disturbance model for the scenario, its
disturbance estimate too; ``estimator="ibe"`` or ``"mbe1"`` for the others), acts every
``control_steps`` fast steps (default 10: 1200 decisions per 12 s episode), on
``n_envs`` copies (default 16) with ``VecNormalize`` (observations and rewards): for ``n_envs > 1`` one
batch (:func:`make_training_vec_env`, the batched env and wrapper through
:class:`blur_env.sb3.SB3VecEnvAdapter`), for one env SB3's ``DummyVecEnv``.
``gamma = 0.99`` at 10 ms per decision looks 1 s ahead, three of the mirror's 0.31 s
oscillations. PPO's settings are :func:`algo_settings`: above all a small initial
action spread, without which the default budget learns nothing. A ``{"plant",
"disturbance"}`` observation is flattened for SB3's plain MLP policy. The run directory
holds ``model.zip``, ``vecnormalize.pkl`` (the normalization statistics), ``config.json``
(what :class:`TrainedPolicy` needs to rebuild the observation) and TensorBoard logs under
``tb/``.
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
from ..ibe.estimator import IBE
from ..moments.ekf import MomentEKF
from ..moments.mbe import MBE1
from ..wrappers.single import FastStateObservation
from ..wrappers.vector import VectorFastStateObservation
from .runner import check_names
from .scenarios import MODELS, SCENARIOS

__all__ = ["ALGOS", "DEFAULT_ESTIMATOR", "DEFAULT_N_ENVS", "TrainedPolicy",
           "algo_settings", "estimator_observation", "make_estimator", "make_training_env",
           "make_training_vec_env", "train"]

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


def algo_settings(algo: str, n_envs: int, steps: int) -> dict:
    """The SB3 hyperparameters ``train`` uses (beside ``gamma`` and the seed): for PPO,
    rollouts of 1024 agent steps over the envs, a constant learning rate of 1e-3 (one
    falling linearly to zero spoiled the default budget; that longer runs drift away from
    what they found is met by keeping the best evaluated agent, :func:`train`), and an initial
    action spread of ``exp(-2) = 0.14`` of full scale (SB3's 1.0 shakes the mirror harder
    than the disturbance does and buries the signal); for SAC, a buffer of the whole run."""
    if algo == "ppo":
        return {"n_steps": max(64, 1024 // n_envs), "batch_size": 256, "learning_rate": 1e-3,
                "policy_kwargs": {"log_std_init": -2.0}}
    return {"buffer_size": min(steps, 200_000), "learning_starts": min(1000, steps // 2)}


DEFAULT_STEPS = 40_000  # agent steps: about 20 s on 2 cores (docs/control.md gives the measured time)
DEFAULT_EVAL_EVERY = 10_000  # agent steps between evaluations of the agent being trained


def train(algo: str = "ppo", steps: int = DEFAULT_STEPS, out: str = "train", *, scenario: str = "vibration",
          estimator: str = DEFAULT_ESTIMATOR, n_envs: int = DEFAULT_N_ENVS, control_steps: int = DEFAULT_CONTROL_STEPS,
          seed: int = 0, progress: bool = False, max_frames: int = 30,
          eval_every: int | None = DEFAULT_EVAL_EVERY) -> dict:
    """Train and save an agent (module docstring).

    With ``eval_every`` (agent steps; None or 0: off) the run directory keeps the agent
    that did best in evaluations every ``eval_every`` steps and at the end (the mean return
    of :data:`~estimators.experiments.keep_best.EVAL_EPISODES` episodes on seeds from
    :data:`~estimators.experiments.keep_best.EVAL_SEED`, apart from the benchmark's),
    not simply the last one; ``config.json`` records them (``evaluations``, ``kept_step``).

    Returns:
        The run's configuration and ``seconds`` and ``fps`` (agent steps per second), the
        evaluations' time left out (``eval_seconds``).

    Raises:
        ValueError: an unknown algorithm, scenario or estimator.
        ImportError: stable-baselines3 is missing (``pip install 'blur-env[rl]'``).
    """
    (algo,) = check_names([algo], ALGOS, "algo", "algorithm")
    (scenario,) = check_names([scenario], SCENARIOS, "scenario", "scenario")
    (estimator,) = check_names([estimator], TRAIN_ESTIMATORS, "estimator")
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from .keep_best import KeepBest

    torch.set_num_threads(1)  # a tiny network: more threads only contend with the envs
    def make():
        return make_training_env(scenario, estimator, control_steps, max_frames)

    if n_envs > 1:  # the batched env and wrapper, through the SB3 adapter
        from stable_baselines3.common.vec_env import VecMonitor

        from blur_env.sb3 import SB3VecEnvAdapter

        batch = SB3VecEnvAdapter(make_training_vec_env(scenario, estimator, n_envs, control_steps, max_frames))
        batch.seed(seed)
        batch.action_space.seed(seed)
        venv = VecNormalize(VecMonitor(batch), gamma=DEFAULT_GAMMA)
    else:
        venv = VecNormalize(make_vec_env(make, n_envs=n_envs, seed=seed), gamma=DEFAULT_GAMMA)
    policy = "MlpPolicy"
    os.makedirs(out, exist_ok=True)
    common = {"gamma": DEFAULT_GAMMA, "seed": seed, "verbose": 0, "tensorboard_log": os.path.join(out, "tb")}
    cls = PPO if algo == "ppo" else SAC
    model = cls(policy, venv, **algo_settings(algo, n_envs, steps), **common)
    keep = KeepBest(out, int(eval_every), make) if eval_every else None
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, progress_bar=progress, callback=keep)
    seconds = time.perf_counter() - t0 - (keep.seconds if keep is not None else 0.0)
    if keep is None:
        model.save(os.path.join(out, "model.zip"))
        venv.save(os.path.join(out, "vecnormalize.pkl"))
    config = {
        "blur_env_version": blur_env.__version__, "algo": algo, "steps": int(steps), "scenario": scenario,
        "estimator": estimator, "n_envs": int(n_envs), "control_steps": int(control_steps), "seed": int(seed),
        "gamma": DEFAULT_GAMMA, "max_frames": int(max_frames), "policy": policy,
        "seconds": round(seconds, 2), "fps": round(steps / seconds, 1),
    }
    if keep is not None:
        config.update(eval_every=int(eval_every), evaluations=keep.history, kept_step=keep.best_step,
                      eval_seconds=round(keep.seconds, 2))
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
        self._space = None

    def wrap(self, env: gym.Env) -> gym.Env:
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
            self._last = np.asarray(action[0], dtype=np.float32)
        self._k += 1
        return self._last
