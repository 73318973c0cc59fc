"""``FastStateObservation``: hand a controller the fast-rate state estimate instead of frames."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from blur_env.env import TipTiltMirrorEnv
from blur_env.errors import InvalidInputError

from ..core.base import Estimator
from .bookkeeping import (
    EstimatorTrack,
    TrackArrays,
    TrackModel,
    check_estimator,
    reset_options,
    state_space,
)

__all__ = ["FastStateObservation"]


class FastStateObservation(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Replace the observation by the estimator's fast-rate state estimate x_hat(k+1).

    Every fast step propagates the estimate with the applied input,
    ``x_hat(k+1) = A x_hat(k) + B u(k)``. When the env delivers frame j (never earlier:
    the wrapper sees frames only through the env's observations), the estimator is
    updated with it and the inputs of period j recorded so far; the estimate is then
    re-propagated from the a posteriori x(j, 0) through every input applied since. Once
    period j is over its full inputs are committed (:meth:`Estimator.commit_inputs`). The
    bookkeeping is this env's :class:`~estimators.wrappers.bookkeeping.EstimatorTrack`, the
    one :class:`~estimators.wrappers.vector.VectorFastStateObservation` holds per env.

    Observation: ``Box(-f32max, f32max, (axes * n,), float32)``, the layout of ``info["state"]``;
    for an estimator with a :class:`~estimators.DisturbanceModel`, ``Dict(plant=that Box,
    disturbance=Box((axes * m,)))``: the plant's states and the disturbance model's (axis-major).
    ``info`` keeps the env's keys and adds ``"estimator"`` (the last update's diagnostics)
    and ``"estimate_frame"`` (the last frame used, -1 before one); the update's wall time
    is left out of ``info`` (it would break determinism) and kept in
    ``wrapper.estimator.diagnostics``.
    ``reset(options={"estimate": x0})`` sets the initial guess of x(0) (default: the
    prior mean, zero); without it the estimator's own start-up (``reset(x0=None)``) runs
    on the first frame.

    Args:
        env: a ``TipTiltMirror-v0`` env (or a wrapper of one).
        estimator: any :class:`~estimators.core.base.Estimator` with the env's timing, axes,
            state size and sensor shape.
        strict: also require the estimator's camera model to equal the env's (cameras
            compare by value; stray light, which ``from_env`` leaves out on purpose, is not
            compared). Default False: a wrong noise or background model is allowed, for
            mismatch studies; :attr:`camera_matches` says whether it is one.

    Raises:
        InvalidInputError: ``estimator`` is not an Estimator or ``env`` not a TipTiltMirrorEnv.
        ValueError: timing, axes, the plant's order or sensor shape differ (with ``strict``,
            any part of the camera model but its stray light), or the plant's states do not
            fit a float32 observation.
    """

    def __init__(self, env: gym.Env, estimator: Estimator, *, strict: bool = False):
        gym.utils.RecordConstructorArgs.__init__(self, estimator=estimator, strict=strict)
        gym.Wrapper.__init__(self, env)
        base = env.unwrapped
        if not isinstance(base, TipTiltMirrorEnv):
            raise InvalidInputError(f"FastStateObservation needs a TipTiltMirrorEnv (or a wrapper of one), got {env!r}")
        #: whether the estimator's camera model is the env's, stray light aside
        self.camera_matches = check_estimator(estimator, base, strict)
        self.estimator = estimator
        self.observation_space = state_space(estimator)
        model = TrackModel(estimator, base.control_steps)
        # the bookkeeping (estimators.wrappers.bookkeeping): this env's track, a batch of one
        self._track = EstimatorTrack(estimator, model, TrackArrays(1, model), 0)
        self._x = self._track.x  # the estimate: a view of the track's row, never replaced
        self._plain = model.plain  # no disturbance model: the observation is the state alone

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset the env and the estimator; ``options["estimate"]``: the initial guess of x(0).

        Returns:
            ``(x_hat, info)``: the estimate (float32, the prior mean zero or the guess) and the
            env's info with ``"estimator"`` and ``"estimate_frame"``.

        Raises:
            InvalidInputError: ``options`` is not a dict, or the guess not real numbers.
            ValueError: the guess has the wrong shape or is not a state of this sensor.
        """
        guess, options = reset_options(options)
        track = self._track
        if guess is not None:  # checked before the env resets
            guess = track.check_guess(guess)
        obs, info = self.env.reset(seed=seed, options=options)
        track.reset(guess)
        return self._observation(), self._info(info)

    def step(self, action):
        """Step the env, propagate the estimate, and update the estimator when a frame arrives.

        Returns:
            ``(x_hat(k+1), reward, terminated, truncated, info)``: the env's, with the
            fast-rate estimate (float32, always finite and inside the space) as the observation.
        """
        obs, reward, terminated, truncated, info = self.env.step(action)
        frame = int(info["frame_index"]) if info["frame_ready"] else None
        self._track.advance_to(info["step"], info["input"], frame, obs["image"])
        return self._observation(), reward, terminated, truncated, self._info(info)

    def _observation(self):
        # a plain state is the float32 copy of the estimate (TrackModel.observation's first case)
        return self._x.astype(np.float32) if self._plain else self._track.model.observation(self._x)

    def _info(self, info: dict) -> dict:
        # the env's info is a new dict every step: extended in place
        info["estimator"] = self._track.diagnostics.copy()
        info["estimate_frame"] = self._track.frame
        return info
