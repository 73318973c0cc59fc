"""The cold start's candidate search at a fraction of the work (estimators.ibe.startup):
distinct paths told apart in the paths' own coordinates, all seeds' mean-matched clouds at
once, the search finding the path on real frames; and the start-up's solves: a clean prior
that cannot explain the frame given up after its coarse fits (``CLEAN_HOPELESS``)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from blur_env import Camera, Plant, StrayLight, Timing
from estimators import IBE
from estimators.ibe import estimator as estimator_module
from estimators.ibe import startup as su
from estimators.ibe.estimator import CLEAN_HOPELESS
from estimators.ibe.solver import SolveRequest

_floats = st.floats(-3.0, 3.0, allow_nan=False, allow_infinity=False)


def _distinct_on_paths(paths, order, separation, count):
    """The definition: greedy in ``order``, each pick's RMS path distance to every earlier
    pick above ``separation`` (the full paths, as the search measured them before)."""
    picked: list[int] = []
    for i in order[: max(su.DISTINCT_POOL * count, su.DISTINCT_POOL_MIN)]:
        if len(picked) == count:
            break
        if all(np.sqrt(np.mean((paths[i] - paths[j]) ** 2)) > separation for j in picked):
            picked.append(int(i))
    return picked


@settings(max_examples=60, deadline=None)
@given(O=arrays(float, (40, 3), elements=_floats), X=arrays(float, (30, 3), elements=_floats),
       shift=arrays(float, (40,), elements=_floats), separation=st.floats(0.05, 2.0), count=st.integers(1, 12),
       seed=st.integers(0, 2**16))
def test_distinct_in_path_coordinates_picks_what_the_paths_pick(O, X, shift, separation, count, seed):
    """For any map, states, shared inputs' part, separation and order: ``distinct`` of the
    states' path coordinates picks the definition's picks on the full paths (distances within
    a part in 1e-9 of the separation, where rounding may decide, are drawn away)."""
    paths = X @ O.T + shift
    T = su.path_coordinates(O)
    Z = X @ T
    d = np.sqrt(np.mean((paths[:, None, :] - paths[None, :, :]) ** 2, axis=-1))
    np.testing.assert_allclose(np.sqrt(np.mean((Z[:, None, :] - Z[None, :, :]) ** 2, axis=-1)), d, atol=1e-9)
    if np.any(np.abs(d - separation) < 1e-9 * max(1.0, separation)):
        return
    order = np.random.default_rng(seed).permutation(len(X))
    assert su.distinct(Z, order, separation, count) == _distinct_on_paths(paths, order, separation, count)
    assert su.distinct(paths, order, separation, count) == _distinct_on_paths(paths, order, separation, count)


def test_distinct_never_picks_a_nan_path_after_the_first():
    Z = np.array([[0.0, 0.0], [np.nan, 0.0], [5.0, 0.0]])
    assert su.distinct(Z, np.arange(3), 1.0, 3) == [0, 2]


def test_the_mean_matched_clouds_of_many_seeds_at_once_are_each_seeds_bit_for_bit():
    """Per-row means and spreads: the concatenation of each seed's cloud, bit for bit, and
    every state's path averages its seed's mean where the ridge is zero."""
    rng = np.random.default_rng(4)
    O, c = rng.normal(size=(50, 3)), rng.normal(size=50)
    design = rng.normal(size=(12, 3))
    means, spreads = np.array([3.0, -1.0, 0.5]), np.array([1.0, 2.0, 0.25])
    blocks = [design[0:4], design[4:8], design[8:12]]
    one = np.concatenate([su.mean_matched_states(O, c, m, s, b, 0.7) for m, s, b in zip(means, spreads, blocks)])
    many = su.mean_matched_states(O, c, np.repeat(means, 4), np.repeat(spreads, 4), design, 0.7)
    np.testing.assert_array_equal(many, one)
    exact = su.mean_matched_states(O, c, np.repeat(means, 4), np.repeat(spreads, 4), design, 0.0)
    np.testing.assert_allclose((exact @ O.T + c).mean(axis=1), np.repeat(means, 4), atol=1e-9)


def _frames(est: IBE, seed: int, x0: np.ndarray, camera: Camera | None = None):
    """A frame of the state ``x0`` and its period's inputs (``camera``: the world's, default the estimator's)."""
    rng = np.random.default_rng(seed)
    us = rng.normal(0.0, 20.0, (est.timing.frame_steps, est.axes))
    return (camera or est.camera).capture(est.lifted.exposure_outputs(x0, us), est.timing.tf, rng), us


def test_the_search_finds_candidates_near_the_true_path_on_every_seed():
    """On the row with the paper's mirror, the first family's candidates of a cold frame
    include one whose path is within a few kernel sigmas of the truth's, on streaks from 40
    to 680 px long (measured: 1.2-5.9 px, the kernel sigma 15 px)."""
    est = IBE(plant=Plant.fsm(), camera=Camera(), timing=Timing())
    L = est.lifted
    chol = np.linalg.cholesky(0.3 * est.default_P0())
    sigma = float(est.camera.kernel.std[0])
    for seed in range(6):
        x = chol @ np.random.default_rng(seed).normal(size=est.nx)
        Y, us = _frames(est, seed, x)
        raw = est.signal(Y)
        cands = est._candidates.families_of(raw, raw, us)[0]
        truth = L.exposure_outputs(x, us)
        near = min(float(np.sqrt(np.mean((L.exposure_outputs(z, us) - truth) ** 2))) for z in cands)
        assert near < 3.0 * sigma, (seed, near)


# the start-up's solves ----------------------------------------------------------------------
@pytest.fixture
def requests(monkeypatch):
    """Every solve's request and fit, in order (a list to clear)."""
    seen: list = []
    solve = SolveRequest.solve

    def recording(self):
        fit = solve(self)
        seen.append((self, fit))
        return fit

    monkeypatch.setattr(SolveRequest, "solve", recording)
    return seen


def test_a_clean_search_that_cannot_explain_stray_light_stops_at_its_coarse_fits(requests, monkeypatch):
    """A frame with bright stray light: the clean prior's coarse fits leave more than
    CLEAN_HOPELESS times the noise's cost, so the clean search neither reverses nor finishes
    its best; the start-up is what it is with the search carried on, bit for bit, in fewer
    solves."""
    world = Camera(stray_light=StrayLight(peak=333.0, center=(0.0, 0.0), sigma=600.0))
    est = IBE(camera=Camera())  # the model lacks the light: its unknown background is to find it
    Y, us = _frames(est, 2, np.array([0.5, -0.04]), world)
    ours = est._start(Y, us)
    spent = len(requests)
    clean = [f for r, f in requests if r.info is not None and r.coarse and f.data_cost > CLEAN_HOPELESS * f.expected]
    assert clean  # the clean search's fits: hopeless
    monkeypatch.setattr(estimator_module, "CLEAN_HOPELESS", np.inf)
    requests.clear()
    full = est._start(Y, us)
    assert len(requests) > spent
    assert ours.clean is full.clean is False
    assert len(ours.hypotheses) == len(full.hypotheses)
    for a, b in zip(ours.hypotheses, full.hypotheses):
        np.testing.assert_array_equal(a.theta, b.theta)
        np.testing.assert_array_equal(a.hessian, b.hessian)
