"""The step model: what one fast step of ``TipTiltMirror-v0`` does, as named, frozen data.

:class:`StepModel` holds everything a step needs that does not change during an episode:
the stacked discrete matrices, the frame cycle, the input scale, the reward's weights, the
sensor's bounds, the exit penalty and the episode's end. :class:`~blur_env.env.TipTiltMirrorEnv`
builds it once from its (validated) arguments and exposes it as ``env.step_model``;
:class:`~blur_env.vector.TipTiltMirrorVectorEnv` shares the very same object.

Its methods are the step's decisions, written once: each takes plain numbers for one env
or numpy arrays for a batch (elementwise, as numpy's operators; a number is a batch of
one), and uses operators only (the clip excepted: numpy's minimum and maximum for an array,
comparisons for a number), so that the single env's Python floats stay fast and the
batch's arrays stay vectorized. Per-axis values (an action, an output) are indexed by axis
first: ``axes`` numbers for one env, an ``(axes, B)`` array (``outputs.T``) for a batch.
The random parts of a step, the disturbance ``w(k)`` and the camera's noise, are drawn by
the env from its own streams; the model is the deterministic rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from .errors import InvalidInputError, InvalidValueError
from .validation import integer, number, real_array

__all__ = ["COST_SCALE_LIMIT", "EXIT_PENALTY_LIMIT", "StepModel"]

_ARRAYS = ("A", "B", "Bw", "C", "D")
#: The largest ``exit_penalty``: the exit's transition then costs at most 100 times the best
#: step's reward (1), and no reward is more than 100 times larger in magnitude than a step's
EXIT_PENALTY_LIMIT = 100.0
#: The largest ``cost_scale``: ``c / c0`` then stays finite for every finite cost the env
#: allows (at most 1.6e301), so every step on the sensor earns more than 0
COST_SCALE_LIMIT = 1e100


@dataclass(frozen=True, eq=False)
class StepModel:
    """One fast step ``k`` of the mirror seen by the camera, the axes stacked (axis-major state).

    Dynamics (the zero-order hold of the continuous plant)::

        x(k+1) = A x(k) + B u(k) + Bw w(k)
        y(k)   = C x(k) + D * u(k)                     (px, one per axis)

    computed as one product ``[x(k+1); 0; 0; y(k)] = M [x(k); u(k); w(k)]`` (:attr:`M`).

    Input: ``u_m = clip(a_m, -1, 1) * action_scale_m`` for the agent's action ``a``, held
    for ``control_steps`` fast steps.

    Frame cycle: with ``d = k - start_step``, step ``k`` is slot ``i = d mod frame_steps``
    of frame ``j = d div frame_steps``; it is exposed when ``d >= 0`` and
    ``i < exposure_steps``; the exposure closes at ``i = exposure_steps - 1`` and its frame
    is delivered in the observation of step ``k + readout_steps``.

    Reward of fast step ``k``, ``a`` clipped::

        c(k) = sum_m (y_m(k) - reference_m)^2 * reward_weight + action_penalty * sum_m a_m^2
        r(k) = (1 / (1 + c(k)) + 1 / (1 + c(k) / cost_scale)) / 2    (in (0, 1]; 1: on the reference, at rest)

    with ``reward_weight = 1 / reward_scale^2`` and ``cost_scale`` (``c0 >= 1``) the cost at
    which the wide half has fallen to 1/2 (the sharp half turns at ``c = 1``, one
    ``reward_scale``); an agent step sums the rewards of its
    fast steps. Termination: the spot centre leaves the sensor, some ``y_m(k)`` outside
    ``[output_low_m, output_high_m]`` (NaN: outside); that step's reward is its own
    ``r(k)`` less ``exit_penalty`` (0 by default), and the episode forfeits every step
    left, each of which would have earned more than 0. Truncation: once
    ``k + 1 >= truncation_step`` (``math.inf``: never).

    Attributes:
        A, B, Bw, C, D: the stacked discrete matrices, (nx, nx), (nx, axes), (nx, axes),
            (axes, nx), (axes,) (read-only copies).
        start_step, frame_steps, exposure_steps, readout_steps: the timing, in fast steps
            (``s0``, ``N``, ``Ne``, ``r``).
        control_steps: fast steps an action holds (``M``), 1 to ``frame_steps``.
        action_scale: the physical input per unit action, one per axis.
        action_penalty: the weight of ``||a||^2`` in the reward.
        reference: ``y_ref`` of the reward (px), one per axis.
        reward_scale: the pointing error (px) whose cost ``c`` is 1.
        cost_scale: ``c0``, the cost at which the reward's wide half has fallen to 1/2, in
            [1, 1e100] (at the error ``reward_scale * sqrt(c0)`` px; 1: the two halves are
            one, ``1 / (1 + c)``).
        output_low, output_high: the outputs that keep the spot centre on the sensor (px).
        exit_penalty: what the exit's transition costs once, beside the rest it forfeits
            (``0 <= exit_penalty <= 100``: at most 100 times the best step's reward).
        truncation_step: the fast steps an episode lasts (``math.inf``: no truncation).
        axes, nx, nz, first_close, M, reward_weight: derived (``nz = nx + 2 axes``, the
            length of ``[x; u; w]``; ``first_close = start_step + exposure_steps - 1``, the
            step that closes frame 0's exposure; ``M`` (nz + axes, nz), read-only).

    Raises:
        InvalidInputError: a field of the wrong kind (matrices not real numbers, a step
            count not an integer).
        ValueError: a field out of range (matrices of mismatched shapes or not finite,
            per-axis tuples of the wrong length, negative weights, an exit penalty above
            100, a cost scale outside [1, 1e100]).

    Two models are equal when every field is (arrays element by element); a model is
    hashable, and pickles (a process pool sends it) as the fields it was built from.
    """

    A: np.ndarray
    B: np.ndarray
    Bw: np.ndarray
    C: np.ndarray
    D: np.ndarray
    start_step: int
    frame_steps: int
    exposure_steps: int
    readout_steps: int
    control_steps: int
    action_scale: tuple[float, ...]
    action_penalty: float
    reference: tuple[float, ...]
    reward_scale: float
    cost_scale: float
    output_low: tuple[float, ...]
    output_high: tuple[float, ...]
    exit_penalty: float
    truncation_step: float
    axes: int = field(init=False)
    nx: int = field(init=False)
    nz: int = field(init=False)
    first_close: int = field(init=False)
    M: np.ndarray = field(init=False, repr=False)
    reward_weight: float = field(init=False)

    def __post_init__(self) -> None:
        self._set_matrices()
        self._set_timing()
        for name in ("action_scale", "reference", "output_low", "output_high"):
            self._set(name, self._per_axis(name, getattr(self, name)))
        self._set("action_penalty", number("StepModel.action_penalty", self.action_penalty, nonnegative=True))
        self._set("exit_penalty", number("StepModel.exit_penalty", self.exit_penalty, nonnegative=True,
                                         limit=EXIT_PENALTY_LIMIT))
        self._set("reward_scale", number("StepModel.reward_scale", self.reward_scale, positive=True))
        c0 = number("StepModel.cost_scale", self.cost_scale, positive=True, limit=COST_SCALE_LIMIT)
        if c0 < 1.0:  # below 1 a finite cost could overflow c / c0 to inf: a step on the sensor earning 0
            raise InvalidValueError(f"StepModel.cost_scale must be >= 1, got {self.cost_scale!r}",
                                    "StepModel.cost_scale")
        self._set("cost_scale", c0)
        try:
            weight = 1.0 / self.reward_scale**2
        except (OverflowError, ZeroDivisionError):  # Python floats raise where numpy's give inf, 0
            weight = 0.0
        self._set("reward_weight", weight)
        if not (weight > 0 and math.isfinite(weight)):
            raise InvalidValueError(
                f"StepModel.reward_scale must give a finite, non-zero 1 / reward_scale^2, got {self.reward_scale!r}",
                "StepModel.reward_scale")
        if any(lo > hi for lo, hi in zip(self.output_low, self.output_high)):
            raise InvalidValueError(f"StepModel.output_low must not exceed output_high, got {self.output_low} > "
                                    f"{self.output_high}", "StepModel.output_low")

    # construction -------------------------------------------------------------------------
    def _set(self, name: str, value) -> None:
        object.__setattr__(self, name, value)  # frozen: set once, here

    def _set_matrices(self) -> None:
        """The matrices as read-only float copies of consistent shapes, and ``M`` from them."""
        mats = {}
        for name in _ARRAYS:
            v = real_array(f"StepModel.{name}", getattr(self, name))  # a copy: the caller's stays writable
            v.flags.writeable = False
            mats[name] = v
        A, B, Bw, C, D = (mats[n] for n in _ARRAYS)
        if A.ndim != 2 or A.shape[0] != A.shape[1] or A.shape[0] < 1:
            raise InvalidValueError(f"StepModel.A must be a square matrix (nx, nx), nx >= 1, got shape {A.shape}",
                                    "StepModel.A")
        if D.ndim != 1 or D.shape[0] < 1:
            raise InvalidValueError(f"StepModel.D must have shape (axes,), axes >= 1, got shape {D.shape}",
                                    "StepModel.D")
        nx, axes = A.shape[0], D.shape[0]
        for name, shape in {"B": (nx, axes), "Bw": (nx, axes), "C": (axes, nx)}.items():
            if mats[name].shape != shape:
                raise InvalidValueError(
                    f"StepModel.{name} must have shape {shape} (nx from StepModel.A, axes from StepModel.D), "
                    f"got {mats[name].shape}", f"StepModel.{name}")
        for name, v in mats.items():
            self._set(name, v)
        self._set("axes", axes)
        self._set("nx", nx)
        self._set("nz", nx + 2 * axes)
        # rows: [x(k+1); 0 (room for u(k+1)); 0 (room for w(k+1)); y(k)], so the leading part
        # of each product is the next step's [x; u; w] without a copy
        zeros_x = np.zeros((axes, nx + 2 * axes))
        M = np.block([[A, B, Bw], [zeros_x], [zeros_x], [C, np.diag(D), np.zeros((axes, axes))]])
        M.flags.writeable = False
        self._set("M", M)

    def _set_timing(self) -> None:
        s0 = integer("StepModel.start_step", self.start_step, 0)
        N = integer("StepModel.frame_steps", self.frame_steps, 2)
        Ne = integer("StepModel.exposure_steps", self.exposure_steps, 1, N - 1)
        r = integer("StepModel.readout_steps", self.readout_steps, 0)
        M = integer("StepModel.control_steps", self.control_steps, 1, N)
        end = self.truncation_step
        if not (isinstance(end, float) and end == math.inf):  # an integer, or math.inf: never
            end = integer("StepModel.truncation_step", end, 1)
        for name, v in zip(("start_step", "frame_steps", "exposure_steps", "readout_steps", "control_steps",
                            "truncation_step"), (s0, N, Ne, r, M, end)):
            self._set(name, v)
        self._set("first_close", s0 + Ne - 1)

    def _per_axis(self, name: str, value) -> tuple[float, ...]:
        if isinstance(value, (str, bytes)) or not hasattr(value, "__len__"):
            raise InvalidInputError(f"StepModel.{name} must hold {self.axes} real numbers, got {value!r}",
                                    f"StepModel.{name}")
        if len(value) != self.axes:
            raise InvalidValueError(f"StepModel.{name} must hold {self.axes} value(s) (one per axis), got {value!r}",
                                    f"StepModel.{name}")
        return tuple(number(f"StepModel.{name}[{m}]", v) for m, v in enumerate(value))

    def __eq__(self, other) -> bool:
        if not isinstance(other, StepModel):
            return NotImplemented
        # the given fields decide (the derived ones follow from them); arrays element by element
        return all(np.array_equal(getattr(self, f.name), getattr(other, f.name)) if f.name in _ARRAYS
                   else getattr(self, f.name) == getattr(other, f.name) for f in fields(self) if f.init)

    def __reduce__(self):
        # rebuilt from the given fields (checked, the arrays read-only again): a pickle's
        # default would restore writable arrays
        return type(self), tuple(getattr(self, f.name) for f in fields(self) if f.init)

    def __hash__(self) -> int:
        # the scalar fields: equal models have equal ones (the arrays only refine the equality)
        return hash(tuple(getattr(self, f.name) for f in fields(self) if f.init and f.name not in _ARRAYS))

    # the step's decisions: numbers for one env, arrays for a batch -------------------------
    def inputs(self, a, u, at: int = 0):
        """The physical input of an action, and the action's cost.

        Args:
            a: the action per axis (axis first): ``axes`` floats, or an (axes, B) array.
            u: where the input goes, ``u[at + m] = clip(a_m, -1, 1) * action_scale_m`` for
                axis ``m``: the env's ``[x; u; w]`` with ``at = nx``, or the batch's
                ``(B, axes)`` inputs transposed.
            at: the index of the first axis' input in ``u``.

        Returns:
            ``action_penalty * sum_m clip(a_m, -1, 1)^2``, summed axis by axis (0.0 without
            a penalty): a float, or a (B,) array.
        """
        squares, penalty, scales = 0.0, self.action_penalty, self.action_scale
        for m in range(self.axes):
            v = a[m]
            if type(v) is float:  # one env: comparisons (a ufunc on a number costs 30 times more)
                v = 1.0 if v > 1.0 else -1.0 if v < -1.0 else v
            else:
                v = np.minimum(np.maximum(v, -1.0), 1.0)
            u[at + m] = v * scales[m]
            if penalty:
                squares = squares + v * v  # from 0.0: exact, the squares are >= 0
        return penalty * squares if penalty else 0.0

    def score(self, y, action_cost):
        """A fast step's reward and whether the spot stays on the sensor.

        Args:
            y: the output per axis (axis first): ``axes`` floats, or an (axes, ...) array.
            action_cost: :meth:`inputs`' cost of the held action (a float or an array).

        Returns:
            ``(reward, on_sensor)``: ``(1 / (1 + c) + 1 / (1 + c / cost_scale)) / 2`` with the
            cost ``c = sum_m (y_m - reference_m)^2 * reward_weight + action_cost``, summed axis
            by axis (NaN where a
            ``y_m`` is NaN), and whether every ``y_m`` lies in ``[output_low_m,
            output_high_m]`` (NaN: no); numbers, or arrays of ``y``'s trailing shape.
        """
        ref, lo, hi = self.reference, self.output_low, self.output_high
        v = y[0]
        e = v - ref[0]
        err2 = e * e
        inside = (lo[0] <= v) & (v <= hi[0])
        if self.axes > 1:  # (the test spares one axis the loop's cost: this runs every fast step)
            for m in range(1, self.axes):
                v = y[m]
                e = v - ref[m]
                err2 = err2 + e * e
                inside = inside & (lo[m] <= v) & (v <= hi[m])
        # bounded in (0, 1]: an exit that forfeits the steps left then never pays, with no
        # transition that dwarfs the others (a cost of 1e300 gives about 5e-301 (1 + c0), an inf cost 0).
        # Two halves: the sharp one pays for holding the spot within its radius (so doing
        # nothing, which leaves a small ringing, scores clearly below a loop that removes
        # it); the wide one, turning at sqrt(c0) radii, still falls over the hundreds of px
        # a poor loop wanders, where the sharp half alone pays the same ~0 for 50 px as for
        # 500 (the return then ranks loops far closer to how their RMS error does)
        c = err2 * self.reward_weight + action_cost
        return 0.5 / (1.0 + c) + 0.5 / (1.0 + c / self.cost_scale), inside

    def exit_cost(self, k):
        """What the exit's transition costs beside its step's reward: ``exit_penalty``,
        whatever the fast steps ``k`` taken (an int or an int array; the steps left are
        forfeited, not charged)."""
        return self.exit_penalty + 0 * k

    def truncates(self, k):
        """Whether the episode is truncated after ``k`` fast steps (an int or an int array)."""
        return k >= self.truncation_step

    def exposure(self, k):
        """Where fast step ``k`` falls in its frame period.

        Args:
            k: the fast step (an int or an int array).

        Returns:
            ``(i, exposed)``: its slot ``i = (k - start_step) mod frame_steps`` and whether
            it is exposed (``k >= start_step`` and ``i < exposure_steps``).
        """
        i = (k - self.start_step) % self.frame_steps
        return i, (k >= self.start_step) & (i < self.exposure_steps)

    def closes(self, i):
        """Whether an exposed step of slot ``i`` closes its frame's exposure (the frame is
        captured then)."""
        return i == self.exposure_steps - 1

    def frame_of(self, k):
        """The frame ``j`` whose period holds fast step ``k >= start_step``: ``(k - start_step) div frame_steps``."""
        return (k - self.start_step) // self.frame_steps

    def exposure_start(self, j):
        """The first exposed fast step of frame ``j``: ``start_step + j frame_steps`` (an int or
        an int array); its exposure is fast steps ``exposure_start(j) .. + exposure_steps - 1``
        and closes at ``exposure_start(j) + exposure_steps - 1``."""
        return self.start_step + j * self.frame_steps

    def next_close(self, k):
        """The first fast step at or after ``k`` whose exposure closes (an int or an int array)."""
        first = self.first_close
        periods = -((first - k) // self.frame_steps)  # ceil((k - first) / N)
        return first + self.frame_steps * (periods * (periods > 0))

    def delivery_step(self, k):
        """The fast step whose observation delivers the frame whose exposure closed at ``k``."""
        return k + self.readout_steps

    def phase(self, k, frame_index):
        """The observation's frame-cycle phase after ``k`` fast steps with frame
        ``frame_index`` shown (ints or int arrays).

        Returns:
            ``(frame_age, exposing)``: the steps since the shown frame's last exposed step,
            less one (0 on delivery without read-out delay; ``k`` itself before the first
            frame, ``frame_index < 0``), and whether the next step, ``k``, is exposed.
        """
        age = k - (frame_index >= 0) * (frame_index * self.frame_steps + self.first_close + 1)
        return age, self.exposure(k)[1]
