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
per env).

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

``SB3VecEnvAdapter`` hands the batch to stable-baselines3 as its ``VecEnv``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv, VectorWrapper
from gymnasium.vector.utils import batch_space

from .env import TipTiltMirrorEnv, reset_options, spec_with_length
from .errors import InvalidInputError
from .noise import apply_noise
from .picture import frame_picture
from .threads import shared_pool, thread_count
from .validation import integer

# and SB3VecEnvAdapter, built on first access (stable-baselines3 is optional): module __getattr__
__all__ = ["MAX_ENVS", "TipTiltMirrorVectorEnv"]

#: The largest batch (memory grows linearly: two frames per env, ~13 kB on the row sensor).
MAX_ENVS = 1_000_000
#: Frames rendered per call in :meth:`TipTiltMirrorVectorEnv._capture`: a few streaks per
#: call share its overhead (four take about 0.65x the time of one call each; their
#: temporaries, in the renderer's scratch buffers, stay within the cache).
CAPTURE_CHUNK = 4
#: Fewest frames a capture splits across threads (below this the pool's overhead wins).
THREADED_CAPTURE_MIN = 4 * CAPTURE_CHUNK
_NEVER = np.iinfo(np.int64).max
_INFO_MASKS = ("_state", "_output", "_input", "_frame_index", "_frame_ready", "_step")


class TipTiltMirrorVectorEnv(VectorEnv):
    """``num_envs`` copies of :class:`~blur_env.env.TipTiltMirrorEnv`, batched (module docstring).

    Args:
        num_envs: how many mirrors (>= 1).
        render_mode: None or ``"rgb_array"`` (``render()`` returns one picture per env).
        max_episode_steps: truncate each env after this many of its steps (what
            ``gymnasium.make_vec`` passes for a registered id that has it; None: the env's
            own truncation at ``max_frames``).
        autoreset_mode: ``"NextStep"`` (Gymnasium's default) or ``"SameStep"`` (module
            docstring; what :class:`SB3VecEnvAdapter` uses).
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
            raise InvalidInputError(f"autoreset_mode must be 'NextStep' or 'SameStep', got {autoreset_mode!r}")
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            mode = None
        if mode not in (AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP):
            raise ValueError(f"autoreset_mode must be 'NextStep' or 'SameStep', got {autoreset_mode!r}")
        if render_mode is not None and not isinstance(render_mode, str):
            raise InvalidInputError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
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
        B, t, cam = self.num_envs, env.timing, env.camera
        H, W = cam.shape
        self._nx, self._nz, self._axes = env._nx, env._nz, env.axes
        self._MT = np.ascontiguousarray(env._M.T)
        self._C = env._C
        self._N, self._Ne, self._s0, self._r = t.frame_steps, t.exposure_steps, t.start_step, t.readout_steps
        self._lag = t.start_step + t.exposure_steps - 1
        self._last = math.inf if env.max_frames is None else t.frame_start(env.max_frames)  # truncation step
        self._scale = np.asarray(env.action_scale, float)
        self._ref = np.asarray(env.reference, float)
        self._weight = 1.0 / env.reward_scale**2
        lo, hi = cam.output_bounds(env.axes)
        self._lo, self._hi = np.asarray(lo, float), np.asarray(hi, float)
        self._ring = self._r // self._N + 1  # frames read out at once, at most
        # per-env state, sized once
        self._Z = np.zeros((B, self._nz))
        self._k = np.zeros(B, dtype=np.int64)
        self._elapsed = np.zeros(B, dtype=np.int64)
        self._frames = np.zeros((B, H, W), dtype=np.float32)
        self._frame_index = np.full(B, -1, dtype=np.int64)
        self._paths = np.zeros((B, self._Ne, 2))
        self._exposure = np.zeros((B, self._Ne, self._axes))
        self._pend_step = np.full((B, self._ring), _NEVER, dtype=np.int64)
        self._pend_index = np.zeros((B, self._ring), dtype=np.int64)
        self._pend_img = np.zeros((B, self._ring, H, W), dtype=np.float32)
        self._pend_path = np.zeros((B, self._ring, self._Ne, 2))
        self._next_delivery = _NEVER  # the earliest pending read-out's step
        self._w = np.zeros((B, self._N, self._axes))
        self._w_pos = np.full(B, self._N, dtype=np.int64)  # exhausted: drawn on the first step
        self._dist_state: list = [None] * B
        self._rngs: list[np.random.Generator | None] = [None] * B
        self._autoreset = np.zeros(B, dtype=bool)
        self._started = False
        self._TT = self._block_map()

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
        B = self.num_envs
        if seed is None:
            seeds = [None] * B
        elif isinstance(seed, (list, tuple)) or (isinstance(seed, np.ndarray) and seed.ndim == 1):
            seed = list(seed)
            if len(seed) != B:
                raise ValueError(f"seed: a list needs {B} seeds (one per env), got {len(seed)}")
            seeds = [None if s is None else integer("seed", s, 0) for s in seed]
        else:
            s0 = integer("seed", seed, 0)
            seeds = [s0 + i for i in range(B)]
        options = reset_options(options, "X0")
        states = options.get("state")
        if states is not None:  # every row checked before anything changes
            if isinstance(states, (str, bytes, Mapping)) or not hasattr(states, "__len__") or len(states) != B:
                raise ValueError(f"options['state'] must hold one state per env, ({B}, {self._nx}), got {states!r}")
            states = np.stack([self.env._check_state(row) for row in states])
        for i in range(B):
            if seeds[i] is not None or self._rngs[i] is None:
                self._rngs[i], _ = seeding.np_random(seeds[i])
        self._reset_envs(np.arange(B), states)
        self._started = True
        self._autoreset[:] = False
        obs = self._observation(np.zeros(B, dtype=bool))
        info = self._info(self._Z[:, : self._nx] @ self._C.T, np.zeros((B, self._axes)), np.zeros(B, dtype=bool))
        return obs, info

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
        B, nx, nz, axes = self.num_envs, self._nx, self._nz, self._axes
        restart = self._autoreset.copy()
        any_restart = bool(restart.any())
        if any_restart:  # next-step autoreset: these envs start again and do not step
            self._reset_envs(np.flatnonzero(restart), None)
        live = ~restart
        env = self.env
        a = np.minimum(np.maximum(a, -1.0), 1.0)  # np.clip's result, without its overhead
        u = a * self._scale
        penalty = env.action_penalty * np.sum(a**2, axis=1) if env.action_penalty else 0.0
        reward = np.zeros(B)
        terminated = np.zeros(B, dtype=bool)
        truncated = np.zeros(B, dtype=bool)
        new_frame = np.zeros(B, dtype=bool)
        Z, k = self._Z, self._k
        # restarted envs report y(0); every other env's output is written below
        y = Z[:, :nx] @ self._C.T if any_restart else np.empty((B, axes))
        disturbed = env.disturbance is not None
        N, Ne, s0 = self._N, self._Ne, self._s0
        stepping = live
        if self._TT is not None:  # held actions: a block without events in one product
            quiet = live & self._quiet(k)
            if quiet.any():
                stepping = live & ~self._block(np.flatnonzero(quiet), u, penalty, reward, truncated, y)
        for s in range(env.control_steps):
            active = stepping if s == 0 else stepping & ~(terminated | truncated)
            if not active.any():
                break
            all_active = bool(active.all())
            Z[:, nx : nx + axes] = u
            if disturbed:
                self._next_w(active, all_active)
            out = Z @ self._MT
            y_s = out[:, nz:]
            i = k - s0
            exposing = (i >= 0) & (i % N < Ne) & active
            if exposing.any():
                e = np.flatnonzero(exposing)
                self._exposure[e, i[e] % N] = y_s[e]
                done = e[i[e] % N == Ne - 1]
                if len(done):
                    self._capture(done, i[done] // N)
            if self._next_delivery <= k.max():  # a scalar test on most steps
                delivered = (self._pend_step <= k[:, None]) & active[:, None]
                if delivered.any():
                    new_frame |= self._deliver(delivered)
                self._next_delivery = int(self._pend_step.min())
            # per axis, as the single env sums them (and cheaper than reductions over a short axis)
            e = y_s[:, 0] - self._ref[0]
            err2 = e * e
            off = (y_s[:, 0] < self._lo[0]) | (y_s[:, 0] > self._hi[0])
            if axes == 2:
                e = y_s[:, 1] - self._ref[1]
                err2 += e * e
                off |= (y_s[:, 1] < self._lo[1]) | (y_s[:, 1] > self._hi[1])
            cost = err2 * self._weight + penalty
            if all_active:
                k += 1
                reward -= cost
                Z[:] = out[:, :nz]
                y[:] = y_s
            else:
                k[active] += 1
                reward[active] -= cost[active]
                Z[active] = out[active, :nz]
                y[active] = y_s[active]
            exit_now = off & active
            if exit_now.any():  # leaving never pays: the worst step's reward for every step left
                reward[exit_now] -= env.exit_penalty * np.maximum(env._horizon - k[exit_now], 0)
                terminated |= exit_now
            truncated |= active & (k >= self._last)
        self._elapsed[live] += 1
        if self.max_episode_steps is not None:
            truncated |= live & (self._elapsed >= self.max_episode_steps)
        done = terminated | truncated
        obs = self._observation(new_frame)
        info = self._info(y, np.where(live[:, None], u, 0.0), new_frame)
        if self.metadata["autoreset_mode"] is AutoresetMode.SAME_STEP and done.any():
            # the ended envs restart now: their last observation and info go in the info
            # Gymnasium's layout: the final infos batched (the ended envs' entries, each key's
            # mask saying which), the final observations one object per env (None for the others)
            idx = np.flatnonzero(done)
            final = {key: np.zeros_like(v) for key, v in info.items() if key[0] != "_"}
            for key, v in final.items():  # the ended envs' entries (zeros for the others)
                v[idx] = info[key][idx]
            final.update({"_" + key: done.copy() for key in list(final)})
            info["final_info"] = final
            info["final_obs"] = np.full(B, None, dtype=object)
            for i in idx:  # ended envs only
                info["final_obs"][i] = {key: v[i].item() if v.ndim == 1 else v[i].copy() for key, v in obs.items()}
            info["_final_obs"], info["_final_info"] = done, done.copy()
            self._reset_envs(idx, None)
            obs = self._observation(new_frame & ~done)
            info["state"][idx] = self._Z[idx, : self._nx]
            info["output"][idx] = self._Z[idx, : self._nx] @ self._C.T
            info["input"][idx] = 0.0
            info["frame_index"][idx] = -1
            info["frame_ready"][idx] = False
            info["step"][idx] = 0
        else:
            self._autoreset = done
        return obs, reward, terminated, truncated, info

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
        B, axes = self.num_envs, self._axes
        if type(actions) is np.ndarray and actions.dtype.kind == "f" and actions.shape == (B, axes):
            a = actions.astype(np.float64, copy=False)  # the usual call: only the finite check left
            # (Python floats: a range past the float range is inf without numpy's overflow warning)
            if math.isfinite(float(a.max()) - float(a.min())) or np.all(np.isfinite(a)):
                return a
        try:
            a = np.asarray(actions)
        except (TypeError, ValueError) as exc:  # ragged nesting
            raise InvalidInputError(f"actions must be real numbers of shape ({B}, {axes}), got {actions!r}") from exc
        if a.dtype.kind not in "fiu":  # bools, complex, strings, objects
            raise InvalidInputError(f"actions must be real numbers of shape ({B}, {axes}), got dtype {a.dtype}")
        a = a.astype(np.float64, copy=False)
        if a.shape == (B,) and axes == 1:
            a = a[:, None]
        if a.shape != (B, axes):
            raise ValueError(f"actions must have shape ({B}, {axes}), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"actions must be finite: env(s) {np.flatnonzero(~np.isfinite(a).all(axis=1)).tolist()}")
        return a

    def _reset_envs(self, idx: np.ndarray, states) -> None:
        """Envs ``idx`` start an episode (drawing from their own streams, as the single env)."""
        env, dist = self.env, self.env.disturbance
        for i in idx:
            rng = self._rngs[i]
            x0 = states[i] if states is not None else env._draw_state(rng)
            self._Z[i] = 0.0
            self._Z[i, : self._nx] = x0
            self._dist_state[i] = None if dist is None else dist.init(rng, self._axes, env.timing.tf)
        self._k[idx] = 0
        self._elapsed[idx] = 0
        self._frames[idx] = 0.0
        self._frame_index[idx] = -1
        self._exposure[idx] = 0.0
        self._pend_step[idx] = _NEVER
        self._next_delivery = int(self._pend_step.min())
        self._w_pos[idx] = self._N

    def _block_map(self) -> np.ndarray | None:
        """``T^T`` of one held action's M fast steps: ``[x(k+1..k+M), y(k..k+M-1)] = T [x(k);
        u; w(k..k+M-1)]`` (None for M = 1)."""
        M = self.env.control_steps
        if M == 1:
            return None
        st, nx, axes = self.env.stacked, self._nx, self._axes
        nv = nx + axes + M * axes
        S = np.zeros((nx, nv))
        S[:, :nx] = np.eye(nx)
        Eu = np.zeros((axes, nv))
        Eu[:, nx : nx + axes] = np.eye(axes)
        D = np.diag(np.asarray(st.D, float).reshape(-1)) if np.ndim(st.D) <= 1 else np.asarray(st.D, float)
        xs, ys = [], []
        for s in range(M):
            ys.append(st.C @ S + D @ Eu)
            Ew = np.zeros((axes, nv))
            Ew[:, nx + axes + s * axes : nx + axes + (s + 1) * axes] = np.eye(axes)
            S = st.A @ S + st.B @ Eu + st.Bw @ Ew
            xs.append(S)
        return np.ascontiguousarray(np.vstack(xs + ys).T)

    def _quiet(self, k: np.ndarray) -> np.ndarray:
        """Envs whose next M fast steps hold no event: no exposure ends (its frame's noise is
        drawn then), no frame is delivered, no disturbance block is drawn, the episode is
        not truncated inside."""
        M, N, first = self.env.control_steps, self._N, self._s0 + self._Ne - 1
        next_end = first + N * np.maximum(0, -((first - k) // N))  # the next step whose exposure ends
        quiet = (next_end >= k + M) & (self._pend_step.min(axis=1) >= k + M) & (k + M <= self._last)
        if self.env.disturbance is not None:  # inside one block, or (w_pos = N) a fresh one drawn first
            quiet &= self._w_pos % N + M <= N
        return quiet

    def _block(self, q: np.ndarray, u, penalty, reward, truncated, y) -> np.ndarray:
        """Envs ``q`` take their M held steps in one product; those whose spot leaves the
        sensor inside are left to the step-by-step path. Returns the mask of envs done."""
        M, nx, axes = self.env.control_steps, self._nx, self._axes
        V = np.zeros((len(q), self._TT.shape[0]))
        V[:, :nx] = self._Z[q, :nx]
        V[:, nx : nx + axes] = u[q]
        if self.env.disturbance is not None:
            # a block that starts a disturbance period draws it first, as its first step would
            # (nothing else draws inside a quiet block: no exposure ends there)
            wq = self._w_pos[q]
            if wq.max() >= self._N:
                self._refill(q[wq >= self._N])
                wq = self._w_pos[q]
            steps = wq[:, None] + np.arange(M)
            V[:, nx + axes :] = self._w[q[:, None], steps].reshape(len(q), -1)
        out = V @ self._TT
        X = out[:, M * nx - nx : M * nx]
        Y = out[:, M * nx :].reshape(len(q), M, axes)
        lo, hi = Y.min(axis=(0, 1)), Y.max(axis=(0, 1))
        if np.any(lo < self._lo) or np.any(hi > self._hi):  # some spot leaves inside (rare)
            ok = ~np.any((Y < self._lo) | (Y > self._hi), axis=(1, 2))
            q, X, Y = q[ok], X[ok], Y[ok]
        k = self._k[q]
        i = k[:, None] + np.arange(M) - self._s0
        exposing = (i >= 0) & (i % self._N < self._Ne)
        if exposing.any():
            r, c = np.nonzero(exposing)
            self._exposure[q[r], i[r, c] % self._N] = Y[r, c]
        e = Y[..., 0] - self._ref[0]  # per axis, as the single env sums them
        err2 = e * e
        if axes == 2:
            e = Y[..., 1] - self._ref[1]
            err2 += e * e
        pen = penalty[q, None] if np.ndim(penalty) else penalty
        # the single env's running sum, step by step (a cumulative sum keeps its order and
        # so its rounding; negating it is exact)
        reward[q] = -np.add.accumulate(err2 * self._weight + pen, axis=1)[:, -1]
        self._Z[q] = 0.0
        self._Z[q, :nx] = X
        self._k[q] = k + M
        if self.env.disturbance is not None:
            self._w_pos[q] += M
        y[q] = Y[:, -1]
        truncated[q] = k + M >= self._last
        done = np.zeros(self.num_envs, dtype=bool)
        done[q] = True
        return done

    def _next_w(self, active: np.ndarray, all_active: bool) -> None:
        """w(k) of every active env: its disturbance block, drawn a frame period at a time."""
        N, nx, axes = self._N, self._nx, self._axes
        empty = (self._w_pos >= N) & active
        if empty.any():
            self._refill(np.flatnonzero(empty))
        rows = np.arange(self.num_envs)
        pos = np.minimum(self._w_pos, N - 1)
        w = self._w[rows, pos]
        if all_active:
            self._Z[:, nx + axes :] = w
            self._w_pos += 1
        else:
            self._Z[active, nx + axes :] = w[active]
            self._w_pos[active] += 1

    def _refill(self, idx: np.ndarray) -> None:
        """Envs ``idx`` draw their next disturbance block (a frame period) from their own streams."""
        dist, N = self.env.disturbance, self._N
        if hasattr(dist, "sample_many"):  # deterministic: every env's block in one call
            self._w[idx], states = dist.sample_many([self._dist_state[i] for i in idx], N)
            for i, st in zip(idx, states):
                self._dist_state[i] = st
        else:
            for i in idx:
                self._w[i], self._dist_state[i] = dist.sample(self._dist_state[i], self._rngs[i], N)
        self._w_pos[idx] = 0

    def _capture(self, envs: np.ndarray, frame: np.ndarray) -> None:
        """The exposures of ``envs`` just ended: their noisy frames, read out r steps later.

        Each env's frame is the single env's (``Camera.capture``): its streak rendered with
        a few others' in one call (:data:`CAPTURE_CHUNK`; the values are the same, each
        streak's are computed alone), then its own noise drawn from its own stream.
        """
        cam, tf = self.env.camera, self.env.timing.tf
        exposure = self._exposure[envs]
        paths = cam.positions(exposure)

        def frames(lo: int, hi: int) -> np.ndarray:
            expected = np.concatenate([cam.expected(exposure[a : min(a + CAPTURE_CHUNK, hi)], tf)
                                       for a in range(lo, hi, CAPTURE_CHUNK)])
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
        self._pend_step[envs, slot] = self._k[envs] + self._r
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
        k, f = self._k, self._frame_index
        age = np.where(f >= 0, k - f * self._N - self._lag - 1, k).astype(np.float32)[:, None]
        i = k - self._s0
        image = self._frames.view()
        image.flags.writeable = False
        return {
            "image": image,
            "new_frame": new_frame.astype(np.int64),
            "frame_age": age,
            "exposing": ((i >= 0) & (i % self._N < self._Ne)).astype(np.int64),
        }

    def _info(self, y: np.ndarray, u: np.ndarray, new_frame: np.ndarray) -> dict:
        info = {
            "state": self._Z[:, : self._nx].copy(),
            "output": np.array(y, dtype=float),
            "input": np.array(u, dtype=float),
            "frame_index": self._frame_index.copy(),
            "frame_ready": new_frame.copy(),
            "step": self._k.copy(),
        }
        info.update(self._masks)
        return info


def _sb3_adapter_class():
    """Build :class:`SB3VecEnvAdapter` on first use: stable-baselines3 is an optional extra."""
    try:
        from stable_baselines3.common.vec_env.base_vec_env import VecEnv
    except ImportError as exc:  # pragma: no cover - the [rl] extra is installed in the tests
        raise ImportError("SB3VecEnvAdapter needs stable-baselines3: pip install 'blur-env[rl]'") from exc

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

        Raises:
            InvalidInputError: ``vec_env`` is not a Gymnasium vector env.
            ValueError: its autoreset mode is not ``SameStep``.
        """

        def __init__(self, vec_env):
            if not isinstance(vec_env, VectorEnv):
                raise InvalidInputError(f"SB3VecEnvAdapter: vec_env must be a gymnasium VectorEnv, got {vec_env!r}")
            mode = vec_env.metadata.get("autoreset_mode")
            if mode is not AutoresetMode.SAME_STEP:
                raise ValueError(f"SB3VecEnvAdapter: vec_env's autoreset_mode must be SameStep, got {mode!r}")
            self.venv = vec_env
            super().__init__(vec_env.num_envs, vec_env.single_observation_space, vec_env.single_action_space)
            self._actions = None

        def reset(self):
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
            return list(self.venv.render() or [])

    return SB3VecEnvAdapter


def __getattr__(name: str):
    if name == "SB3VecEnvAdapter":
        cls = _sb3_adapter_class()
        globals()[name] = cls
        return cls
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
