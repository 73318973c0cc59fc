"""The banded solves of the static map (issue 26): the block-tridiagonal algebra of
:mod:`estimators.ibe.background` and :class:`~estimators.ibe.static_light.StaticLight`'s
banded path equal, to rounding, the dense definitions they replace (``gram``,
``np.linalg.solve`` / ``inv``, :func:`~estimators.ibe.static_light.map_solve`,
:func:`~estimators.ibe.static_light.inconsistency`, :func:`~estimators.ibe.static_light.detects`).
No timings here: the speed is ``benchmarks/bench.py``'s."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from estimators.ibe.background import BlockTridiagonal, SplineBackground, block_size
from estimators.ibe.static_light import (
    CONSISTENT_Z,
    MIN_FRAMES,
    StaticLight,
    banded_inconsistency,
    detects,
    inconsistency,
    map_solve,
)


def _banded_spd(rng, n: int, band: int) -> np.ndarray:
    """A random symmetric positive definite (n, n) matrix with nonzeros within ``band``."""
    A = rng.normal(size=(n, n))
    A = A @ A.T / n
    i, j = np.indices((n, n))
    A[np.abs(i - j) > band] = 0.0
    return A + (np.abs(A).sum(axis=1).max() + 0.1) * np.eye(n)  # diagonally dominant: definite


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 90), band=st.integers(0, 30), extra=st.integers(0, 40))
def test_the_block_cholesky_solves_and_inverts_as_the_dense_algebra(seed, n, band, extra):
    """For any banded SPD A and any block size at least its band (many blocks, one, a last
    block padded): ``solve(b) = A^-1 b``, the selected inverse is ``A^-1`` on the block
    pattern, ``matvec``, ``diagonal`` and ``trace_product`` are the dense ones, and the
    blocks hold A exactly."""
    rng = np.random.default_rng(seed)
    A = _banded_spd(rng, n, min(band, max(n - 1, 0)))
    s = max(band, 1) + extra
    blocks = BlockTridiagonal.from_dense(A, s)
    np.testing.assert_array_equal(blocks.to_dense(), A)
    factor = blocks.cholesky()
    b = rng.normal(size=n)
    np.testing.assert_allclose(factor.solve(b), np.linalg.solve(A, b), rtol=1e-9, atol=1e-12)
    inv = np.linalg.inv(A)
    pattern = BlockTridiagonal.from_dense(np.ones((n, n)), s).to_dense() != 0
    np.testing.assert_allclose(factor.selected_inverse().to_dense()[pattern], inv[pattern], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(blocks.matvec(b), A @ b, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(blocks.diagonal(), np.diag(A))
    B = BlockTridiagonal.from_dense(_banded_spd(rng, n, min(band, max(n - 1, 0))), s)
    assert blocks.trace_product(B) == pytest.approx(float(np.trace(A @ B.to_dense())), rel=1e-12, abs=1e-12)
    assert 0.0 < factor.min_pivot() <= 1.0 + 1e-12


def test_the_block_size_covers_the_band_and_keeps_small_matrices_whole():
    assert block_size(100, 3) == 100
    assert block_size(576, 75) == 75 and block_size(2000, 10) == 250


def test_a_matrix_that_is_not_definite_is_refused():
    """A block Cholesky of an indefinite matrix raises LinAlgError (no factor of garbage)."""
    A = np.diag([1.0, -1.0, 2.0])
    with pytest.raises(np.linalg.LinAlgError):
        BlockTridiagonal.from_dense(A, 2).cholesky()


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), H=st.sampled_from([1, 5, 33]), W=st.integers(8, 300),
       spacing=st.floats(2.0, 40.0), per_axis=st.sampled_from([10, 24, 400]))
def test_the_gram_from_its_band_is_the_dense_gram(seed, H, W, spacing, per_axis):
    """``gram_blocks(w, s)`` is ``gram(w)`` (to rounding) for any weights on any sensor, at
    the smallest block size and a larger one."""
    rng = np.random.default_rng(seed)
    bg = SplineBackground((H, W), spacing, per_axis)
    w = rng.uniform(0.0, 2.0, (H, W)) * (rng.random((H, W)) < 0.8)
    G = bg.gram(w)
    for s in (block_size(bg.nb, bg.band), bg.nb + 3):
        np.testing.assert_allclose(bg.gram_blocks(w, s).to_dense(), G, rtol=1e-12, atol=1e-12 * np.abs(G).max())


def test_a_block_size_below_the_band_is_refused():
    bg = SplineBackground((20, 20), 4.0, 24)
    with pytest.raises(ValueError, match="band"):
        bg.gram_blocks(np.ones((20, 20)), bg.band - 1)


def _frames(rng, shape, count, hole: bool):
    """Frames of residual light and weights: noise, a blob for the first frames, a masked
    streak that moves; ``hole``: a corner masked but for one pixel (a singular Gram there)."""
    H, W = shape
    for f in range(count):
        w = np.where(rng.random(shape) < 0.9, 1.0 / 100.0, 0.0)
        if H == 1:
            w[0, 300 + 90 * f : 480 + 90 * f] = 0.0
        else:
            w[H // 3 : H // 2, 15 * f : 15 * f + 25] = 0.0
        if hole:
            w[:9, :9] = 0.0
            w[0, 0] = 1.0 / 100.0
        x = np.arange(W)
        light = rng.normal(0.0, 10.0, shape) + (60.0 * np.exp(-(((x - 0.45 * W) / 8.0) ** 2)) if f < 4 else 0.0)
        yield light, w


@pytest.mark.parametrize("shape,spacing,hole", [((1, 1600), 60.0, False), ((64, 64), 12.0, False),
                                                ((64, 64), 12.0, True)])
def test_the_static_map_is_the_dense_map_to_rounding(shape, spacing, hole):
    """StaticLight's banded path replays the dense definitions: each frame's consistency test
    (:func:`inconsistency`), the restart, the map and its covariance (:func:`map_solve`) and
    the detection (:func:`detects`), to rounding, on frames that engage it and then break it
    (light that went), with a corner the frame sees through one pixel (``hole``)."""
    rng = np.random.default_rng(7)
    coarse = SplineBackground.shared(shape, spacing, 40 if shape[0] == 1 else 10)
    light = StaticLight(coarse, 30.0, 10.0)
    grid = (light.basis.nby, light.basis.nbx)
    G = np.zeros((light.basis.nb,) * 2)
    g = np.zeros(light.basis.nb)
    M = P = None
    engaged, frames, restarts = False, 0, 0
    for o, w in _frames(rng, shape, 7, hole):
        o = np.where(w > 0, o, 0.0)
        Gj, gj = light.basis.gram(w), light.basis.project(w * o)
        if P is not None:
            z = inconsistency(Gj, gj, M, P)
            fast, _ = banded_inconsistency(light.basis.gram_blocks(w, light._s), gj, light.coefficients, light._H)
            assert fast == pytest.approx(z, rel=1e-7, abs=1e-7)
            if z > CONSISTENT_Z:
                G, g, frames, restarts = np.zeros_like(G), np.zeros_like(g), 0, restarts + 1
        G, g, frames = G + Gj, g + gj, frames + 1
        M, P = map_solve(G, g, light.prior)
        if not engaged and frames >= MIN_FRAMES:
            engaged = detects(M, P, G, grid)
        light.observe(o, w)
        assert light.frames == frames and light.engaged == engaged
        np.testing.assert_allclose(light.coefficients, M, rtol=1e-9, atol=1e-9 * np.abs(M).max())
        np.testing.assert_allclose(light.covariance, P, rtol=1e-9, atol=1e-9 * np.abs(P).max())
        np.testing.assert_allclose(light.G, G, rtol=1e-12, atol=1e-12 * np.abs(G).max())
    assert engaged and restarts >= 1  # the scenes exercise both the detection and the restart
