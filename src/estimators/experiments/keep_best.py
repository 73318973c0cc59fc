"""``blur-env train``'s evaluations: the agent is scored as it trains and the best one kept.

PPO can drift away from a controller it found, so :func:`~estimators.experiments.training.train`
keeps the agent that did best in evaluations rather than the last one. The callback is
stable-baselines3's (the ``[rl]`` extra), imported at the top of this module: importing it
without SB3 raises an ImportError that says what to install. ``training`` imports this
module only when it trains.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import gymnasium as gym
import numpy as np

try:
    from stable_baselines3.common.callbacks import BaseCallback
except ImportError as exc:  # the [rl] extra is optional: say what to install
    raise ImportError("blur-env train's evaluations need stable-baselines3: pip install 'blur-env[rl]'") from exc

__all__ = ["EVAL_EPISODES", "EVAL_SEED", "KeepBest", "episode_return"]

EVAL_EPISODES = 2
EVAL_SEED = 1000  # evaluation episodes' seeds: apart from the benchmark's (0, 1, 2, ...)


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


class KeepBest(BaseCallback):
    """An SB3 callback that evaluates the agent every ``every`` agent steps and at the end
    (``EVAL_EPISODES`` episodes, seeds from ``EVAL_SEED``) and keeps the best one's model
    (``model.zip``) and normalization statistics (``vecnormalize.pkl``) in ``out``.

    Args:
        out: the run directory the kept agent is saved in.
        every: agent steps between evaluations (0: only at the end).
        make_env: builds the evaluation env (one env as the agent sees it).

    Attributes:
        best: the best mean return so far.
        best_step: the agent step the best one was reached at.
        history: ``[agent step, mean return]`` per evaluation.
        seconds: the time spent evaluating (left out of the training speed).
    """

    def __init__(self, out: str, every: int, make_env: Callable[[], gym.Env]):
        super().__init__()
        self.out, self.every = out, every
        self.env = make_env()
        self.best, self.best_step, self.history, self._last, self.seconds = -np.inf, 0, [], 0, 0.0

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
        score = float(np.mean([episode_return(self.model, norm, self.env, EVAL_SEED + e)
                               for e in range(EVAL_EPISODES)]))
        self.logger.record("eval/mean_return", score)
        self.history.append([int(self.num_timesteps), round(score, 1)])
        if score > self.best:
            self.best, self.best_step = score, int(self.num_timesteps)
            self.model.save(os.path.join(self.out, "model.zip"))
            norm.save(os.path.join(self.out, "vecnormalize.pkl"))
        self.seconds += time.perf_counter() - t0
