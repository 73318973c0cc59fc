"""``FastStateObservation``: hand a controller the fast-rate state estimate instead of frames."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .base import Estimator
from .lifting import fast_trajectory

__all__ = ["FastStateObservation"]


class FastStateObservation(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Replace the observation by the estimator's fast-rate state estimate x_hat(k+1).

    Every fast step propagates the estimate with the applied input,
    ``x_hat(k+1) = A x_hat(k) + B u(k)``. When the env delivers frame j (never earlier:
    the wrapper sees frames only through the env's observations), the estimator is
    updated with it and the inputs of period j recorded so far; the estimate is then
    re-propagated from the a posteriori x(j, 0) through every input applied since. Once
    period j is over its full inputs are committed (:meth:`Estimator.commit_inputs`).

    Observation: ``Box(-f32max, f32max, (axes * n,), float32)``, the layout of ``info["state"]``.
    ``info`` keeps the env's keys and adds ``"estimator"`` (the last update's diagnostics)
    and ``"estimate_frame"`` (the last frame used, -1 before one); the update's wall time
    is left out of ``info`` (it would break determinism) and kept in
    ``wrapper.estimator.diagnostics``.
    ``reset(options={"estimate": x0})`` sets the initial guess of x(0) (default: the
    prior mean, zero); without it the estimator's own start-up (``reset(x0=None)``) runs
    on the first frame.
    """

    def __init__(self, env: gym.Env, estimator: Estimator):
        gym.utils.RecordConstructorArgs.__init__(self, estimator=estimator)
        gym.Wrapper.__init__(self, env)
        if not isinstance(estimator, Estimator):
            raise TypeError(f"estimator must be an estimators.Estimator, got {estimator!r}")
        base = env.unwrapped
        for name in ("timing", "camera", "axes"):
            if getattr(base, name, None) is None:
                raise TypeError(f"FastStateObservation needs a TipTiltMirrorEnv, got {env!r}")
        if estimator.timing != base.timing:
            raise ValueError(
                f"estimator timing {estimator.timing} does not match the env's {base.timing}"
            )
        if estimator.axes != base.axes or estimator.nx != base.axes * base.n:
            raise ValueError(
                f"estimator state (axes={estimator.axes}, nx={estimator.nx}) does not match the "
                f"env's (axes={base.axes}, nx={base.axes * base.n})"
            )
        if estimator.camera.shape != base.camera.shape:
            raise ValueError(
                f"estimator camera shape {estimator.camera.shape} does not match the env's "
                f"{base.camera.shape}"
            )
        self.estimator = estimator
        big = float(np.finfo(np.float32).max)  # finite bounds: the checkers warn on infinite ones
        self.observation_space = spaces.Box(-big, big, shape=(estimator.nx,), dtype=np.float32)
        self._A = estimator.lifted.A
        self._B = estimator.lifted.B

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        options = dict(options or {})
        guess = options.pop("estimate", None)
        obs, info = self.env.reset(seed=seed, options=options)
        est = self.estimator
        t = est.timing
        self._xhat = np.zeros(est.nx) if guess is None else est._state("estimate", guess)
        self._given_guess = guess is not None
        self._k = 0
        N = t.frame_steps
        self._inputs: dict[int, np.ndarray] = {}  # period j -> its (N, axes) inputs so far
        self._period_len: dict[int, int] = {}
        self._pending_commit: set[int] = set()
        self._next_frame = 0
        self._N = N
        est.reset(x0=self._xhat if (self._given_guess and t.start_step == 0) else None)
        return self._observation(), self._info(info)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        est = self.estimator
        t = est.timing
        k = self._k
        u = np.asarray(info["input"], dtype=float)
        # record u(k) in its frame period
        j, i = t.locate(k)
        if j >= 0:
            buf = self._inputs.setdefault(j, np.zeros((self._N, est.axes)))
            buf[i] = u
            self._period_len[j] = i + 1
        self._xhat = self._A @ self._xhat + self._B @ u
        self._k = k + 1
        if self._k == t.start_step and self._given_guess and t.start_step > 0:
            est.reset(x0=self._xhat)
        if info["frame_ready"]:
            self._use_frame(int(info["frame_index"]), obs["image"])
        if j >= 0 and i == self._N - 1 and j in self._pending_commit:
            est.commit_inputs(self._inputs[j])
            self._pending_commit.discard(j)
        if j >= 0 and i == self._N - 1:
            self._drop_old()
        return self._observation(), reward, terminated, truncated, self._info(info)

    def _use_frame(self, j: int, image) -> None:
        est = self.estimator
        t = est.timing
        while self._next_frame < j:  # a frame the env never delivered: propagate blind
            est.predict(self._inputs.get(self._next_frame, np.zeros((self._N, est.axes))))
            self._next_frame += 1
        us = self._inputs.get(j, np.zeros((self._N, est.axes))).copy()
        x_post = est.update(image, us)
        self._next_frame = j + 1
        complete = self._period_len.get(j, 0) == self._N
        if not complete:
            self._pending_commit.add(j)
        # re-propagate from x(j, 0) through every input applied since the frame period began
        start = t.frame_start(j)
        applied = [
            self._inputs[jj][: self._period_len[jj]]
            for jj in range(j, t.locate(self._k - 1)[0] + 1)
        ]
        u = np.concatenate(applied)[: self._k - start]
        self._xhat = fast_trajectory(est.lifted, x_post, u)[-1]

    def _drop_old(self) -> None:
        # periods before the next frame's are no longer needed for re-propagation
        for old in [p for p in self._inputs if p < self._next_frame and p not in self._pending_commit]:
            del self._inputs[old]
            self._period_len.pop(old, None)

    def _observation(self) -> np.ndarray:
        return self._xhat.astype(np.float32)

    def _info(self, info: dict) -> dict:
        out = dict(info)
        diag = self.estimator.diagnostics.as_dict()
        diag.pop("seconds")  # wall time would make info non-deterministic; see .estimator
        out["estimator"] = diag
        out["estimate_frame"] = self.estimator.frame
        return out
