"""Gymnasium environment: a fast-rate tip-tilt mirror seen by a slow integrating camera."""

from __future__ import annotations

import copy
import math
from collections import deque
from collections.abc import Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.envs.registration import EnvSpec

from .camera import Camera
from .disturbance import make_disturbance, used_up
from .errors import InvalidInputError, InvalidValueError
from .model import resolve_model
from .picture import frame_picture
from .plant import Plant, controllability_gramian, discretize, matrix_powers, stack_axes
from .step_model import COST_SCALE_LIMIT, EXIT_PENALTY_LIMIT, StepModel
from .timing import Timing
from .validation import integer, is_real, number, real_array

__all__ = ["TipTiltMirrorEnv"]

_SPOT_MARGIN_SIGMAS = 3.0  # the actuator limit keeps the spot this many sigmas inside the edge
# Magnitudes that keep every reward finite: over the checked horizon each of the free
# response of x(0), the response to full-scale input and that to the disturbance's bound
# stays within _OUTPUT_LIMIT px, |reference| too, so |y - y_ref| <= 4e100 and
# (y - y_ref)^2 / reward_scale^2 <= 1.6e301 with reward_scale >= 1e-50. The horizon is the
# first frame period, cut where a diverging plant's free response C A^k has grown
# _GROWTH_LIMIT-fold (its spot leaves the sensor long before; a frame period of it would
# reject any input).
_OUTPUT_LIMIT = 1e100  # px
_GROWTH_LIMIT = 1e50
_STATE_LIMIT = 1e100  # |x_i(0)|
_REWARD_SCALE_RANGE = (1e-50, 1e50)  # px
_PENALTY_LIMIT = 1e100
#: The default ``reward_width`` as a share of the room to the sensor edge (less 3 sigma, the
#: nearest axis' ``_edge_distances``): a step earns 1/2 at this error, 1/17 at the edge
_REWARD_WIDTH_ROOM = 0.25
_SPREAD_LIMIT = 1e6  # init_spread: the draw is scaled to 0.9 of the room anyway
_STATE = "options['state']"  # the field a given x(0) is checked as



def spec_with_length(spec: EnvSpec | None, steps: int | None) -> EnvSpec | None:
    """``spec`` with ``max_episode_steps = steps`` (the episode's real length in agent
    steps), a copy where that changes it: the caller's spec (the registry's) stays as it was."""
    if spec is None or spec.max_episode_steps == steps:
        return spec
    spec = copy.copy(spec)
    spec.max_episode_steps = steps
    return spec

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
    of step ``s0 + j N + Ne - 1 + readout_steps``, never earlier. These equations, the
    constants and the step's decisions (input, reward, exit, truncation, the frame cycle)
    are ``env.step_model``, a frozen :class:`~blur_env.step_model.StepModel` that
    :class:`~blur_env.vector.TipTiltMirrorVectorEnv` shares.

    ## Action Space

    ``Box(-1, 1, (axes,), float32)``, normalized. The physical input is
    ``u = a * action_scale`` per axis; by default ``action_scale`` is the constant input
    whose steady-state output puts the spot 3 kernel sigmas inside the nearest sensor edge
    (``|dc_gain| * action_scale = distance``; 1.0 when the DC gain is zero or infinite).
    Where the DC gain is so far below the transient gain that this input's response could
    leave 1e100 px within the first frame period, it is the input whose worst-case response
    ``(|D| + sum_k |C A^k B|) * action_scale`` over that period is the distance instead.
    Out-of-range actions are clipped; non-finite or wrongly shaped ones raise ValueError,
    ones of the wrong kind (a bool -- ``True`` is no full-scale 1.0 --, complex numbers,
    strings) ``InvalidInputError``.

    ## Observation Space

    ``Dict``:

    | key         | space                                  | meaning                                   |
    |-------------|----------------------------------------|-------------------------------------------|
    | `image`     | `Box(lo, hi, (H, W), float32)`         | latest delivered frame (zeros before one) |
    | `new_frame` | `Discrete(2)`                          | 1 on the step that delivered a new frame  |
    | `frame_age` | `Box(0, N + r + 1, (1,), float32)`     | fast steps since the shown frame's last   |
    |             |                                        | exposed step (0 on delivery without       |
    |             |                                        | read-out delay); before the first frame,  |
    |             |                                        | the steps since reset                     |
    | `exposing`  | `Discrete(2)`                          | 1 if the next fast step is exposed: the   |
    |             |                                        | next action shows in a frame              |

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

    ``r = (1 / (1 + c) + 1 / (1 + c / c0)) / 2`` per fast step, with the cost ``c =
    ||y(k) - y_ref||^2 / reward_scale^2 + action_penalty * ||a||^2``, ``y`` the spot
    displacement per axis in pixels, ``y_ref`` the reference (default 0: the rest position),
    ``reward_scale`` the kernel's sigma along ``eta_x`` by default (15 px, the spot radius:
    the weights the LQR loops use) and ``c0 = (reward_width / reward_scale)^2``
    (``step_model.cost_scale``). The sharp half turns at one spot radius and pays for holding
    the spot on its reference; the wide half turns at ``reward_width``, by default a quarter
    of the room from rest to the nearest sensor edge less 3 sigma (189 px on the row), and
    still falls over the hundreds of px a poor loop wanders, where the sharp half alone pays
    the same ~0 for 50 px as for 500. So: 1 on the reference, 0.75 at 15 px, 0.51 at 50 px,
    0.40 at 100 px, 0.14 at 300 px, 0.063 at 500 px, 0.026 at the edge; ``reward_width =
    reward_scale`` is the sharp ``1 / (1 + c)`` alone. With ``control_steps = M`` an action
    holds for M fast steps and ``step`` returns the sum of their rewards, so an episode's
    return is the sum over its fast steps whatever M: at most 12 000 in the default 30 frames.

    Range: every step on the sensor earns between ``worst_step_reward`` (the spot on the
    sensor corner farthest from ``y_ref``, at full action: 0.026 on the row) and 1. The step
    on which the spot leaves the sensor earns its own reward (about the worst step's: the spot
    is at an edge) less ``exit_penalty`` (default 0, at most 100) and ends the episode, which
    forfeits every step left.

    Leaving never pays: take any policy and any episode in which it leaves after fast step
    ``T``; its return is the sum of its rewards up to ``T`` less ``exit_penalty``. Any way
    of staying on the sensor from that same state on (the same actions up to ``T``, then
    anything that keeps the spot on) earns those same rewards up to ``T`` and then more than
    0 on every step, so it returns more. No transition is large: a fast step on the sensor
    earns a reward in ``[worst_step_reward, 1]``, the exit's step one in ``[-exit_penalty,
    1]``; with the default ``exit_penalty`` the exit's step is about the worst step on the
    sensor (the spot just past an edge; on the registered ids, where ``y_ref`` is the
    sensor's centre, at most 1.001 times it, measured), where the reward before (Version
    History) charged an exit ``-worst_step_reward`` for every step left, up to 12 000 times
    the worst step.

    ``reward_threshold`` of each registration (``blur_env.REWARD_THRESHOLDS``): 11 500 for
    ``TipTiltMirror-v0`` (a constant 4.5 px error over the episode), 10 000 for the disturbed
    variants (10.5 px). Doing nothing never reaches it (seeds 0-59; on the undisturbed task
    600 seeds, best 11 426) and the oracle LQR on the true state reaches it on every seed
    measured (docs/task.md).

    ## Starting State

    ``options={"state": x0}`` sets ``x(0)`` (shape ``(axes * n,)``, axis-major): real,
    finite, every ``|x_i(0)| <= 1e100``, and its free output ``C A^k x(0)`` within 1e100 px
    over the first frame period (so that every reward stays finite; for a diverging plant,
    until ``C A^k`` has grown 1e50-fold). Otherwise
    ``x(0) ~ N(0, s^2 W_N)`` per axis, with ``W_N = sum_{k<N} A^k B B^T A^kT`` the state
    covariance one frame period of white input produces, ``s`` chosen so that the output
    standard deviation is ``init_spread`` times the distance to the sensor edge (less 3
    sigma), and the draw scaled down if its free response over the episode would leave
    90 % of that distance. The spot starts on the sensor.

    ## Episode End

    Terminated when the spot centre ``eta0 + y(k)`` leaves the sensor: the episode forfeits
    the steps left (and pays ``exit_penalty`` once, 0 by default). Truncated after
    ``s0 + max_frames * N`` fast steps (30 frames, the paper's J, by default; 12 000
    steps), which is ``episode_steps =
    ceil((s0 + max_frames N) / control_steps)`` agent steps (1200 with ``control_steps=10``).
    The env's own arguments decide the episode: no registered id has a time limit
    (``max_episode_steps=None``, so ``gym.make`` adds no ``TimeLimit`` that would override
    ``max_frames``), and ``env.spec.max_episode_steps`` reports ``episode_steps`` (None
    with ``max_frames=None``). The fixed variants keep their 30 frames by default, for
    comparability; ``gym.make(id, max_episode_steps=K)`` still truncates after K agent
    steps where that comes first (its ``TimeLimit``'s spec says K).

    ## Arguments

    | argument         | type                                       | default          | meaning                     |
    |------------------|--------------------------------------------|------------------|-----------------------------|
    | `plant`          | `Plant`, a sequence of them, None          | `Plant.fsm()`    | every axis, or one per axis |
    | `timing`         | `Timing`, None                             | `Timing()`       | 1 ms, N = 400, Ne = 100     |
    | `camera`         | `Camera`, None                             | `Camera()`       | the 1 x 1600 row sensor     |
    | `axes`           | int: 1 or 2                                | 1                | 2 needs a 2-D sensor        |
    | `disturbance`    | None, `White`/`Vibration`/`BandLimited`, dict | None          | enters through Bw           |
    | `render_mode`    | None, `"rgb_array"`, `"human"`             | None             | what `render()` does        |
    | `max_frames`     | int >= 1, None                             | 30               | None: no truncation         |
    | `reference`      | float or (axes,) floats, at most 1e100     | 0.0              | y_ref of the reward (px)    |
    | `reward_scale`   | float in [1e-50, 1e50], None               | kernel sigma_x   | px of error for cost 1      |
    | `action_penalty` | float in [0, 1e100]                        | 0.0              | weight of ``||a||^2``       |
    | `action_scale`   | float > 0 or (axes,) of them, None         | see Action Space | input u per unit action     |
    | `init_spread`    | float in [0, 1e6]                          | 0.25             | see Starting State          |
    | `control_steps`  | int in [1, N]                              | 1                | fast steps an action holds  |
    | `exit_penalty`   | `"auto"` (0), float in [0, 100]            | `"auto"`         | see Rewards                 |
    | `reward_width`   | float, reward_scale to 1e50 reward_scale, None | room / 4     | px: the wide half at 1/2    |

    The response to full-scale input (``action_scale``) and to the disturbance's bound
    (10 std of ``White``/``BandLimited``, the summed amplitudes of ``Vibration``) must each
    keep the outputs within 1e100 px over the horizon of ``options["state"]``'s check, and
    a frame of the exposure within the camera's limits (:meth:`Camera.check_exposure`).
    Errors follow :mod:`blur_env.errors`: ``InvalidInputError`` (a ``ValueError`` and a
    ``TypeError``) for a value of the wrong kind, ``ValueError`` for one out of range, each
    naming the field.

    A camera whose stray light changes (``Camera(stray_light=blur_env.Changing(...))``,
    ``camera.stray_changes``) gives frame ``j`` the light of that frame: the env passes each
    frame's index ``j`` and its exposure's first fast step ``s0 + jN`` to
    :meth:`Camera.capture` (``frame=``, ``first_step=``), so a light of unit ``"frame"`` is
    ``Changing.image(shape, j)`` over the whole exposure and one of unit ``"step"`` its mean
    over fast steps ``s0 + jN .. s0 + jN + Ne - 1``; ``j`` restarts at 0 with every
    ``reset()``. A static light is the same in every frame, as before.

    Examples:
        >>> import gymnasium as gym
        >>> import numpy as np
        >>> import blur_env  # registers TipTiltMirror-v0
        >>> env = gym.make("TipTiltMirror-v0")
        >>> obs, info = env.reset(seed=0)
        >>> sorted(obs)
        ['exposing', 'frame_age', 'image', 'new_frame']
        >>> obs["image"].shape, info["state"].shape
        ((1, 1600), (2,))
        >>> obs, reward, terminated, truncated, info = env.step(np.zeros(1, dtype=np.float32))
        >>> info["state"].shape, info["step"], obs["new_frame"], terminated, truncated
        ((2,), 1, 0, False, False)
        >>> env.close()

    ## Rendering

    ``render()`` returns the latest delivered frame with its true exposure path (red
    points), a uint8 RGB picture drawn with numpy alone; ``metadata["render_fps"]`` is
    ``1 / (Tf control_steps)``, so a video of one picture per step plays in real time.
    Gymnasium's ``RecordVideo`` takes such a picture on every step (it needs moviepy:
    ``pip install "gymnasium[other]"``): with ``control_steps=1``, 1000 video frames per
    second of simulated time, 400 identical ones per camera frame. For one video frame per
    camera frame, with a legend and the frame's times, wrap the env in
    :class:`blur_env.video.RecordCameraVideo` (about 0.1 MB per 30-frame episode); for an
    estimator's path drawn with the truth, ``blur-env simulate --video``.

    ## Version History

    - v0: initial release; the exit penalty, ``frame_age``, ``exposing`` and
      ``control_steps`` came before the first published results. Stray light that changes
      while the camera runs (``blur_env.Changing``) came later: it adds a camera, and
      changes no frame of a static light (the frames are bit for bit those before it).
    - v0, reward: the reward was ``-c``, the cost above, and leaving the sensor
      cost ``-worst_step_reward`` for every step left (``exit_penalty``'s old meaning, up
      to 1e100). That exit was one transition of about -3.4e7, 12 000 times the worst step
      on the sensor: it wrecked value targets and reward normalization, and SB3's default
      PPO learned nothing (71 px against 75 with no control). The reward is now
      ``1 / (1 + c)`` in (0, 1], the same order of the outcomes step by step (a smaller
      cost, a larger reward), leaving forfeits the rest instead of paying for it, and
      ``exit_penalty`` is a one-time cost in [0, 100] (default 0). The single
      ``reward_threshold`` of -12 000, met by doing nothing on some seeds and missed by the
      oracle LQR on a quarter, is one per id. Frames, states and ``info`` are bit for bit
      those before; only rewards changed.
    - v0, reward width: ``1 / (1 + c)`` turned at one spot radius (15 px) and paid about 0
      for any error past 50 px, so a spot 50 px off earned what one 500 px off did: SB3's
      default PPO raised its return while its RMS error stayed near 80 px, and 5 of 18
      held-out episodes left the sensor. The reward is now the mean of that sharp half and a
      wide one, ``1 / (1 + c / c0)``, ``c0`` from ``reward_width`` (default a quarter of the
      room to the edge, 189 px on the row): the same order of outcomes step by step, bounded
      in (0, 1] as before, with slope over the tens to hundreds of px a loop sees;
      ``reward_width = reward_scale`` is the reward before, bit for bit. The wide half alone
      was measured too and rejected: doing nothing on ``TipTiltMirror-v0`` then returns up
      to 11 977 (a seed with little ringing), more than the oracle LQR on 5 % of seeds, so no
      threshold could part them. The thresholds were measured again. Frames, states and
      ``info`` are bit for bit those before; only rewards changed.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 1000}  # per instance: 1 / (Tf M)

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
        control_steps: int = 1,
        exit_penalty: float | str = "auto",
        reward_width: float | None = None,
    ):
        self.plants, self.timing, self.camera, self.axes = resolve_model(
            plant, timing, camera, axes
        )
        H, W = self.camera.shape
        self.n = self.plants[0].n
        self.disturbance = make_disturbance(disturbance)
        modes = self.metadata["render_modes"]
        if render_mode is not None and not isinstance(render_mode, str):
            raise InvalidInputError(f"render_mode must be None or one of {modes}, got {render_mode!r}", "render_mode")
        if render_mode is not None and render_mode not in modes:
            raise InvalidValueError(f"render_mode must be None or one of {modes}, got {render_mode!r}", "render_mode")
        self.render_mode = render_mode
        self.max_frames = None if max_frames is None else integer("max_frames", max_frames, 1)
        self.reference = self._vector("reference", reference, 0.0, _OUTPUT_LIMIT)
        sx = float(self.camera.kernel.std[0])
        reward_scale = sx if reward_scale is None else number("reward_scale", reward_scale, positive=True)
        lo, hi = _REWARD_SCALE_RANGE
        if not lo <= reward_scale <= hi:  # 1 / scale^2 must be a finite, non-zero weight
            raise InvalidValueError(f"reward_scale must lie in [{lo:g}, {hi:g}] px, got {reward_scale!r}",
                                    "reward_scale")
        action_penalty = number("action_penalty", action_penalty, nonnegative=True, limit=_PENALTY_LIMIT)
        self.init_spread = number("init_spread", init_spread, nonnegative=True, limit=_SPREAD_LIMIT)
        control_steps = integer("control_steps", control_steps, 1, self.timing.frame_steps)
        # render() shows the env after each step: a video of one picture per step plays in
        # real time at 1 / (Tf M) pictures per second (Gymnasium's RecordVideo reads this)
        self.metadata = {**self.metadata, "render_fps": 1.0 / (self.timing.tf * control_steps)}
        if isinstance(exit_penalty, str) and exit_penalty != "auto":
            raise InvalidValueError(f"exit_penalty must be 'auto' or a number in [0, {EXIT_PENALTY_LIMIT:g}], "
                                    f"got {exit_penalty!r}", "exit_penalty")
        if not isinstance(exit_penalty, str):
            exit_penalty = number("exit_penalty", exit_penalty, nonnegative=True, limit=EXIT_PENALTY_LIMIT)

        self.discrete = [discretize(p, self.timing.tf) for p in self.plants]
        # one block-diagonal system over the axis-major state: one dot per matrix per step
        self.stacked = stack_axes(self.discrete)
        self._half_range = self._edge_distances()
        cost_scale = self._cost_scale(reward_width, reward_scale)
        self._init_cov, self._free_response, self._checked = self._initial_distribution()
        self.action_scale = self._action_scale(action_scale)
        self._check_input_responses(action_scale is None)
        last_step = math.inf if self.max_frames is None else self.timing.frame_start(self.max_frames)
        #: agent steps (``step`` calls) per episode, ``ceil((s0 + max_frames N) / control_steps)``:
        #: the env truncates itself there (None: ``max_frames=None``, no truncation); ``spec``
        #: reports it as ``max_episode_steps``
        self.episode_steps = None if self.max_frames is None else -(-last_step // control_steps)
        lo_b, hi_b = self.camera.output_bounds(self.axes)
        far = np.maximum(np.abs(lo_b - self.reference), np.abs(hi_b - self.reference))
        #: the reward of the worst fast step on the sensor: the spot on the sensor corner
        #: farthest from the reference, at full action (every step on the sensor earns more
        #: than 0 and at most 1)
        worst_cost = float(np.sum(far**2)) / reward_scale**2 + action_penalty * self.axes
        self.worst_step_reward = 0.5 / (1.0 + worst_cost) + 0.5 / (1.0 + worst_cost / cost_scale)
        t, st = self.timing, self.stacked
        self._step_model = StepModel(
            A=st.A, B=st.B, Bw=st.Bw, C=st.C, D=st.D, start_step=t.start_step, frame_steps=t.frame_steps,
            exposure_steps=t.exposure_steps, readout_steps=t.readout_steps, control_steps=control_steps,
            action_scale=self.action_scale.tolist(), action_penalty=action_penalty,
            reference=self.reference.tolist(), reward_scale=reward_scale, cost_scale=cost_scale,
            output_low=lo_b.tolist(), output_high=hi_b.tolist(),
            # leaving the sensor never pays without a penalty: it forfeits the steps left,
            # each worth more than 0 ("auto": none)
            exit_penalty=0.0 if exit_penalty == "auto" else exit_penalty,
            truncation_step=last_step,
        )
        self._z = np.zeros(self._step_model.nz)  # [x(k); u(k); w(k)]
        self._action_shape = (self.axes,) if self.axes > 1 else ()

        self.action_space = spaces.Box(-1.0, 1.0, shape=(self.axes,), dtype=np.float32)
        big = float(np.finfo(np.float32).max)  # finite bounds: the checkers warn on infinite ones
        lo, hi = (0.0, self.camera.saturation) if self.camera.bits is not None else (-big, big)
        self.observation_space = spaces.Dict(
            {
                "image": spaces.Box(lo, hi, shape=(H, W), dtype=np.float32),
                "new_frame": spaces.Discrete(2),
                "frame_age": spaces.Box(0.0, float(self._max_age()), shape=(1,), dtype=np.float32),
                "exposing": spaces.Discrete(2),
            }
        )
        self._k = 0
        self._age_box = np.zeros(1, dtype=np.float32)  # frame_age's template: each step hands out a copy
        self._pending: deque | None = None  # the episode's state exists after reset()
        self._frame_path = None
        self._fig = None

    # the step's constants: read-only, the step model's -------------------------------------
    @property
    def step_model(self) -> StepModel:
        """The frozen :class:`~blur_env.step_model.StepModel` every step runs on (the matrices,
        the frame cycle, the input scale, the reward, the sensor's bounds, the episode's end),
        built once from the arguments; a :class:`~blur_env.vector.TipTiltMirrorVectorEnv`
        over this env shares the same object."""
        return self._step_model

    @property
    def reward_scale(self) -> float:
        """The pointing error (px) whose cost is 1, the reward's sharp half at 1/2
        (``step_model.reward_scale``)."""
        return self._step_model.reward_scale

    @property
    def action_penalty(self) -> float:
        """The weight of ``||a||^2`` in the reward (``step_model.action_penalty``)."""
        return self._step_model.action_penalty

    @property
    def exit_penalty(self) -> float:
        """What the exit's transition costs once, beside the steps it forfeits
        (``step_model.exit_penalty``; 0 for ``"auto"``)."""
        return self._step_model.exit_penalty

    @property
    def control_steps(self) -> int:
        """Fast steps an action holds (``step_model.control_steps``)."""
        return self._step_model.control_steps

    # construction helpers -------------------------------------------------------------
    def _max_age(self) -> int:
        """The largest ``frame_age``: before the first frame, or between two deliveries."""
        t = self.timing
        return max(t.start_step + t.exposure_steps + t.readout_steps, t.frame_steps + t.readout_steps) + 1

    def _vector(self, name: str, value, default: float, limit: float) -> np.ndarray:
        if value is None:
            return np.full(self.axes, default)
        v = real_array(name, value, finite=False).reshape(-1)
        if v.size == 1:
            v = np.repeat(v, self.axes)
        if v.shape != (self.axes,) or not np.all(np.isfinite(v)):
            raise InvalidValueError(f"{name} must be finite with {self.axes} value(s), got {value!r}", name)
        if np.any(np.abs(v) > limit):
            raise InvalidValueError(f"{name} must be at most {limit:g} in magnitude, got {value!r}", name)
        return v

    def _edge_distances(self) -> np.ndarray:
        """Per axis: how far the spot may move from rest and keep 3 sigma inside the sensor."""
        full = self.camera.room(self.axes, 0.0)  # distance from eta0 to the nearest edge
        d = self.camera.room(self.axes, _SPOT_MARGIN_SIGMAS)
        # a sensor narrower than the margin still needs a usable range
        return np.where(d > 0, d, np.maximum(full, 0.5))

    def _cost_scale(self, reward_width, reward_scale: float) -> float:
        """``c0 = (reward_width / reward_scale)^2``, ``reward_width`` checked (default: the
        share ``_REWARD_WIDTH_ROOM`` of the nearest axis' room, ``c0`` then clipped to [1, 1e100])."""
        if reward_width is None:
            width = float(np.min(self._half_range)) * _REWARD_WIDTH_ROOM
            return min(max((width / reward_scale) ** 2, 1.0), COST_SCALE_LIMIT)
        reward_width = number("reward_width", reward_width, positive=True)
        c0 = (reward_width / reward_scale) ** 2
        if not 1.0 <= c0 <= COST_SCALE_LIMIT:  # c / c0 finite for every finite cost; c0 >= 1 keeps it so
            raise InvalidValueError(f"reward_width must lie in [reward_scale, 1e50 reward_scale] = [{reward_scale:g}, "
                                    f"{reward_scale * 1e50:g}] px, got {reward_width!r}", "reward_width")
        return c0

    @property
    def reward_width(self) -> float:
        """The pointing error (px) at which the reward's wide half is 1/2 (without an action
        penalty): ``reward_scale * sqrt(step_model.cost_scale)``."""
        return self._step_model.reward_scale * math.sqrt(self._step_model.cost_scale)

    def _action_scale(self, action_scale) -> np.ndarray:
        if action_scale is not None:
            v = self._vector("action_scale", action_scale, 1.0, math.inf)
            if np.any(v <= 0):
                raise InvalidValueError(f"action_scale must be > 0, got {action_scale!r}", "action_scale")
            return v
        scale = []
        for plant, dist in zip(self.plants, self._half_range):
            g = abs(plant.dc_gain())
            with np.errstate(over="ignore"):  # a denormal gain
                s = dist / g if np.isfinite(g) and g > 0 else 1.0
            scale.append(s if np.isfinite(s) else 1.0)
        return np.array(scale)

    def _initial_distribution(self):
        """Per axis: the covariance of the random x(0), the free output rows C A^k over the
        episode that scale the draw, and those over the checked horizon (``_checked_rows``)."""
        N = self.timing.frame_steps
        horizon = self.timing.start_step + N * (self.max_frames or 30)
        horizon = min(horizon, 20000)
        covs, O, checked = [], [], []
        # a fast-diverging or lopsided plant overflows somewhere: kept finite below, not warned
        with np.errstate(over="ignore", invalid="ignore", under="ignore"):
            for d, dist in zip(self.discrete, self._half_range):
                # W_N, over fewer steps where one frame period of a diverging axis overflows
                steps = N
                Wk = controllability_gramian(d.A, d.B, steps)
                while steps > 1 and not np.all(np.isfinite(Wk)):
                    steps //= 2
                    Wk = controllability_gramian(d.A, d.B, steps)
                var_y = float((d.C @ Wk @ d.C.T)[0, 0]) if np.all(np.isfinite(Wk)) else math.nan
                cov = np.zeros((self.n, self.n))  # at rest, where no spread can be scaled
                if math.isfinite(var_y) and var_y > 0:
                    cov = (self.init_spread * dist) ** 2 / var_y * Wk
                    if not np.all(np.isfinite(cov)):  # too lopsided to scale: W's shape, drawn
                        big = np.max(np.abs(Wk))  # at the state limit and scaled down on draw
                        cov = Wk * (_STATE_LIMIT / big) ** 2
                        cov = cov if np.all(np.isfinite(cov)) else np.zeros((self.n, self.n))
                covs.append(cov)
                # free output response y(k) = C A^k x0 over the episode, (K, n), cut where it
                # overflows (a fast-diverging plant): the draw is scaled on what is finite
                rows = np.einsum("j,kji->ki", d.C[0], matrix_powers(d.A, horizon))
                finite = np.all(np.isfinite(rows), axis=1)
                bad = ~(finite & np.all(np.abs(rows) <= 1e150, axis=1))
                O.append(rows[: int(np.argmax(bad))] if bad.any() else rows)
                checked.append(self._checked_rows(rows[: int(np.argmin(finite))] if not finite.all() else rows))
        return covs, O, checked

    def _checked_rows(self, rows: np.ndarray) -> np.ndarray:
        """C A^k over the checked horizon: k < N, and before C A^k has grown 1e50-fold."""
        rows = rows[: self.timing.frame_steps]
        scale = np.max(np.abs(rows[0])) if len(rows) else 0.0
        if scale > 0:
            grown = np.max(np.abs(rows), axis=1) > _GROWTH_LIMIT * scale
            if grown.any():
                rows = rows[: int(np.argmax(grown))]
        return rows

    def _check_input_responses(self, default_scale: bool) -> None:
        """Reject an action scale or disturbance that could drive the outputs beyond
        _OUTPUT_LIMIT within the first frame period (the reward would overflow).

        Worst case over the checked horizon K: ``|y| <= s (|D| + sum_{k<K-1} |C A^k B|)`` for
        inputs ``|u| <= s``, ``|y| <= b sum_{k<K-1} |C A^k Bw|`` for a disturbance bound ``b``.
        """
        bound = 0.0 if self.disturbance is None else self.disturbance.bound
        with np.errstate(over="ignore", invalid="ignore"):
            for a, (d, rows) in enumerate(zip(self.discrete, self._checked)):
                rows = rows[:-1]
                gain_u = abs(float(d.D[0, 0])) + float(np.sum(np.abs(rows @ d.B[:, 0])))
                reach = self.action_scale[a] * gain_u
                if default_scale and not reach <= _OUTPUT_LIMIT:
                    # a DC gain far below the transient gain: the input whose worst-case
                    # response over the horizon just reaches the room instead
                    s = self._half_range[a] / gain_u
                    self.action_scale[a] = s if np.isfinite(s) and s > 0 else 1.0
                    reach = self.action_scale[a] * gain_u
                if not reach <= _OUTPUT_LIMIT:
                    which = (
                        "the default action_scale (from the plant's gains; pass a smaller one)"
                        if default_scale else "action_scale"
                    )
                    raise InvalidValueError(
                        f"{which} {float(self.action_scale[a])!r} of axis {a}: full-scale input moves the "
                        f"plant's output by up to {reach:.3g} px within the first frame period; at most "
                        f"{_OUTPUT_LIMIT:g} keeps the reward finite", "action_scale"
                    )
                if bound > 0:
                    reach = bound * float(np.sum(np.abs(rows @ d.Bw[:, 0])))
                    if not reach <= _OUTPUT_LIMIT:
                        raise InvalidValueError(
                            f"disturbance {self.disturbance!r} moves the plant's output of axis {a} by up to "
                            f"{reach:.3g} px within the first frame period (|w| up to {bound:.3g}); at most "
                            f"{_OUTPUT_LIMIT:g} keeps the reward finite", "disturbance"
                        )

    # gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Start an episode.

        Args:
            seed: a non-negative integer seeds ``np_random`` (None: keep its stream).
            options: None or a dict; its one key ``"state"`` sets x(0) (see Starting State).

        Returns:
            ``(observation, info)``; ``info["state"]`` is x(0), ``info["output"]`` y(0).

        Raises:
            InvalidInputError: ``seed`` not an integer, ``options`` not a dict, or a state
                of the wrong kind (strings, bools, complex numbers).
            ValueError: a negative seed, an unknown option, or a state of the wrong shape,
                not finite or too large (see Starting State).
        """
        if seed is not None:
            seed = integer("seed", seed, 0)  # gymnasium's own check raises a bare Error
        super().reset(seed=seed)
        options = reset_options(options, "x0")
        if options.get("state") is not None:
            x0 = self.check_state(options["state"])
        else:
            x0 = self.draw_state()
        self._z = np.zeros(self._step_model.nz)
        self._z[: self._step_model.nx] = x0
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
        self._w_block = np.zeros((self.timing.frame_steps, self.axes))
        self._w_pos = self.timing.frame_steps  # used up: the first step draws the first block
        info = {
            "state": x0.copy(),
            "output": self._step_model.C @ x0,
            "input": np.zeros(self.axes),
            "frame_index": -1,
            "frame_ready": False,
            "step": 0,
        }
        if self.render_mode == "human":
            self.render()
        return self._observation(False), info

    def _observation(self, new_frame: bool) -> dict:
        """The observation after ``self._k`` fast steps (the frame cycle's phase from the step model)."""
        age, exposing = self._step_model.phase(self._k, self._frame_index)
        box = self._age_box
        box[0] = age
        return {
            "image": self._frame.copy(),
            "new_frame": int(new_frame),
            "frame_age": box.copy(),
            "exposing": int(exposing),  # whether the next action shows in a frame
        }

    def check_state(self, value) -> np.ndarray:
        """``options['state']`` checked (see Starting State): the batched env checks each row with it.

        Args:
            value: x(0), shape ``(axes * n,)``, axis-major.

        Returns:
            A flat float copy.

        Raises:
            InvalidInputError: not real numbers (strings, bools, complex numbers).
            ValueError: the wrong shape, not finite, above 1e100 in magnitude, or a free
                output beyond 1e100 px within the first frame period.
        """
        nx = self.axes * self.n
        x0 = real_array(_STATE, value, finite=False)
        if x0.shape != (nx,):  # exactly: a (1, nx) or (axes, n) array is not silently flattened
            raise InvalidValueError(
                f"options['state'] must have shape ({nx},) (axes * n, axis-major), got shape "
                f"{x0.shape}: {x0.tolist()}", _STATE
            )
        if not np.all(np.isfinite(x0)):
            raise InvalidValueError(f"options['state'] must be finite, got {x0.tolist()}", _STATE)
        if np.max(np.abs(x0)) > _STATE_LIMIT:
            raise InvalidValueError(
                f"options['state'] must be at most {_STATE_LIMIT:g} in magnitude, got {x0.tolist()}", _STATE)
        with np.errstate(over="ignore", invalid="ignore"):
            first = self._step_model.M[:, :nx] @ x0
            peak = max(
                float(np.max(np.abs(rows @ x0[a * self.n : (a + 1) * self.n]), initial=0.0))
                for a, rows in enumerate(self._checked)
            )
        if not (np.all(np.isfinite(first)) and peak <= _OUTPUT_LIMIT):
            raise InvalidValueError(
                f"options['state'] {x0.tolist()} drives the plant's free output C A^k x(0) to "
                f"{peak:.3g} px within the first frame period; at most {_OUTPUT_LIMIT:g} keeps the reward finite",
                _STATE,
            )
        return x0

    def draw_state(self, rng: np.random.Generator | None = None) -> np.ndarray:
        """A random x(0), as ``reset()`` draws it (see Starting State).

        Args:
            rng: the stream to draw from: the env's ``np_random`` by default (the batched
                env passes each sub-env's own).

        Returns:
            The state, shape ``(axes * n,)``, axis-major.
        """
        rng = self.np_random if rng is None else rng
        parts = []
        for a, cov in enumerate(self._init_cov):
            x = rng.multivariate_normal(np.zeros(self.n), cov, method="eigh")
            with np.errstate(over="ignore", invalid="ignore"):  # inf: start at rest
                peak = max(np.max(np.abs(rows @ x), initial=0.0) if x.any() else 0.0
                           for rows in (self._free_response[a], self._checked[a]))
            limit = 0.9 * self._half_range[a]
            if peak > limit:
                x *= limit / peak if math.isfinite(peak) else 0.0
            big = np.max(np.abs(x))
            if big > _STATE_LIMIT:  # the bound a given state must keep, for the draw too
                x *= _STATE_LIMIT / big
            parts.append(x)
        return np.concatenate(parts)

    def step(self, action):
        """Apply u(k) = clip(action) * action_scale for fast step k (``control_steps`` of them).

        Args:
            action: (axes,) real numbers (a scalar too, for one axis), float32 or float64.

        Returns:
            ``(observation, reward, terminated, truncated, info)`` (see the class docstring).

        Raises:
            gymnasium.error.ResetNeeded: before the first ``reset()``.
            InvalidInputError: an action of the wrong kind (bool, complex, string, None).
            ValueError: an action of the wrong shape or not finite.
        """
        if self._pending is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        model = self._step_model
        # the hot path: one product [x(k+1); 0; 0; y(k)] = M [x(k); u(k); w(k)] per fast step,
        # the rest in Python floats (the step model's decisions take numbers as they take arrays)
        nx, nz, M = model.nx, model.nz, model.M
        z = out = self._z
        action_cost = model.inputs(self._action_values(action), z, nx)
        reward, new_frame, terminated = 0.0, False, False
        disturbed = self.disturbance is not None
        pending, k = self._pending, self._k
        for s in range(model.control_steps):  # the action holds for control_steps fast steps
            if disturbed:
                z[nx + model.axes :] = self._next_w()
            if s:  # the next fast step starts from the new state, with the same input
                z[:nx] = out[:nx]
            out = M.dot(z)  # np.dot's product, without its dispatch (a third of its cost here)
            y = out[nz:]
            i, exposed = model.exposure(k)
            if exposed:
                self._exposure[i] = y
                if model.closes(i):
                    self._expose(model.frame_of(k), k)
            while pending and pending[0][0] <= k:
                _, self._frame_index, self._frame, self._frame_path = pending.popleft()
                new_frame = True
            self._k = k = k + 1
            r, on_sensor = model.score(y.tolist(), action_cost)
            reward += r
            truncated = model.truncates(k)
            if not on_sensor:  # leaving forfeits the steps left, each worth more than 0
                reward -= model.exit_cost(k)
                terminated = True
                break
            if truncated:
                break
        self._z = out[:nz]  # [x(k+1); zeros]: the next step writes its u and w there
        if new_frame and self.render_mode == "human":
            self.render()
        info = {
            "state": out[:nx].copy(),
            "output": y,
            "input": z[nx : nx + model.axes].copy(),  # u(k), after clipping and scaling
            "frame_index": self._frame_index,
            "frame_ready": new_frame,
            "step": k,
        }
        return self._observation(new_frame), reward, terminated, truncated, info

    def _action_values(self, action) -> list:
        """The action's values, one float per axis, or an error naming it (the checks the
        step needs first; a bool, a complex number or a string is not an action)."""
        axes = self.axes
        if type(action) is not np.ndarray:
            # is_real: numpy would read True as full-scale 1.0 and "0.5" as 0.5
            if not is_real(action):
                raise InvalidInputError(f"action must be real numbers, an array of shape ({axes},), got {action!r}",
                                        "action")
            try:
                action = np.asarray(action, dtype=np.float64)
            except (TypeError, ValueError) as exc:  # ragged nesting
                raise InvalidInputError(f"action must be an array of shape ({axes},), got {action!r}",
                                        "action") from exc
        elif action.dtype.kind not in "fiu":  # bool, complex, strings, objects
            raise InvalidInputError(f"action must be real numbers, got {action!r} of dtype {action.dtype}", "action")
        if action.shape != self._action_shape and action.shape != (axes,):
            raise InvalidValueError(f"action must have shape ({axes},), got {action.shape}", "action")
        if action.dtype.char not in "efd":  # integers, long doubles: Python floats below
            action = action.astype(np.float64)
        vals = action.tolist()
        if type(vals) is not list:
            vals = [vals]
        for v in vals:
            if not -math.inf < v < math.inf:  # False for NaN too
                raise InvalidValueError(f"action must be finite, got {action!r}", "action")
        return vals

    @property
    def frame_path(self) -> np.ndarray | None:
        """Spot centres (Ne, 2) of the latest delivered frame's exposure (ground truth)."""
        return None if self._frame_path is None else self._frame_path.copy()

    @property
    def state(self) -> np.ndarray:
        """The true state x(k), axis-major (a copy)."""
        return self._z[: self._step_model.nx].copy()

    @property
    def frame(self) -> np.ndarray | None:
        """The latest delivered frame (H, W), float32 counts, a copy: what the observation's
        ``image`` shows (zeros before the first frame; None before ``reset()``)."""
        return None if self._pending is None else self._frame.copy()

    @property
    def frame_index(self) -> int:
        """The latest delivered frame's index j (-1 before the first, and before ``reset()``)."""
        return self._frame_index if self._pending is not None else -1

    @property
    def fast_steps(self) -> int:
        """The fast steps taken since ``reset()`` (``info["step"]``; 0 before it)."""
        return self._k

    @property
    def spec(self) -> EnvSpec | None:
        """The env's ``EnvSpec`` (``gymnasium.make`` sets it), whose ``max_episode_steps`` is
        the env's own episode length :attr:`episode_steps`, in agent steps.

        ``gymnasium.make`` sets ``max_episode_steps=None`` on the env it built and applies a
        time limit in a ``TimeLimit`` wrapper above it: none for the registered ids (their
        episode is the env's own, ``s0 + max_frames N`` fast steps, which follows
        ``max_frames``, the timing and ``control_steps``), or the user's
        ``gym.make(..., max_episode_steps=K)``, which that wrapper's spec reports. So the
        env's spec says how long the episode really is, and ``gym.make(env.spec)`` builds the
        same env (its ``TimeLimit`` then ends the episode on the step the env ends it).
        """
        return self.__dict__.get("_spec")

    @spec.setter
    def spec(self, value: EnvSpec | None) -> None:
        self.__dict__["_spec"] = spec_with_length(value, getattr(self, "episode_steps", None))

    def _expose(self, j: int, k: int) -> None:
        # frame j's light (a changing stray light's at j, or over its exposure's fast steps)
        img = self.camera.capture(self._exposure, self.timing.tf, self.np_random, frame=j,
                                  first_step=self._step_model.exposure_start(j))
        path = self.camera.positions(self._exposure)
        self._pending.append((self._step_model.delivery_step(k), j, img.astype(np.float32), path))

    def _next_w(self) -> np.ndarray:
        """w(k): the disturbance block's next value, a block (a frame period) drawn from
        ``np_random`` when the last is used up (the batched env's rule, :func:`used_up`)."""
        N = len(self._w_block)
        if used_up(self._w_pos, N):
            blocks, (self._dist_state,) = self.disturbance.sample_many([self._dist_state], [self.np_random], N)
            self._w_block = blocks[0]
            self._w_pos = 0
        w = self._w_block[self._w_pos]
        self._w_pos += 1
        return w

    # rendering -----------------------------------------------------------------------------
    def render(self):
        """The latest frame with its exposure path: an (h, w, 3) uint8 picture for
        ``"rgb_array"``, drawn with matplotlib for ``"human"`` (None without a render mode).

        Raises:
            gymnasium.error.ResetNeeded: before the first ``reset()``.
        """
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode (rgb_array or human)")
            return None
        if self._pending is None:
            raise gym.error.ResetNeeded("call reset() before render()")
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


def reset_options(options, state: str) -> Mapping:
    """``reset``'s options checked: None or a dict whose only key is ``"state"`` (``state``
    names its value in the message).

    Raises:
        InvalidInputError: ``options`` is not a dict.
        ValueError: an unknown key.
    """
    if options is None:
        return {}
    if not isinstance(options, Mapping):
        raise InvalidInputError(f"options must be None or a dict such as {{'state': {state}}}, got {options!r}",
                                "options")
    unknown = [k for k in options if k != "state"]
    if unknown:
        raise InvalidValueError(f"reset options: unknown key(s) {unknown!r}; known: ['state']", "options")
    return options
