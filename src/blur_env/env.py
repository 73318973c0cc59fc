"""Gymnasium environment: a fast-rate tip-tilt mirror seen by a slow integrating camera."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from scipy.linalg import block_diag

from .camera import Camera
from .disturbance import make_disturbance
from .errors import InvalidInputError
from .model import resolve_model
from .picture import frame_picture
from .plant import Plant, discretize, matrix_powers
from .timing import Timing
from .validation import integer, number

__all__ = ["TipTiltMirrorEnv"]

_SPOT_MARGIN_SIGMAS = 3.0  # the actuator limit keeps the spot this many sigmas inside the edge


class TipTiltMirrorEnv(gym.Env):
    """
    ## Description

    A laser spot steered by a tip-tilt fast steering mirror onto a camera. The mirror is
    an LTI plant per axis that moves at the fast rate ``Tf`` (1 ms); the camera integrates
    the light over ``Ne`` fast steps and delivers a motion-blurred frame once every ``N``
    steps, after a read-out delay, with read noise, shot noise, background, ADC and stray
    light. The agent acts at the fast rate but sees only the slow, blurred frames: a
    partially observed control problem. The true state is in ``info`` for evaluation.

    Each ``step(a)`` applies ``u(k)`` for fast step ``k``: the output
    ``y(k) = C x(k) + D u(k)`` is integrated if ``k`` is exposed, then
    ``x(k+1) = A x(k) + B u(k) + Bw w(k)`` (zero-order hold of the continuous plant).
    Frame ``j`` exposes ``k = s0 + j N + i, i < Ne`` and is delivered in the observation
    of step ``s0 + j N + Ne - 1 + readout_steps``, never earlier.

    ## Action Space

    ``Box(-1, 1, (axes,), float32)``, normalized. The physical input is
    ``u = a * action_scale`` per axis; by default ``action_scale`` is the constant input
    whose steady-state output puts the spot 3 kernel sigmas inside the nearest sensor edge
    (``|dc_gain| * action_scale = distance``; 1.0 when the DC gain is zero or infinite).
    Out-of-range actions are clipped; non-finite or wrongly shaped ones raise ValueError.

    ## Observation Space

    ``Dict``:

    | key         | space                                  | meaning                                   |
    |-------------|----------------------------------------|-------------------------------------------|
    | `image`     | `Box(lo, hi, (H, W), float32)`         | latest delivered frame (zeros before one) |
    | `new_frame` | `Discrete(2)`                          | 1 on the step that delivered a new frame  |

    ``lo, hi`` are ``0, 2^bits - 1`` with an ADC, the float32 range without one. Counts.

    ``info`` of ``step(a)`` at fast step k (ground truth, for evaluation):

    | key           | meaning                                                           |
    |---------------|-------------------------------------------------------------------|
    | `state`       | x(k+1), the state after the step, shape (axes * n,), axis-major    |
    | `output`      | y(k) = C x(k) + D u(k), the spot displacement during the step (px) |
    | `input`       | u(k), the physical input applied (after clipping and scaling)     |
    | `frame_index` | the latest delivered frame j (-1 before the first)                |
    | `frame_ready` | True exactly on the step that delivers a new frame                |
    | `step`        | k + 1, the fast steps taken                                       |

    ``reset`` returns x(0) as ``state`` and y(0) = C x(0) as ``output``.

    ## Rewards

    ``r = -||y(k) - y_ref||^2 / reward_scale^2 - action_penalty * ||a||^2``, with ``y`` the
    spot displacement per axis in pixels, ``y_ref`` the reference (default 0: the rest
    position) and ``reward_scale`` the kernel's sigma along ``eta_x`` by default (so -1
    means one spot radius of pointing error).

    ## Starting State

    ``options={"state": x0}`` sets ``x(0)`` (shape ``(axes * n,)``, axis-major). Otherwise
    ``x(0) ~ N(0, s^2 W_N)`` per axis, with ``W_N = sum_{k<N} A^k B B^T A^kT`` the state
    covariance one frame period of white input produces, ``s`` chosen so that the output
    standard deviation is ``init_spread`` times the distance to the sensor edge (less 3
    sigma), and the draw scaled down if its free response over the episode would leave
    90 % of that distance. The spot starts on the sensor.

    ## Episode End

    Terminated when the spot centre ``eta0 + y(k)`` leaves the sensor. Truncated after
    ``s0 + max_frames * N`` fast steps (30 frames, the paper's J, by default).

    ## Arguments

    - `plant`: a :class:`Plant` (used on every axis) or one per axis (same order n);
      default ``Plant.fsm()``.
    - `timing`: :class:`Timing` (default: the paper's 1 ms, N = 400, Ne = 100).
    - `camera`: :class:`Camera` (default: the paper's 1 x 1600 row sensor).
    - `axes`: 1 (motion along ``eta_x``) or 2 (tip and tilt; needs a 2-D sensor).
    - `disturbance`: None, a ``White``/``Vibration``/``BandLimited`` or a dict spec.
    - `render_mode`: ``"rgb_array"`` or ``"human"``.
    - `max_frames`: frames per episode (None: no truncation).
    - `reference`, `reward_scale`, `action_penalty`, `action_scale`, `init_spread`: above.

    ## Version History

    - v0: initial release.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 4}

    def __init__(
        self,
        plant: Plant | Sequence[Plant] | None = None,
        timing: Timing | None = None,
        camera: Camera | None = None,
        axes: int = 1,
        disturbance=None,
        render_mode: str | None = None,
        max_frames: int | None = 30,
        reference=None,
        reward_scale: float | None = None,
        action_penalty: float = 0.0,
        action_scale=None,
        init_spread: float = 0.25,
    ):
        self.plants, self.timing, self.camera, self.axes = resolve_model(
            plant, timing, camera, axes
        )
        H, W = self.camera.shape
        self.n = self.plants[0].n
        self.disturbance = make_disturbance(disturbance)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.render_mode = render_mode
        self.max_frames = None if max_frames is None else integer("max_frames", max_frames, 1)
        self.reference = self._vector("reference", reference, 0.0)
        sx = float(self.camera.kernel.std[0])
        self.reward_scale = sx if reward_scale is None else number(
            "reward_scale", reward_scale, positive=True
        )
        self.action_penalty = number("action_penalty", action_penalty, nonnegative=True)
        self.init_spread = number("init_spread", init_spread, nonnegative=True)

        tf = self.timing.tf
        self.discrete = [discretize(p, tf) for p in self.plants]
        # one block-diagonal system over the axis-major state: one dot per matrix per step
        self._A = block_diag(*[d.A for d in self.discrete])
        self._B = block_diag(*[d.B for d in self.discrete])
        self._Bw = block_diag(*[d.Bw for d in self.discrete])
        self._C = block_diag(*[d.C for d in self.discrete])
        self._D = np.array([d.D[0, 0] for d in self.discrete])
        self._half_range = self._edge_distances()
        self.action_scale = self._action_scale(action_scale)
        nx = self.axes * self.n
        self._nx = nx
        # rows: [x(k+1); 0 (room for u(k+1)); 0 (room for w(k+1)); y(k)], so the leading part of
        # each product is the next step's z without a copy
        zeros = np.zeros((self.axes, self.axes))
        zeros_x = np.zeros((self.axes, nx + 2 * self.axes))
        self._M = np.block(
            [
                [self._A, self._B, self._Bw],
                [zeros_x],
                [zeros_x],
                [self._C, np.diag(self._D), zeros],
            ]
        )
        self._nz = nx + 2 * self.axes
        self._z = np.zeros(nx + 2 * self.axes)  # [x(k); u(k); w(k)]
        self._action_shape = (self.axes,) if self.axes > 1 else ()
        last_step = math.inf if self.max_frames is None else self.timing.frame_start(self.max_frames)
        t = self.timing
        self._consts = (
            nx, self._nz, self.axes, t.start_step, t.frame_steps, t.exposure_steps, last_step,
            self.action_scale.tolist(), self.reference.tolist(), 1.0 / self.reward_scale**2,
            self._output_bounds_flat(),
        )

        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.axes,), dtype=np.float32)
        big = float(np.finfo(np.float32).max)  # finite bounds: the checkers warn on infinite ones
        lo, hi = (0.0, self.camera.saturation) if self.camera.bits is not None else (-big, big)
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(lo, hi, shape=(H, W), dtype=np.float32),
                "new_frame": spaces.Discrete(2),
            }
        )
        self._init_cov, self._free_response = self._initial_distribution()
        self._k = 0
        self._pending: deque | None = None  # the episode's state exists after reset()
        self._frame_path = None
        self._fig = None

    # construction helpers -------------------------------------------------------------
    def _vector(self, name: str, value, default: float) -> np.ndarray:
        if value is None:
            return np.full(self.axes, default)
        try:
            v = np.asarray(value, dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise InvalidInputError(f"{name} must be numeric, got {value!r}") from exc
        if v.size == 1:
            v = np.repeat(v, self.axes)
        if v.shape != (self.axes,) or not np.all(np.isfinite(v)):
            raise ValueError(f"{name} must be finite with {self.axes} value(s), got {value!r}")
        return v

    def _output_bounds_flat(self) -> tuple[float, ...]:
        """(lo_u, hi_u[, lo_v, hi_v]) of the camera's output bounds, as Python floats."""
        lo, hi = self.camera.output_bounds(self.axes)
        return tuple(v for pair in zip(lo.tolist(), hi.tolist()) for v in pair)

    def _edge_distances(self) -> np.ndarray:
        """Per axis: how far the spot may move from rest and keep 3 sigma inside the sensor."""
        lo, hi = self.camera.output_bounds(self.axes)
        full = np.minimum(-lo, hi)  # distance from eta0 to the nearest edge
        d = full - _SPOT_MARGIN_SIGMAS * self.camera.kernel.std[: self.axes]
        # a sensor narrower than the margin still needs a usable range
        return np.where(d > 0, d, np.maximum(full, 0.5))

    def _action_scale(self, action_scale) -> np.ndarray:
        if action_scale is not None:
            v = self._vector("action_scale", action_scale, 1.0)
            if np.any(v <= 0):
                raise ValueError(f"action_scale must be > 0, got {action_scale!r}")
            return v
        scale = []
        for plant, dist in zip(self.plants, self._half_range):
            g = abs(plant.dc_gain())
            scale.append(dist / g if np.isfinite(g) and g > 0 else 1.0)
        return np.array(scale)

    def _initial_distribution(self):
        N = self.timing.frame_steps
        covs = []
        for d, dist in zip(self.discrete, self._half_range):
            # finite-horizon controllability Gramian W_N by doubling: W_{2k} = W_k + A^k W_k A^kT
            Wk, Ak, k = d.B @ d.B.T, d.A.copy(), 1
            while 2 * k <= N:
                Wk, Ak, k = Wk + Ak @ Wk @ Ak.T, Ak @ Ak, 2 * k
            while k < N:
                Wk, k = d.A @ Wk @ d.A.T + d.B @ d.B.T, k + 1
            var_y = float((d.C @ Wk @ d.C.T)[0, 0])
            s2 = (self.init_spread * dist) ** 2 / var_y if var_y > 0 else 0.0
            covs.append(s2 * Wk)
        horizon = self.timing.start_step + N * (self.max_frames or 30)
        horizon = min(horizon, 20000)
        # free output response y(k) = C A^k x0 of each axis over the episode, (K, n) per axis,
        # cut where it overflows (a fast-diverging plant): the draw is scaled on what is finite
        O = []
        for d in self.discrete:
            with np.errstate(over="ignore", invalid="ignore"):
                rows = np.einsum("j,kji->ki", d.C[0], matrix_powers(d.A, horizon))
            bad = ~np.all(np.isfinite(rows) & (np.abs(rows) <= 1e150), axis=1)
            O.append(rows[: int(np.argmax(bad))] if bad.any() else rows)
        return covs, O

    # gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"state"}
        if unknown:
            raise ValueError(f"reset options: unknown key(s) {sorted(unknown)}; known: ['state']")
        if options.get("state") is not None:
            try:
                x0 = np.asarray(options["state"], dtype=float)
            except (TypeError, ValueError) as exc:
                raise InvalidInputError(
                    f"options['state'] must be numeric, got {options['state']!r}"
                ) from exc
            if x0.shape not in ((self.axes * self.n,), (self.axes, self.n)):
                raise ValueError(
                    f"options['state'] must have shape ({self.axes * self.n},), got {x0.shape}"
                )
            x0 = x0.reshape(-1)
            if not np.all(np.isfinite(x0)):
                raise ValueError(f"options['state'] must be finite, got {x0.tolist()}")
            with np.errstate(over="ignore", invalid="ignore"):
                first = self._M[:, : self._nx] @ x0
            if not np.all(np.isfinite(first)):
                raise ValueError(f"options['state'] overflows the first step: {x0.tolist()}")
        else:
            x0 = self._draw_state()
        self._z = np.zeros(self._nz)
        self._z[: self._nx] = x0
        self._k = 0
        self._frame = np.zeros(self.camera.shape, dtype=np.float32)
        self._frame_index = -1
        self._frame_path = None
        self._pending = deque()
        self._exposure = np.zeros((self.timing.exposure_steps, self.axes))
        self._dist_state = (
            None
            if self.disturbance is None
            else self.disturbance.init(self.np_random, self.axes, self.timing.tf)
        )
        self._w_block = np.zeros((0, self.axes))
        self._w_pos = 0
        info = {
            "state": x0.copy(),
            "output": self._C @ x0,
            "input": np.zeros(self.axes),
            "frame_index": -1,
            "frame_ready": False,
            "step": 0,
        }
        if self.render_mode == "human":
            self.render()
        return {"image": self._frame.copy(), "new_frame": 0}, info

    def _draw_state(self) -> np.ndarray:
        parts = []
        for a, cov in enumerate(self._init_cov):
            x = self.np_random.multivariate_normal(np.zeros(self.n), cov, method="eigh")
            peak = np.max(np.abs(self._free_response[a] @ x)) if x.any() else 0.0
            limit = 0.9 * self._half_range[a]
            if peak > limit:
                x *= limit / peak
            parts.append(x)
        return np.concatenate(parts)

    def step(self, action):
        # the hot path: one matmul [x(k+1); y(k)] = M [x(k); u(k); w(k)], the rest in Python
        # floats, the constants unpacked once (attribute lookups cost as much as the math)
        nx, nz, axes, s0, N, Ne, last, scales, ref, weight, bounds = self._consts
        pending = self._pending
        if pending is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        if type(action) is not np.ndarray:
            if action is None:
                raise ValueError(f"action must be an array of shape ({self.axes},), got None")
            try:
                action = np.asarray(action, dtype=np.float64)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"action must be numeric, got {action!r}") from exc
        a = action
        if a.shape != self._action_shape and a.shape != (axes,):
            raise ValueError(f"action must have shape ({axes},), got {a.shape}")
        vals = a.tolist()
        if type(vals) is not list:
            vals = [vals]
        z = self._z
        a_clipped = []
        for m in range(axes):
            v = vals[m]
            try:
                finite = -math.inf < v < math.inf  # False for NaN too
            except TypeError:
                raise ValueError(f"action must be numeric, got {action!r}") from None
            if not finite:
                raise ValueError(f"action must be finite, got {vals}")
            v = 1.0 if v > 1.0 else -1.0 if v < -1.0 else float(v)
            a_clipped.append(v)
            z[nx + m] = v * scales[m]
        if self.disturbance is not None:
            z[nx + axes :] = self._next_w()
        out = np.dot(self._M, z)
        y = out[nz:]
        k = self._k
        i = k - s0
        if i >= 0:
            j, i = divmod(i, N)
            if i < Ne:
                self._exposure[i] = y
                if i == Ne - 1:
                    self._expose(j, k)
        self._z = out[:nz]
        new_frame = False
        while pending and pending[0][0] <= k:
            _, self._frame_index, self._frame, self._frame_path = pending.popleft()
            new_frame = True
        self._k = k = k + 1
        yl = y.tolist()
        e = yl[0] - ref[0]
        err2 = e * e
        if axes == 2:
            e = yl[1] - ref[1]
            err2 += e * e
        reward = -err2 * weight
        if self.action_penalty:
            reward -= self.action_penalty * sum(v * v for v in a_clipped)
        terminated = not (bounds[0] <= yl[0] <= bounds[1])
        if axes == 2:
            terminated = terminated or not (bounds[2] <= yl[1] <= bounds[3])
        if new_frame and self.render_mode == "human":
            self.render()
        obs = {"image": self._frame.copy(), "new_frame": int(new_frame)}
        info = {
            "state": out[:nx].copy(),
            "output": y,
            "input": z[nx : nx + axes].copy(),  # u(k), after clipping and scaling
            "frame_index": self._frame_index,
            "frame_ready": new_frame,
            "step": k,
        }
        return obs, reward, terminated, k >= last, info

    @property
    def frame_path(self) -> np.ndarray | None:
        """Spot centres (Ne, 2) of the latest delivered frame's exposure (ground truth)."""
        return None if self._frame_path is None else self._frame_path.copy()

    @property
    def state(self) -> np.ndarray:
        """The true state x(k), axis-major (a copy)."""
        return self._z[: self._nx].copy()

    def _expose(self, j: int, k: int) -> None:
        img = self.camera.capture(self._exposure, self.timing.tf, self.np_random)
        path = self.camera.positions(self._exposure)
        self._pending.append((k + self.timing.readout_steps, j, img.astype(np.float32), path))

    def _next_w(self) -> np.ndarray:
        if self._w_pos >= len(self._w_block):
            self._w_block, self._dist_state = self.disturbance.sample(
                self._dist_state, self.np_random, self.timing.frame_steps
            )
            self._w_pos = 0
        w = self._w_block[self._w_pos]
        self._w_pos += 1
        return w

    # rendering -----------------------------------------------------------------------------
    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode (rgb_array or human)")
            return None
        picture = frame_picture(self._frame, self._frame_path, self.camera.saturation)
        if self.render_mode == "rgb_array":
            return picture
        import matplotlib.pyplot as plt

        if self._fig is None:
            plt.ion()
            self._fig, ax = plt.subplots(figsize=(8, 3))
            self._artist = ax.imshow(picture, aspect="auto")
            ax.set_xlabel("eta_x (pixel)")
            self._title = ax.set_title("")
        self._artist.set_data(picture)
        self._title.set_text(f"frame {self._frame_index}, fast step {self._k}")
        self._fig.canvas.draw_idle()
        plt.pause(0.001)
        return None

    def close(self):
        if self._fig is not None:
            import matplotlib.pyplot as plt

            plt.close(self._fig)
            self._fig = None
