"""``VectorFastStateObservation``: the fast-rate state estimate of every env of a batch.

The batched counterpart of :class:`~estimators.wrappers.single.FastStateObservation` over
:class:`blur_env.vector.TipTiltMirrorVectorEnv`: each env has its own estimator and the
same bookkeeping as the single wrapper (frames used on the step that delivers them, the
estimate re-propagated from the a posteriori x(j, 0) through the inputs since, a period's
inputs committed once it is over, the initial guess set at the start step, a restart when
the estimate leaves the float32 range). What every env does on every step, propagating
``x_hat <- A^M x_hat + G_M u`` under the held input and logging the input, is one product
and one write for the whole batch; only envs with an event in the step (a frame, a commit,
the start step) take the single wrapper's step-by-step path. The estimators of the envs
whose frames arrive in the same step update together (:func:`estimators.core.batch.update_many`:
the moment estimators' corrections as stacked arrays, the IBEs' fits, tracked, start-up and
contest, as vectorized Gauss-Newton solves, on ``solve_threads`` threads).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from gymnasium.vector.utils import batch_space

from blur_env.errors import InvalidInputError
from blur_env.threads import thread_count

from ..core.base import Estimator
from ..core.batch import update_many
from ..core.lifting import fast_trajectory, held_input_map
from .single import check_camera

__all__ = ["VectorFastStateObservation"]


class _Track:
    """One env's estimator and the single wrapper's bookkeeping for it (what every step
    reads, the pending commit step, the guess flag and the frame used, is in the wrapper's
    arrays)."""

    __slots__ = ("est", "next_frame", "commit_period")

    def __init__(self, est: Estimator):
        self.est = est
        self.reset()

    def reset(self) -> None:
        self.next_frame = 0
        self.commit_period = -1


class VectorFastStateObservation(VectorWrapper):
    """Replace a batched env's observation by each env's fast-rate state estimate.

    Args:
        env: a :class:`blur_env.vector.TipTiltMirrorVectorEnv` (``gymnasium.make_vec(...,
            vectorization_mode="vector_entry_point")``), either autoreset mode.
        estimator: an :class:`~estimators.core.base.Estimator` (copied for every env) or a
            callable returning a new one per env (e.g. ``lambda: IBE.from_env(env.env)``).
        solve_threads: threads the envs' batched fits run on (:func:`~estimators.core.batch.update_many`),
            the estimates the same whatever the count. ``"auto"`` (default): the cores this
            process may use, at most 4; 1: none.

    Observation: per env what ``FastStateObservation`` gives (a float32 ``Box`` of the state,
    or ``Dict(plant, disturbance)`` with a disturbance model; ``flatten=True``: that Dict
    as ``gymnasium.spaces.flatten`` makes it one vector), batched. ``strict`` and
    :attr:`camera_matches` as the single wrapper's (every env's estimator). ``info`` keeps the
    env's keys and adds ``"estimate_frame"`` (num_envs,): the last frame each estimator
    used (-1 before one), and on a step where some env's estimator updated or restarted
    ``"estimator"``: the single wrapper's ``info["estimator"]`` (its last update's
    diagnostics) of those envs, batched the way Gymnasium's vector envs batch infos (a key's
    array with its ``"_key"`` mask; ``info["_estimator"]`` says which envs).
    ``reset(options={"estimate": X0})`` sets every env's initial guess
    (num_envs, nx); the other options go to the env.

    Raises:
        InvalidInputError: ``env`` is not a TipTiltMirrorVectorEnv, ``estimator`` gives no
            Estimator, or ``solve_threads`` is not ``"auto"`` or an integer.
        ValueError: ``solve_threads`` is outside [1, 64]; the estimator's timing, axes, plant
            order or sensor shape differ from the env's.
    """

    def __init__(self, env: gym.vector.VectorEnv, estimator: Estimator | Callable[[], Estimator], *,
                 flatten: bool = False, strict: bool = False, solve_threads: int | str = "auto"):
        super().__init__(env)
        self.solve_threads = thread_count("solve_threads", solve_threads)
        base = env.unwrapped
        single = getattr(base, "env", None)
        if not (hasattr(base, "_MT") and single is not None and getattr(single, "timing", None) is not None):
            raise InvalidInputError(f"VectorFastStateObservation needs a TipTiltMirrorVectorEnv, got {env!r}")
        self._base = base
        # copies share the (frozen) camera: estimators of one camera batch their solves
        make = (lambda: copy.deepcopy(estimator, {id(estimator.camera): estimator.camera})) if isinstance(
            estimator, Estimator) else estimator
        if not callable(make):
            raise InvalidInputError(f"estimator must be an Estimator or a callable returning one, got {estimator!r}")
        tracks = []
        for _ in range(self.num_envs):
            est = make()
            if not isinstance(est, Estimator):
                raise InvalidInputError(f"estimator must give an estimators.Estimator, got {est!r}")
            tracks.append(_Track(est))
        est = tracks[0].est
        if est.timing != single.timing:
            raise ValueError(f"estimator timing {est.timing} does not match the env's {single.timing}")
        if est.axes != single.axes or est.plant_order != single.n:
            raise ValueError(
                f"estimator state (axes={est.axes}, plant order {est.plant_order}) does not match the env's "
                f"(axes={single.axes}, n={single.n})"
            )
        if est.camera.shape != single.camera.shape:
            raise ValueError(f"estimator camera shape {est.camera.shape} does not match the env's "
                             f"{single.camera.shape}")
        #: whether every estimator's camera model is the env's, stray light aside
        self.camera_matches = all([check_camera(tr.est.camera, single.camera, strict) for tr in tracks])
        self._tracks = tracks
        big = float(np.finfo(np.float32).max)
        plant_box = spaces.Box(-big, big, shape=(single.axes * single.n,), dtype=np.float32)
        if est.disturbance_model is None:
            self.single_observation_space = plant_box
        else:
            m = len(est.disturbance_index)
            self.single_observation_space = spaces.Dict(
                {"plant": plant_box, "disturbance": spaces.Box(-big, big, shape=(m,), dtype=np.float32)})
        # flattened as gymnasium.spaces.flatten does the single Dict (its keys' order)
        if not isinstance(flatten, (bool, np.bool_)):
            raise InvalidInputError(f"flatten must be True or False, got {flatten!r}")
        self._flatten = bool(flatten) and isinstance(self.single_observation_space, spaces.Dict)
        if self._flatten:
            order = {"plant": est.plant_index, "disturbance": est.disturbance_index}
            self._order = np.concatenate([order[key] for key in self.single_observation_space.spaces])
            self.single_observation_space = spaces.flatten_space(self.single_observation_space)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._plant_index, self._dist_index = est.plant_index, est.disturbance_index
        self._nx, self._axes = est.nx, est.axes
        self._lifted = est.lifted
        self._AB = np.hstack([est.lifted.A, est.lifted.B])
        self._timing = t = est.timing
        self._N = t.frame_steps
        self._start_step = t.start_step if t.start_step > 0 else -1
        self._limit = big / 1e3
        # the inputs of every step still needed (the oldest from the start of the period of
        # a pending frame or commit), a ring indexed by the step
        self._L = t.frame_steps * (t.readout_steps // t.frame_steps + 3) + single.control_steps
        self._log = np.zeros((self.num_envs, self._L, self._axes))
        self._envs = np.arange(self.num_envs)
        self._X = np.zeros((self.num_envs, self._nx))
        self._k = np.zeros(self.num_envs, dtype=np.int64)
        self._ended = np.zeros(self.num_envs, dtype=bool)
        self._commit = np.full(self.num_envs, -1, dtype=np.int64)  # the step a period's inputs commit on
        self._guess = np.zeros(self.num_envs, dtype=bool)  # an initial guess to set at the start step
        self._used = np.full(self.num_envs, -1, dtype=np.int64)  # the last frame each estimator used
        self._touched = np.zeros(self.num_envs, dtype=bool)  # estimators changed since the last info
        self._held: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._same_step = base.metadata.get("autoreset_mode") is AutoresetMode.SAME_STEP
        self._every = np.ones(self.num_envs, dtype=bool)  # the estimate's info mask, read-only as the env's
        self._every.flags.writeable = False

    # gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed=None, options: dict | None = None):
        if options is not None and not isinstance(options, Mapping):
            raise InvalidInputError(f"options must be a dict or None, got {options!r}")
        options = dict(options or {})
        unknown = sorted(str(k) for k in options if k not in ("estimate", "state"))
        if unknown:  # named here: the env knows only its own
            raise ValueError(f"reset options: unknown key(s) {unknown!r}; known: ['estimate', 'state']")
        guess = options.pop("estimate", None)
        B = self.num_envs
        if guess is not None:  # every env's guess checked before anything is reset
            if isinstance(guess, (str, bytes, Mapping)) or np.ndim(guess) < 1 or len(guess) != B:
                raise ValueError(f"estimate must be one state per env, ({B}, {self._nx}), got {guess!r}")
            guess = np.stack([tr.est.check_state("estimate", row) for tr, row in zip(self._tracks, guess)])
            if not np.all(np.abs(guess) <= self._limit):
                raise ValueError(f"estimate must fit the float32 observation (|x| <= {self._limit:.3g})")
        obs, info = self.env.reset(seed=seed, options=options or None)
        self._X = np.zeros((B, self._nx)) if guess is None else guess.copy()
        self._k[:] = 0
        self._ended[:] = False
        self._commit[:] = -1
        self._guess[:] = guess is not None
        s0 = self._timing.start_step
        for i, tr in enumerate(self._tracks):
            tr.reset()
            tr.est.reset(x0=self._X[i].copy() if (guess is not None and s0 == 0) else None)
            self._mark(i)
        return self._observation(), self._info(info)

    def step(self, actions):
        obs, reward, terminated, truncated, info = self.env.step(actions)
        done = terminated | truncated
        if self._same_step and done.any():
            # the ended envs' last block is the old episode's: estimated from the final info
            final, idx = info["final_info"], np.flatnonzero(done)
            images = np.zeros(obs["image"].shape)
            for i in idx:  # the ended envs' last frames (the others are not read)
                images[i] = info["final_obs"][i]["image"]
            self._advance(final["step"], final["input"], final["frame_ready"], final["frame_index"], images, done)
            X = self._observation(rows=done)
            info["final_obs"] = np.full(self.num_envs, None, dtype=object)
            for i in idx:
                info["final_obs"][i] = {key: v[i].copy() for key, v in X.items()} if isinstance(X, dict) else (
                    X[i].copy())
            self._restart(np.flatnonzero(done))
            self._advance(info["step"], info["input"], info["frame_ready"], info["frame_index"], obs["image"], ~done)
        else:
            restarted = self._ended
            if restarted.any():  # next-step autoreset: the env started again
                self._restart(np.flatnonzero(restarted))
            self._advance(info["step"], info["input"], info["frame_ready"], info["frame_index"], obs["image"],
                          ~restarted)
            self._ended = done
        return self._observation(), reward, terminated, truncated, self._info(info)

    # the batch's parts --------------------------------------------------------------------
    def _restart(self, idx: np.ndarray) -> None:
        for i in idx:
            tr = self._tracks[i]
            tr.reset()
            tr.est.reset()
            self._mark(i)
        self._X[idx] = 0.0
        self._k[idx] = 0
        self._commit[idx] = -1
        self._guess[idx] = False

    def _held_map(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """``A^M`` and ``sum_{i<M} A^i B``, transposed: M fast steps under one held input
        (cached per M)."""
        H = self._held.get(count)
        if H is None:
            nx = self._nx
            T = held_input_map(self._AB[:, :nx], self._AB[:, nx:], count).T
            H = self._held[count] = (np.ascontiguousarray(T[:nx]), np.ascontiguousarray(T[nx:]))
        return H

    def _advance(self, k_new, u, frame_ready, frame_index, images, rows: np.ndarray) -> None:
        """Envs ``rows`` stepped from ``self._k`` to ``k_new`` under inputs ``u``."""
        k0 = self._k
        count = np.where(rows, k_new - k0, 0)
        M, least = int(count.max()), int(count.min())
        if M == 0:
            return
        L = self._L
        if least == M:  # the usual step: every env stepped M times, one write
            if M == 1:
                self._log[self._envs, k0 % L] = u
            else:
                self._log[self._envs[:, None], (k0[:, None] + np.arange(M)) % L] = u[:, None, :]
        else:
            for s in range(M):  # log the held input of every step (a loop over time, not envs)
                sel = count > s
                self._log[sel, (k0[sel] + s) % L] = u[sel]
        event = rows & frame_ready
        event |= rows & (self._commit > k0) & (self._commit <= k0 + count)
        if self._start_step > 0:
            event |= rows & self._guess & (self._start_step > k0) & (self._start_step <= k0 + count)
        any_event = bool(event.any())
        if least == M and not any_event:  # the usual step: one held map for all envs
            Ax, Bu = self._held_map(M)
            self._X = self._X @ Ax + u @ Bu
        else:
            plain = rows & ~event & (count > 0)
            for c in np.unique(count[plain]):
                sel = plain & (count == c)
                Ax, Bu = self._held_map(int(c))
                self._X[sel] = self._X[sel] @ Ax + u[sel] @ Bu
        if any_event:
            updated = self._batched_updates(event & frame_ready, k0, count, frame_index, images)
            for i in np.flatnonzero(event):
                self._event_steps(i, int(k0[i]), int(count[i]), u[i], bool(frame_ready[i]), int(frame_index[i]),
                                  images[i], updated.get(i))
        self._k = np.where(rows, k_new, k0)

    def _batched_updates(self, ready: np.ndarray, k0, count, frame_index, images) -> dict[int, np.ndarray]:
        """The estimators of envs whose frame arrives in this step, updated together
        (:func:`~estimators.core.batch.update_many`: the IBEs' tracked fits as one batch) before
        their step-by-step paths run; their a posteriori x(j, 0) by env. An env whose step
        also holds a commit or its initial guess keeps the order of the single wrapper's
        path (its update runs there)."""
        if not ready.any():  # most steps
            return {}
        inside = (self._commit > k0) & (self._commit <= k0 + count)
        if self._start_step > 0:
            inside |= self._guess & (self._start_step > k0) & (self._start_step <= k0 + count)
        idx = [int(i) for i in np.flatnonzero(ready & ~inside)]
        k_use = {i: self._timing.delivery_step(int(frame_index[i])) + 1 for i in idx}
        idx = [i for i in idx if k0[i] < k_use[i] <= k0[i] + count[i]]
        if len(idx) < 2:
            return {}
        for i in idx:
            self._catch_up(i, int(frame_index[i]), k_use[i])
        x_post = update_many([self._tracks[i].est for i in idx], [np.array(images[i]) for i in idx],
                             [self._period_inputs(i, int(frame_index[i]), k_use[i]) for i in idx],
                             threads=self.solve_threads)
        return dict(zip(idx, x_post))

    def _event_steps(self, i: int, k0: int, count: int, u, frame_ready: bool, frame_index: int, image,
                     x_post=None) -> None:
        """The single wrapper's step-by-step path for env ``i`` (``x_post``: its estimator
        already updated with this step's frame, :meth:`_batched_updates`)."""
        tr, t = self._tracks[i], self._timing
        delivered = t.delivery_step(frame_index) if frame_ready else None
        z = np.concatenate([self._X[i], u])
        nx = self._nx
        for s in range(count):
            x = self._AB.dot(z)
            z[:nx] = x
            k = k0 + s + 1
            if k == self._start_step and self._guess[i]:
                tr.est.reset(x0=x)
            if delivered is not None and k == delivered + 1:
                z[:nx] = self._use_frame(i, frame_index, image, k, x, x_post)
            elif k == self._commit[i]:
                z[:nx] = self._commit_inputs(i, k, x)
        self._X[i] = z[:nx]

    def _inputs(self, i: int, start: int, stop: int) -> np.ndarray:
        """Env ``i``'s inputs of steps start..stop-1, (stop - start, axes)."""
        return self._log[i, np.arange(start, stop) % self._L]

    def _period_inputs(self, i: int, j: int, k: int) -> np.ndarray:
        start = self._timing.frame_start(j)
        out = np.zeros((self._N, self._axes))
        n = min(max(k - start, 0), self._N)
        if n:
            out[:n] = self._inputs(i, start, start + n)
        return out

    def _catch_up(self, i: int, j: int, k: int) -> None:
        """Env ``i``'s estimator propagated blind over frames the env never delivered, up to j."""
        tr = self._tracks[i]
        est = tr.est
        while tr.next_frame < j:
            if est.x_prior is None:
                tr.next_frame = j
                break
            est.predict(self._period_inputs(i, tr.next_frame, k))
            tr.next_frame += 1

    def _use_frame(self, i: int, j: int, image, k: int, x, x_post=None) -> np.ndarray:
        tr, t = self._tracks[i], self._timing
        est = tr.est
        if x_post is None:
            self._catch_up(i, j, k)
            x_post = est.update(np.array(image), self._period_inputs(i, j, k))
        tr.next_frame = j + 1
        start = t.frame_start(j)
        if k < start + self._N:  # the period runs on: commit its inputs once complete
            self._commit[i], tr.commit_period = start + self._N, j
        else:
            self._commit[i] = -1
        xhat = fast_trajectory(self._lifted, x_post, self._inputs(i, start, k))[-1] if est.x_post is not None else x
        self._mark(i)
        return self._guard(i, xhat)

    def _commit_inputs(self, i: int, k: int, x) -> np.ndarray:
        tr = self._tracks[i]
        x_next = tr.est.commit_inputs(self._period_inputs(i, tr.commit_period, k))
        start = self._timing.frame_start(tr.commit_period + 1)
        self._commit[i] = -1
        if x_next is None:
            return x
        return self._guard(i, fast_trajectory(self._lifted, x_next, self._inputs(i, start, k))[-1])

    def _guard(self, i: int, xhat: np.ndarray) -> np.ndarray:
        """Never hand out a non-finite estimate or one outside the float32 range: restart
        the estimator (its start-up runs on the next frame), as the single wrapper does."""
        if np.all(np.abs(xhat) <= self._limit):
            return xhat
        tr = self._tracks[i]
        tr.est.reset()
        self._commit[i] = -1
        tr.est.diagnostics.converged = False
        tr.est.diagnostics.reinitialized = True
        tr.est.diagnostics.reason = "estimate left the observation space: estimator restarted"
        self._mark(i)
        return np.zeros(self._nx)

    def _observation(self, rows: np.ndarray | None = None):
        X = (self._X if rows is None else np.where(rows[:, None], self._X, 0.0)).astype(np.float32)
        if self._dist_index.size == 0:
            return X
        if self._flatten:
            return X[:, self._order]
        return {"plant": X[:, self._plant_index], "disturbance": X[:, self._dist_index]}

    def _mark(self, i: int) -> None:
        """Env ``i``'s estimator changed (an update, a restart): its frame and diagnostics."""
        self._used[i] = self._tracks[i].est.frame
        self._touched[i] = True

    def _info(self, info: dict) -> dict:
        info["estimate_frame"], info["_estimate_frame"] = self._used.copy(), self._every
        if self._touched.any():  # the single wrapper's info["estimator"], where it changed
            diags: dict = {}
            for i in np.flatnonzero(self._touched):
                diag = self._tracks[i].est.diagnostics.as_dict()
                diag.pop("seconds")  # wall time would make info non-deterministic
                diags = VectorEnv._add_info(self, diags, diag, int(i))
            info["estimator"], info["_estimator"] = diags, self._touched.copy()
            self._touched[:] = False
        return info

    @property
    def estimators(self) -> list[Estimator]:
        """Every env's estimator, in env order."""
        return [tr.est for tr in self._tracks]
