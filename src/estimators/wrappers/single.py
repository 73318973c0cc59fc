"""``FastStateObservation``: hand a controller the fast-rate state estimate instead of frames."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from blur_env.errors import InvalidInputError

from ..core.base import Estimator, flag
from ..core.lifting import fast_trajectory, held_input_map

__all__ = ["FastStateObservation"]


class FastStateObservation(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Replace the observation by the estimator's fast-rate state estimate x_hat(k+1).

    Every fast step propagates the estimate with the applied input,
    ``x_hat(k+1) = A x_hat(k) + B u(k)``. When the env delivers frame j (never earlier:
    the wrapper sees frames only through the env's observations), the estimator is
    updated with it and the inputs of period j recorded so far; the estimate is then
    re-propagated from the a posteriori x(j, 0) through every input applied since. Once
    period j is over its full inputs are committed (:meth:`Estimator.commit_inputs`).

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
            any part of the camera model but its stray light).
    """

    def __init__(self, env: gym.Env, estimator: Estimator, *, strict: bool = False):
        gym.utils.RecordConstructorArgs.__init__(self, estimator=estimator, strict=strict)
        gym.Wrapper.__init__(self, env)
        if not isinstance(estimator, Estimator):
            raise InvalidInputError(f"estimator must be an estimators.Estimator, got {estimator!r}")
        base = env.unwrapped
        for name in ("timing", "camera", "axes"):
            if getattr(base, name, None) is None:
                raise InvalidInputError(f"FastStateObservation needs a TipTiltMirrorEnv, got {env!r}")
        if estimator.timing != base.timing:
            raise ValueError(
                f"estimator timing {estimator.timing} does not match the env's {base.timing}"
            )
        if estimator.axes != base.axes or estimator.plant_order != base.n:
            raise ValueError(
                f"estimator state (axes={estimator.axes}, plant order {estimator.plant_order}) does not match "
                f"the env's (axes={base.axes}, n={base.n}); a larger state needs a disturbance model "
                f"(estimators.DisturbanceModel)"
            )
        if estimator.camera.shape != base.camera.shape:
            raise ValueError(
                f"estimator camera shape {estimator.camera.shape} does not match the env's "
                f"{base.camera.shape}"
            )
        #: whether the estimator's camera model is the env's, stray light aside
        self.camera_matches = check_camera(estimator.camera, base.camera, strict)
        self.estimator = estimator
        big = float(np.finfo(np.float32).max)  # finite bounds: the checkers warn on infinite ones
        plant_box = spaces.Box(-big, big, shape=(base.axes * base.n,), dtype=np.float32)
        if estimator.disturbance_model is None:
            self.observation_space = plant_box
        else:  # which is which: the plant's states, and the disturbance model's
            m = len(estimator.disturbance_index)
            self.observation_space = spaces.Dict(
                {"plant": plant_box, "disturbance": spaces.Box(-big, big, shape=(m,), dtype=np.float32)}
            )
        self._plain = estimator.disturbance_model is None
        self._plant_index = estimator.plant_index
        self._dist_index = estimator.disturbance_index
        self._nx = estimator.nx
        self._AB = np.hstack([estimator.lifted.A, estimator.lifted.B])
        self._held_maps: dict[int, np.ndarray] = {}
        self._timing = estimator.timing
        self._N = estimator.timing.frame_steps
        self._start_step = estimator.timing.start_step if estimator.timing.start_step > 0 else -1
        self._limit = big / 1e3  # room for the next steps' propagation in float32
        # the plant's states must fit the float32 observation: its default prior says how big
        # they get (a third of the spot's room on the sensor)
        scale = float(np.sqrt(np.max(np.diag(estimator.default_P0()))))
        if not scale * 1e6 <= self._limit:
            raise ValueError(
                f"the plant's states (about {scale:.3g} for a spot a third of the way to the "
                f"sensor's edge) do not fit a float32 observation: rescale the plant's state"
            )
        self._commit_step = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset the env and the estimator; ``options["estimate"]``: the initial guess of x(0).

        Returns:
            ``(x_hat, info)``: the estimate (float32, the prior mean zero or the guess) and the
            env's info with ``"estimator"`` and ``"estimate_frame"``.

        Raises:
            InvalidInputError: ``options`` is not a dict, or the guess not real numbers.
            ValueError: the guess has the wrong shape or is not a state of this sensor.
        """
        if options is not None and not isinstance(options, Mapping):
            raise InvalidInputError(f"options must be a dict or None, got {options!r}")
        options = dict(options or {})
        guess = options.pop("estimate", None)
        est = self.estimator
        xhat = np.zeros(est.nx) if guess is None else est.check_state("estimate", guess)
        if not np.all(np.abs(xhat) <= self._limit):
            raise ValueError(
                f"estimate must fit the float32 observation (|x| <= {self._limit:.3g}), got {xhat.tolist()}"
            )
        obs, info = self.env.reset(seed=seed, options=options)
        t = est.timing
        self._xhat = xhat
        self._z = np.concatenate([xhat, np.zeros(est.axes)])
        self._given_guess = guess is not None
        self._k = 0
        # every input since the first step still needed (the start of the oldest period
        # whose frame or commit is pending): u(k) is _log[k - _log_start]
        self._log: list[np.ndarray] = []
        self._log_start = 0
        self._next_frame = 0
        self._commit_step: int | None = None  # the step after which a pending period is complete
        self._commit_period = -1
        est.reset(x0=xhat if (self._given_guess and t.start_step == 0) else None)
        self._diag = self._diag_dict()
        self._frame = est.frame
        return self._observation(), self._info(info)

    def step(self, action):
        """Step the env, propagate the estimate, and update the estimator when a frame arrives.

        Returns:
            ``(x_hat(k+1), reward, terminated, truncated, info)``: the env's, with the
            fast-rate estimate (float32, always finite and inside the space) as the observation.
        """
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps(info["step"] - self._k, info, obs)  # more than one with control_steps > 1
        info["estimator"] = self._diag.copy()  # the env's info is new every step: extended
        info["estimate_frame"] = self._frame
        obs = self._xhat.astype(np.float32) if self._plain else self._observation()
        return obs, reward, terminated, truncated, info

    def _steps(self, count: int, info: dict, obs) -> None:
        """``count`` fast steps under one held input: each propagates the estimate with one
        product ``[A B] [x_hat(k); u(k)]``; the guess is set at the start step, a period's
        inputs committed at its end, the frame used on its delivery step."""
        u, z, nx = info["input"], self._z, self._nx
        delivered = self._timing.delivery_step(int(info["frame_index"])) if info["frame_ready"] else None
        k0, k1 = self._k, self._k + count
        if count > 1 and delivered is None and not (self._commit_step is not None and k0 < self._commit_step <= k1) \
                and not (self._given_guess and k0 < self._start_step <= k1):
            # nothing happens inside: one product [A^M G_M] [x_hat; u] for the M held steps
            self._log.extend([u] * count)
            z[nx:] = u
            self._xhat = xhat = self._held_map(count).dot(z)
            z[:nx] = xhat
            self._k = k1
            return
        for _ in range(count):
            self._log.append(u)
            z[nx:] = u
            self._xhat = xhat = self._AB.dot(z)
            z[:nx] = xhat
            self._k = k = self._k + 1
            if k == self._start_step and self._given_guess:
                self.estimator.reset(x0=xhat)
            if delivered is not None and k == delivered + 1:
                self._use_frame(int(info["frame_index"]), obs["image"])
                z[:nx] = self._xhat
            elif k == self._commit_step:
                self._commit()
                z[:nx] = self._xhat

    def _held_map(self, count: int) -> np.ndarray:
        """``[A^M, sum_{i<M} A^i B]``: M fast steps under one held input (cached per M)."""
        M = self._held_maps.get(count)
        if M is None:
            M = self._held_maps[count] = held_input_map(self._AB[:, : self._nx], self._AB[:, self._nx :], count)
        return M

    def _period_inputs(self, j: int) -> np.ndarray:
        """The (N, axes) inputs of period j applied so far (zeros after them)."""
        start = self._timing.frame_start(j) - self._log_start
        rows = self._log[max(start, 0) : start + self._N]
        out = np.zeros((self._N, self.estimator.axes))
        if rows:
            out[: len(rows)] = rows
        return out

    def _use_frame(self, j: int, image) -> None:
        est = self.estimator
        t = self._timing
        while self._next_frame < j:  # a frame the env never delivered: propagate blind
            if est.x_prior is None:  # nothing to propagate: the start-up is still waiting
                self._next_frame = j
                break
            est.predict(self._period_inputs(self._next_frame))
            self._next_frame += 1
        x_post = est.update(image, self._period_inputs(j))
        self._next_frame = j + 1
        start = t.frame_start(j)
        if self._k < start + self._N:  # the period runs on: commit its inputs once complete
            self._commit_step, self._commit_period = start + self._N, j
        else:
            self._commit_step = None
        if est.x_post is not None:
            # re-propagate from x(j, 0) through every input applied since the period began
            u = np.asarray(self._log[start - self._log_start :])
            xhat = fast_trajectory(est.lifted, x_post, u.reshape(-1, est.axes))[-1]
        else:  # the start-up waits for a spot: the open-loop propagation goes on
            xhat = self._xhat
        self._xhat = self._guard(xhat)
        self._diag = self._diag_dict()
        self._frame = est.frame
        self._drop_old()

    def _commit(self) -> None:
        est = self.estimator
        x_next = est.commit_inputs(self._period_inputs(self._commit_period))
        self._commit_step = None
        if x_next is not None:
            start = self._timing.frame_start(self._commit_period + 1) - self._log_start
            u = np.asarray(self._log[start:]).reshape(-1, est.axes)
            self._xhat = self._guard(fast_trajectory(est.lifted, x_next, u)[-1])
        self._drop_old()

    def _guard(self, xhat: np.ndarray) -> np.ndarray:
        """Never hand out a non-finite estimate or one outside the observation space: restart
        the estimator (its start-up runs on the next frame) and say so."""
        if np.all(np.abs(xhat) <= self._limit):
            return xhat
        est = self.estimator
        est.reset()
        self._commit_step = None  # nothing left to commit to
        est.diagnostics.converged = False
        est.diagnostics.reinitialized = True
        est.diagnostics.reason = "estimate left the observation space: estimator restarted"
        self._diag = self._diag_dict()
        self._frame = est.frame
        return np.zeros(est.nx)

    def _drop_old(self) -> None:
        # inputs before the period of the next frame (or of a pending commit) are done with
        keep = self._next_frame if self._commit_step is None else self._commit_period
        first = self._timing.frame_start(keep) - self._log_start
        if first > 0:
            del self._log[:first]
            self._log_start += first

    def _observation(self):
        if self.estimator.disturbance_model is None:
            return self._xhat.astype(np.float32)
        x = self._xhat.astype(np.float32)
        return {"plant": x[self._plant_index], "disturbance": x[self._dist_index]}

    def _diag_dict(self) -> dict:
        diag = self.estimator.diagnostics.as_dict()
        diag.pop("seconds")  # wall time would make info non-deterministic; see .estimator
        return diag

    def _info(self, info: dict) -> dict:
        # the env's info is a new dict every step: extended in place
        info["estimator"] = self._diag.copy()
        info["estimate_frame"] = self._frame
        return info


def check_camera(model, env_camera, strict: bool) -> bool:
    """Whether an estimator's camera ``model`` is the env's, stray light aside (cameras compare
    by value); with ``strict``, a mismatch is an error.

    Raises:
        InvalidInputError: ``strict`` is not a bool.
        ValueError: ``strict`` and the cameras differ.
    """
    unlit = dict(stray_light=None)
    matches = bool(dataclasses.replace(model, **unlit) == dataclasses.replace(env_camera, **unlit))
    if flag("strict", strict) and not matches:
        raise ValueError(f"strict: the estimator's camera model {model} differs from the env's {env_camera} "
                         "(stray light aside)")
    return matches
