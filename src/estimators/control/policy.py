"""The policy interface every controller shares (stable-baselines3's ``predict``)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from ..core.persist import Persistent

__all__ = ["Policy"]


class Policy(Persistent):
    """A controller: ``predict(obs) -> (action, state)`` like a stable-baselines3 model.

    Subclasses implement :meth:`act`; :meth:`wrap` gives the env whose observations the
    policy reads (the raw env by default), :meth:`reset` clears its memory between episodes.
    A trained SB3 model is used through the same calls (``model.predict``).

    ``save``/``load`` (:class:`~estimators.core.persist.Persistent`) keep the controller, its
    configuration and state (its estimator's, its anti-windup's; mid-episode included). A
    loop saved mid-episode saves the policy with its wrapped env and the pending observation
    in one file, ``estimators.save((policy, wrapped, obs), path)``.
    """

    name = "policy"

    def wrap(self, env: gym.Env) -> gym.Env:
        """The env this policy observes (``env`` itself unless overridden)."""
        return env

    def reset(self) -> None:
        """Forget the last episode (integrator states, filters)."""

    def act(self, obs) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        """``(action, None)``: the action for ``obs``, float32 in [-1, 1] (SB3's signature)."""
        return np.clip(np.asarray(self.act(obs), dtype=np.float32), -1.0, 1.0), None
