"""Aggregate statistics over training runs, as rliable (Agarwal et al., NeurIPS 2021) defines them.

An RL result is a matrix of scores, one row per training run (a training seed) and one column
per evaluation episode (a held-out seed): ``scores[i, j]`` is run ``i``'s score on seed ``j``.

- The **mean** over every entry, and the **interquartile mean** (IQM): the mean of the middle
  50 % of the flattened scores, ``scipy.stats.trim_mean(scores, 0.25, axis=None)``, which
  rliable uses because it is robust to an outlying run and more efficient than the median.
- A **stratified bootstrap** confidence interval: each replicate redraws the runs with
  replacement *within each column* (the column is the stratum, as rliable's tasks are) and
  recomputes the statistic; the interval is the percentile interval of the replicates (rliable's
  default). It measures the spread that comes from which training seeds were drawn, the
  evaluation seeds held fixed.
- Against a **baseline** evaluated on the same seeds (a deterministic controller: one value per
  column), the paired differences ``scores[i, j] - baseline[j]`` get the same treatment, and the
  fraction of ``(run, seed)`` pairs where the run is better.

Pure functions on arrays; randomness only from the ``numpy.random.Generator`` passed in.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from scipy.stats import trim_mean

from blur_env.errors import InvalidInputError, InvalidValueError

__all__ = ["STATISTICS", "bootstrap_ci", "compare_to_baseline", "iqm", "mean", "score_matrix", "summarize"]

DEFAULT_REPS = 2000
DEFAULT_CONFIDENCE = 0.95


def score_matrix(scores, field: str = "scores") -> np.ndarray:
    """``scores`` as a finite float ``(runs, seeds)`` matrix (a 1-D array is one seed per run).

    Raises:
        InvalidInputError: not an array of numbers.
        InvalidValueError: empty, more than two dimensions, or not finite.
    """
    try:
        a = np.asarray(scores, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{field} must be an array of numbers, got {scores!r}", field) from exc
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.size == 0:
        raise InvalidValueError(f"{field} must be a non-empty (runs, seeds) matrix, got shape {a.shape}", field)
    if not np.all(np.isfinite(a)):
        raise InvalidValueError(f"{field} must be finite, got {a.tolist()}", field)
    return a


def mean(samples: np.ndarray) -> np.ndarray:
    """The mean along the last axis (a batch of flattened score sets)."""
    return np.mean(samples, axis=-1)


def iqm(samples) -> np.ndarray | float:
    """The interquartile mean along the last axis: the mean of the scores left when the lowest
    and highest 25 % are cut, ``scipy.stats.trim_mean(x, 0.25)`` (rliable's ``aggregate_iqm``;
    ``floor(0.25 n)`` scores are cut at each end, so three or fewer give the plain mean).

    Args:
        samples: scores; a matrix is a batch, one flattened score set per row.

    Returns:
        A float for a 1-D input, else one value per row.
    """
    return trim_mean(np.asarray(samples, dtype=float), 0.25, axis=-1)


#: The statistics by name: each maps ``(batch, n)`` flattened score sets to ``(batch,)``.
STATISTICS: dict[str, Callable[[np.ndarray], np.ndarray]] = {"mean": mean, "iqm": iqm}


def _check_interval(reps: int, confidence: float) -> None:
    if isinstance(reps, bool) or not isinstance(reps, (int, np.integer)) or reps < 1:
        raise InvalidValueError(f"reps must be an integer >= 1, got {reps!r}", "reps")
    if not 0.0 < confidence < 1.0:
        raise InvalidValueError(f"confidence must be in (0, 1), got {confidence!r}", "confidence")


def bootstrap_ci(scores, statistic: Callable[[np.ndarray], np.ndarray], rng: np.random.Generator,
                 reps: int = DEFAULT_REPS, confidence: float = DEFAULT_CONFIDENCE) -> tuple[float, float]:
    """The stratified-bootstrap percentile interval of ``statistic`` of ``scores``.

    Replicate ``b`` draws, for each column ``j`` independently, ``runs`` row indices
    ``i_1 .. i_runs`` uniformly with replacement and forms ``scores*[k, j] = scores[i_k, j]``;
    the interval is the ``(1 - c) / 2`` and ``(1 + c) / 2`` quantiles of
    ``statistic(scores*)`` over the replicates (``c`` the confidence). One draw of
    ``(reps, runs, seeds)`` indices, vectorized.

    Args:
        scores: ``(runs, seeds)`` (:func:`score_matrix`).
        statistic: maps ``(batch, n)`` flattened score sets to ``(batch,)`` (:data:`STATISTICS`).
        rng: the only source of randomness.
        reps: bootstrap replicates.
        confidence: the interval's coverage, in (0, 1).

    Returns:
        ``(low, high)``.

    Raises:
        InvalidInputError, InvalidValueError: bad scores, ``reps`` or ``confidence``.
    """
    a = score_matrix(scores)
    _check_interval(reps, confidence)
    runs, seeds = a.shape
    rows = rng.integers(0, runs, size=(reps, runs, seeds))
    replicates = statistic(a[rows, np.arange(seeds)].reshape(reps, runs * seeds))
    low, high = np.quantile(replicates, [(1.0 - confidence) / 2.0, (1.0 + confidence) / 2.0])
    return float(low), float(high)


def summarize(scores, rng: np.random.Generator, reps: int = DEFAULT_REPS,
              confidence: float = DEFAULT_CONFIDENCE) -> dict:
    """The mean and IQM of ``scores`` with their stratified-bootstrap intervals.

    Args:
        scores: ``(runs, seeds)`` (:func:`score_matrix`).
        rng: the bootstrap's randomness (one stream, drawn for the mean, then the IQM).
        reps: bootstrap replicates.
        confidence: the intervals' coverage.

    Returns:
        ``{"mean", "mean_ci": [low, high], "iqm", "iqm_ci", "per_run": the mean of each run
        over the seeds, "runs", "seeds", "confidence", "reps"}``.
    """
    a = score_matrix(scores)
    out: dict = {}
    for name, stat in STATISTICS.items():
        out[name] = float(stat(a.ravel()))
        out[f"{name}_ci"] = list(bootstrap_ci(a, stat, rng, reps, confidence))
    out.update(per_run=a.mean(axis=1).tolist(), runs=a.shape[0], seeds=a.shape[1], confidence=confidence,
               reps=int(reps))
    return out


def compare_to_baseline(scores, baseline, rng: np.random.Generator, lower_is_better: bool = True,
                        reps: int = DEFAULT_REPS, confidence: float = DEFAULT_CONFIDENCE) -> dict:
    """Runs against a baseline evaluated on the same seeds.

    The paired differences ``d[i, j] = scores[i, j] - baseline[j]`` are summarized as
    :func:`summarize` does (their mean is the difference of the means), beside the ratio of the
    means ``mean(scores) / mean(baseline)`` and the fraction of pairs where the run is better.
    With ``lower_is_better`` (an error), the runs beat the baseline with confidence ``c`` when
    the upper end of the mean difference's interval is below zero.

    Args:
        scores: ``(runs, seeds)``.
        baseline: ``(seeds,)``, one value per column.
        rng: the bootstrap's randomness.
        lower_is_better: the scores are errors (True) or returns (False).
        reps: bootstrap replicates.
        confidence: the intervals' coverage.

    Returns:
        ``{"baseline_mean", "baseline_iqm", "difference": summarize(d), "ratio_of_means",
        "fraction_better", "better": whether the interval excludes zero on the better side}``.

    Raises:
        InvalidValueError: a baseline whose length is not the number of columns.
    """
    a = score_matrix(scores)
    b = score_matrix(baseline, "baseline").ravel()
    if b.shape != (a.shape[1],):
        raise InvalidValueError(f"baseline must have one value per seed ({a.shape[1]}), got {b.shape[0]}",
                                "baseline")
    d = a - b[None, :]
    diff = summarize(d, rng, reps, confidence)
    better = d < 0 if lower_is_better else d > 0
    low, high = diff["mean_ci"]
    base_mean = float(b.mean())
    return {
        "baseline_mean": base_mean,
        "baseline_iqm": float(iqm(b)),
        "difference": diff,
        "ratio_of_means": float(a.mean() / base_mean) if base_mean != 0 else None,
        "fraction_better": float(better.mean()),
        "better": bool(high < 0) if lower_is_better else bool(low > 0),
    }
