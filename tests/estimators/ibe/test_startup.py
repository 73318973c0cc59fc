"""estimators.ibe.startup: the named constants of the cold-start candidates do what they say."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blur_env import Camera, Plant, Timing
from estimators import IBE, lift
from estimators.ibe import GaussNewtonSettings
from estimators.ibe import startup as su
from estimators.ibe.problem import Entry, WindowProblem
from estimators.ibe.solver import GaussNewton, SolveRequest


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


# weakly informed fast modes (the consider update) ------------------------------------------
def _lag_plant(rate: float) -> Plant:
    """The paper FSM behind a first-order actuator lag at ``rate`` /s (three states)."""
    return Plant(A=[[0.0, -400.0, 1.0], [1.0, -0.6, 0.0], [0.0, 0.0, -rate]], B=[[0.0], [0.0], [rate]],
                 C=[[0.0, 900.0, 0.0]])


def test_fast_projector_splits_the_modes_a_frame_forgets():
    """``E`` is the oblique projector onto the modes of ``As`` below FAST_MODE: ``E^2 = E``,
    it commutes with ``As``, its rank is the number of such modes, and ``As E`` is that
    small; the paper FSM (a lightly damped mirror, ``|mu| = 0.89``) has none."""
    As = lift(_lag_plant(50.0), Timing()).As
    E = su.fast_projector(As)
    assert E is not None
    np.testing.assert_allclose(E @ E, E, atol=1e-9)
    np.testing.assert_allclose(As @ E, E @ As, atol=1e-9)
    assert round(np.trace(E)) == 1
    assert np.linalg.norm(As @ E) < su.FAST_MODE * np.linalg.norm(E)
    assert su.fast_projector(lift(Plant.fsm(), Timing()).As) is None


def _spd(rng, n: int, scale: float = 1.0) -> np.ndarray:
    M = rng.normal(size=(n, n))
    return scale * (M @ M.T + 0.1 * np.eye(n))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 10_000))
def test_prior_kept_is_the_consider_update(seed):
    """Where the frame informs the fast mode less than its prior does, ``prior_kept`` keeps
    the fast coordinate at the prior (``E z' = E zbar``), leaves the others at the fit's
    (``(I - E)(z' - z) = 0``, the secondary unknowns too) and gives ``P' = P - E P E^T + E P0
    E^T``, never surer than the fit (``P' >= P``)."""
    rng = np.random.default_rng(seed)
    As = lift(_lag_plant(50.0), Timing()).As
    E = su.fast_projector(As)
    nx, nc = 3, 2
    slow = np.eye(nx) - E
    # the prior: the fast and the slow coordinates independent (in coordinates xi = T^-1 x,
    # T = [a basis of the slow modes, the fast one]), the secondary unknowns correlated
    T = np.column_stack([np.linalg.svd(slow)[0][:, :2], np.linalg.svd(E)[0][:, :1]])
    Pxi = np.zeros((nx, nx))
    Pxi[:2, :2] = _spd(rng, 2)
    Pxi[2, 2] = rng.uniform(0.5, 2.0)
    P0 = _spd(rng, nx + nc, 0.1)
    P0[:nx, :nx] = T @ Pxi @ T.T
    P0[:nx, nx:] = 0.0
    P0[nx:, :nx] = 0.0
    # a frame that tells the slow coordinates a lot and the fast one less than its prior
    Ti = np.linalg.inv(T)
    J = np.zeros((nx + nc, nx + nc))
    J[:nx, :nx] = 50.0 * Ti[:2].T @ Ti[:2] + rng.uniform(0.0, 0.9) / Pxi[2, 2] * np.outer(Ti[2], Ti[2])
    J[nx:, nx:] = np.eye(nc)
    R = np.hstack([rng.normal(size=(2, 2)) @ Ti[:2], rng.normal(size=(2, nc))])
    J += R.T @ R  # light the frame shares between the slow coordinates and the background
    info = np.linalg.inv(P0)
    H = info + J
    zbar = rng.normal(size=nx + nc)
    z = rng.normal(size=nx + nc)
    theta, c, H1, kept = su.prior_kept(z[:nx], z[nx:], H, zbar, info, E)
    assert kept
    np.testing.assert_allclose(E @ theta, E @ zbar[:nx], atol=1e-9)
    np.testing.assert_allclose(slow @ (theta - z[:nx]), 0.0, atol=1e-9)
    np.testing.assert_allclose(c, z[nx:], atol=1e-12)
    P, P1 = np.linalg.inv(H), np.linalg.inv(H1)
    Ez = np.zeros_like(P)
    Ez[:nx, :nx] = E
    expected = P - Ez @ P @ Ez.T + Ez @ P0 @ Ez.T
    np.testing.assert_allclose(P1, 0.5 * (expected + expected.T), rtol=1e-7, atol=1e-9)
    assert np.linalg.eigvalsh(P1 - P).min() > -1e-9


def test_prior_kept_leaves_a_fit_that_informs_the_fast_mode():
    """A frame that tells the fast mode more than the prior does (the ratio at or above
    WEAK_INFORMATION) keeps its fit; so does one without a prior (a cold start's)."""
    rng = np.random.default_rng(1)
    E = su.fast_projector(lift(_lag_plant(50.0), Timing()).As)
    P0 = _spd(rng, 3)
    info = np.linalg.inv(P0)
    H = info + 10.0 * info  # the frame: ten times the prior's information in every direction
    z, zbar = rng.normal(size=3), rng.normal(size=3)
    theta, c, H1, kept = su.prior_kept(z, np.zeros(0), H, zbar, info, E)
    assert not kept and theta is z and H1 is H
    assert not su.prior_kept(z, np.zeros(0), H, None, None, E)[3]


def test_binned_scores_without_the_smoother_are_the_plain_residual():
    """``scores(..., smooth=False)`` of a profile model with a background basis is the score
    of the same model without one (nothing put down to a smooth background), and differs
    from the smoothed score."""
    rng = np.random.default_rng(3)
    size = 400
    basis = np.stack([np.ones(size), np.linspace(-1, 1, size), np.linspace(-1, 1, size) ** 2], axis=1)
    with_bg = su.BinnedProfile(size, 20.0, 10.0, 5.0, background=basis)
    plain = su.BinnedProfile(size, 20.0, 10.0, 5.0)
    positions = rng.uniform(50, 350, size=(6, 30))
    measured = plain.predict(positions[:1])[0] + rng.normal(0, 1, plain.nbins)
    np.testing.assert_allclose(with_bg.scores(positions, measured, smooth=False), plain.scores(positions, measured))
    assert not np.allclose(with_bg.scores(positions, measured), plain.scores(positions, measured))


def _lag_map():
    """A stiff mirror (3x the paper's frequency) behind a 50 /s lag: the exposed-output map
    of its three states, (Ne, 3), and the inputs' part of a path."""
    plant = Plant(A=[[0.0, -3600.0, 1.0], [1.0, -1.8, 0.0], [0.0, 0.0, -50.0]], B=[[0.0], [0.0], [50.0]],
                  C=[[0.0, 900.0, 0.0]])
    lifted = lift(plant, Timing())
    us = np.random.default_rng(3).normal(0.0, 20.0, (Timing().frame_steps, 1))
    return lifted.O[0][:, :3], lifted.input_outputs(us)[:, 0]


LAG_MAP = _lag_map()


@settings(max_examples=40, deadline=None)
@given(st.floats(-300.0, 300.0), st.floats(5.0, 500.0))
def test_moment_shell_states_have_the_asked_mean_and_spread(mean, std):
    """Every shell state's path ``O x + c`` has the asked mean, and its standard deviation
    is ``f std`` for ``f`` on the radii's grid from SHELL_LOW to SHELL_HIGH (or the least a
    path of that mean can have, where that is more): the set the frame's first two moments
    allow."""
    O, c = LAG_MAP
    spacing = 15.0
    P = su.moment_shell(O, c, mean, std**2, spacing) @ O.T + c
    np.testing.assert_allclose(P.mean(axis=1), mean, atol=1e-6 * (abs(mean) + std))
    least = float((su.moment_shell(O, c, mean, 0.0, spacing) @ O.T + c).std(axis=1).max())
    count = int(np.clip(np.ceil((su.SHELL_HIGH - su.SHELL_LOW) * std / spacing) + 1, 3, su.SHELL_MAX_RADII))
    want = np.maximum(np.linspace(su.SHELL_LOW, su.SHELL_HIGH, count) * std, least)
    got = P.std(axis=1)
    nearest = np.min(np.abs(got[:, None] - want[None, :]), axis=1)
    assert nearest.max() <= 1e-6 * want.max()
    assert got.max() == pytest.approx(want.max(), rel=1e-6)


def test_moment_shell_points_are_the_named_spacing_apart_along_the_circle():
    """Three states an axis: each radius's points lie on a circle in the mean's plane,
    neighbours ``2 pi r / count`` apart in RMS path (``r`` the radius's spread above the
    least), ``count`` at least ``2 pi r / spacing`` (within the named bounds)."""
    O, c = LAG_MAP
    X = su.moment_shell(O, c, 10.0, 200.0**2, spacing=15.0)
    P = X @ O.T + c
    s = np.round(P.std(axis=1), 6)
    for level in np.unique(s):
        ring = P[s == level]
        step = np.sqrt(np.mean((ring[1:] - ring[:-1]) ** 2, axis=1))
        assert np.ptp(step) < 1e-6 * step.max()  # evenly spaced
        assert step.max() <= 15.0 * (1 + 1e-9) or len(ring) == su.SHELL_MAX_DIRECTIONS


def test_descend_never_raises_a_score_and_finds_a_quadratic_minimum():
    """:func:`descend` keeps a move only where it lowers the score: on a quadratic bowl
    every state ends lower than it began, and near the minimum at the finest scale."""
    rng = np.random.default_rng(0)
    target = np.array([1.0, -2.0, 0.5])
    X0 = target + rng.normal(0.0, 3.0, (20, 3))

    def score(X):
        return np.sum((X - target) ** 2, axis=1)

    moves = np.vstack([np.eye(3), -np.eye(3)])
    X, value = su.descend(X0, score, moves, [2.0, 1.0, 0.5, 0.25, 0.125], rounds=20)
    assert np.all(value <= score(X0))
    np.testing.assert_allclose(value, score(X))
    assert np.max(np.abs(X - target)) <= 0.125


def test_linear_histogram_keeps_every_step_and_matches_bin_centres():
    """The shared (cloud-in-cell) histogram puts each step's unit weight in the bins, split
    by nearness: a step at a bin centre is that bin's alone (as the plain histogram's), one
    between two centres shares itself linearly."""
    b = su.BinnedProfile(100, 10.0, 3.0, 1.0)
    centres = -0.5 + 10.0 * (np.arange(b.nbins) + 0.5)
    at = centres[[2, 5, 5, 7]][None, :]
    np.testing.assert_allclose(b._histogram(at, linear=True), b._histogram(at))
    mid = np.array([[centres[3] + 2.5]])  # a quarter of the way from bin 3 to bin 4
    h = b._histogram(mid, linear=True)[0, 1:-1]
    np.testing.assert_allclose(h[[3, 4]], [0.75, 0.25])
    paths = np.random.default_rng(1).uniform(0.0, 99.0, (5, 40))
    np.testing.assert_allclose(b._histogram(paths, linear=True).sum(axis=1), 40.0)


def test_a_coarse_solve_with_a_radius_of_its_own_stops_within_it():
    """The shell's fits (``coarse=SHELL_FIT_NEAR``): ``coarse`` a number, the solve stops
    within that many standard deviations (the state's steps alone, as a coarse one): it
    iterates at least as long as the coarse solve (``near``, 10) and its cost lies between
    that one's and the fine one's (which moves the background too); its requests batch
    apart from plain coarse ones (a radius of 1 is not ``True``)."""
    rng = np.random.default_rng(0)
    est = IBE(camera=Camera(), weighting="uniform")
    us = rng.normal(0.0, 20.0, (est.timing.frame_steps, 1))
    theta = np.array([0.3, -0.05])
    frame = est.camera.capture(est.lifted.exposure_outputs(theta, us), est.timing.tf, rng)
    p = WindowProblem(est.model, [Entry(frame, us, None, None)], None, None)
    c = np.concatenate([rng.normal(0.0, 1.0, est.nb), rng.normal(0.0, 0.05, est.nn)])
    far = theta + np.array([0.22, 0.004])
    fine = GaussNewton(p, GaussNewtonSettings()).run([far], [c])[0]
    coarse = GaussNewton(p, GaussNewtonSettings(), coarse=True).run([far], [c])[0]
    tight = GaussNewton(p, GaussNewtonSettings(), coarse=0.5).run([far], [c])[0]
    assert tight.converged and tight.iterations >= coarse.iterations
    assert fine.cost - 1e-9 <= tight.cost <= coarse.cost + 1e-9
    np.testing.assert_array_equal(tight.c, c)
    window = [Entry(np.zeros(est.camera.shape), np.zeros((est.timing.frame_steps, 1)), None, None)]
    keys = {SolveRequest(est.model, window, far, c, None, None, k).batch_key() for k in (True, 1.0, 3.0, False)}
    assert len(keys) == 4
