"""Multi-rate timing (paper eq. 5): fast period, frame period, exposure, start and read-out.

Frame ``j`` exposes the fast steps ``k = s0 + j N + i``, ``i = 0 .. Ne-1``; its
image is delivered in the observation of step ``s0 + j N + Ne - 1 + r`` (``r`` the
read-out delay), never earlier.
"""

from __future__ import annotations

from dataclasses import dataclass

from .validation import integer, number

__all__ = ["Timing"]

_MAX_TF = 1e6  # s: a fast period of 11 days is already no fast period
_MAX_FRAME_STEPS = 10**6  # a frame's buffers (exposure, disturbance) are N or Ne long


@dataclass(frozen=True)
class Timing:
    """Timing of the fast plant and the slow camera, in fast steps.

    Args:
        tf: fast period Tf in seconds (paper: 1 ms), at most 1e6.
        frame_steps: N, fast steps per frame period (paper: 400, Ts = 400 ms), at most 10^6.
        exposure_steps: Ne, exposed fast steps per frame (paper: 100, Te = 100 ms); N > Ne >= 1.
        start_step: s0, the fast step at which frame 0's exposure starts (the paper's
            Ta = 1 s is ``start_step=1000``).
        readout_steps: read-out delay r in fast steps between the last exposed step
            and the step whose observation carries the frame.

    Raises:
        InvalidInputError: a field of the wrong kind (a float or bool step count, a string).
        ValueError: a field out of range (``N > Ne >= 1``, steps >= 0, ``0 < tf <= 1e6``,
            ``N <= 10^6``).
    """

    tf: float = 1e-3
    frame_steps: int = 400
    exposure_steps: int = 100
    start_step: int = 0
    readout_steps: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "tf", number("Timing.tf", self.tf, positive=True, limit=_MAX_TF))
        N = integer("Timing.frame_steps", self.frame_steps, 2, _MAX_FRAME_STEPS)
        Ne = integer("Timing.exposure_steps", self.exposure_steps, 1)
        if Ne >= N:
            raise ValueError(
                f"Timing.exposure_steps must be < frame_steps (N > Ne >= 1), got "
                f"exposure_steps={Ne}, frame_steps={N}"
            )
        object.__setattr__(self, "frame_steps", N)
        object.__setattr__(self, "exposure_steps", Ne)
        object.__setattr__(self, "start_step", integer("Timing.start_step", self.start_step, 0))
        object.__setattr__(
            self, "readout_steps", integer("Timing.readout_steps", self.readout_steps, 0)
        )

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
