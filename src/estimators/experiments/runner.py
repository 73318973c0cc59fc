"""The estimators of the comparison, run on the same episode.

| name        | estimator                                                                   |
|-------------|-----------------------------------------------------------------------------|
| `mbe1`      | ``MBE1``: Luenberger observer on the first moment, poles 0.5 (eq. 21)       |
| `mbe2`      | ``MomentEKF(order=2)``: the paper's MBE2, an EKF on moments 1 and 2          |
| `ibe`       | ``IBE``, this project's default: MAP on the streak and an unknown smooth     |
|             | background, camera-weighted, Huber loss, the propagated prior                |
| `ibe_plain` | the paper's IBE: one frame alone (``use_prior=False``), least squares,       |
|             | uniform weights, no background model (``background=None``)                  |
| `ibe_frame` | the default IBE on each frame alone (``use_prior=False``): the estimator    |
|             | the one-frame Cramer-Rao bound applies to (the noise sweep)                 |

The moment estimators and the paper's IBE start from the same initial guess ``x_hat(0, 0)``
(:mod:`.episode`) with their default covariance, as in the paper; the default IBE starts
the way a user's does, cold (``reset()``: its start-up on the first frame, which resolves
the time-reversal ambiguity that a single-frame fit from a guess can fall into). All get
the same frames and inputs (:meth:`Estimator.run`); the a priori estimate of period 0 is
the guess for all. Each run gives
two estimates of period j: the a priori one (from frames before j, propagated) and the a
posteriori one (with frame j).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from ..core.base import Estimator
from ..ibe.estimator import IBE
from ..moments.ekf import MomentEKF
from ..moments.mbe import MBE1
from .episode import Episode, estimator_model
from .metrics import frame_costs, normalized_errors, period_trajectories

__all__ = ["ESTIMATORS", "EstimatorSpec", "evaluate", "check_names"]


@dataclass(frozen=True)
class EstimatorSpec:
    """How to build one compared estimator from the model (plant, timing, camera, axes)."""

    label: str
    build: Callable[[dict], Estimator]
    description: str
    cold_start: bool = False  # True: reset() without x0 (the estimator's start-up)


ESTIMATORS: dict[str, EstimatorSpec] = {
    "mbe1": EstimatorSpec("MBE1", lambda m: MBE1(**m), "MBE1: Luenberger on the first moment (eq. 21), poles 0.5"),
    "mbe2": EstimatorSpec("MBE2", lambda m: MomentEKF(**m, order=2), "MBE2: EKF on moments 1 and 2 (Sec. V-C)"),
    "ibe": EstimatorSpec(
        "IBE", lambda m: IBE(**m),
        "IBE (default): MAP on the streak and an unknown background, camera weights, Huber, prior; "
        "cold start", cold_start=True,
    ),
    "ibe_plain": EstimatorSpec(
        "IBE plain",
        lambda m: IBE(**m, use_prior=False, background=None, loss="l2", weighting="uniform"),
        "the paper's IBE: one frame, least squares, no background model",
    ),
    "ibe_frame": EstimatorSpec(
        "IBE frame only", lambda m: IBE(**m, use_prior=False),
        "the default IBE without the prior: each frame alone (what the one-frame Cramer-Rao bound is for)",
        cold_start=True,
    ),
}


def check_names(
    names: Iterable[str], known: Iterable[str], field: str = "estimators", kind: str = "estimator"
) -> list[str]:
    """``names`` as a list, each one of ``known``; ValueError naming the first unknown one."""
    known = list(known)
    out = []
    for name in names:
        if name not in known:
            raise ValueError(f"{field}: unknown {kind} {name!r}; known: {', '.join(known)}")
        if name not in out:
            out.append(name)
    if not out:
        raise ValueError(f"{field}: name at least one {kind} of {', '.join(known)}")
    return out


def evaluate(episode: Episode, names: Iterable[str] = tuple(ESTIMATORS), model: dict | None = None) -> dict:
    """Run each named estimator on the episode and measure it.

    Args:
        episode: the frames, inputs and truth.
        names: keys of :data:`ESTIMATORS`.
        model: the estimators' model (default: the episode's world without its stray light).

    Returns:
        ``{name: {"prior": part, "post": part, "seconds_per_update": s, "x_post": (J, nx),
        "P_post": (J, nx, nx) or None, "result": RunResult}}``, each ``part`` a dict with ``e``
        (n, J) eq. 33 errors, ``cost`` (J,) per-frame costs, ``starts`` (J, nx) x(j, 0) and
        ``trajectory`` (J N, nx) the fast-rate estimate.

    Raises:
        ValueError: an unknown estimator name.
    """
    names = check_names(names, ESTIMATORS)
    model = estimator_model(episode.env_kwargs) if model is None else model
    out: dict = {}
    for name in names:
        spec = ESTIMATORS[name]
        est = spec.build(model)
        lifted, N, n = est.lifted, est.timing.frame_steps, est.lifted.n
        t0 = time.perf_counter()
        result = est.run(episode.frames, episode.inputs, x0=None if spec.cold_start else episode.guess)
        seconds = (time.perf_counter() - t0) / episode.n_frames
        guess = period_trajectories(lifted, episode.guess[None], episode.inputs[:1])
        starts = {"post": result.x_post, "prior": _a_priori(result, episode)}
        entry: dict = {"seconds_per_update": seconds, "result": result}
        for kind, x in starts.items():
            traj = period_trajectories(lifted, x, episode.inputs)
            entry[kind] = {
                "e": normalized_errors(episode.states, traj, guess, N, n),
                "cost": frame_costs(lifted, est.camera, x, episode.frames, episode.inputs),
                "starts": x,
                "trajectory": traj,
            }
        out[name] = entry
    return out


def _a_priori(result, episode: Episode) -> np.ndarray:
    """x(j, 0) from the frames before j: the guess for frame 0, then each run's prior."""
    x = np.array(result.x_prior, dtype=float)
    x[0] = episode.guess
    return x
