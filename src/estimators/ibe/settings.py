"""The IBE's tuned internals as two frozen settings objects: the solver's and the start-up's.

A user chooses the model (background, disturbance, horizon, prior) and the robustness (loss,
re-acquisition) as :class:`~estimators.ibe.estimator.IBE`'s own arguments; what is tuned
once for the method and rarely touched lives here, each value named, documented and
checked when the object is made::

    IBE(solver=GaussNewtonSettings(max_iter=50), startup=StartupSettings(hypotheses=6))

The free nuisance of the spot's kernel is a third such object, :class:`NuisanceSettings`
(``IBE(nuisance=NuisanceSettings(width_std=0.05))``; ``nuisance=None``: off).

- :class:`GaussNewtonSettings`: the Gauss-Newton solver's stopping rules, step rules and
  Huber's outlier rejection (:mod:`estimators.ibe.solver`);
- :class:`StartupSettings`: the cold start's hypotheses, candidates and the constants of
  its candidate search (:mod:`estimators.ibe.startup`);
- :class:`NuisanceSettings`: the prior and random walk of the kernel's free brightness and
  width (:mod:`estimators.ibe.estimator`).

All are hashable (a batch of fits shares one solver's settings) and compare by value. A
bad value raises at construction, naming the field and the value: a value of the wrong kind
:class:`~blur_env.errors.InvalidInputError`, one out of range ``ValueError``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.validation import check_fields, count_rule, real_rule

__all__ = ["GaussNewtonSettings", "StartupSettings", "NuisanceSettings", "MAX_HYPOTHESES", "MAX_CANDIDATES",
           "MAX_NUISANCE_STD"]

#: Largest start-up hypotheses and candidates (each costs memory and time linearly).
MAX_HYPOTHESES = 100
MAX_CANDIDATES = 100_000
#: Largest prior standard deviation of a log scale of the kernel (a factor e^1 = 2.7 at one
#: sigma: beyond it the camera model is not a model any more).
MAX_NUISANCE_STD = 1.0


# the shared field checks (one wording with every other settings class)
_check, _count, _real = check_fields, count_rule, real_rule


def _reals(*, empty: bool, high: float | None = None):
    """A rule: a tuple of positive finite reals (at most ``high``), or an empty one if ``empty``."""

    def rule(name: str, v) -> tuple[float, ...]:
        if not isinstance(v, (tuple, list)):
            raise InvalidInputError(f"{name} must be a tuple of real numbers, got {v!r}", name)
        if not v and not empty:
            raise InvalidValueError(f"{name} must hold at least one value, got {v!r}", name)
        one = _real(positive=True, high=high)
        return tuple(one(f"{name}[{i}]", x) for i, x in enumerate(v))

    return rule


@dataclass(frozen=True)
class GaussNewtonSettings:
    """The Gauss-Newton solver's tolerances and step rules (:class:`~estimators.ibe.solver.GaussNewton`).

    Step lengths are in standard deviations of the estimate, ``m = sqrt(d^T H d)`` for a
    step ``d`` and the Gauss-Newton Hessian ``H``.

    Attributes:
        max_iter: iterations at most (the fit is reported not converged beyond).
        xtol: stop once an accepted step is below this fraction of the state's norm.
        ftol: stop once the cost falls by less than this fraction of itself.
        stat_tol: stop once a step is below this many standard deviations (it is taken):
            the noise cannot tell the rest; also the cost decrease ``stat_tol^2 / 2`` below
            which the cost is flat.
        near: a step shorter than this ends near the minimum: the joint step (state and
            background) starts there, and a coarse solve (the start-up's) stops.
        trusted: a joint step shorter than this is taken as it is (its cost not checked).
        trusted_shift: so is a joint step within ``near`` that moves the exposure path by
            at most this many spot widths (the streak is linear in the state to
            ``(shift / width)^2``: the step lands closer than the noise can tell).
        backtracks: trial points of the line search at most, halving the step each time,
            before the direction is given up (no descent along it: a minimum).
        turn_back_cos: a step turning back on the last one, their cosine in the Hessian's
            metric below minus this (0.5: more than 120 degrees, a curved valley), ...
        turn_back_alpha: ... starts its line search at this fraction of the step.
        trial_jacobian: a line-search trial of a long step (beyond ``near``) at least this
            fraction of it is rendered with its Jacobian (it is most likely kept: no second
            render).
        huber_reject: under Huber's loss, residuals beyond this many Huber thresholds of a
            converged fit are gross outliers (hot pixels, cosmic rays) ...
        huber_reject_max: ... dropped (and the fit polished) when they are at most this
            fraction of the pixels (more would mean a wrong fit, not outliers).

    Raises:
        InvalidInputError: a field of the wrong kind (a float for a count, a string).
        ValueError: a field out of range, naming it (``GaussNewtonSettings.max_iter must be
            >= 1, got 0``), or ``trusted`` beyond ``near``.
    """

    max_iter: int = 30
    xtol: float = 1e-10
    ftol: float = 1e-9
    stat_tol: float = 0.1
    near: float = 10.0
    trusted: float = 3.0
    trusted_shift: float = 0.01
    backtracks: int = 12
    turn_back_cos: float = 0.5
    turn_back_alpha: float = 0.5
    trial_jacobian: float = 0.5
    huber_reject: float = 10.0
    huber_reject_max: float = 0.01

    def __post_init__(self) -> None:
        # the upper limits: far beyond any use, and below where the squares overflow
        _check(self, {
            "max_iter": _count(1, 100_000), "xtol": _real(low=0.0, high=1.0), "ftol": _real(low=0.0, high=1.0),
            "stat_tol": _real(low=0.0, high=1e6), "near": _real(positive=True, high=1e6),
            "trusted": _real(low=0.0, high=1e6), "trusted_shift": _real(low=0.0, high=1e6),
            "backtracks": _count(1, 1000), "turn_back_cos": _real(low=0.0, high=1.0),
            "turn_back_alpha": _real(positive=True, high=1.0), "trial_jacobian": _real(low=0.0, high=1.0),
            "huber_reject": _real(positive=True, high=1e6), "huber_reject_max": _real(low=0.0, high=1.0),
        })
        if self.trusted > self.near:
            raise InvalidValueError(f"GaussNewtonSettings.trusted must be <= near ({self.near:g}), got "
                                    f"{self.trusted!r}", "GaussNewtonSettings.trusted")


@dataclass(frozen=True)
class StartupSettings:
    """The cold start's hypotheses, candidates and candidate search (:mod:`estimators.ibe.startup`).

    Distances and widths are in kernel standard deviations (``sigma``) of the axis unless
    said otherwise.

    Attributes:
        hypotheses: start-up hypotheses kept for the second frame's two-frame fit (a
            single frame cannot tell a path from its reversal).
        candidates: states of the fixed design scored against the binned profile per axis.
        refined: candidates refined on the first frame (the best by the binned profile) ...
        tries: ... and the most Gauss-Newton tries to get them with the spot on the sensor.
        per_axis: candidates kept per axis.
        joint_per_axis: on a 2-D sensor, the best of each axis whose combinations are tried.
        regions: lit regions of a profile that seed candidates, at most.
        levels: the thresholds the lit regions are found at, fractions of the profile's peak
            (light the background guess missed merges with the streak at a low one, the
            streak's bright turning points stand alone at a high one).
        means: means spread evenly across each region that seed candidates besides the
            region's own mean.
        floor_sigmas: a lit region is above this many noise sigmas of the profile (the
            frame's noise summed across the axis): the noise alone makes no region.
        region_gap: runs of lit pixels closer than this are one region (light that close
            overlaps under the kernel: one source).
        region_margin: a region's moments take in this much beyond its ends (the kernel's
            tails of its light).
        spread_pad: a region's candidates spread about its mean over its RMS extent plus
            this (a short path's extent is lost under the kernel: the spread never collapses).
        bin_sigmas: the binned profile model's bin width (about a spot width).
        refine_seeds: the finer candidate searches start about this many of the best ...
        refine_scales: ... at these fractions of the spread (one search each) ...
        refine_split: ... each with 1 / ``refine_split`` of the design's states shared
            among them.
        seed_separation: distinct seeds of the finer searches are paths this far apart (RMS).
        pick_separation: distinct candidates kept per axis are paths this far apart (RMS).
        hypothesis_separation: distinct hypotheses are exposure paths apart by more than
            this fraction of the spot size (the smaller kernel sigma).
        held_fraction: a start-up fit holds tones too slow to turn by ``slow_tone`` radians
            over an exposure (on one frame they are a bias) to this fraction of their prior
            standard deviation.
        slow_tone: see ``held_fraction`` (radians over an exposure).
        baseline_stiffness: stiffness of the first guess of the background under the
            streak, in pixels' worth of data per unit second difference
            (:func:`~estimators.ibe.background.robust_baseline`).
        baseline_min_std: the noise sigma that guess assumes at least, in units of one fast
            step's peak ``a Tf`` (a noise-free camera's frame still has pixels "above the fit").

    Raises:
        InvalidInputError: a field of the wrong kind.
        ValueError: a field out of range, naming it (``StartupSettings.hypotheses must be
            >= 1, got 0``), or ``tries`` below ``refined``.
    """

    hypotheses: int = 4
    candidates: int = 500
    refined: int = 2
    tries: int = 4
    per_axis: int = 4
    joint_per_axis: int = 3
    regions: int = 6
    levels: tuple[float, ...] = (0.05, 0.3, 0.6)
    means: int = 5
    floor_sigmas: float = 5.0
    region_gap: float = 4.0
    region_margin: float = 4.0
    spread_pad: float = 1.0
    bin_sigmas: float = 2.0
    refine_seeds: int = 8
    refine_scales: tuple[float, ...] = (0.15, 0.05)
    refine_split: int = 2
    seed_separation: float = 0.25
    pick_separation: float = 0.5
    hypothesis_separation: float = 0.05
    held_fraction: float = 1e-3
    slow_tone: float = 1.0
    baseline_stiffness: float = 100.0
    baseline_min_std: float = 1e-2

    def __post_init__(self) -> None:
        length = _real(low=0.0, high=1e6)
        _check(self, {
            "hypotheses": _count(1, MAX_HYPOTHESES), "candidates": _count(1, MAX_CANDIDATES),
            "refined": _count(1, 1000), "tries": _count(1, 1000), "per_axis": _count(1, 1000),
            "joint_per_axis": _count(1, 1000), "regions": _count(1, 1000), "levels": _reals(empty=False, high=1.0),
            "means": _count(1, 1000), "floor_sigmas": length, "region_gap": length, "region_margin": length,
            "spread_pad": length, "bin_sigmas": _real(positive=True, high=1e6), "refine_seeds": _count(1, 1000),
            "refine_scales": _reals(empty=True, high=1e6), "refine_split": _count(1, 1000),
            "seed_separation": length, "pick_separation": length, "hypothesis_separation": length,
            "held_fraction": _real(positive=True, high=1.0), "slow_tone": length,
            "baseline_stiffness": _real(positive=True, high=1e12), "baseline_min_std": _real(low=0.0, high=1e6),
        })
        if self.tries < self.refined:
            raise InvalidValueError(f"StartupSettings.tries must be >= refined ({self.refined}), got {self.tries}",
                                    "StartupSettings.tries")


@dataclass(frozen=True)
class NuisanceSettings:
    """The kernel's free brightness and width: their prior and their random walk per frame.

    The IBE renders the camera's kernel scaled, ``Psi'(eta) = f Psi(eta0 + (eta - eta0) / s)``
    (:meth:`blur_env.kernel.Kernel.scaled`), and estimates ``nu = [log f, log s]`` (one
    isotropic width scale on a row sensor or with one axis) or ``nu = [log f, log sx, log sy]``
    (a 2-D sensor with two axes: the width and the ellipticity) jointly with the state. The
    prior at a reset is ``nu ~ N(0, diag(flux_std^2, width_std^2, ...))``: a lab's
    calibration of the spot's brightness within about 20 % and of its width within about
    10 % (one sigma); from frame to frame ``nu`` is carried with the state (its posterior is
    the next frame's prior) and walks by ``N(0, diag(flux_walk^2, width_walk^2, ...))``
    per frame (a slow drift of the lamp or the focus). A cold start holds ``nu`` at its
    carried estimate (one frame cannot tell a wider spot from a longer path); the start-up's
    two-frame contest and the tracked frames free it (see
    :class:`~estimators.ibe.estimator.IBE` for the exceptions: stray light, implausible fits).

    Attributes:
        flux_std: prior standard deviation of ``log f`` (default 0.2).
        width_std: prior standard deviation of each ``log s`` (default 0.1).
        flux_walk: random walk of ``log f`` per frame (default 1e-4: a drift of 1 % over
            10 000 frames; a larger walk keeps the nuisance loose and costs the state: with
            1e-3 a frame-alone IBE's efficiency falls from 0.85 to 0.34).
        width_walk: random walk of each ``log s`` per frame (default 1e-4).
    Raises:
        InvalidInputError: a field of the wrong kind.
        ValueError: a standard deviation not positive or above :data:`MAX_NUISANCE_STD`, a
            walk negative or above it.
    """

    flux_std: float = 0.2
    width_std: float = 0.1
    flux_walk: float = 1e-4
    width_walk: float = 1e-4

    def __post_init__(self) -> None:
        std = _real(positive=True, high=MAX_NUISANCE_STD)
        walk = _real(low=0.0, high=MAX_NUISANCE_STD)
        _check(self, {"flux_std": std, "width_std": std, "flux_walk": walk, "width_walk": walk})

    def prior_std(self, n: int) -> np.ndarray:
        """The prior standard deviations of ``nu`` with ``n`` (2 or 3) components."""
        return np.array([self.flux_std] + [self.width_std] * (n - 1))

    def walk_std(self, n: int) -> np.ndarray:
        """The random walk's standard deviations per frame of ``nu`` with ``n`` components."""
        return np.array([self.flux_walk] + [self.width_walk] * (n - 1))
