"""The per-env bookkeeping both estimator wrappers share: one :class:`EstimatorTrack` per env.

What a wrapper must decide for each env is written once here:

- which fast step the env is at, its estimate ``x_hat(k)`` and the inputs applied since the
  oldest period still needed (:class:`TrackArrays`, one row per env);
- which steps of an agent step hold an event (:func:`inside`): a frame used (on the step
  after its delivery step, :meth:`TrackModel.use_step`), a period's inputs committed once
  it is over, the initial guess set at the start step;
- the step-by-step causal propagation ``x_hat(k+1) = A x_hat(k) + B u(k)`` through a step
  with an event, with the estimator's current model (:class:`Propagation`: one that
  re-identifies its plant online swaps it in an update), the update with the inputs of the
  period so far (after blind predictions over frames never delivered), the re-propagation
  from the a posteriori x(j, 0) through the inputs since, the commit
  (:meth:`EstimatorTrack.steps`);
- the guard on an estimate (never hand out one outside the float32 observation: restart the
  estimator) and the diagnostics a step's ``info`` carries (:meth:`EstimatorTrack.mark`).

:class:`~estimators.wrappers.single.FastStateObservation` holds one track (a batch of one);
:class:`~estimators.wrappers.vector.VectorFastStateObservation` holds one per env, stepping
the envs without an event in one product for the whole batch and updating the estimators
whose frames arrive in the same step together (:func:`estimators.core.batch.update_many`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces

from blur_env.errors import InvalidInputError
from blur_env.validation import flag

from ..core.base import Estimator
from ..core.lifting import Lifted, fast_trajectory, held_input_map

__all__ = [
    "LIMIT",
    "EstimatorTrack",
    "Propagation",
    "TrackArrays",
    "TrackModel",
    "add_info",
    "check_camera",
    "check_estimator",
    "inside",
    "reset_options",
    "state_space",
]

#: The observation's bound: float32's largest finite value (the checkers warn on infinite bounds).
FLOAT32_MAX = float(np.finfo(np.float32).max)
#: The largest estimate handed out: room for the next steps' propagation in float32.
LIMIT = FLOAT32_MAX / 1e3
#: The reason a guarded estimate's diagnostics give.
RESTARTED = "estimate left the observation space: estimator restarted"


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


def check_estimator(estimator, env, strict: bool) -> bool:
    """Check that ``estimator`` can run on ``env`` (a ``TipTiltMirrorEnv``): its timing, axes,
    plant order and sensor shape are the env's and its plant's states fit a float32
    observation. Returns whether its camera model is the env's (:func:`check_camera`).

    Raises:
        InvalidInputError: ``estimator`` is not an :class:`~estimators.core.base.Estimator`
            or ``strict`` not a bool.
        ValueError: the timing, axes, plant order or sensor shape differ; the states do not
            fit float32; ``strict`` and the cameras differ (stray light aside).
    """
    if not isinstance(estimator, Estimator):
        raise InvalidInputError(f"estimator must be an estimators.Estimator, got {estimator!r}")
    if estimator.timing != env.timing:
        raise ValueError(f"estimator timing {estimator.timing} does not match the env's {env.timing}")
    if estimator.axes != env.axes or estimator.plant_order != env.n:
        raise ValueError(
            f"estimator state (axes={estimator.axes}, plant order {estimator.plant_order}) does not match "
            f"the env's (axes={env.axes}, n={env.n}); a larger state needs a disturbance model "
            f"(estimators.DisturbanceModel)"
        )
    if estimator.camera.shape != env.camera.shape:
        raise ValueError(f"estimator camera shape {estimator.camera.shape} does not match the env's "
                         f"{env.camera.shape}")
    # the plant's states must fit the float32 observation: its default prior says how big
    # they get (a third of the spot's room on the sensor)
    scale = float(np.sqrt(np.max(np.diag(estimator.default_P0()))))
    if not scale * 1e6 <= LIMIT:
        raise ValueError(
            f"the plant's states (about {scale:.3g} for a spot a third of the way to the "
            f"sensor's edge) do not fit a float32 observation: rescale the plant's state"
        )
    return check_camera(estimator.camera, env.camera, strict)


def reset_options(options) -> tuple[Any, dict]:
    """A wrapper's ``reset`` options split: the initial guess (``"estimate"``, None without
    one) and the rest, for the env.

    Raises:
        InvalidInputError: ``options`` is neither a mapping nor None.
    """
    if options is not None and not isinstance(options, Mapping):
        raise InvalidInputError(f"options must be a dict or None, got {options!r}")
    options = dict(options or {})
    return options.pop("estimate", None), options


def state_space(estimator: Estimator) -> spaces.Space:
    """One env's observation: ``Box((axes * n,), float32)`` of the state, or with a
    disturbance model ``Dict(plant=that Box, disturbance=Box((axes * m,)))``."""
    plant = spaces.Box(-FLOAT32_MAX, FLOAT32_MAX, shape=(len(estimator.plant_index),), dtype=np.float32)
    if estimator.disturbance_model is None:
        return plant
    m = len(estimator.disturbance_index)  # which is which: the plant's states, and the model's
    return spaces.Dict({"plant": plant,
                        "disturbance": spaces.Box(-FLOAT32_MAX, FLOAT32_MAX, shape=(m,), dtype=np.float32)})


def inside(k0, count, commit, guess, start_step: int):
    """Whether a period's commit or the initial guess falls in fast steps ``k0+1 .. k0+count``
    (elementwise over arrays of envs, or one env's numbers).

    Args:
        k0: the step each env is at.
        count: the steps it takes.
        commit: the step a pending commit is due on (-1: none).
        guess: whether an initial guess waits for the start step.
        start_step: the step the guess is set on (-1: none, the frames start at step 0).
    """
    window = (commit > k0) & (commit <= k0 + count)
    if start_step > 0:
        window = window | (guess & (start_step > k0) & (start_step <= k0 + count))
    return window


def add_info(batch: dict[str, Any], one: dict[str, Any], i: int, num_envs: int) -> dict[str, Any]:
    """Put env ``i``'s ``info`` dict ``one`` into the batched info ``batch`` as Gymnasium's
    vector envs batch infos: each key's values in an array over the envs (numbers typed by
    the first value, arrays stacked, anything else in an object array; a dict recursively)
    with its ``"_key"`` mask of the envs that have it. Returns ``batch``."""
    for key, value in one.items():
        if isinstance(value, dict):
            array = add_info(batch.get(key, {}), value, i, num_envs)
        else:
            array = batch.get(key)
            if array is None:
                if type(value) in (int, float, bool) or isinstance(value, np.number):
                    array = np.zeros(num_envs, dtype=type(value))
                elif isinstance(value, np.ndarray):
                    array = np.zeros((num_envs, *value.shape), dtype=value.dtype)
                else:
                    array = np.full(num_envs, None, dtype=object)
            array[i] = value
        mask = batch.get(f"_{key}")
        if mask is None:
            mask = np.zeros(num_envs, dtype=bool)
        mask[i] = True
        batch[key], batch[f"_{key}"] = array, mask
    return batch


class Propagation:
    """The fast steps of one model: ``[A B]`` and the held-input maps, made once each.

    A track propagates with its estimator's current model (:meth:`EstimatorTrack.follow`):
    the tracks of estimators of one model share one ``Propagation``; an estimator that
    re-identifies its plant online (:class:`~estimators.sysid.adapt.Adaptive`) swaps its
    ``lifted`` between frames, and its track then gets the new model's.

    Args:
        lifted: the estimator's lifted model (its ``A``, ``B``, ``nx``).
    """

    def __init__(self, lifted: Lifted):
        self.lifted = lifted
        self.nx = lifted.nx
        self.AB = np.hstack([lifted.A, lifted.B])
        self._held: dict[int, np.ndarray] = {}
        self._held_T: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def describes(self, lifted: Lifted) -> bool:
        """Whether ``lifted`` steps as this one does (the same object, or equal ``A`` and ``B``)."""
        return lifted is self.lifted or (np.array_equal(lifted.A, self.lifted.A)
                                         and np.array_equal(lifted.B, self.lifted.B))

    def held_map(self, count: int) -> np.ndarray:
        """``[A^M, sum_{i<M} A^i B]``: M fast steps under one held input (cached per M)."""
        M = self._held.get(count)
        if M is None:
            nx = self.nx
            M = self._held[count] = held_input_map(self.AB[:, :nx], self.AB[:, nx:], count)
        return M

    def held_map_T(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`held_map`'s two blocks transposed, ``(A^M.T, G_M.T)``, for a batch of row
        states ``X @ A^M.T + U @ G_M.T`` (cached per M)."""
        H = self._held_T.get(count)
        if H is None:
            T = self.held_map(count).T
            H = self._held_T[count] = (np.ascontiguousarray(T[: self.nx]), np.ascontiguousarray(T[self.nx :]))
        return H


class TrackModel:
    """What the tracks of one wrapper share: the estimator's timing, the observation's
    layout, the length of the input log, and the propagation of the model the tracks start
    on (each track then follows its own estimator's, :meth:`EstimatorTrack.follow`).

    Args:
        estimator: the (first) estimator: its ``timing``, ``lifted``, ``nx``, ``axes``.
        control_steps: the fast steps one agent step holds its action for (the env's).
    """

    def __init__(self, estimator: Estimator, control_steps: int):
        t = self.timing = estimator.timing
        self.frame_steps = t.frame_steps
        #: the step an initial guess is set on (-1: at the reset, the frames start at step 0)
        self.start_step = t.start_step if t.start_step > 0 else -1
        self.nx, self.axes = estimator.nx, estimator.axes
        #: the propagation of the estimators' model at the start (the wrapper checks they share it)
        self.propagation = Propagation(estimator.lifted)
        self.plain = estimator.disturbance_model is None
        self.plant_index, self.disturbance_index = estimator.plant_index, estimator.disturbance_index
        #: steps of inputs the log holds: from the start of the oldest period still needed (a
        #: frame's, until it is used after its exposure and read-out, or a pending commit's)
        #: through the agent step's last
        self.log_steps = t.frame_steps * (t.readout_steps // t.frame_steps + 3) + control_steps
        self.control_steps = control_steps

    def use_step(self, j: int) -> int:
        """The step k on which frame j is used, x_hat(k) the first estimate to include it: the
        one after its delivery step (the wrapper sees a frame only through the env's
        observation of that step)."""
        return self.timing.delivery_step(j) + 1

    def observation(self, x: np.ndarray, order: np.ndarray | None = None):
        """The observation of estimates ``x`` ((nx,) or (envs, nx)): float32, as
        :func:`state_space` lays it out (``order``: the flattened Dict's state indices)."""
        x = x.astype(np.float32)
        if self.plain:
            return x
        if order is not None:
            return x[..., order]
        return {"plant": x[..., self.plant_index], "disturbance": x[..., self.disturbance_index]}


class TrackArrays:
    """What every step reads of every env's track, one row per env, so that a batch steps
    all its envs with array operations. ``xu`` and ``log`` are never replaced (a track keeps
    views of its rows); the others may be, a batch's step writing them whole.

    Attributes:
        xu: (envs, nx + axes) each env's ``[x_hat(k); u]``, what ``[A B]`` multiplies: the
            estimate, then the last input of the step-by-step path.
        k: (envs,) the fast step each env is at.
        commit: (envs,) the step a pending period's inputs commit on (-1: none).
        guess: (envs,) whether an initial guess waits to be set at the start step.
        used: (envs,) the last frame each estimator used (-1 before one).
        touched: (envs,) whether an estimator updated or restarted since the last info.
        log: (envs, log_steps, axes) the inputs applied, a ring: u(k) at ``k % log_steps``.
        moved: whether a track took another model's propagation since the wrapper last
            grouped its envs by model (:meth:`EstimatorTrack.follow`).
    """

    def __init__(self, num_envs: int, model: TrackModel):
        self.nx = model.nx
        self.xu = np.zeros((num_envs, model.nx + model.axes))
        self.k = np.zeros(num_envs, dtype=np.int64)
        self.commit = np.full(num_envs, -1, dtype=np.int64)
        self.guess = np.zeros(num_envs, dtype=bool)
        self.used = np.full(num_envs, -1, dtype=np.int64)
        self.touched = np.zeros(num_envs, dtype=bool)
        self.log = np.zeros((num_envs, model.log_steps, model.axes))
        self.moved = False

    @property
    def x(self) -> np.ndarray:
        """(envs, nx) the estimates x_hat(k): a view of ``xu``."""
        return self.xu[:, : self.nx]


class EstimatorTrack:
    """One env's estimator and its bookkeeping: the period and frame it is at, the inputs of
    the period so far, when a frame is used and a period committed, the guard on the
    estimate, the causal propagation and the diagnostics (module docstring).

    The track's state every step reads is its row ``index`` of ``rows``; the rest (the next
    frame to use, the period a commit is pending for, the diagnostics, the propagation of
    its estimator's current model) is its own.

    Args:
        estimator: this env's estimator (its model the ``model``'s).
        model: what the wrapper's tracks share.
        rows: the arrays of the wrapper's tracks.
        index: this track's row.
    """

    def __init__(self, estimator: Estimator, model: TrackModel, rows: TrackArrays, index: int):
        self.estimator = estimator
        self.model = model
        self.rows = rows
        self.index = index
        self.next_frame = 0  # the next frame the estimator takes (frames before it: used or predicted)
        self.commit_period = -1  # the period whose inputs commit on rows.commit[index]
        #: the estimator's diagnostics as ``info["estimator"]`` gives them (its last update's,
        #: a restart's), without the wall time, which would make info non-deterministic
        self.diagnostics: dict = {}
        self.frame = -1  #: the last frame the estimator used (-1 before one), as rows.used[index]
        #: the propagation of the estimator's model (the wrapper's shared one while it is that)
        self.propagation = model.propagation
        self._lifted = estimator.lifted  # the estimator's model the propagation was last checked against
        self._z = rows.xu[index]  # [x_hat(k); u]: this env's row, a view
        self._log = rows.log[index]
        # the model's numbers every step reads, as plain attributes (fixed with the model)
        self._nx, self._log_steps, self._start_step = model.nx, model.log_steps, model.start_step
        # the row's two parts as views made once: writing into a whole view (``v[...] = ``)
        # skips the slicing a ``z[:nx] = `` does on every step
        self._zx, self._zu = self._z[: model.nx], self._z[model.nx :]

    @property
    def x(self) -> np.ndarray:
        """(nx,) the estimate x_hat(k): a view of this env's row."""
        return self._z[: self.model.nx]

    def follow(self) -> Propagation:
        """The propagation of the estimator's current model: an estimator that re-identifies
        its plant online (:class:`~estimators.sysid.adapt.Adaptive`) swaps its ``lifted``
        in an update, and ``x_hat(k+1) = A x_hat(k) + B u(k)`` goes on with the new ``A``
        and ``B`` from there (a new :class:`Propagation`, ``rows.moved`` set, where they are
        not the current one's).

        Returns:
            The :class:`Propagation` of the estimator's ``lifted`` (this track's, kept).
        """
        lifted = self.estimator.lifted
        if lifted is not self._lifted:
            self._lifted = lifted
            if not self.propagation.describes(lifted):
                self.propagation = Propagation(lifted)
                self.rows.moved = True
        return self.propagation

    # the episode ---------------------------------------------------------------------------
    def check_guess(self, guess) -> np.ndarray:
        """An initial guess of x(0) checked: a state of this estimator inside the float32 range.

        Raises:
            InvalidInputError: the guess is not real numbers.
            ValueError: its shape is wrong, it is not finite, or outside the float32 range.
        """
        x = self.estimator.check_state("estimate", guess)
        if not np.all(np.abs(x) <= LIMIT):
            raise ValueError(f"estimate must fit the float32 observation (|x| <= {LIMIT:.3g}), got {x.tolist()}")
        return x

    def reset(self, guess: np.ndarray | None = None) -> None:
        """Start an episode at step 0 from ``guess`` (checked, :meth:`check_guess`; None: the
        prior mean, zero, and the estimator's own start-up on the first frame). The guess
        is the estimator's x(0) at once when the frames start at step 0, else at the start step."""
        r, i = self.rows, self.index
        self._z[: self.model.nx] = 0.0 if guess is None else guess
        r.k[i] = 0
        r.commit[i] = -1
        r.guess[i] = guess is not None
        self.next_frame, self.commit_period = 0, -1
        given = guess is not None and self.model.timing.start_step == 0
        self.estimator.reset(x0=self._z[: self.model.nx].copy() if given else None)
        self.follow()
        self.mark()

    # a step --------------------------------------------------------------------------------
    def advance_to(self, k_new: int, u, frame: int | None, image) -> None:
        """The env's fast steps up to ``k_new`` (more than one with ``control_steps > 1``)
        under the held input ``u``: logged, then one product ``[A^M G_M] [x_hat; u]`` (one
        step: ``[A B] [x_hat; u]``) when nothing happens inside, else :meth:`steps`.

        Args:
            k_new: the step the env is at now.
            u: (axes,) the input applied on each step.
            frame: the frame the env delivered in them (None: none).
            image: that frame (read only when one is delivered).
        """
        r, i = self.rows, self.index
        # the estimator's model, should it have swapped it (:meth:`follow`; most steps it has not)
        prop = self.propagation if self.estimator.lifted is self._lifted else self.follow()
        k0 = r.k.item(i)
        count = k_new - k0
        if count == 1:
            self._log[k0 % self._log_steps] = u
            if frame is None and k_new != r.commit.item(i) and not (k_new == self._start_step and r.guess.item(i)):
                # the usual step, no event in it: :meth:`steps`' one product, without its loop
                self._zu[...] = u
                self._zx[...] = prop.AB.dot(self._z)
                r.k[i] = k_new
                return
        m = self.model
        if count != 1:
            self._log[np.arange(k0, k_new) % m.log_steps] = u
        if count > 1 and frame is None and not inside(k0, count, r.commit[i], r.guess[i], m.start_step):
            z = self._z
            z[m.nx :] = u
            z[: m.nx] = prop.held_map(count).dot(z)
        else:
            self.steps(k0, count, u, frame, image)
        r.k[i] = k_new

    def steps(self, k0: int, count: int, u, frame: int | None, image, x_post=None) -> None:
        """Fast steps ``k0+1 .. k0+count`` one by one, each ``x_hat <- [A B] [x_hat; u]``: the
        guess set at the start step, the frame used on :meth:`TrackModel.use_step`, the
        pending period's inputs committed on its end (the inputs already logged).

        Args:
            k0: the step the env was at.
            count: the steps it took.
            u: (axes,) the held input.
            frame: the frame delivered in them (None: none).
            image: that frame (read only when one is delivered).
            x_post: the estimator's a posteriori x(j, 0) when it was already updated with
                this step's frame (a batch's update, :func:`estimators.core.batch.update_many`).
        """
        m, r, i = self.model, self.rows, self.index
        use = -1 if frame is None else m.use_step(frame)
        # a batch's update (x_post given) has already run, and may have swapped the model:
        # the steps before the frame's go on with the model they started on, as in one env
        nx, AB, start = m.nx, (self.propagation if x_post is not None else self.follow()).AB, m.start_step
        commit = r.commit.item(i)  # read once: most calls are one step of no event
        z = self._z
        z[nx:] = u
        for k in range(k0 + 1, k0 + count + 1):
            x = AB.dot(z)
            z[:nx] = x
            if k == start and r.guess[i]:
                self.estimator.reset(x0=x)
            if k == use:
                z[:nx] = self.use_frame(frame, image, k, x, x_post)
                commit = r.commit.item(i)  # the frame's period commits at its end, maybe in this step
                AB = self.follow().AB  # the update may have swapped the estimator's model
            elif k == commit:
                z[:nx] = self.commit(k, x)
                commit = -1

    # the events ----------------------------------------------------------------------------
    def inputs(self, start: int, stop: int) -> np.ndarray:
        """The inputs of steps ``start .. stop-1`` (none after the agent step's last), (stop - start, axes).

        Raises:
            RuntimeError: they are no longer logged: the env skipped frames for periods (the
                log holds the inputs of every step a frame or a commit of an env that
                delivers every frame needs).
        """
        m = self.model
        L = m.log_steps
        # the agent step logged its inputs through step k0 + control_steps - 1 at most, over
        # the oldest ones: the log holds every step from k0 + control_steps - L on
        if start < self.rows.k.item(self.index) + m.control_steps - L:
            raise RuntimeError(f"the inputs of steps {start}..{stop - 1} are no longer logged "
                               f"(the log holds {L} steps): did the env skip frames?")
        return self._log[np.arange(start, stop) % L]

    def period_inputs(self, j: int, k: int) -> np.ndarray:
        """The (N, axes) inputs of period j applied before step k (zeros after them)."""
        N = self.model.frame_steps
        start = self.model.timing.frame_start(j)
        out = np.zeros((N, self.model.axes))
        n = min(max(k - start, 0), N)
        if n:
            out[:n] = self.inputs(start, start + n)
        return out

    def update_inputs(self, j: int, k: int) -> np.ndarray:
        """What the update with frame j at step k takes, the inputs of period j so far, after
        the estimator predicted blind over any frame the env never delivered before j."""
        est = self.estimator
        while self.next_frame < j:
            if est.x_next is None:  # nothing to propagate: the start-up is still waiting
                self.next_frame = j
                break
            est.predict(self.period_inputs(self.next_frame, k))
            self.next_frame += 1
        return self.period_inputs(j, k)

    def use_frame(self, j: int, image, k: int, x: np.ndarray, x_post=None) -> np.ndarray:
        """Update with frame j at step k (unless ``x_post`` says it was) and return the
        estimate of step k: the a posteriori x(j, 0) propagated through every input since
        the period began (``x``, the open-loop one, while the start-up waits for a spot),
        guarded. A period still running commits its inputs once it is complete."""
        est, m, r, i = self.estimator, self.model, self.rows, self.index
        if x_post is None:
            x_post = est.update(image, self.update_inputs(j, k))
        self.next_frame = j + 1
        start = m.timing.frame_start(j)
        if k < start + m.frame_steps:  # the period runs on: commit its inputs once complete
            r.commit[i], self.commit_period = start + m.frame_steps, j
        else:
            r.commit[i] = -1
        if est.x_post is not None:  # re-propagated from x(j, 0) through the inputs since
            x = fast_trajectory(est.lifted, x_post, self.inputs(start, k))[-1]
        self.mark()
        return self.guard(x)

    def commit(self, k: int, x: np.ndarray) -> np.ndarray:
        """Commit the pending period's full inputs at step k (its end) and return the estimate
        of step k from the estimator's moved x(j+1, 0) (``x`` while it has none), guarded."""
        r, i = self.rows, self.index
        x_next = self.estimator.commit_inputs(self.period_inputs(self.commit_period, k))
        r.commit[i] = -1
        if x_next is None:
            return x
        start = self.model.timing.frame_start(self.commit_period + 1)
        return self.guard(fast_trajectory(self.estimator.lifted, x_next, self.inputs(start, k))[-1])

    def guard(self, x: np.ndarray) -> np.ndarray:
        """``x``, or where it is not finite or outside the float32 observation, zero: the
        estimator restarted (its start-up runs on the next frame) and its diagnostics say so."""
        if np.all(np.abs(x) <= LIMIT):
            return x
        est = self.estimator
        est.reset()
        self.rows.commit[self.index] = -1  # nothing left to commit to
        est.diagnostics.converged = False
        est.diagnostics.reinitialized = True
        est.diagnostics.reason = RESTARTED
        self.mark()
        return np.zeros(self.model.nx)

    def mark(self) -> None:
        """The estimator changed (an update, a restart): keep its diagnostics and frame for info."""
        est = self.estimator
        diag = est.diagnostics.as_dict()
        diag.pop("seconds")  # wall time would make info non-deterministic; see the estimator's
        self.diagnostics = diag
        self.frame = self.rows.used[self.index] = est.frame
        self.rows.touched[self.index] = True
