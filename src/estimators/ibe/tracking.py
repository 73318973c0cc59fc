"""The IBE's tracking state: the window of frames, the track's cost record and its contests.

An IBE tracks one fit from frame to frame (:class:`Tracking`). A single frame cannot tell
a path from its reversal, and a track can be lost (its estimate leaves the sensor, or its
cost stays far above what it was); then candidate fits compete on a two-frame fit
(:class:`Contest`, of a :class:`ContestKind`): the start-up's hypotheses after a cold
start, or the track against fresh start-up fits (a re-acquisition); :meth:`Contest.winner`
is the rule that decides one, and :meth:`Contest.settled` says when it is decided before the
rivals' fits end (a winner that explains both frames as the noise does). What the start-up
found on its frame is a :class:`StartUp`.

The state moves only through :class:`Tracking`'s methods, each saying what changes:

- :meth:`Tracking.extend` a tracked frame joins the window (the oldest beyond the horizon
  leave it, the window's start moving on with them, as with :meth:`Tracking.trim`),
  :meth:`Tracking.commit` the newest frame's inputs are completed, :meth:`Tracking.fitted`
  the window's fit gives its start's estimate;
- :meth:`Tracking.observe` records the track's cost on a frame and says whether it is
  questioned (far above the track's reference on two frames in a row), and
  :meth:`Tracking.heard` resets that count once a contest was considered;
- :meth:`Tracking.begin` the window starts afresh at one frame (a start-up's or a contest's),
  with a contest or none; :meth:`Tracking.conclude` a contest is decided, its two frames
  (with their arrival priors) the window;
- :meth:`Tracking.rebase` the track's reference cost starts afresh;
- :meth:`Tracking.break_window` a frame without light breaks the window (and any contest);
  :meth:`Tracking.forget` divergence: everything goes.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from blur_env.errors import InvalidInputError

from ..core.lifting import Lifted
from .problem import Entry
from .solver import Fit

__all__ = ["Contest", "ContestKind", "StartUp", "Tracking", "COST_HISTORY", "REACQUIRE_MARGIN", "CONTEST_ROUND",
           "CONTEST_SIGMAS", "explains"]

#: Recent frames whose median cost is the track's reference.
COST_HISTORY = 8
#: A re-acquisition candidate must beat the track's two-frame cost by this fraction
#: (:meth:`Contest.winner`).
REACQUIRE_MARGIN = 0.02
#: A contest's first round fits every hypothesis's two frames with at most this many
#: Gauss-Newton iterations (:meth:`Contest.settled`); a fit that converged within them is the
#: fit to the end, bit for bit (the cap is the solver's only difference).
CONTEST_ROUND = 1
#: A contest is decided once its leading fit converged and explains both frames as the noise
#: does: its data cost within this many of the noise's standard deviations of what the noise
#: explains (``expected + CONTEST_SIGMAS sqrt(expected)``; a data cost of ``2 expected``
#: pixels is half a chi-square, of variance ``expected``). No rival can then fit the frames
#: better by more than the noise tells (the truth's own cost is ``expected +- sqrt(expected)``):
#: at best it ties, and a tie is the noise's to decide either way. Measured on the contests of
#: the row, the 128 x 128 sensor, the fast camera and stray light (4 seeds each, 6 frames):
#: the losers' fits took 2-20 iterations each to end 11x-30x above the winner, or at its
#: cost within 4 (a tie: the same minimum reached from another start).
CONTEST_SIGMAS = 3.0


class ContestKind(Enum):
    """What opened a contest."""

    #: A cold start's hypotheses (also after a track lost off the sensor): the fits are equals.
    STARTUP = "start-up"
    #: A questioned track against fresh start-up fits: the track (the first fit) keeps a tie.
    REACQUISITION = "re-acquisition"


@dataclass(frozen=True)
class StartUp:
    """What a cold start found on its frame: distinct single-frame fits, best first, and the
    background they were fitted under.

    Attributes:
        hypotheses: the fits (at least one); the first is the frame's estimate, the rest
            (if any) compete with it on the next frame.
        background: the start-up's start of the secondary unknowns (the cold prior's mean):
            the unknown background's coefficients (its guess under the frame's light, or
            zero for a clean frame) and the nuisance's carried estimate (nb + nn,), or None
            without either.
        clean: the fits were made under the clean frame's background prior (the
            self-calibration's, :meth:`~estimators.ibe.estimator.IBE._cold_fits`).
        explained: the frame's light is the model's (no stray light that would trade with
            the spot's brightness and width): the contest frees the nuisance.
    """

    hypotheses: tuple[Fit, ...]
    background: np.ndarray | None = None
    clean: bool = False
    explained: bool = True

    @property
    def fit(self) -> Fit:
        """The best fit: the frame's estimate."""
        return self.hypotheses[0]


@dataclass(frozen=True)
class Contest:
    """Fits of the window's first frame competing on the next frame's two-frame fit.

    Attributes:
        kind: what opened it (:class:`ContestKind`).
        hypotheses: the competing fits (two or more); in a re-acquisition the first is the
            track's own, which keeps a tie (:data:`REACQUIRE_MARGIN`).
        track_cost: the track's cost (in units of the noise's) on the frame the contest
            opened: a track that holds a re-acquisition keeps the lower of it and its
            two-frame fit's as its reference.

    Raises:
        InvalidInputError: ``kind`` not a :class:`ContestKind`.
        ValueError: fewer than two hypotheses.
    """

    kind: ContestKind
    hypotheses: tuple[Fit, ...]
    track_cost: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.kind, ContestKind):
            raise InvalidInputError(f"Contest.kind must be a ContestKind, got {self.kind!r}")
        if len(self.hypotheses) < 2:
            raise ValueError(f"Contest.hypotheses must hold two fits or more, got {len(self.hypotheses)}")

    @property
    def reacquisition(self) -> bool:
        """Whether the track itself competes (its fit first), keeping a tie."""
        return self.kind is ContestKind.REACQUISITION

    def winner(self, costs: Sequence[float], off: Sequence[bool]) -> int:
        """The index of the best of the hypotheses' two-frame fits.

        The lowest cost wins among the fits on the sensor on both frames (a fit that leaves
        it on either frame explains no light there; when every fit does, among all); in a
        re-acquisition the track's cost (the first) counts :data:`REACQUIRE_MARGIN` of itself
        lower, so the track keeps a tie; a NaN cost never wins (unless all are).

        Args:
            costs: the two-frame fits' costs (data and prior), one per hypothesis.
            off: whether each fit leaves the sensor on either frame.

        Raises:
            ValueError: ``costs`` or ``off`` not one per hypothesis.
        """
        return int(np.argmin(self._scored(costs, off)))

    def _scored(self, costs: Sequence[float], off: Sequence[bool]) -> np.ndarray:
        """The costs :meth:`winner` compares: infinite off the sensor (unless every fit is
        off) and for NaN, the track's (a re-acquisition's first) less the margin."""
        n = len(self.hypotheses)
        if len(costs) != n or len(off) != n:
            raise ValueError(f"Contest.winner needs one cost and one off flag per hypothesis ({n}), "
                             f"got {len(costs)} and {len(off)}")
        every_off = all(off)
        scored = np.array([np.inf if o and not every_off else c for c, o in zip(costs, off)], dtype=float)
        if self.reacquisition and np.isfinite(scored[0]):
            scored[0] -= REACQUIRE_MARGIN * abs(scored[0])  # the track keeps a tie
        return np.where(np.isnan(scored), np.inf, scored)

    def settled(self, fits: Sequence[Fit], off: Sequence[bool], sigmas: float = CONTEST_SIGMAS) -> int | None:
        """The winner of the hypotheses' two-frame fits so far (:meth:`winner` of their
        costs) if it is decided beyond doubt, else None: the winner converged, stays on the
        sensor and explains both frames as the noise does (data cost at most
        ``expected + sigmas sqrt(expected)``, :data:`CONTEST_SIGMAS`): the rivals' fits
        need not be carried to their ends (each could at best tie with it).

        Args:
            fits: the hypotheses' two-frame fits (one per hypothesis), ended or not.
            off: whether each fit leaves the sensor on either frame.
            sigmas: the noise's standard deviations a decided winner's data cost may lie
                above what the noise explains.

        Raises:
            ValueError: ``fits`` or ``off`` not one per hypothesis.
        """
        best = self.winner([f.cost for f in fits], off)
        w = fits[best]
        return best if (w.converged and not off[best] and explains(w, sigmas)) else None

    def may_settle(self, sigmas: float = CONTEST_SIGMAS) -> bool:
        """Whether a hypothesis explains its own frame as the noise does (:func:`explains`):
        else no two-frame fit will (the frames hold light the model lacks) and the contest
        cannot be settled early (:meth:`settled`)."""
        return any(explains(h, sigmas) for h in self.hypotheses)


def explains(fit: Fit, sigmas: float = CONTEST_SIGMAS) -> bool:
    """Whether a fit explains its frames as the noise does: its data cost at most
    ``expected + sigmas sqrt(expected)`` (a data cost of ``2 expected`` pixels is half a
    chi-square, of variance ``expected``; :data:`CONTEST_SIGMAS`)."""
    return bool(fit.data_cost <= fit.expected + sigmas * np.sqrt(max(fit.expected, 0.0)))


@dataclass
class Tracking:
    """An IBE's tracking state (module docstring).

    Attributes:
        window: the frames of the current fit, oldest first (at most the horizon).
        theta: the estimate of the window's first frame start (None before a fit).
        c: the secondary unknowns of the window's fit (None before a fit): with ``theta``
            the point the window's oldest frame is linearized at when it leaves.
        contest: the contest the next frame decides, or None.
        costs: the track's recent costs (data cost over its expectation): their median is
            the track's reference, once a contest the track won set it (else the noise's, 1).
        high: frames in a row whose cost was far above the reference.
        scanned: whether the track's tones' frequencies are acquired: a window that reads
            them fitted its frames as the noise does, or a scan of them over their prior
            was kept (the IBE's acquisition; a divergence acquires them again).
        scans: the scans the track tried.
    """

    window: list[Entry] = field(default_factory=list)
    theta: np.ndarray | None = None
    c: np.ndarray | None = None
    contest: Contest | None = None
    costs: deque[float] = field(default_factory=lambda: deque(maxlen=COST_HISTORY))
    high: int = 0
    scanned: bool = False
    scans: int = 0

    def reference(self) -> float:
        """The track's reference cost: the median of its recent costs, at least the noise's."""
        return max(float(np.median(self.costs)), 1.0) if self.costs else 1.0

    def extend(self, entry: Entry, horizon: int, lifted: Lifted) -> None:
        """A tracked frame joins the window; the oldest frames beyond ``horizon`` leave it."""
        self.window.append(entry)
        self.trim(horizon, lifted)

    def trim(self, horizon: int, lifted: Lifted) -> None:
        """Drop the oldest frames beyond ``horizon``; the window's start moves on with them."""
        while len(self.window) > horizon:
            self.theta = lifted.next_start(self.theta, self.window[0].us)
            self.window.pop(0)

    def commit(self, us: np.ndarray) -> None:
        """The newest frame's inputs were completed."""
        if self.window:
            self.window[-1].us = us

    def fitted(self, theta: np.ndarray, c: np.ndarray | None = None) -> None:
        """The window's fit: ``theta`` is its first frame start's estimate from now on, ``c``
        its secondary unknowns."""
        self.theta, self.c = theta, c

    def observe(self, q: float, reacquire: float | None) -> tuple[bool, float]:
        """Record the track's cost ``q`` (in units of the noise's) on a frame.

        A cost above ``reacquire`` times the reference is high (None: never); a frame that
        is not high joins the record once there is one (a contest the track won starts it).

        Returns:
            ``(questioned, reference)``: whether the cost was high on two frames in a row,
            and the reference it was judged against.
        """
        ref = self.reference()
        high = reacquire is not None and q > reacquire * ref
        self.high = self.high + 1 if high else 0
        if self.costs and not high:
            self.costs.append(q)
        return self.high >= 2, ref

    def heard(self) -> None:
        """A questioned track was heard out (a contest considered): the count starts again."""
        self.high = 0

    def begin(self, entry: Entry, contest: Contest | None = None) -> None:
        """The window starts afresh at ``entry`` (a start-up's frame, or a contest's), with
        ``contest`` to decide on the next frame (or none)."""
        self.window = [entry]
        self.contest = contest

    def conclude(self, window: list[Entry]) -> Contest:
        """The contest is decided on ``window``, its two frames with the arrival priors the
        winner gives them (the window from now on): returns the contest, and no contest is
        open any more."""
        contest, self.contest = self.contest, None
        self.window = window
        return contest

    def rebase(self, cost: float | None = None) -> None:
        """The track's reference starts afresh: from ``cost``, or from the noise's (None)."""
        self.costs.clear()
        if cost is not None:
            self.costs.append(cost)

    def break_window(self) -> None:
        """A frame without light breaks the window (the prior carries on); a contest ends undecided."""
        self.window, self.contest = [], None

    def forget(self) -> None:
        """Divergence: the window, any contest and the track's cost record go."""
        self.break_window()
        self.costs.clear()
        self.high = 0
        self.scanned, self.scans = False, 0
