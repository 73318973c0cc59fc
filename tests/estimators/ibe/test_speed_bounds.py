"""The cheap statistics and the reuse behind the IBE's online update decide as the exact
paths do: the variances' floors of :func:`~estimators.ibe.static_light.inverse_diagonal_floor`
bound the selected inverse's from below and the detection they skip is the exact one's; the
consistency test's one-factor bound (``banded_inconsistency(..., below=...)``) bounds the
exact statistic from above; the light test's Cholesky path
(:func:`~estimators.ibe.background._full_rank_statistic`) is the eigen-decomposition's
statistic; a one-frame problem's reused affine map, nuisance kernel and prediction are the
ones made anew, bit for bit. No timings here: the speed is ``benchmarks/bench.py``'s."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blur_env import Camera
from estimators import IBE
from estimators.ibe import problem as problem_module
from estimators.ibe.background import (
    INNOVATION_RANK_TOL,
    BlockTridiagonal,
    SplineBackground,
    _full_rank_statistic,
    block_size,
    light_change,
)
from estimators.ibe.problem import Entry, WindowProblem
from estimators.ibe.static_light import (
    COMPACT_Z,
    CONSISTENT_Z,
    StaticLight,
    _cannot_engage,
    _scan,
    banded_inconsistency,
    inverse_diagonal_floor,
)


def _information(rng, basis: SplineBackground, s: int, holes: int) -> BlockTridiagonal:
    """A map's information ``G + Lambda`` of the basis: random positive pixel weights with
    ``holes`` dark stretches (coefficients only the prior sees), in blocks of s."""
    H, W = basis.shape
    w = rng.uniform(0.01, 1.0, (H, W))
    for _ in range(holes):
        lo = int(rng.integers(0, W))
        w[:, lo : lo + int(rng.integers(1, W // 3 + 2))] = 0.0
    prior = basis.prior_information(300.0, 30.0)
    return basis.gram_blocks(w, s) + BlockTridiagonal.from_dense(prior, s, basis.band)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), square=st.booleans(), holes=st.integers(0, 3))
def test_the_variance_floors_bound_the_selected_inverse_from_below(seed, square, holes):
    """``(H^-1)_ii >= ((H_SS)^-1)_ii``: the floors never exceed the exact variances (to
    rounding) and stay positive, on a row's one block and a 2-D grid's many."""
    rng = np.random.default_rng(seed)
    basis = SplineBackground((40, 40) if square else (1, 600), 5.0 if square else 8.0, 24 if square else 400)
    s = block_size(basis.nb, basis.band)
    H = _information(rng, basis, s, holes)
    floor = inverse_diagonal_floor(H, (basis.nby, basis.nbx))
    assert floor is not None
    exact = np.diag(np.linalg.inv(H.to_dense()))
    assert np.all(floor > 0.0)
    assert np.all(floor <= exact * (1.0 + 1e-9))
    some = np.flatnonzero(rng.random(basis.nb) < 0.5)  # a subset's floors are those of the whole
    np.testing.assert_allclose(inverse_diagonal_floor(H, (basis.nby, basis.nbx), some), floor[some], rtol=1e-12)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), square=st.booleans(), scale=st.floats(0.0, 3.0))
def test_a_detection_the_floors_rule_out_is_ruled_out_by_the_exact_scan(seed, square, scale):
    """Where :func:`_cannot_engage` says no, the exact scan statistic (the selected inverse's
    variances) is at most ``COMPACT_Z``: maps of noise and of bright compact light."""
    rng = np.random.default_rng(seed)
    basis = SplineBackground((40, 40) if square else (1, 600), 5.0 if square else 8.0, 24 if square else 400)
    s = block_size(basis.nb, basis.band)
    H = _information(rng, basis, s, 1)
    P = np.linalg.inv(H.to_dense())
    M = rng.multivariate_normal(np.zeros(basis.nb), P) * scale
    grid = (basis.nby, basis.nbx)
    exact = _scan(M / np.sqrt(np.diag(P)), grid)
    if _cannot_engage(M, H, grid):
        assert exact <= COMPACT_Z
    floor = inverse_diagonal_floor(H, grid)
    assert _scan(M / np.sqrt(floor), grid) >= exact - 1e-9
    assert _cannot_engage(-np.abs(M) - 1.0, H, grid)  # no light at all: nothing to detect


def test_bright_compact_light_is_not_ruled_out():
    """The floors do not hide light: a map with a compact excess of many sigmas is left to
    the exact detection."""
    rng = np.random.default_rng(3)
    basis = SplineBackground((1, 600), 8.0, 400)
    s = block_size(basis.nb, basis.band)
    H = _information(rng, basis, s, 0)
    P = np.linalg.inv(H.to_dense())
    M = np.zeros(basis.nb)
    M[40:44] = 20.0 * np.sqrt(np.diag(P)[40:44])
    assert not _cannot_engage(M, H, (basis.nby, basis.nbx))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), square=st.booleans(), moved=st.floats(0.0, 40.0))
def test_the_one_factor_bound_is_above_the_exact_consistency_statistic(seed, square, moved):
    """``banded_inconsistency(..., below=CONSISTENT_Z)`` returns the exact statistic, or an
    upper bound of it that lies below the threshold: the restart decision is the exact one's."""
    rng = np.random.default_rng(seed)
    shape = (40, 40) if square else (1, 600)
    coarse = SplineBackground.shared(shape, 20.0 if square else 32.0, 10 if square else 40)
    light = StaticLight(coarse, 30.0, 10.0)
    basis = light.basis
    H, W = shape
    x = np.arange(W)
    for k in range(2):
        w = np.full(shape, 0.01)
        w[:, W // 3 : W // 3 + W // 8] = 0.0
        o = rng.normal(0.0, 10.0, shape) + 50.0 * np.exp(-(((x - 0.6 * W - k * moved) / 6.0) ** 2))
        o = np.where(w > 0, o, 0.0)
        if k == 1:
            Gj, gj = basis.gram_blocks(w, light._s), basis.project(w * o)
            exact, _ = banded_inconsistency(Gj, gj, light.coefficients, light._H)
            fast, factor = banded_inconsistency(Gj, gj, light.coefficients, light._H, below=CONSISTENT_Z)
            assert exact is not None and fast is not None
            assert fast >= exact - 1e-9 * (1.0 + abs(exact))
            assert (fast > CONSISTENT_Z) == (exact > CONSISTENT_Z)
            if factor is None:  # the bound: below the threshold
                assert fast < CONSISTENT_Z
        light.observe(o, w)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 40), cond=st.floats(0.0, 12.0))
def test_the_cholesky_statistic_is_the_eigen_decompositions(seed, n, cond):
    """Where :func:`_full_rank_statistic` answers, every eigenvalue passes the rank tolerance
    and its ``T`` is ``g^T S^-1 g`` of the eigen-decomposition to rounding; badly conditioned
    systems are left to the eigen-decomposition."""
    rng = np.random.default_rng(seed)
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    vals = 10.0 ** rng.uniform(-cond, 0.0, n)
    S = (Q * vals) @ Q.T
    S = 0.5 * (S + S.T)
    g = rng.normal(size=n)
    out = _full_rank_statistic(S, g, 0.01)
    ev, V = np.linalg.eigh(S)
    if out is None:
        return
    T, dof, _ = out
    assert dof == n
    assert np.all(ev > INNOVATION_RANK_TOL * ev[-1])
    proj = V.T @ g
    assert T == pytest.approx(float(np.sum(proj * proj / ev)), rel=1e-6)


@pytest.mark.parametrize("shape,spacing,dark", [((64, 64), 8.0, (slice(28, 36), slice(14, 40))),
                                                 ((1, 2000), 20.0, (slice(0, 1), slice(800, 960))),
                                                 ((1, 2000), 20.0, (slice(0, 1), slice(805, 1000))),
                                                 ((1, 800), 30.0, (slice(0, 1), slice(300, 520)))])
def test_the_light_test_decides_as_the_eigen_decomposition(shape, spacing, dark):
    """:func:`light_change` fires exactly where the eigen-decomposition's statistic passes
    its threshold, with steady and changed light: on a 2-D sensor whose far pixels see every
    coefficient (the Cholesky path on S) and on rows whose streak hides some (their exact
    null directions dropped, the Cholesky path on the rest; where the rest is too badly
    conditioned for its bounds, or has few coefficients, the eigen-decomposition)."""
    rng = np.random.default_rng(5)
    bg = SplineBackground(shape, spacing, 200)
    info = bg.prior_information(300.0, 30.0)
    P = np.eye(bg.nb) * 4.0
    w = np.full(shape, 0.01)
    far = np.ones(shape, bool)
    far[dark] = False
    x = np.arange(shape[1])
    hidden = ~np.any(bg.gram(np.where(far, w, 0.0)) != 0.0, axis=1)
    assert hidden.any() == (shape[0] == 1)
    for amp in (0.0, 3.0, 30.0):
        r = rng.normal(0.0, 10.0, shape) + amp * np.exp(-((x - 0.7 * shape[1]) / 5.0) ** 2)[None, :]
        out = light_change(bg, r, w, far, P, info, 0.01)
        ww = np.where(far, w, 0.0)
        G, g = bg.gram(ww), bg.project(np.sqrt(ww) * (r * np.sqrt(ww)))
        S = G + G @ P @ G
        ev, V = np.linalg.eigh(0.5 * (S + S.T))
        keep = ev > INNOVATION_RANK_TOL * ev[-1]
        T = float(np.sum((V[:, keep].T @ g) ** 2 / ev[keep]))
        assert out.dof == int(keep.sum())
        assert out.statistic == pytest.approx(T, rel=1e-8)
        assert out.changed == (T > out.threshold)


def test_a_one_frame_problem_reuses_what_is_equal_bit_for_bit():
    """Problems of one frame share the affine map (read only) and a repeated prediction
    without the Jacobian; either equals the one made anew, bit for bit, and a changed state
    renders afresh."""
    est = IBE(camera=Camera(), axes=1)
    rng = np.random.default_rng(0)
    us = rng.normal(0, 20, (400, 1))
    x = np.array([1.2, 0.25])
    Y = est.camera.capture(est.lifted.exposure_outputs(x, us), 1e-3, rng)
    c = np.zeros(est.model.nb)
    c[: est.model.nbg] = 3.0
    a = WindowProblem(est.model, [Entry(Y, us, None, None)], None, None)
    b = WindowProblem(est.model, [Entry(Y.copy(), us.copy(), None, None)], None, None)
    assert a.M is b.M and not a.M.flags.writeable
    problem_module._LAST.render = None
    r1, p1, J1 = a.residual(x, c, False)
    r2, p2, _ = b.residual(x.copy(), c.copy(), False)  # reused: a copy of the same prediction
    assert J1 is None and p2 is not p1
    np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(r1, r2)
    p2[...] = 0.0  # the caller's copy: the kept one is untouched
    _, p3, _ = a.residual(x, c, False)
    np.testing.assert_array_equal(p3, p1)
    # made anew (another thread's view: nothing kept) equals the reused one
    problem_module._LAST.render = None
    problem_module._LAST.affine = None
    fresh = WindowProblem(est.model, [Entry(Y, us, None, None)], None, None)
    np.testing.assert_array_equal(fresh.M, a.M)
    _, p4, _ = fresh.residual(x, c, False)
    np.testing.assert_array_equal(p4, p1)
    # the Jacobian's render gives the same image; another state renders anew
    _, pj, _ = fresh.residual(x, c, True)
    np.testing.assert_allclose(pj, p1, rtol=1e-12, atol=1e-9)
    _, p5, _ = fresh.residual(x * 1.01, c, False)
    assert not np.array_equal(p5, p1)
