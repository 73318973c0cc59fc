"""Registered ids with the estimator's fast-rate state built in, for the RL Zoo and friends.

Each task of :data:`blur_env.TASKS` gets a ``...State-v0`` twin (:data:`STATE_IDS`)::

    TipTiltMirrorState-v0           = TipTiltMirror-v0, seen through the moment EKF
    TipTiltMirrorVibrationState-v0  = TipTiltMirrorVibration-v0, the EKF given the tones (5, 12 Hz)
    TipTiltMirrorDriftState-v0      = TipTiltMirrorDrift-v0, the EKF given the swing's tone and a bias

The env is the task's, acting every :data:`CONTROL_STEPS` = 10 fast steps, wrapped in
``FastStateObservation(env, MomentEKF.from_env(env, order=2, disturbance=model))`` with
``model`` the task's disturbance's structure (:func:`disturbance_model`: a ``Vibration``'s
frequencies, a ``Drift``'s frequency and a bias; none for no disturbance, white or
band-limited noise), then in :class:`NormalizedStateObservation`: one flat float32 vector
of O(1), so that stable-baselines3's default ``MlpPolicy`` runs on it as it is. The reward,
the episode's end and its ``reward_threshold`` are the task's (the threshold read from the
base id's spec). Keyword arguments of ``gym.make`` go to the env (``control_steps`` too).

The ids are registered when this module is imported, and by ``import estimators`` where
Gymnasium is already loaded (``gym.make("estimators:TipTiltMirrorVibrationState-v0")``,
the RL Zoo's ``--gym-packages estimators``, or ``import gymnasium`` before ``import
estimators``): ``blur-env --help`` imports neither Gymnasium nor this module.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import register, registry

import blur_env
from blur_env import BandLimited, Drift, TipTiltMirrorEnv, Vibration, White
from blur_env.errors import InvalidInputError, InvalidValueError

from ..core.base import Estimator
from ..core.disturbance_model import DisturbanceModel
from ..moments.ekf import MomentEKF
from .single import FastStateObservation

__all__ = ["CONTROL_STEPS", "OBSERVATION_LIMIT", "STATE_IDS", "NormalizedStateObservation",
           "disturbance_model", "make_state_env", "register_state_envs", "state_id"]

#: Fast steps each action of a state id holds: 10 ms, 1200 decisions per 12 s episode (the
#: estimator's propagation and the policy then cost a tenth of acting every 1 ms).
CONTROL_STEPS = 10
#: The normalized observation's bound: 10 prior standard deviations (a diverged estimate is
#: clipped there, never non-finite).
OBSERVATION_LIMIT = 10.0


def state_id(task: str) -> str:
    """The state id of a registered task: ``"TipTiltMirrorVibration-v0"`` ->
    ``"TipTiltMirrorVibrationState-v0"``.

    Raises:
        InvalidValueError: ``task`` is not a key of :data:`blur_env.TASKS`.
    """
    if task not in blur_env.TASKS:
        raise InvalidValueError(f"task must be one of {list(blur_env.TASKS)}, got {task!r}", "task")
    name, version = task.rsplit("-", 1)
    return f"{name}State-{version}"


#: Each state id and the task it wraps.
STATE_IDS: dict[str, str] = {state_id(task): task for task in blur_env.TASKS}


def disturbance_model(disturbance) -> DisturbanceModel | None:
    """The structure of ``disturbance`` an estimator tracks, without its amplitudes or phases.

    Args:
        disturbance: an env's disturbance (``env.unwrapped.disturbance``): None, ``White``,
            ``BandLimited``, ``Vibration`` or ``Drift``.

    Returns:
        ``DisturbanceModel(frequencies=f)`` for ``Vibration(frequencies=f, ...)``,
        ``DisturbanceModel(frequencies=(f,), bias=True)`` for ``Drift(frequency=f, ...)``
        (the swing's tone and the offset), None for none, white or band-limited noise (which
        forgets itself within a frame period: no estimate from the frames predicts it).

    Raises:
        InvalidInputError: a disturbance of another kind.
    """
    if disturbance is None or isinstance(disturbance, (White, BandLimited)):
        return None
    if isinstance(disturbance, Vibration):
        return DisturbanceModel(frequencies=tuple(float(f) for f in np.atleast_1d(disturbance.frequencies)))
    if isinstance(disturbance, Drift):
        return DisturbanceModel(frequencies=(float(disturbance.frequency),), bias=True)
    raise InvalidInputError(f"disturbance must be None, White, BandLimited, Vibration or Drift, got {disturbance!r}",
                            "disturbance")


class NormalizedStateObservation(gym.ObservationWrapper, gym.utils.RecordConstructorArgs):
    """The estimator's state as one flat float32 vector in prior standard deviations.

    Observation: ``Box(-10, 10, (nx,), float32)``, ``o_i = clip(x_hat_i / s_i, -10, 10)``
    over the plant's states then the disturbance model's (the layouts of
    ``FastStateObservation``'s ``"plant"`` and ``"disturbance"``), with ``s_i =
    sqrt(P0_ii)`` the estimator's prior standard deviation of state ``i``: the initial
    ringing's spread for the plant, the input that moves the spot a third of its room for a
    disturbance state. So every entry is O(1) on the task whatever its unit (px, px/s,
    input units), as a default MLP wants.

    Args:
        env: a :class:`~estimators.wrappers.single.FastStateObservation` (or a wrapper of one).

    Raises:
        InvalidInputError: ``env`` is not one.
        InvalidValueError: a prior standard deviation is not finite and positive.
    """

    def __init__(self, env: gym.Env):
        gym.utils.RecordConstructorArgs.__init__(self)
        gym.ObservationWrapper.__init__(self, env)
        wrapper = env
        while not isinstance(wrapper, FastStateObservation):
            if not isinstance(wrapper, gym.Wrapper):
                raise InvalidInputError(f"NormalizedStateObservation needs a FastStateObservation, got {env!r}", "env")
            wrapper = wrapper.env
        estimator: Estimator = wrapper.estimator
        std = np.sqrt(np.diag(np.asarray(estimator.P0, dtype=float)))
        index = np.concatenate([estimator.plant_index, estimator.disturbance_index]).astype(int)
        scale = std[index]
        if not np.all(np.isfinite(scale) & (scale > 0)):
            raise InvalidValueError(f"the estimator's prior standard deviations must be finite and > 0, got {scale}",
                                    "estimator.P0")
        self._inverse = 1.0 / scale
        self._plant = len(estimator.plant_index)
        self.observation_space = spaces.Box(-OBSERVATION_LIMIT, OBSERVATION_LIMIT, shape=(len(index),),
                                            dtype=np.float32)

    def observation(self, observation) -> np.ndarray:
        """``clip(x_hat / s, -10, 10)`` as float32 (the class docstring)."""
        if isinstance(observation, dict):
            x = np.concatenate([observation["plant"], observation["disturbance"]])
        else:
            x = np.asarray(observation)
        o = np.clip(x.astype(np.float64) * self._inverse, -OBSERVATION_LIMIT, OBSERVATION_LIMIT)
        return o.astype(np.float32)


def make_state_env(task: str, control_steps: int = CONTROL_STEPS, **kwargs) -> gym.Env:
    """The state id's env (the module docstring): the entry point ``gym.make`` calls.

    Args:
        task: the registered task (a key of :data:`blur_env.TASKS`).
        control_steps: fast steps each action holds (default :data:`CONTROL_STEPS`).
        **kwargs: more arguments of :class:`~blur_env.env.TipTiltMirrorEnv` (they override
            the task's own, its disturbance too: the estimator's model follows it).

    Returns:
        ``NormalizedStateObservation(FastStateObservation(env, MomentEKF.from_env(env,
        order=2, disturbance=disturbance_model(env.disturbance))))``.

    Raises:
        InvalidValueError: an unknown task, or an env argument out of range.
        InvalidInputError: an env argument of the wrong kind.
    """
    state_id(task)  # checks the task
    env = TipTiltMirrorEnv(**{**blur_env.TASKS[task], **kwargs, "control_steps": control_steps})
    estimator = MomentEKF.from_env(env, order=2, disturbance=disturbance_model(env.disturbance))
    return NormalizedStateObservation(FastStateObservation(env, estimator))


def register_state_envs() -> None:
    """Register every id of :data:`STATE_IDS` not registered yet (importing this module
    does), each with its task's ``reward_threshold``."""
    for sid, task in STATE_IDS.items():
        if sid not in registry:
            register(id=sid, entry_point=f"{__name__}:make_state_env", kwargs={"task": task},
                     reward_threshold=gym.spec(task).reward_threshold, max_episode_steps=None)


register_state_envs()
