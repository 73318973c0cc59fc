"""Multi-rate timing (paper eq. 5): fast period, frame period, exposure, start and read-out.

Frame ``j`` exposes the fast steps ``k = s0 + j N + i``, ``i = 0 .. Ne-1``; its
image is delivered in the observation of step ``s0 + j N + Ne - 1 + r`` (``r`` the
read-out delay), never earlier.
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import InvalidValueError
from .validation import integer, number

__all__ = ["Timing"]

# The fast period's physical range, s. Below 1 ns no actuator, ADC or control loop runs a
# step (a 1 GHz loop), and A Tf of any mirror is so small that the zero-order hold loses
# the plant to rounding (Tf = 1e-300 made LAPACK's scaling fail and every cost NaN);
# above 1e3 s (17 minutes) a step is no fast period of a mirror.
_TF_RANGE = (1e-9, 1e3)
_MAX_FRAME_STEPS = 10**6  # a frame's buffers (exposure, disturbance) are N or Ne long
# The read-out delay, in frame periods N: a frame may arrive during a later period (a
# camera's pipeline holds a few frames), but one delivered 100 periods after its exposure
# is of no use to a controller, and the env and the wrappers keep every frame in flight
# (r / N + 1 of them) and r steps of history: 1e10 steps would never deliver a frame.
_MAX_READOUT_PERIODS = 100


def _fast_period(value) -> float:
    """``Timing.tf`` as a float within :data:`_TF_RANGE`, or an error naming it."""
    tf = number("Timing.tf", value, positive=True)
    lo, hi = _TF_RANGE
    if not lo <= tf <= hi:
        raise InvalidValueError(
            f"Timing.tf must lie in [{lo:g}, {hi:g}] s (a fast period of 1 ns to 17 minutes), got {value!r}",
            "Timing.tf",
        )
    return tf


@dataclass(frozen=True)
class Timing:
    """Timing of the fast plant and the slow camera, in fast steps.

    Args:
        tf: fast period Tf in seconds (paper: 1 ms), within [1e-9, 1e3] s: 1 ns (a 1 GHz
            loop, faster than any actuator) to 17 minutes.
        frame_steps: N, fast steps per frame period (paper: 400, Ts = 400 ms), at most 10^6.
        exposure_steps: Ne, exposed fast steps per frame (paper: 100, Te = 100 ms); N > Ne >= 1.
        start_step: s0, the fast step at which frame 0's exposure starts (the paper's
            Ta = 1 s is ``start_step=1000``).
        readout_steps: read-out delay r in fast steps between the last exposed step
            and the step whose observation carries the frame, at most 100 N (a frame may
            arrive in a later frame period, docs/conventions.md, but not 100 periods late).

    Raises:
        InvalidInputError: a field of the wrong kind (a float or bool step count, a string).
        ValueError: a field out of range (``N > Ne >= 1``, steps >= 0, ``1e-9 <= tf <= 1e3``,
            ``N <= 10^6``, ``r <= 100 N``).
    """

    tf: float = 1e-3
    frame_steps: int = 400
    exposure_steps: int = 100
    start_step: int = 0
    readout_steps: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "tf", _fast_period(self.tf))
        N = integer("Timing.frame_steps", self.frame_steps, 2, _MAX_FRAME_STEPS)
        Ne = integer("Timing.exposure_steps", self.exposure_steps, 1)
        if Ne >= N:
            raise InvalidValueError(
                f"Timing.exposure_steps must be < frame_steps (N > Ne >= 1), got "
                f"exposure_steps={Ne}, frame_steps={N}",
                "Timing.exposure_steps",
            )
        object.__setattr__(self, "frame_steps", N)
        object.__setattr__(self, "exposure_steps", Ne)
        object.__setattr__(self, "start_step", integer("Timing.start_step", self.start_step, 0))
        r = integer("Timing.readout_steps", self.readout_steps, 0)
        if r > _MAX_READOUT_PERIODS * N:
            raise InvalidValueError(
                f"Timing.readout_steps must be at most {_MAX_READOUT_PERIODS} frame periods "
                f"({_MAX_READOUT_PERIODS} * frame_steps = {_MAX_READOUT_PERIODS * N} fast steps), got {r}",
                "Timing.readout_steps",
            )
        object.__setattr__(self, "readout_steps", r)

    @property
    def frame_period(self) -> float:
        """Ts = N Tf in seconds."""
        return self.frame_steps * self.tf

    @property
    def exposure_time(self) -> float:
        """Te = Ne Tf in seconds."""
        return self.exposure_steps * self.tf

    def frame_start(self, j: int) -> int:
        """First exposed fast step of frame ``j``: ``s0 + j N`` (``j`` an integer)."""
        return self.start_step + integer("frame index j", j) * self.frame_steps

    def delivery_step(self, j: int) -> int:
        """Fast step whose observation first carries frame ``j``: ``s0 + j N + Ne - 1 + r``."""
        return self.frame_start(j) + self.exposure_steps - 1 + self.readout_steps

    def locate(self, k: int) -> tuple[int, int]:
        """``(j, i)`` of fast step ``k``: frame period ``j`` and offset ``i`` in it (``j = -1`` before s0).

        Raises:
            InvalidInputError: ``k`` is not an integer.
            ValueError: ``k < 0`` (fast steps count from 0).
        """
        k = integer("fast step k", k, 0)
        if k < self.start_step:
            return -1, k - self.start_step
        j, i = divmod(k - self.start_step, self.frame_steps)
        return j, i

    def is_exposed(self, k: int) -> bool:
        """Whether fast step ``k`` lies in a frame's exposure (``0 <= i < Ne``, ``j >= 0``).

        Raises:
            InvalidInputError, ValueError: as :meth:`locate`.
        """
        j, i = self.locate(k)
        return j >= 0 and i < self.exposure_steps
