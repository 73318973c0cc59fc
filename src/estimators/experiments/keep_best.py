"""``blur-env train``'s evaluations: the agent is scored as it trains and the best one kept.

PPO can drift away from a controller it found, so :func:`~estimators.experiments.training.train`
keeps the agent that did best in evaluations rather than the last one. The callback is
stable-baselines3's (the ``[rl]`` extra), imported at the top of this module: importing it
without SB3 raises an ImportError that says what to install. ``training`` imports this
module only when it trains.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

try:
    from stable_baselines3.common.callbacks import BaseCallback
except ImportError as exc:  # the [rl] extra is optional: say what to install
    raise ImportError("blur-env train's evaluations need stable-baselines3: pip install 'blur-env[rl]'") from exc

__all__ = ["EVAL_EPISODES", "EVAL_SEED", "KeepBest", "episode_return", "eval_seeds", "pointing_errors", "steady_rms"]

EVAL_EPISODES = 2
EVAL_SEED = 1000  # evaluation episodes' seeds: apart from the benchmark's (0, 1, 2, ...)


def eval_seeds() -> list[int]:
    """The seeds of the evaluations during training (the agent kept is chosen on them)."""
    return [EVAL_SEED + e for e in range(EVAL_EPISODES)]


def steady_rms(run: dict) -> float:
    """A closed-loop episode's score: its RMS px from frame 3 (``rms_px_steady``), or over the
    whole episode where it ended before frame 3 (a short episode, or an early exit)."""
    return float(run["rms_px"] if run["rms_px_steady"] is None else run["rms_px_steady"])


def episode_return(model, norm, env: gym.Env, seed: int) -> float:
    """One deterministic episode of ``model`` on ``env``, observations normalized by ``norm``.

    Args:
        model: an SB3 algorithm (its ``predict``).
        norm: the ``VecNormalize`` whose statistics normalize the observations.
        env: one env as the agent sees it (``make_training_env``).
        seed: the episode's reset seed.

    Returns:
        The episode's total reward.
    """
    obs, _ = env.reset(seed=seed)
    total, done = 0.0, False
    while not done:
        action, _ = model.predict(norm.normalize_obs(np.asarray(obs, dtype=np.float32)[None]), deterministic=True)
        obs, reward, terminated, truncated, _ = env.step(action[0])
        total += float(reward)
        done = terminated or truncated
    return total


def pointing_errors(model, norm, policy_config: dict, seeds: list[int], env_kwargs: dict) -> list[dict]:
    """The agent in training as ``blur-env control`` scores it: one closed-loop episode per seed
    of :func:`~estimators.experiments.closed_loop.run_loop` (the benchmark's own code: the
    fast-step env, the agent's action held for ``control_steps`` fast steps, RMS px from frame 3),
    on a copy of the agent saved in a temporary directory (what ``run_loop`` loads).

    Args:
        model: an SB3 algorithm.
        norm: its ``VecNormalize`` (the observation statistics).
        policy_config: what :class:`~estimators.experiments.training.TrainedPolicy` reads
            (``algo``, ``scenario``, ``estimator``, ``control_steps``, ...).
        seeds: the episodes' seeds.
        env_kwargs: the env's arguments (``max_frames``).

    Returns:
        ``run_loop``'s result per seed.
    """
    from .closed_loop import run_loop

    with tempfile.TemporaryDirectory(prefix="blur-env-eval-") as tmp:
        model.save(os.path.join(tmp, "model.zip"))
        norm.save(os.path.join(tmp, "vecnormalize.pkl"))
        with open(os.path.join(tmp, "config.json"), "w") as f:
            json.dump(policy_config, f)
        return [run_loop("policy", policy_config["scenario"], s, env_kwargs, tmp) for s in seeds]


class KeepBest(BaseCallback):
    """An SB3 callback that evaluates the agent every ``every`` agent steps and at the end
    (``EVAL_EPISODES`` episodes, seeds from ``EVAL_SEED``) and keeps the best one's model
    (``model.zip``) and normalization statistics (``vecnormalize.pkl``) in ``out``.

    Args:
        out: the run directory the kept agent is saved in.
        every: agent steps between evaluations (0: only at the end).
        make_env: builds the evaluation env (one env as the agent sees it).
        curve: with ``policy_config`` and ``env_kwargs``, also score each evaluation's agent
            as the control benchmark does (:func:`pointing_errors`, on the same seeds): the
            learning curve in RMS px. None: returns only.

    Attributes:
        best: the best mean return so far.
        best_step: the agent step the best one was reached at.
        history: ``[agent step, mean return]`` per evaluation.
        curve_points: with ``curve``, per evaluation ``[agent step, [RMS px from frame 3 per
            episode], [whether it left the sensor per episode]]``.
        seconds: the time spent evaluating (left out of the training speed).
    """

    def __init__(self, out: str, every: int, make_env: Callable[[], gym.Env], curve: tuple[dict, dict] | None = None):
        super().__init__()
        self.out, self.every, self.curve = out, every, curve
        self.env = make_env()
        self.best, self.best_step, self.history, self._last, self.seconds = -np.inf, 0, [], 0, 0.0
        self.curve_points: list = []

    def _on_step(self) -> bool:
        if self.every and self.num_timesteps - self._last >= self.every:
            self._last = self.num_timesteps
            self._evaluate()
        return True

    def _on_training_end(self) -> None:
        if self.num_timesteps != self._last:  # the final agent competes too
            self._evaluate()

    def _evaluate(self) -> None:
        t0 = time.perf_counter()
        norm = self.model.get_vec_normalize_env()
        score = float(np.mean([episode_return(self.model, norm, self.env, s) for s in eval_seeds()]))
        self.logger.record("eval/mean_return", score)
        self.history.append([int(self.num_timesteps), score])  # unrounded: the kept one is the max
        if self.curve is not None:
            policy_config, env_kwargs = self.curve
            runs = pointing_errors(self.model, norm, policy_config, eval_seeds(), env_kwargs)
            self.curve_points.append([int(self.num_timesteps), [steady_rms(r) for r in runs],
                                      [bool(r["left_sensor"]) for r in runs]])
        if score > self.best:
            self.best, self.best_step = score, int(self.num_timesteps)
            self.model.save(os.path.join(self.out, "model.zip"))
            norm.save(os.path.join(self.out, "vecnormalize.pkl"))
        self.seconds += time.perf_counter() - t0
