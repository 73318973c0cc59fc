"""estimators.ibe.startup: the named constants of the cold-start candidates do what they say."""

from __future__ import annotations

import numpy as np
import pytest

from blur_env import Plant, Timing
from estimators import lift
from estimators.ibe import startup as su


@pytest.fixture(scope="module")
def out_map():
    """The paper FSM's exposed-output map of the first axis, (Ne, n)."""
    return lift(Plant.fsm(), Timing()).O[0][:, :2]


def test_path_design_scales_span_the_named_range(out_map):
    """The fixed design's states ``x = R^-1 v`` (``R R^T`` the path metric, jittered) have
    ``|v|`` log-uniform between DESIGN_MIN_SCALE and DESIGN_MAX_SCALE; the design is the
    same on every call (DESIGN_SEED)."""
    X = su.path_design(out_map, 2000)
    gram = out_map.T @ out_map / len(out_map)
    R = np.linalg.cholesky(gram + su.DESIGN_JITTER * np.trace(gram) * np.eye(2))
    radius = np.linalg.norm(X @ R.T, axis=1)
    assert radius.min() >= su.DESIGN_MIN_SCALE * (1 - 1e-9) and radius.max() <= su.DESIGN_MAX_SCALE * (1 + 1e-9)
    assert radius.min() < 1.1 * su.DESIGN_MIN_SCALE and radius.max() > 0.9 * su.DESIGN_MAX_SCALE
    np.testing.assert_array_equal(X, su.path_design(out_map, 2000, seed=su.DESIGN_SEED))
    assert not np.array_equal(X, su.path_design(out_map, 2000, seed=su.DESIGN_SEED + 1))


def test_mean_ridge_is_the_named_fraction_of_the_path_metric(out_map):
    top = float(np.linalg.eigvalsh(out_map.T @ out_map / len(out_map))[-1])
    assert su.mean_ridge(out_map) == pytest.approx(su.MEAN_RIDGE_FRACTION * top, rel=1e-12)


def test_mean_matched_states_meet_the_mean_where_it_is_well_determined(out_map):
    """Where the mean is sensitive to the state (|Cs|^2 much above the ridge) the states'
    paths average the asked mean."""
    c = np.zeros(len(out_map))
    design = su.path_design(out_map, 200)
    X = su.mean_matched_states(out_map, c, 3.0, 1.0, design, ridge=0.0)
    np.testing.assert_allclose((X @ out_map.T).mean(axis=1), 3.0, rtol=1e-9)
    damped = su.mean_matched_states(out_map, c, 3.0, 1.0, design)
    cs = out_map.mean(axis=0)
    share = cs @ cs / (cs @ cs + su.mean_ridge(out_map))
    # the damped move goes ``share`` of the way from the design's own mean to the asked one
    own = (design @ out_map.T).mean(axis=1)
    np.testing.assert_allclose((damped @ out_map.T).mean(axis=1), own + share * (3.0 - own), rtol=1e-9, atol=1e-12)


def test_distinct_looks_only_at_the_named_pool():
    """``distinct`` scans the best max(DISTINCT_POOL * count, DISTINCT_POOL_MIN) of the order."""
    count = 2
    pool = max(su.DISTINCT_POOL * count, su.DISTINCT_POOL_MIN)
    paths = np.zeros((pool + 10, 3))
    paths[pool:] = 10.0 + np.arange(10)[:, None]  # distinct paths, but beyond the pool
    picked = su.distinct(paths, np.arange(len(paths)), 0.5, count)
    assert picked == [0]  # the pool's paths are all one
    paths[1] = 5.0
    assert su.distinct(paths, np.arange(len(paths)), 0.5, count) == [0, 1]


def test_binned_profile_bins_are_at_least_the_named_width():
    bp = su.BinnedProfile(100, 0.3, 1.0, 1.0)
    assert bp.width == su.MIN_BIN_WIDTH and bp.nbins == 100
    assert su.BinnedProfile(100, 2.5, 1.0, 1.0).nbins == 40


def test_a_row_sensor_seeds_candidates_with_the_psf_cut_along_its_row(monkeypatch):
    """A row sensor sees the PSF's cut along its row, not its marginal: for a PSF no
    Gaussian is (two offset lobes, the second off the row) the candidate search's kernel
    variance is the cut's (:func:`blur_env.kernel.row_central_moment`), which differs from
    the plane's (:func:`blur_env.kernel.sampled_central_moment`)."""
    from blur_env import Camera, SampledKernel
    from blur_env.kernel import row_central_moment, sampled_central_moment
    from estimators import IBE

    d = np.arange(-40, 41) / 2.0
    x, y = d[None, :], d[:, None]
    psf = np.exp(-0.5 * (x**2 + y**2) / 16.0) + 0.5 * np.exp(-0.5 * ((x - 6.0) ** 2 / 9.0 + (y - 6.0) ** 2 / 4.0))
    camera = Camera(shape=(1, 400), kernel=SampledKernel(psf, oversampling=2, flux=3.0e5, center=(200.0, 0.0)))
    est = IBE(plant=[Plant.fsm()], camera=camera, axes=1, nuisance=None)
    seen = []
    real = su.region_moments
    monkeypatch.setattr(su, "region_moments", lambda *a: seen.append(a[4]) or real(*a))
    rng = np.random.default_rng(0)
    us = rng.normal(0.0, 5.0, (est.timing.frame_steps, 1))
    Y = camera.capture(est.lifted.exposure_outputs(np.zeros(est.nx), us), est.timing.tf, rng)
    est.update(Y, us)
    cut = row_central_moment(camera.kernel, 2, 0, mode=camera.mode, row=0.0)
    plane = sampled_central_moment(camera.kernel, 2, 0, mode=camera.mode)
    assert seen and abs(cut - plane) > 0.05 * plane
    np.testing.assert_allclose(seen, cut)
