"""Registered ids with the estimator's fast-rate state built in, for the RL Zoo and friends.

Each task of :data:`blur_env.TASKS` gets a ``...State-v0`` twin (:data:`STATE_IDS`)::

    TipTiltMirrorState-v0           = TipTiltMirror-v0, seen through the moment EKF
    TipTiltMirrorVibrationState-v0  = TipTiltMirrorVibration-v0, the EKF given the tones (5, 12 Hz)
    TipTiltMirrorDriftState-v0      = TipTiltMirrorDrift-v0, the EKF given the swing's tone and a bias

The env is the task's, acting every :data:`CONTROL_STEPS` = 10 fast steps with a full-scale
input of :data:`ACTION_FRACTION` = 0.3 of the task's (``action_scale``), wrapped in
``FastStateObservation(env, MomentEKF.from_env(env, order=2, disturbance=model))`` with
``model`` the task's disturbance's structure (:func:`disturbance_model`: a ``Vibration``'s
frequencies, a ``Drift``'s frequency and a bias; none for no disturbance, white or
band-limited noise), then in :class:`NormalizedStateObservation`: one flat float32 vector
of O(1), so that stable-baselines3's default ``MlpPolicy`` runs on it as it is. The reward
and the episode's end are the task's; the ``reward_threshold`` is each id's own
(:data:`STATE_REWARD_THRESHOLDS`: the oracle LQR acting every 10 fast steps at 0.3 of full
scale reaches less than at the fast rate, above all on the vibration, whose 12 Hz tone it
can no longer cancel). Keyword arguments of ``gym.make`` go to the env (``control_steps`` and
``action_scale`` too).

Why 0.3 of full scale: the task's full-scale input holds the spot 3 sigma inside the sensor
edge at steady state, and the mirror rings at 3.2 Hz with a damping ratio of 0.015, so a
policy that explores as SB3's do (a Gaussian of standard deviation 1 around its mean, 100
held inputs a second) pumps that ring out of the sensor within about a second: the first
rollouts end in exits and say little about the pointing (measured, a ~ clip(N(0, 1)) on the
vibration id, seeds 100-119: all 20 episodes leave, after 0.81 s in the median; at 0.5 of
full scale all 20, after 1.9 s; at 0.3 only 9, the median episode running its 12 s at 257 px
RMS). At 0.3 the input still holds the spot
226 px off (the drift's 150 px) and cancels the vibration's 5 Hz tone (26 of 100 units;
its 12 Hz tone, 117 units, but 20 px, only in part). Measured, SB3's default PPO at 30 000
agent steps on the vibration id, one training seed, with the reward's wide half alone: 31.4
px from frame 3 on held-out seeds 2000-2005 at 0.3, 47.6 (one episode leaving the sensor) at
the full scale, 49.7 at 0.5 (no control 53.7, the tuned camera loop 45.1); with the reward as
it is, at 0.3, three training seeds: 31.0 px, no exit (docs/task.md).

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

__all__ = ["ACTION_FRACTION", "CONTROL_STEPS", "OBSERVATION_LIMIT", "STATE_IDS", "STATE_REWARD_THRESHOLDS",
           "NormalizedStateObservation", "disturbance_model", "make_state_env", "register_state_envs", "state_id"]

#: Fast steps each action of a state id holds: 10 ms, 1200 decisions per 12 s episode (the
#: estimator's propagation and the policy then cost a tenth of acting every 1 ms).
CONTROL_STEPS = 10
#: A state id's full-scale input as a share of its task's (the module docstring says why).
ACTION_FRACTION = 0.3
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
#: Each state id's ``reward_threshold``: between doing nothing, which never reaches it, and
#: ``OracleLQR`` on the true state acting as the id does (every 10 fast steps, designed on
#: the held input's model, at 0.3 of full scale), which reaches it on at least 95 % of seeds
#: (seeds 0-59; docs/task.md gives the table).
STATE_REWARD_THRESHOLDS: dict[str, float] = {
    "TipTiltMirrorState-v0": 11480.0,
    "TipTiltMirrorVibrationState-v0": 8300.0,
    "TipTiltMirrorDriftState-v0": 10000.0,
}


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
            the task's own, its disturbance too: the estimator's model follows it); without
            ``action_scale``, :data:`ACTION_FRACTION` of the env's default one.

    Returns:
        ``NormalizedStateObservation(FastStateObservation(env, MomentEKF.from_env(env,
        order=2, disturbance=disturbance_model(env.disturbance))))``.

    Raises:
        InvalidValueError: an unknown task, or an env argument out of range.
        InvalidInputError: an env argument of the wrong kind.
    """
    state_id(task)  # checks the task
    kwargs = {**blur_env.TASKS[task], **kwargs, "control_steps": control_steps}
    if kwargs.get("action_scale") is None:  # the default input of this setup (plant, camera), scaled
        probe = TipTiltMirrorEnv(**{**kwargs, "max_frames": 1})
        kwargs["action_scale"] = (ACTION_FRACTION * probe.action_scale).tolist()
    env = TipTiltMirrorEnv(**kwargs)
    estimator = MomentEKF.from_env(env, order=2, disturbance=disturbance_model(env.disturbance))
    return NormalizedStateObservation(FastStateObservation(env, estimator))


def register_state_envs() -> None:
    """Register every id of :data:`STATE_IDS` not registered yet (importing this module
    does), each with its ``reward_threshold`` (:data:`STATE_REWARD_THRESHOLDS`)."""
    for sid, task in STATE_IDS.items():
        if sid not in registry:
            register(id=sid, entry_point=f"{__name__}:make_state_env", kwargs={"task": task},
                     reward_threshold=STATE_REWARD_THRESHOLDS[sid], max_episode_steps=None)


register_state_envs()
