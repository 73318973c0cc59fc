"""A stable-baselines3 VecEnv that does nothing: PPO's own speed floor (``bench.py sb3``).

It has the task's spaces and ends every episode after :data:`EPISODE_STEPS` steps, so
PPO's agent steps per second on it is what no env can beat. Needs stable-baselines3.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

#: The task's episode length in agent steps (30 frame periods of 400 fast steps, 10 a step).
EPISODE_STEPS = 1200


class IdleVecEnv(VecEnv):
    """``n_envs`` envs of the given spaces whose observations are zeros and rewards nothing."""

    def __init__(self, n_envs: int, observation_space: spaces.Box, action_space: spaces.Box):
        super().__init__(n_envs, observation_space, action_space)
        self.t = 0

    def reset(self):
        return np.zeros((self.num_envs,) + self.observation_space.shape, np.float32)

    def step_async(self, actions):
        pass

    def step_wait(self):
        self.t += 1
        done = np.full(self.num_envs, self.t % EPISODE_STEPS == 0)
        return self.reset(), np.zeros(self.num_envs, np.float32), done, [{} for _ in range(self.num_envs)]

    def close(self):
        pass

    def get_attr(self, name, indices=None):
        return [None] * self.num_envs

    def set_attr(self, name, value, indices=None):
        pass

    def env_method(self, name, *args, indices=None, **kwargs):
        return [None] * self.num_envs

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * self.num_envs
