"""A row basis applied through its nonzeros (:class:`~estimators.ibe.background.SplineBackground`
on a row: compiled at any size, on the numpy path from
:data:`~estimators.ibe.background.LOCAL_MIN_FUNCTIONS` functions on): its image,
projection and Grams equal the dense products of the basis ``Bx`` itself, to rounding, for
any row, spacing and weights, one frame or a batch, either side of that size; the compiled
sums are the numpy path's bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from blur_env import compiled
from estimators.ibe.background import LOCAL_MIN_FUNCTIONS, SplineBackground, block_size

needs_numba = pytest.mark.skipif(not compiled.available(), reason="numba is not installed (the fast extra)")


@pytest.fixture(params=[False, True], ids=["numpy", "compiled"])
def kernels(request):
    """Each test once on the numpy path and once compiled (skipped without numba)."""
    if request.param and not compiled.available():
        pytest.skip("numba is not installed (the fast extra)")
    previous = compiled.set_enabled(request.param)
    yield request.param
    compiled.set_enabled(previous)


def _close(a, b):
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * max(float(np.abs(b).max()), 1e-300))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 2**32 - 1), W=st.integers(2, 2500), spacing=st.floats(1.0, 60.0),
       per_axis=st.sampled_from([10, 40, 400]), batch=st.sampled_from([(), (3,), (2, 5)]))
def test_the_row_products_are_the_dense_basis_products(kernels, seed, W, spacing, per_axis, batch):
    rng = np.random.default_rng(seed)
    bg = SplineBackground((1, W), spacing, per_axis)
    Bx = np.array(bg.Bx)
    assert (bg._row() is not None) == (kernels or bg.nbx >= LOCAL_MIN_FUNCTIONS)
    c = rng.normal(size=bg.nb)
    _close(bg.image(c), (c @ Bx.T)[None])
    X = rng.normal(size=batch + (1, W))
    _close(bg.project(X), X[..., 0, :] @ Bx)
    w = rng.uniform(0.0, 2.0, W) * (rng.random(W) < 0.8)
    G = Bx.T @ (w[:, None] * Bx)
    _close(bg.gram(w[None]), G)
    wb = rng.uniform(0.0, 2.0, batch + (W,))
    _close(bg.row_grams(wb), np.einsum("...p,pa,pb->...ab", wb, Bx, Bx))
    for s in (block_size(bg.nb, bg.band), bg.nb + 3):
        _close(bg.gram_blocks(w[None], s).to_dense(), G)


def test_a_long_row_holds_no_dense_pairs_and_its_arrays_are_read_only():
    """The 400-function basis of a 1600-pixel row keeps its nonzeros (W x 4 and W x 10), not
    the W x P products of every pair in the band; what the shared instance holds is never
    written."""
    bg = SplineBackground((1, 1600), 4.0, 400)
    assert bg._local is not None and bg._band_pairs is None
    assert bg._local.vals.shape == (1600, 4) and bg._local.pair_vals.shape == (1600, 10)
    with pytest.raises(ValueError):
        bg._local.vals[0, 0] = 1.0


@needs_numba
@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), W=st.integers(2, 2000), spacing=st.floats(1.0, 60.0), m=st.integers(1, 4))
def test_the_compiled_sums_are_the_numpy_paths_bit_for_bit(seed, W, spacing, m):
    """The compiled projection and band sums equal ``bincount``'s exactly (the same products
    added in the same order); the compiled image equals the numpy one to rounding."""
    rng = np.random.default_rng(seed)
    local = SplineBackground((1, W), spacing, 400)._local
    x, C = rng.normal(size=(m, W)), rng.normal(size=(m, local.nb))
    previous = compiled.set_enabled(False)
    try:
        expect = local.project(x), local.band(x), local.combine(C)
    finally:
        compiled.set_enabled(True)
    try:
        got = local.project(x), local.band(x), local.combine(C)
    finally:
        compiled.set_enabled(previous)
    np.testing.assert_array_equal(got[0], expect[0])
    np.testing.assert_array_equal(got[1], expect[1])
    _close(got[2], expect[2])
