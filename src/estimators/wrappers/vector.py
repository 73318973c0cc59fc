"""``VectorFastStateObservation``: the fast-rate state estimate of every env of a batch.

The batched counterpart of :class:`~estimators.wrappers.single.FastStateObservation` over
:class:`blur_env.vector.TipTiltMirrorVectorEnv`: each env has its own estimator and its own
:class:`~estimators.wrappers.bookkeeping.EstimatorTrack`, the bookkeeping the single wrapper
holds one of (frames used on the step after the one that delivers them, the estimate
re-propagated from the a posteriori x(j, 0) through the inputs since, a period's inputs
committed once it is over, the initial guess set at the start step, a restart when the
estimate leaves the float32 range). The tracks keep what every step reads in shared arrays
(:class:`~estimators.wrappers.bookkeeping.TrackArrays`), so that what every env does on
every step, propagating ``x_hat <- A^M x_hat + G_M u`` under the held input and logging the
input, is one product and one write for the whole batch; only envs with an event in the
step (a frame, a commit, the start step) take their track's step-by-step path. Each env
propagates with its estimator's current model (an :class:`~estimators.sysid.adapt.Adaptive`
swaps its plant in an update, :meth:`~estimators.wrappers.bookkeeping.EstimatorTrack.follow`):
while the estimators share one model the product is the batch's one matrix product, and
once theirs differ a batched product of each env's own maps. The
estimators of the envs whose frames arrive in the same step update together
(:func:`estimators.core.batch.update_many`: the moment estimators' corrections as stacked
arrays, the IBEs' fits, tracked, start-up and contest, as vectorized Gauss-Newton solves, on
``solve_threads`` threads).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorWrapper
from gymnasium.vector.utils import batch_space

from blur_env.errors import InvalidInputError
from blur_env.threads import thread_count
from blur_env.vector import TipTiltMirrorVectorEnv

from ..core.base import Estimator
from ..core.batch import update_many
from .bookkeeping import (
    EstimatorTrack,
    TrackArrays,
    TrackModel,
    add_info,
    check_estimator,
    inside,
    reset_options,
    state_space,
)

__all__ = ["VectorFastStateObservation"]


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
        ValueError: ``solve_threads`` is outside [1, 64]; an estimator's timing, axes, plant
            order or sensor shape differ from the env's, its states do not fit float32, or
            the estimators' plant models (lifted ``A``, ``B``) differ from one another.
    """

    def __init__(self, env: gym.vector.VectorEnv, estimator: Estimator | Callable[[], Estimator], *,
                 flatten: bool = False, strict: bool = False, solve_threads: int | str = "auto"):
        super().__init__(env)
        self.solve_threads = thread_count("solve_threads", solve_threads)
        base = env.unwrapped
        if not isinstance(base, TipTiltMirrorVectorEnv):
            raise InvalidInputError(f"VectorFastStateObservation needs a TipTiltMirrorVectorEnv, got {env!r}")
        single = base.env
        ests = self._make_estimators(estimator)
        #: whether every estimator's camera model is the env's, stray light aside
        self.camera_matches = all([check_estimator(est, single, strict) for est in ests])
        est = ests[0]
        for other in ests[1:]:  # the batch propagates every estimate with one model
            if other.lifted is not est.lifted and not (np.array_equal(other.lifted.A, est.lifted.A)
                                                       and np.array_equal(other.lifted.B, est.lifted.B)):
                raise ValueError("every env's estimator must have the same plant model (lifted A and B): "
                                 f"{other!r} differs from {est!r}")
        self.single_observation_space = state_space(est)
        # flattened as gymnasium.spaces.flatten does the single Dict (its keys' order)
        if not isinstance(flatten, (bool, np.bool_)):
            raise InvalidInputError(f"flatten must be True or False, got {flatten!r}")
        self._order = None
        if flatten and isinstance(self.single_observation_space, spaces.Dict):
            order = {"plant": est.plant_index, "disturbance": est.disturbance_index}
            self._order = np.concatenate([order[key] for key in self.single_observation_space.spaces])
            self.single_observation_space = spaces.flatten_space(self.single_observation_space)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        # the bookkeeping (estimators.wrappers.bookkeeping): one track per env, their arrays shared
        self._model = model = TrackModel(est, single.control_steps)
        self._rows = rows = TrackArrays(self.num_envs, model)
        self._tracks = [EstimatorTrack(e, model, rows, i) for i, e in enumerate(ests)]
        self._envs = np.arange(self.num_envs)
        self._groups: tuple[list, np.ndarray] | None = None  # the envs' models (:meth:`_models`)
        self._stacks: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._ended = np.zeros(self.num_envs, dtype=bool)
        self._same_step = base.metadata.get("autoreset_mode") is AutoresetMode.SAME_STEP
        self._every = np.ones(self.num_envs, dtype=bool)  # the estimate's info mask, read-only as the env's
        self._every.flags.writeable = False

    def _make_estimators(self, estimator) -> list[Estimator]:
        """One estimator per env: copies of ``estimator``, or what the factory gives."""
        if isinstance(estimator, Estimator):
            # copies share the (frozen) camera: estimators of one camera batch their solves
            return [copy.deepcopy(estimator, {id(estimator.camera): estimator.camera}) for _ in range(self.num_envs)]
        if not callable(estimator):
            raise InvalidInputError(f"estimator must be an Estimator or a callable returning one, got {estimator!r}")
        ests = []
        for _ in range(self.num_envs):
            est = estimator()
            if not isinstance(est, Estimator):
                raise InvalidInputError(f"estimator must give an estimators.Estimator, got {est!r}")
            ests.append(est)
        return ests

    # gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed=None, options: dict | None = None):
        guess, options = reset_options(options)
        unknown = sorted(str(k) for k in options if k != "state")
        if unknown:  # named here: the env knows only its own
            raise ValueError(f"reset options: unknown key(s) {unknown!r}; known: ['estimate', 'state']")
        B = self.num_envs
        guesses = [None] * B
        if guess is not None:  # every env's guess checked before anything is reset
            if isinstance(guess, (str, bytes, Mapping)) or np.ndim(guess) < 1 or len(guess) != B:
                raise ValueError(f"estimate must be one state per env, ({B}, {self._model.nx}), got {guess!r}")
            guesses = [tr.check_guess(row) for tr, row in zip(self._tracks, guess)]
        obs, info = self.env.reset(seed=seed, options=options or None)
        self._ended[:] = False
        for tr, x0 in zip(self._tracks, guesses):
            tr.reset(x0)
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
            self._restart(idx)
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
            self._tracks[i].reset()

    def _log_inputs(self, k0: np.ndarray, count: np.ndarray, u: np.ndarray, M: int, least: int) -> None:
        """Every env's held input on each of its ``count`` steps (at most ``M``, at least
        ``least``), into the tracks' input log (a loop over time where the counts differ,
        never over envs)."""
        log, L = self._rows.log, self._model.log_steps
        if least == M:  # the usual step: every env stepped M times, one write
            if M == 1:
                log[self._envs, k0 % L] = u
            else:
                log[self._envs[:, None], (k0[:, None] + np.arange(M)) % L] = u[:, None, :]
        else:
            for s in range(M):
                sel = count > s
                log[sel, (k0[sel] + s) % L] = u[sel]

    def _advance(self, k_new, u, frame_ready, frame_index, images, rows: np.ndarray) -> None:
        """Envs ``rows`` stepped from their step to ``k_new`` under inputs ``u``: every env
        without an event in the step (:func:`~estimators.wrappers.bookkeeping.inside`)
        propagated with one held-input map per step count; the others by their tracks'
        step-by-step path (:meth:`~estimators.wrappers.bookkeeping.EstimatorTrack.steps`),
        after the batched updates of the frames that arrive."""
        r = self._rows
        k0 = r.k
        count = np.where(rows, k_new - k0, 0)
        M, least = int(count.max()), int(count.min())
        if M == 0:
            return
        self._log_inputs(k0, count, u, M, least)
        event = rows & (frame_ready | inside(k0, count, r.commit, r.guess, self._model.start_step))
        any_event = bool(event.any())
        models, _ = self._models()
        if least == M and not any_event and len(models) == 1:  # the usual step: one held map for all envs
            X = r.x
            Ax, Bu = models[0].held_map_T(M)
            np.add(X @ Ax, u @ Bu, out=X)
        else:
            X, plain = r.x, rows & ~event & (count > 0)
            for c in np.unique(count[plain]):  # the envs' step counts
                sel = plain & (count == c)
                X[sel] = self._held(int(c), X[sel], u[sel], sel)
        if any_event:
            updated = self._batched_updates(event & frame_ready, k0, count, frame_index, images)
            for i in np.flatnonzero(event):
                frame = int(frame_index[i]) if frame_ready[i] else None
                self._tracks[i].steps(int(k0[i]), int(count[i]), u[i], frame, images[i], updated.get(i))
        r.k = np.where(rows, k_new, k0)

    def _models(self) -> tuple[list, np.ndarray]:
        """The distinct propagations of the envs' estimators' current models and each env's
        index into them (regrouped only after a track took another model: ``rows.moved``)."""
        r = self._rows
        if self._groups is None or r.moved:
            models, place, index = [], {}, []
            for tr in self._tracks:  # envs, once per change of model, not per step
                key = id(tr.propagation)
                if key not in place:
                    place[key] = len(models)
                    models.append(tr.propagation)
                index.append(place[key])
            self._groups, self._stacks = (models, np.array(index)), {}
            r.moved = False
        return self._groups

    def _held(self, count: int, X: np.ndarray, u: np.ndarray, sel: np.ndarray) -> np.ndarray:
        """``X A^M.T + u G_M.T`` of the envs ``sel`` (rows ``X``, ``u``), each env's held-input
        maps of ``count`` steps its own model's: one product when they share one model,
        else a batched product of the envs' stacked maps (made once per model change)."""
        models, index = self._models()
        if len(models) == 1:
            Ax, Bu = models[0].held_map_T(count)
            return X @ Ax + u @ Bu
        stack = self._stacks.get(count)
        if stack is None:  # per model, then gathered per env
            maps = [m.held_map_T(count) for m in models]
            stack = self._stacks[count] = (np.stack([a for a, _ in maps])[index], np.stack([b for _, b in maps])[index])
        Ax, Bu = stack[0][sel], stack[1][sel]
        return np.matmul(X[:, None, :], Ax)[:, 0] + np.matmul(u[:, None, :], Bu)[:, 0]

    def _batched_updates(self, ready: np.ndarray, k0, count, frame_index, images) -> dict[int, np.ndarray]:
        """The estimators of envs whose frame arrives in this step, updated together
        (:func:`~estimators.core.batch.update_many`: the IBEs' tracked fits as one batch) before
        their step-by-step paths run; their a posteriori x(j, 0) by env. An env whose step
        also holds a commit or its initial guess keeps the order of the step-by-step path
        (its update runs there)."""
        if not ready.any():  # most steps
            return {}
        r, model = self._rows, self._model
        idx = [int(i) for i in np.flatnonzero(ready & ~inside(k0, count, r.commit, r.guess, model.start_step))]
        k_use = {i: model.use_step(int(frame_index[i])) for i in idx}
        idx = [i for i in idx if k0[i] < k_use[i] <= k0[i] + count[i]]
        if len(idx) < 2:
            return {}
        inputs = [self._tracks[i].update_inputs(int(frame_index[i]), k_use[i]) for i in idx]
        x_post = update_many([self._tracks[i].estimator for i in idx], [np.array(images[i]) for i in idx], inputs,
                             threads=self.solve_threads)
        return dict(zip(idx, x_post))

    def _observation(self, rows: np.ndarray | None = None):
        X = self._rows.x if rows is None else np.where(rows[:, None], self._rows.x, 0.0)
        return self._model.observation(X, self._order)

    def _info(self, info: dict) -> dict:
        r = self._rows
        info["estimate_frame"], info["_estimate_frame"] = r.used.copy(), self._every
        if r.touched.any():  # the single wrapper's info["estimator"], where it changed
            diags: dict = {}
            for i in np.flatnonzero(r.touched):
                diags = add_info(diags, self._tracks[i].diagnostics, int(i), self.num_envs)
            info["estimator"], info["_estimator"] = diags, r.touched.copy()
            r.touched[:] = False
        return info

    @property
    def estimators(self) -> list[Estimator]:
        """Every env's estimator, in env order."""
        return [tr.estimator for tr in self._tracks]
