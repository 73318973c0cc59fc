"""The aggregate statistics over training runs: rliable's IQM and stratified bootstrap."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from blur_env.errors import InvalidInputError, InvalidValueError
from estimators.experiments.aggregate import bootstrap_ci, compare_to_baseline, iqm, mean, score_matrix, summarize

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)
matrices = st.tuples(st.integers(1, 6), st.integers(1, 5)).flatmap(lambda shape: arrays(float, shape, elements=finite))


@given(value=finite, n=st.integers(1, 40))
def test_the_iqm_of_a_constant_is_the_constant(value, n):
    assert iqm(np.full(n, value)) == pytest.approx(value, rel=1e-12, abs=1e-9)


@given(x=arrays(float, st.integers(1, 12).map(lambda m: 4 * m), elements=finite))
def test_the_iqm_is_the_mean_of_the_middle_half(x):
    """rliable's definition: with n = 4m scores, the mean of the sorted scores m .. 3m - 1."""
    m = len(x) // 4
    assert iqm(x) == pytest.approx(np.sort(x)[m:3 * m].mean(), rel=1e-9, abs=1e-6)
    assert iqm(np.random.default_rng(0).permutation(x)) == pytest.approx(iqm(x), rel=1e-9, abs=1e-6)


def test_the_iqm_ignores_an_outlying_run_the_mean_does_not():
    scores = np.array([1.0, 1.1, 0.9, 1.0, 1.05, 0.95, 1.0, 500.0])
    assert iqm(scores) == pytest.approx(1.0, abs=0.05) and mean(scores) > 60


@settings(max_examples=60, deadline=None)
@given(scores=matrices, seed=st.integers(0, 2**32 - 1))
def test_the_interval_of_the_mean_contains_the_mean(scores, seed):
    low, high = bootstrap_ci(scores, mean, np.random.default_rng(seed), reps=500)
    m = scores.mean()
    tol = 1e-9 * max(1.0, np.abs(scores).max())
    assert low - tol <= m <= high + tol
    assert scores.min() - tol <= low <= high <= scores.max() + tol  # a mean of resampled scores


@settings(max_examples=30, deadline=None)
@given(scores=matrices, seed=st.integers(0, 2**32 - 1))
def test_the_bootstrap_is_determined_by_its_generator(scores, seed):
    first = summarize(scores, np.random.default_rng(seed), reps=200)
    assert summarize(scores, np.random.default_rng(seed), reps=200) == first


def test_the_strata_are_the_columns():
    """Runs are redrawn within each seed's column: columns constant over the runs leave nothing
    to redraw, so the interval is the point (an unstratified bootstrap would spread it)."""
    scores = np.tile([1.0, 5.0, 30.0], (4, 1))
    for stat in (mean, iqm):
        low, high = bootstrap_ci(scores, stat, np.random.default_rng(1), reps=300)
        assert low == pytest.approx(high) == pytest.approx(float(stat(scores.ravel())))


def test_the_interval_covers_the_true_mean_about_as_often_as_it_says():
    """Normal scores, 12 runs on 3 seeds, 300 experiments: the 95 % interval of the mean covers
    the true mean in 85 to 99 % of them (the percentile bootstrap is a little narrow for
    small samples)."""
    rng = np.random.default_rng(7)
    hits = 0
    for _ in range(300):
        scores = rng.normal(2.0, 1.0, size=(12, 3))
        low, high = bootstrap_ci(scores, mean, rng, reps=400)
        hits += low <= 2.0 <= high
    assert 0.85 <= hits / 300 <= 0.99, hits


def test_a_summary_holds_both_statistics_and_the_runs():
    scores = np.array([[10.0, 12.0], [20.0, 22.0], [15.0, 17.0]])
    s = summarize(scores, np.random.default_rng(0), reps=500, confidence=0.9)
    assert s["mean"] == pytest.approx(16.0) and s["per_run"] == [11.0, 21.0, 16.0]
    assert (s["runs"], s["seeds"], s["confidence"], s["reps"]) == (3, 2, 0.9, 500)
    assert s["mean_ci"][0] <= s["mean"] <= s["mean_ci"][1] and s["iqm_ci"][0] <= s["iqm_ci"][1]


def test_runs_against_a_baseline_on_the_same_seeds():
    scores = np.array([[1.0, 2.0, 3.0], [1.5, 2.5, 2.0], [0.5, 1.0, 2.5]])
    baseline = np.array([4.0, 5.0, 6.0])
    c = compare_to_baseline(scores, baseline, np.random.default_rng(0), reps=500)
    assert c["difference"]["mean"] == pytest.approx(scores.mean() - baseline.mean())
    assert c["better"] and c["fraction_better"] == 1.0 and c["ratio_of_means"] == pytest.approx(16 / 45)
    worse = compare_to_baseline(scores, np.array([1.0, 1.0, 3.0]), np.random.default_rng(0), reps=500)
    assert not worse["better"] and 0 < worse["fraction_better"] < 1
    returns = compare_to_baseline(-scores, -baseline, np.random.default_rng(0), lower_is_better=False, reps=500)
    assert returns["better"]  # higher returns are better
    with pytest.raises(InvalidValueError, match="one value per seed") as err:
        compare_to_baseline(scores, baseline[:2], np.random.default_rng(0))
    assert err.value.field == "baseline"


@pytest.mark.parametrize("bad, field, kind", [
    (np.zeros((0, 3)), "scores", InvalidValueError), (np.zeros((2, 2, 2)), "scores", InvalidValueError),
    ([[1.0, np.nan]], "scores", InvalidValueError), ("many", "scores", InvalidInputError),
])
def test_bad_scores_name_the_field(bad, field, kind):
    with pytest.raises(kind) as err:
        score_matrix(bad)
    assert err.value.field == field


@pytest.mark.parametrize("kwargs, field", [({"reps": 0}, "reps"), ({"reps": 2.5}, "reps"),
                                           ({"confidence": 1.0}, "confidence"), ({"confidence": 0}, "confidence")])
def test_bad_bootstrap_settings_name_the_field(kwargs, field):
    with pytest.raises(InvalidValueError) as err:
        bootstrap_ci(np.ones((3, 2)), mean, np.random.default_rng(0), **kwargs)
    assert err.value.field == field
