"""A natively batched ``TipTiltMirror-v0``: ``num_envs`` mirrors stepped by one matrix product.

:class:`TipTiltMirrorVectorEnv` has the single env's physics and semantics (the same
model, camera, disturbance, reward, exit penalty, observation and info) with its state
held in arrays over a leading env axis. Each fast step is one product
``[x(k+1); y(k)] = [x(k); u(k); w(k)] M^T`` for the whole batch and a handful of array
operations; a held action of ``control_steps = M`` fast steps in which nothing happens
(no exposure ends, no frame arrives, no disturbance block is drawn) is one product with
the M-step map. Per-env Python work happens only where each env's own random stream is
drawn (an exposure's noise, a disturbance block every frame period, a reset), so the same
seeds give the same flags and frames as the single env, env by env (with an ADC, count for
count), and its trajectories and rewards to rounding (one product for the batch, not one
per env). A camera whose stray light changes (:class:`~blur_env.stray.Changing`) gives each
env's frame the light of that env's own frame index and exposure start, as the single env
does: envs that restarted at different times see different frames' light on the same step.

Sub-env ``i`` seeded ``s`` (``reset(seed=s0)`` seeds env ``i`` with ``s0 + i``, as
Gymnasium's sync vector env does) draws exactly what ``TipTiltMirror-v0`` reset with seed
``s`` draws. Episodes end per env; the env restarts on its next step (Gymnasium's
next-step autoreset): that step returns its reset observation, reward 0 and no flags, and
ignores its action. With ``autoreset_mode="SameStep"`` an env that ends restarts within
that step instead: the step returns its reset observation, and its last observation and
info in ``info["final_obs"]`` and ``info["final_info"]``, laid out as Gymnasium's sync
vector env lays them out: the observations an object array with one per ended env (None
for the others), the infos batched with each key's mask (the ended envs);
``info["_final_obs"]`` says which envs ended. Every info key has its ``"_key"`` mask.

The observation's ``"image"`` is a read-only view of the batch's frame buffer (no copy of
the whole batch per step): it changes in place when an env's next frame arrives or the env
restarts (its frame cleared, the next-step autoreset's step included), so copy
it to keep a frame.

The step's decisions (inputs, exposures, rewards, the exit, truncation, the observation's
phase) are the single env's own: both call the methods of their shared
:class:`~blur_env.step_model.StepModel` (``env.step_model``), the batch on arrays.
:class:`blur_env.sb3.SB3VecEnvAdapter` hands the batch to stable-baselines3 as its ``VecEnv``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .disturbance import used_up
from .env import TipTiltMirrorEnv, reset_options, spec_with_length
from .errors import InvalidInputError, InvalidValueError
from .noise import apply_noise
from .picture import frame_picture
from .step_model import StepModel
from .threads import shared_pool, thread_count
from .validation import integer

__all__ = ["MAX_ENVS", "TipTiltMirrorVectorEnv"]

#: The largest batch (memory grows linearly: two frames per env, ~13 kB on the row sensor).
MAX_ENVS = 1_000_000
#: The threads' parts of a capture (:meth:`TipTiltMirrorVectorEnv._capture`) are whole
#: multiples of this many frames.
CAPTURE_CHUNK = 4
#: Fewest frames a capture splits across threads (below this the pool's overhead wins).
THREADED_CAPTURE_MIN = 4 * CAPTURE_CHUNK
_NEVER = np.iinfo(np.int64).max
_INFO_MASKS = ("_state", "_output", "_input", "_frame_index", "_frame_ready", "_step")


@dataclass
class _StepTotals:
    """A batch step's results, accumulated over the held action's fast steps (per env)."""

    reward: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    new_frame: np.ndarray
    y: np.ndarray  # the last fast step's output (y(0) for an env that restarted)


class TipTiltMirrorVectorEnv(VectorEnv):
    """``num_envs`` copies of :class:`~blur_env.env.TipTiltMirrorEnv`, batched (module docstring).

    Args:
        num_envs: how many mirrors (>= 1).
        render_mode: None or ``"rgb_array"`` (``render()`` returns one picture per env).
        max_episode_steps: truncate each env after this many of its steps (what
            ``gymnasium.make_vec`` passes for a registered id that has it; None: the env's
            own truncation at ``max_frames``).
        autoreset_mode: ``"NextStep"`` (Gymnasium's default) or ``"SameStep"`` (module
            docstring; what :class:`blur_env.sb3.SB3VecEnvAdapter` uses).
        capture_threads: threads that render and draw the frames of a step on which many
            exposures end (at least :data:`THREADED_CAPTURE_MIN`), each env's frame from
            its own stream as before, so the frames are the same whatever the count.
            ``"auto"`` (default): the cores this process may use, at most 4; 1: none.
        **kwargs: the single env's arguments (``plant``, ``timing``, ``camera``, ``axes``,
            ``disturbance``, ``max_frames``, ``control_steps``, ...), validated by it.

    Raises:
        InvalidInputError, ValueError: as the single env, and for ``num_envs``,
            ``render_mode``, ``max_episode_steps`` or ``capture_threads``.
    """

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, render_mode: str | None = None, max_episode_steps: int | None = None,
                 autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP, capture_threads: int | str = "auto",
                 **kwargs):
        self.num_envs = integer("num_envs", num_envs, 1, MAX_ENVS)
        self.capture_threads = thread_count("capture_threads", capture_threads)
        # each info key's mask, as Gymnasium's vector envs give it: every env has every key on
        # every step, so one read-only set serves all steps (none is a new array per step)
        every = np.ones(self.num_envs, dtype=bool)
        every.flags.writeable = False
        self._masks = dict.fromkeys(_INFO_MASKS, every)
        if not isinstance(autoreset_mode, (str, AutoresetMode)):
            raise InvalidInputError(f"autoreset_mode must be 'NextStep' or 'SameStep', got {autoreset_mode!r}",
                                    "autoreset_mode")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            mode = None
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise InvalidValueError(f"autoreset_mode must be 'NextStep' or 'SameStep', got {autoreset_mode!r}",
                                    "autoreset_mode")
        if render_mode is not None and not isinstance(render_mode, str):
            raise InvalidInputError(f"render_mode must be None or 'rgb_array', got {render_mode!r}", "render_mode")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise InvalidValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}", "render_mode")
        self.render_mode = render_mode
        self.max_episode_steps = None if max_episode_steps is None else integer(
            "max_episode_steps", max_episode_steps, 1)
        # the single env validates and builds the model, its matrices and constants; it is
        # never stepped
        self.env = env = TipTiltMirrorEnv(**kwargs)
        #: agent steps per episode, each env's: the single env's own length (``max_frames``)
        #: or ``max_episode_steps`` where that is shorter (None: neither); ``spec`` reports it
        self.episode_steps = min((s for s in (env.episode_steps, self.max_episode_steps) if s is not None),
                                 default=None)
        self.metadata = {**self.metadata, "render_fps": env.metadata["render_fps"], "autoreset_mode": mode}
        self.single_observation_space = env.observation_space
        self.single_action_space = env.action_space
        self.observation_space = batch_space(env.observation_space, self.num_envs)
        self.action_space = batch_space(env.action_space, self.num_envs)
        B, model, (H, W) = self.num_envs, env.step_model, env.camera.shape
        self._model = model
        self._MT = np.ascontiguousarray(model.M.T)  # the batch's product: Z M^T, rows of [x; u; w]
        N, Ne = model.frame_steps, model.exposure_steps
        self._ring = model.readout_steps // N + 1  # frames read out at once, at most
        # per-env state, sized once
        self._Z = np.zeros((B, model.nz))
        self._k = np.zeros(B, dtype=np.int64)
        self._elapsed = np.zeros(B, dtype=np.int64)
        self._frames = np.zeros((B, H, W), dtype=np.float32)
        self._frame_index = np.full(B, -1, dtype=np.int64)
        self._paths = np.zeros((B, Ne, 2))
        self._exposure = np.zeros((B, Ne, model.axes))
        self._pend_step = np.full((B, self._ring), _NEVER, dtype=np.int64)
        self._pend_index = np.zeros((B, self._ring), dtype=np.int64)
        self._pend_img = np.zeros((B, self._ring, H, W), dtype=np.float32)
        self._pend_path = np.zeros((B, self._ring, Ne, 2))
        self._next_delivery = _NEVER  # the earliest pending read-out's step
        self._w = np.zeros((B, N, model.axes))
        self._w_pos = np.full(B, N, dtype=np.int64)  # exhausted: drawn on the first step
        self._dist_state: list = [None] * B
        self._rngs: list[np.random.Generator | None] = [None] * B
        self._autoreset = np.zeros(B, dtype=bool)
        self._started = False
        self._TT = self._block_map()

    @property
    def step_model(self) -> StepModel:
        """The frozen step model every env of the batch runs on: the single env's
        (``self.env.step_model``), the very same object."""
        return self._model

    @property
    def spec(self) -> EnvSpec | None:
        """The batch's ``EnvSpec`` (``gymnasium.make_vec`` sets it), whose
        ``max_episode_steps`` is :attr:`episode_steps`, each env's real episode length in
        agent steps (as :attr:`TipTiltMirrorEnv.spec <blur_env.env.TipTiltMirrorEnv.spec>`)."""
        return self.__dict__.get("_spec")

    @spec.setter
    def spec(self, value: EnvSpec | None) -> None:
        self.__dict__["_spec"] = spec_with_length(value, getattr(self, "episode_steps", None))

    # gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | list | None = None, options: dict | None = None):
        """Reset every env.

        Args:
            seed: None (each env keeps its stream), an integer ``s`` (env ``i`` gets
                ``s + i``) or a list (tuple, 1-D array) of ``num_envs`` integers or Nones.
            options: None or a dict; ``"state"``: x(0) for every env, (num_envs, nx).

        Returns:
            ``(observation, info)``, batched.

        Raises:
            InvalidInputError: a seed or ``options`` of the wrong kind.
            ValueError: a negative seed, a seed list of the wrong length, an unknown option
                or a bad state (as the single env).
        """
        B, nx = self.num_envs, self._model.nx
        seeds = self._seeds(seed)
        options = reset_options(options, "X0")
        states = options.get("state")
        if states is not None:  # every row checked before anything changes
            if isinstance(states, (str, bytes, Mapping)) or not hasattr(states, "__len__") or len(states) != B:
                raise InvalidValueError(f"options['state'] must hold one state per env, ({B}, {nx}), got {states!r}",
                                        "options['state']")
            states = np.stack([self.env.check_state(row) for row in states])
        for i in range(B):
            if seeds[i] is not None or self._rngs[i] is None:
                self._rngs[i], _ = seeding.np_random(seeds[i])
        self._reset_envs(np.arange(B), states)
        self._started = True
        self._autoreset[:] = False
        obs = self._observation(np.zeros(B, dtype=bool))
        info = self._info(self._Z[:, :nx] @ self._model.C.T, np.zeros((B, self._model.axes)), np.zeros(B, dtype=bool))
        return obs, info

    def _seeds(self, seed) -> list:
        """``reset``'s seed as one seed (or None) per env."""
        B = self.num_envs
        if seed is None:
            return [None] * B
        if isinstance(seed, (list, tuple)) or (isinstance(seed, np.ndarray) and seed.ndim == 1):
            seed = list(seed)
            if len(seed) != B:
                raise InvalidValueError(f"seed: a list needs {B} seeds (one per env), got {len(seed)}", "seed")
            return [None if s is None else integer("seed", s, 0) for s in seed]
        s0 = integer("seed", seed, 0)
        return [s0 + i for i in range(B)]

    def step(self, actions):
        """One step of every env (``control_steps`` fast steps under its action).

        Args:
            actions: (num_envs, axes) real numbers in [-1, 1] (clipped as the single env).

        Returns:
            ``(observation, reward, terminated, truncated, info)``, batched: reward float64
            (num_envs,), the flags bool (num_envs,).

        Raises:
            gymnasium.error.ResetNeeded: before the first ``reset()``.
            InvalidInputError: actions that are not real numbers.
            ValueError: actions of the wrong shape or not finite.
        """
        if not self._started:
            raise gym.error.ResetNeeded("call reset() before step()")
        a = self._check_actions(actions)
        B, model = self.num_envs, self._model
        restart = self._autoreset.copy()
        any_restart = bool(restart.any())
        if any_restart:  # next-step autoreset: these envs start again and do not step
            self._reset_envs(np.flatnonzero(restart), None)
        live = ~restart
        u = np.empty_like(a)
        action_cost = model.inputs(a.T, u.T)
        # restarted envs report y(0); every other env's output is written as it steps
        y = self._Z[:, : model.nx] @ model.C.T if any_restart else np.empty((B, model.axes))
        totals = _StepTotals(np.zeros(B), np.zeros(B, dtype=bool), np.zeros(B, dtype=bool),
                             np.zeros(B, dtype=bool), y)
        self._advance(live, u, action_cost, totals)
        if any_restart:
            self._elapsed[live] += 1
        else:  # every env stepped: no mask to gather by
            self._elapsed += 1
        if self.max_episode_steps is not None:
            totals.truncated |= live & (self._elapsed >= self.max_episode_steps)
        done = totals.terminated | totals.truncated
        obs = self._observation(totals.new_frame)
        info = self._info(totals.y, np.where(live[:, None], u, 0.0) if any_restart else u, totals.new_frame)
        if self.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP and done.any():
            obs = self._restart_now(done, obs, info, totals.new_frame)
        else:
            self._autoreset = done
        return obs, totals.reward, totals.terminated, totals.truncated, info

    def render(self):
        """One (h, w, 3) uint8 picture per env (the latest frame with its exposure path), or
        None without a render mode."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode (rgb_array)")
            return None
        if not self._started:
            raise gym.error.ResetNeeded("call reset() before render()")
        sat = self.env.camera.saturation
        return tuple(frame_picture(self._frames[i], self._paths[i] if self._frame_index[i] >= 0 else None, sat)
                     for i in range(self.num_envs))

    def close_extras(self, **kwargs) -> None:
        self.env.close()

    # the batch's parts --------------------------------------------------------------------
    def _check_actions(self, actions) -> np.ndarray:
        B, axes = self.num_envs, self._model.axes
        if type(actions) is np.ndarray and actions.dtype.kind == "f" and actions.shape == (B, axes):
            a = actions.astype(np.float64, copy=False)  # the usual call: only the finite check left
            # (Python floats: a range past the float range is inf without numpy's overflow warning)
            if math.isfinite(float(a.max()) - float(a.min())) or np.all(np.isfinite(a)):
                return a
        try:
            a = np.asarray(actions)
        except (TypeError, ValueError) as exc:  # ragged nesting
            raise InvalidInputError(f"actions must be real numbers of shape ({B}, {axes}), got {actions!r}",
                                    "actions") from exc
        if a.dtype.kind not in "fiu":  # bools, complex, strings, objects
            raise InvalidInputError(f"actions must be real numbers of shape ({B}, {axes}), got dtype {a.dtype}",
                                    "actions")
        a = a.astype(np.float64, copy=False)
        if a.shape == (B,) and axes == 1:
            a = a[:, None]
        if a.shape != (B, axes):
            raise InvalidValueError(f"actions must have shape ({B}, {axes}), got {a.shape}", "actions")
        if not np.all(np.isfinite(a)):
            bad = np.flatnonzero(~np.isfinite(a).all(axis=1)).tolist()
            raise InvalidValueError(f"actions must be finite: env(s) {bad}", "actions")
        return a

    def _advance(self, live: np.ndarray, u: np.ndarray, action_cost, totals: _StepTotals) -> None:
        """The live envs take their held action's fast steps: a block without events in one
        product where there is one, else step by step until each ends."""
        stepping = live
        if self._TT is not None:  # held actions: a block without events in one product
            quiet = live & self._quiet(self._k)
            if quiet.any():
                stepping = live & ~self._block(np.flatnonzero(quiet), u, action_cost, totals)
        for s in range(self._model.control_steps):
            active = stepping if s == 0 else stepping & ~(totals.terminated | totals.truncated)
            if not active.any():
                break
            self._fast_step(active, u, action_cost, totals)

    def _fast_step(self, active: np.ndarray, u: np.ndarray, action_cost, totals: _StepTotals) -> None:
        """One fast step of the active envs: the product, the exposures, the deliveries, the
        reward and the episode's end, each decided by the step model."""
        model, Z, k = self._model, self._Z, self._k
        nx, nz = model.nx, model.nz
        all_active = bool(active.all())
        Z[:, nx : nx + model.axes] = u
        if self.env.disturbance is not None:
            self._next_w(active, all_active)
        out = Z @ self._MT
        y = out[:, nz:]
        self._expose(y, active)
        if self._next_delivery <= k.max():  # a scalar test on most steps
            delivered = (self._pend_step <= k[:, None]) & active[:, None]
            if delivered.any():
                totals.new_frame |= self._deliver(delivered)
            self._next_delivery = int(self._pend_step.min())
        r, on_sensor = model.score(y.T, action_cost)
        if all_active:
            k += 1
            totals.reward += r
            Z[:] = out[:, :nz]
            totals.y[:] = y
        else:
            k[active] += 1
            totals.reward[active] += r[active]
            Z[active] = out[active, :nz]
            totals.y[active] = y[active]
        exit_now = active & ~on_sensor
        if exit_now.any():  # leaving forfeits the steps left, each worth more than 0
            totals.reward[exit_now] -= model.exit_cost(k[exit_now])
            totals.terminated |= exit_now
        totals.truncated |= active & model.truncates(k)

    def _expose(self, y: np.ndarray, active: np.ndarray) -> None:
        """The active envs' outputs ``y`` of this fast step enter their exposures; the frames
        whose exposure closes are captured."""
        model, k = self._model, self._k
        i, exposed = model.exposure(k)
        exposing = exposed & active
        if exposing.any():
            e = np.flatnonzero(exposing)
            self._exposure[e, i[e]] = y[e]
            ended = e[model.closes(i[e])]
            if len(ended):
                self._capture(ended, model.frame_of(k[ended]))

    def _restart_now(self, done: np.ndarray, obs: dict, info: dict, new_frame: np.ndarray) -> dict:
        """``SameStep`` autoreset: the ended envs restart within this step; their last
        observation and info go in ``info`` (in place) in Gymnasium's layout: the final infos
        batched (the ended envs' entries, each key's mask saying which), the final
        observations one object per env (None for the others). Returns the observation."""
        idx = np.flatnonzero(done)
        final = {key: np.zeros_like(v) for key, v in info.items() if key[0] != "_"}
        for key, v in final.items():  # the ended envs' entries (zeros for the others)
            v[idx] = info[key][idx]
        final.update({"_" + key: done.copy() for key in list(final)})
        info["final_info"] = final
        info["final_obs"] = np.full(self.num_envs, None, dtype=object)
        for i in idx:  # ended envs only
            info["final_obs"][i] = {key: v[i].item() if v.ndim == 1 else v[i].copy() for key, v in obs.items()}
        info["_final_obs"], info["_final_info"] = done, done.copy()
        self._reset_envs(idx, None)
        nx = self._model.nx
        info["state"][idx] = self._Z[idx, :nx]
        info["output"][idx] = self._Z[idx, :nx] @ self._model.C.T
        info["input"][idx] = 0.0
        info["frame_index"][idx] = -1
        info["frame_ready"][idx] = False
        info["step"][idx] = 0
        return self._observation(new_frame & ~done)

    def _reset_envs(self, idx: np.ndarray, states) -> None:
        """Envs ``idx`` start an episode (drawing from their own streams, as the single env)."""
        env, dist, model = self.env, self.env.disturbance, self._model
        for i in idx:
            rng = self._rngs[i]
            x0 = states[i] if states is not None else env.draw_state(rng)
            self._Z[i] = 0.0
            self._Z[i, : model.nx] = x0
            self._dist_state[i] = None if dist is None else dist.init(rng, model.axes, env.timing.tf)
        self._k[idx] = 0
        self._elapsed[idx] = 0
        self._frames[idx] = 0.0
        self._frame_index[idx] = -1
        self._exposure[idx] = 0.0
        self._pend_step[idx] = _NEVER
        self._next_delivery = int(self._pend_step.min())
        self._w_pos[idx] = model.frame_steps

    def _block_map(self) -> np.ndarray | None:
        """``T^T`` of one held action's M fast steps: ``[x(k+1..k+M), y(k..k+M-1)] = T [x(k);
        u; w(k..k+M-1)]`` (None for M = 1)."""
        model = self._model
        M, nx, axes = model.control_steps, model.nx, model.axes
        if M == 1:
            return None
        nv = nx + axes + M * axes
        S = np.zeros((nx, nv))
        S[:, :nx] = np.eye(nx)
        Eu = np.zeros((axes, nv))
        Eu[:, nx : nx + axes] = np.eye(axes)
        D = np.diag(model.D)
        xs, ys = [], []
        for s in range(M):
            ys.append(model.C @ S + D @ Eu)
            Ew = np.zeros((axes, nv))
            Ew[:, nx + axes + s * axes : nx + axes + (s + 1) * axes] = np.eye(axes)
            S = model.A @ S + model.B @ Eu + model.Bw @ Ew
            xs.append(S)
        return np.ascontiguousarray(np.vstack(xs + ys).T)

    def _quiet(self, k: np.ndarray) -> np.ndarray:
        """Envs whose next M fast steps hold no event: no exposure closes (its frame's noise is
        drawn then), no frame is delivered, no disturbance block is drawn, the episode is
        not truncated inside."""
        model = self._model
        M, N = model.control_steps, model.frame_steps
        quiet = ((model.next_close(k) >= k + M) & (self._pend_step.min(axis=1) >= k + M)
                 & ~model.truncates(k + M - 1))
        if self.env.disturbance is not None:  # inside one block, or (w_pos = N) a fresh one drawn first
            quiet &= self._w_pos % N + M <= N
        return quiet

    def _block(self, q: np.ndarray, u: np.ndarray, action_cost, totals: _StepTotals) -> np.ndarray:
        """Envs ``q`` take their M held steps in one product; those whose spot leaves the
        sensor inside are left to the step-by-step path. Returns the mask of envs done."""
        model = self._model
        M, nx, axes = model.control_steps, model.nx, model.axes
        V = np.zeros((len(q), self._TT.shape[0]))
        V[:, :nx] = self._Z[q, :nx]
        V[:, nx : nx + axes] = u[q]
        if self.env.disturbance is not None:
            V[:, nx + axes :] = self._block_w(q)
        out = V @ self._TT
        X = out[:, M * nx - nx : M * nx]
        Y = out[:, M * nx :].reshape(len(q), M, axes)
        pen = action_cost[q, None] if np.ndim(action_cost) else action_cost
        gain, on_sensor = model.score(Y.transpose(2, 0, 1), pen)  # (len(q), M) each
        stays = on_sensor.all(axis=1)
        if not stays.all():  # some spot leaves inside (rare)
            q, X, Y, gain = q[stays], X[stays], Y[stays], gain[stays]
        k = self._k[q]
        i, exposed = model.exposure(k[:, None] + np.arange(M))
        if exposed.any():
            r, c = np.nonzero(exposed)
            self._exposure[q[r], i[r, c]] = Y[r, c]
        # the single env's running sum, step by step (a cumulative sum keeps its order and
        # so its rounding)
        totals.reward[q] = np.add.accumulate(gain, axis=1)[:, -1]
        self._Z[q] = 0.0
        self._Z[q, :nx] = X
        self._k[q] = k + M
        if self.env.disturbance is not None:
            self._w_pos[q] += M
        totals.y[q] = Y[:, -1]
        totals.truncated[q] = model.truncates(k + M)
        done = np.zeros(self.num_envs, dtype=bool)
        done[q] = True
        return done

    def _block_w(self, q: np.ndarray) -> np.ndarray:
        """w over the next M fast steps of envs ``q``, (len(q), M axes): a block that starts a
        disturbance period draws it first, as its first step would (nothing else draws inside
        a quiet block: no exposure closes there)."""
        M = self._model.control_steps
        wq = self._w_pos[q]
        due = used_up(wq, self._model.frame_steps)
        if due.any():
            self._refill(q[due])
            wq = self._w_pos[q]
        steps = wq[:, None] + np.arange(M)
        return self._w[q[:, None], steps].reshape(len(q), -1)

    def _next_w(self, active: np.ndarray, all_active: bool) -> None:
        """w(k) of every active env: its disturbance block, drawn a frame period at a time."""
        model = self._model
        N, w_at = model.frame_steps, model.nx + model.axes
        empty = used_up(self._w_pos, N) & active
        if empty.any():
            self._refill(np.flatnonzero(empty))
        rows = np.arange(self.num_envs)
        pos = np.minimum(self._w_pos, N - 1)
        w = self._w[rows, pos]
        if all_active:
            self._Z[:, w_at:] = w
            self._w_pos += 1
        else:
            self._Z[active, w_at:] = w[active]
            self._w_pos[active] += 1

    def _refill(self, idx: np.ndarray) -> None:
        """Envs ``idx`` draw their next disturbance block (a frame period) from their own streams."""
        dist, N = self.env.disturbance, self._model.frame_steps
        self._w[idx], states = dist.sample_many([self._dist_state[i] for i in idx], [self._rngs[i] for i in idx], N)
        for i, st in zip(idx, states):
            self._dist_state[i] = st
        self._w_pos[idx] = 0

    def _capture(self, envs: np.ndarray, frame: np.ndarray) -> None:
        """The exposures of ``envs`` just closed: their noisy frames, read out r steps later.

        Each env's frame is the single env's (``Camera.capture``): the streaks rendered in
        one call per thread (the renderer takes a batch's frames a block at a time; each
        streak's values are computed alone), then each env's noise drawn from its own stream.
        """
        cam, tf = self.env.camera, self.env.timing.tf
        exposure = self._exposure[envs]
        paths = cam.positions(exposure)
        # each env's own frame index and exposure start (envs reset at different times): a
        # changing stray light is each env's own frame's, as in the single env
        first = self._model.exposure_start(frame)

        def frames(lo: int, hi: int) -> np.ndarray:
            expected = cam.expected(exposure[lo:hi], tf, frame=frame[lo:hi], first_step=first[lo:hi])
            return apply_noise(expected, [self._rngs[i] for i in envs[lo:hi]], read_noise=cam.read_noise,
                               gain=cam.gain, bits=cam.bits)

        n, T = len(envs), self.capture_threads
        if T > 1 and n >= THREADED_CAPTURE_MIN:
            # contiguous parts of whole chunks: numpy's kernels and draws release the GIL
            cuts = [min(n, CAPTURE_CHUNK * round(n * t / T / CAPTURE_CHUNK)) for t in range(T + 1)]
            cuts[-1] = n
            parts = [(a, b) for a, b in zip(cuts, cuts[1:]) if b > a]
            images = np.concatenate(list(shared_pool(T).map(lambda ab: frames(*ab), parts)))
        else:
            images = frames(0, n)
        slot = np.argmax(self._pend_step[envs] == _NEVER, axis=1)
        self._pend_step[envs, slot] = self._model.delivery_step(self._k[envs])
        self._pend_index[envs, slot] = frame
        self._pend_img[envs, slot] = images
        self._pend_path[envs, slot] = paths
        self._next_delivery = int(self._pend_step.min())

    def _deliver(self, ready: np.ndarray) -> np.ndarray:
        """Hand out the frames whose read-out ended (oldest first); which envs got one."""
        got = np.zeros(self.num_envs, dtype=bool)
        for slot in np.argsort(np.where(ready, self._pend_step, _NEVER), axis=1).T:
            rows = np.flatnonzero(ready[np.arange(self.num_envs), slot])
            if not len(rows):
                continue
            s = slot[rows]
            self._frames[rows] = self._pend_img[rows, s]
            self._frame_index[rows] = self._pend_index[rows, s]
            self._paths[rows] = self._pend_path[rows, s]
            self._pend_step[rows, s] = _NEVER
            ready[rows, s] = False
            got[rows] = True
        return got

    def _observation(self, new_frame: np.ndarray) -> dict:
        age, exposing = self._model.phase(self._k, self._frame_index)
        image = self._frames.view()
        image.flags.writeable = False
        return {
            "image": image,
            "new_frame": new_frame.astype(np.int64),
            "frame_age": age.astype(np.float32)[:, None],
            "exposing": exposing.astype(np.int64),
        }

    def _info(self, y: np.ndarray, u: np.ndarray, new_frame: np.ndarray) -> dict:
        info = {
            "state": self._Z[:, : self._model.nx].copy(),
            # y and u are the call's own fresh arrays (nothing of the batch's state): no copy
            "output": np.asarray(y, dtype=float),
            "input": np.asarray(u, dtype=float),
            "frame_index": self._frame_index.copy(),
            "frame_ready": new_frame.copy(),
            "step": self._k.copy(),
        }
        info.update(self._masks)
        return info
