"""stable-baselines3 on a batched env: :class:`SB3VecEnvAdapter`, SB3's ``VecEnv`` over a
Gymnasium ``VectorEnv`` (such as :class:`~blur_env.vector.TipTiltMirrorVectorEnv`).

stable-baselines3 is an optional dependency (the ``rl`` extra): importing this module
without it raises an ``ImportError`` that says what to install, as Gymnasium's optional
integrations do::

    pip install "blur-env[rl]"
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper

try:
    from stable_baselines3.common.vec_env.base_vec_env import VecEnv
except ImportError as exc:
    raise ImportError(
        f'blur_env.sb3 needs stable-baselines3, which is not installed ({exc}): run `pip install "blur-env[rl]"`'
    ) from exc

from .errors import InvalidInputError, InvalidValueError

__all__ = ["SB3VecEnvAdapter"]


class SB3VecEnvAdapter(VecEnv):
    """A stable-baselines3 ``VecEnv`` over a batched env, so SB3 trains on it directly.

    ``vec_env`` is a Gymnasium ``VectorEnv`` whose autoreset mode is ``SameStep`` (e.g.
    ``TipTiltMirrorVectorEnv(num_envs, autoreset_mode="SameStep")``, or the batched
    estimator wrapper over one): SB3 wants an ended env restarted in the same step, its
    last observation in ``infos[i]["terminal_observation"]`` and
    ``infos[i]["TimeLimit.truncated"]`` when time, not failure, ended it. Rewards are
    float32, ``dones`` bool; ``seed()`` and ``set_options()`` apply at the next
    ``reset()``, as in SB3 (each option's per-env values are stacked into the batch's,
    e.g. ``set_options({"state": x0})`` starts every env at x0); a read-only observation
    (the raw env's frame view) is copied for torch. ``infos[i]`` holds only those two
    keys: the batch's info (``state``, ``output``, ...) is not split into a dict per env
    on every step (``venv`` has the batch, and its estimators' diagnostics, at any time).
    The batch acts on all its envs at once: ``env_method`` and ``set_attr`` take
    ``indices`` that name every env (or None), and raise ``ValueError`` for some.

    Args:
        vec_env: the batch.

    Raises:
        InvalidInputError: ``vec_env`` is not a Gymnasium vector env.
        ValueError: its autoreset mode is not ``SameStep``.
    """

    def __init__(self, vec_env: VectorEnv):
        if not isinstance(vec_env, VectorEnv):
            raise InvalidInputError(f"SB3VecEnvAdapter: vec_env must be a gymnasium VectorEnv, got {vec_env!r}",
                                    "vec_env")
        mode = vec_env.metadata.get("autoreset_mode")
        if mode is not AutoresetMode.SAME_STEP:
            raise InvalidValueError(f"SB3VecEnvAdapter: vec_env's autoreset_mode must be SameStep, got {mode!r}",
                                    "vec_env")
        self.venv = vec_env
        super().__init__(vec_env.num_envs, vec_env.single_observation_space, vec_env.single_action_space)
        self._actions = None

    def reset(self):
        """Reset every env with the seeds and options set since the last reset (SB3's
        ``seed()`` and ``set_options()``); the batch's observation."""
        seeds = list(self._seeds)
        obs, info = self.venv.reset(seed=None if all(s is None for s in seeds) else seeds,
                                    options=self._batched_options())
        self._reset_seeds()
        self._reset_options()
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return self._obs(obs)

    def _batched_options(self) -> dict | None:
        """SB3's per-env reset options (``set_options``) as the batch's: each key's values
        stacked over the envs (``{"state": x0}`` per env: ``{"state": (num_envs, nx)}``)."""
        opts = [dict(o or {}) for o in self._options]
        if not any(opts):
            return None
        keys = set(opts[0])
        if any(set(o) != keys for o in opts):
            raise ValueError("SB3VecEnvAdapter: set_options must give every env the same keys (the batch "
                             f"resets together), got {[sorted(o) for o in opts]}")
        return {key: np.stack([np.asarray(o[key]) for o in opts]) for key in sorted(keys)}

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        """The batch's step on the actions of :meth:`step_async`, in SB3's layout:
        ``(obs, rewards float32, dones, infos)``."""
        obs, reward, terminated, truncated, info = self.venv.step(self._actions)
        dones = terminated | truncated
        infos = [{} for _ in range(self.num_envs)]
        if dones.any():
            final = info["final_obs"]  # Gymnasium's layout: one object per env
            for i in np.flatnonzero(dones):
                last = final[i]
                infos[i]["terminal_observation"] = (
                    {key: np.array(v) for key, v in last.items()} if isinstance(last, Mapping) else np.array(last))
                infos[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        return self._obs(obs), reward.astype(np.float32), dones, infos

    @staticmethod
    def _obs(obs):
        # torch wants writable arrays: the env's read-only frame view is copied here (SB3
        # copies every observation into its rollout buffer anyway)
        if isinstance(obs, dict):
            return {key: v if v.flags.writeable else np.array(v) for key, v in obs.items()}
        return obs if obs.flags.writeable else np.array(obs)

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices=None) -> list:
        """The batch's attribute, once per env named by ``indices``."""
        return [getattr(self.venv, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        """Set the batch's attribute (one batch holds every env: it cannot differ per env).

        Raises:
            ValueError: ``indices`` name some envs but not all.
        """
        self._whole_batch("set_attr", indices)
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        """Call the batch's method once (it acts on every env), its result repeated per env.

        Raises:
            ValueError: ``indices`` name some envs but not all.
        """
        self._whole_batch("env_method", indices)
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        """Whether the batch is wrapped in ``wrapper_class`` (a Gymnasium vector wrapper)."""
        env, wrapped = self.venv, False
        while not wrapped and env is not None:
            wrapped = isinstance(env, wrapper_class)
            env = env.env if isinstance(env, VectorWrapper) else None
        return [wrapped for _ in self._get_indices(indices)]

    def _whole_batch(self, name: str, indices) -> None:
        chosen = sorted({int(i) for i in self._get_indices(indices)})
        if chosen != list(range(self.num_envs)):
            raise ValueError(f"SB3VecEnvAdapter.{name}: indices={indices!r} name some envs, but the batch "
                             f"acts on all {self.num_envs} at once (give indices=None)")

    def get_images(self):
        """The batch's pictures (``render()``), one per env."""
        return list(self.venv.render() or [])
