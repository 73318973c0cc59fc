"""Kernel moments as the camera samples them (eq. 15): point and pixel-integrated."""

from __future__ import annotations

from math import comb

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad
from scipy.special import ndtr

from blur_env import GaussianKernel, render
from blur_env.kernel import (
    covariance,
    gaussian_central_moment,
    sampled_central_moment,
    sampled_moment,
    uniform_moment,
)

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None)

ORDERS = [(r, s) for r in range(7) for s in range(7) if r + s <= 6]


def _box_convolved_moment(sigma: float, k: int) -> float:
    """int x^k h(x) dx, h the N(0, sigma^2) density convolved with the unit box: by quadrature."""

    def h(x: float) -> float:  # P(|X - x| <= 1/2): the density of X + U at x
        return ndtr((x + 0.5) / sigma) - ndtr((x - 0.5) / sigma)

    reach = 12.0 * sigma + 1.0
    value, _ = quad(lambda x: x**k * h(x), 0.0, reach, limit=200, epsabs=1e-14, epsrel=1e-12)
    return 0.0 if k % 2 else 2.0 * value  # h is even


def _gauss_quadrature_moment(cov: np.ndarray, r: int, s: int) -> float:
    """E[(X + U)^r (Y + V)^s] by tensor Gauss-Hermite (X, Y) and Gauss-Legendre (U, V) rules.

    Both rules are exact for the polynomial degrees used here: an independent brute force.
    """
    z, wz = np.polynomial.hermite_e.hermegauss(12)  # weight exp(-z^2 / 2)
    wz = wz / wz.sum()
    u, wu = np.polynomial.legendre.leggauss(12)  # on [-1, 1]
    u, wu = u / 2.0, wu / 2.0
    L = np.linalg.cholesky(cov)
    Z1, Z2, U, V = np.meshgrid(z, z, u, u, indexing="ij")
    W = np.einsum("a,b,c,d->abcd", wz, wz, wu, wu)
    X = L[0, 0] * Z1
    Y = L[1, 0] * Z1 + L[1, 1] * Z2
    return float(np.sum(W * (X + U) ** r * (Y + V) ** s))


def _random_cov(rng: np.random.Generator, diagonal: bool) -> np.ndarray:
    sx, sy = rng.uniform(0.3, 5.0, size=2)
    rho = 0.0 if diagonal else rng.uniform(-0.9, 0.9)
    return np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])


def test_uniform_moments_are_the_pixel_box():
    for k in range(9):
        want, _ = quad(lambda u, k=k: u**k, -0.5, 0.5)
        assert uniform_moment(k) == pytest.approx(want, rel=1e-14, abs=1e-300)
    assert uniform_moment(2) == 1.0 / 12.0
    assert uniform_moment(4) == 1.0 / 80.0


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), diagonal=st.booleans())
def test_integrated_moments_equal_exact_quadrature(seed, diagonal):
    rng = np.random.default_rng(seed)
    cov = _random_cov(rng, diagonal)
    k = GaussianKernel(sigma=cov, center=rng.uniform(0, 100, size=2))
    for r, s in ORDERS:
        want = _gauss_quadrature_moment(cov, r, s)
        got = sampled_central_moment(k, r, s, mode="integrated")
        scale = (np.sqrt(cov[0, 0]) + 0.5) ** r * (np.sqrt(cov[1, 1]) + 0.5) ** s
        assert got == pytest.approx(want, rel=1e-11, abs=1e-11 * scale), (r, s)


@SETTINGS
@given(sx=st.floats(0.3, 6.0), sy=st.floats(0.3, 6.0))
def test_integrated_moments_equal_the_box_convolved_density(sx, sy):
    """Diagonal kernel: the moment is the product of 1-D integrals of the pixel-integrated profile."""
    k = GaussianKernel(sigma=(sx, sy), center=(3.0, 4.0))
    mx = [_box_convolved_moment(sx, a) for a in range(5)]
    my = [_box_convolved_moment(sy, b) for b in range(5)]
    for r in range(5):
        for s in range(5 - r):
            want = mx[r] * my[s]
            scale = (sx + 0.5) ** r * (sy + 0.5) ** s
            got = sampled_central_moment(k, r, s, "integrated")
            assert got == pytest.approx(want, rel=1e-9, abs=1e-10 * scale), (r, s)


def test_integrated_second_and_fourth_moments_in_closed_form():
    k = GaussianKernel(sigma=(2.0, 3.0))
    assert sampled_central_moment(k, 2, 0, "integrated") == pytest.approx(4.0 + 1.0 / 12.0)
    assert sampled_central_moment(k, 0, 2, "integrated") == pytest.approx(9.0 + 1.0 / 12.0)
    assert sampled_central_moment(k, 4, 0, "integrated") == pytest.approx(
        3 * 16.0 + 4.0 / 2.0 + 1.0 / 80.0
    )
    assert sampled_central_moment(k, 1, 1, "integrated") == 0.0
    assert sampled_central_moment(k, 3, 0, "integrated") == 0.0
    assert sampled_central_moment(k, 0, 0, "integrated") == 1.0


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), diagonal=st.booleans())
def test_point_moments_are_the_gaussian_moments(seed, diagonal):
    rng = np.random.default_rng(seed)
    cov = _random_cov(rng, diagonal)
    k = GaussianKernel(sigma=cov)
    for r, s in ORDERS:
        assert sampled_central_moment(k, r, s) == gaussian_central_moment(cov, r, s)
        assert sampled_central_moment(k, r, s, "point") == gaussian_central_moment(cov, r, s)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(["point", "integrated"]))
def test_moments_about_the_origin_shift_the_central_ones(seed, mode):
    rng = np.random.default_rng(seed)
    cov = _random_cov(rng, diagonal=False)
    center = rng.uniform(-20, 20, size=2)
    k = GaussianKernel(sigma=cov, center=center)
    # E[(cx + X + U)^p (cy + Y + V)^q] by the same exact quadrature
    for p, q in [(1, 0), (0, 1), (2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 3)]:
        want = 0.0
        for r in range(p + 1):
            for s in range(q + 1):
                c = comb(p, r) * comb(q, s) * center[0] ** (p - r) * center[1] ** (q - s)
                want += c * (
                    _gauss_quadrature_moment(cov, r, s)
                    if mode == "integrated"
                    else gaussian_central_moment(cov, r, s)
                )
        scale = (abs(center[0]) + 6) ** p * (abs(center[1]) + 6) ** q
        assert sampled_moment(k, p, q, mode) == pytest.approx(want, abs=1e-10 * scale)
        assert k.moment(p, q, mode=mode) == sampled_moment(k, p, q, mode)
    assert k.moment(1, 0, "integrated") == pytest.approx(center[0])


@SETTINGS
@given(
    sx=st.floats(1.5, 4.0),  # aliasing is below rounding from 1.5 px on
    sy=st.floats(1.5, 4.0),
    cx=st.floats(35.0, 45.0),
    cy=st.floats(35.0, 45.0),
)
def test_rendered_still_spot_has_the_sampled_moments(sx, sy, cx, cy):
    """Pixel sums of a spot at rest rendered per mode equal that mode's moments (aliasing only)."""
    k = GaussianKernel(sigma=(sx, sy), center=(cx, cy))
    H = W = 80  # at least 8.5 sigma from every edge
    ex = np.arange(W) - cx
    ey = np.arange(H) - cy
    for mode in ("point", "integrated"):
        img = render(np.array([[cx, cy]]), k, (H, W), mode=mode, tol=1e-15)
        total = img.sum()
        for r, s in [(2, 0), (0, 2), (1, 1), (4, 0), (2, 2), (0, 4)]:
            got = (ey**s) @ img @ (ex**r) / total
            want = sampled_central_moment(k, r, s, mode)
            assert got == pytest.approx(want, rel=1e-10, abs=1e-10), (mode, r, s)
    # the pixel box is visible: the point-mode variance misses 1/12
    img = render(np.array([[cx, cy]]), k, (H, W), mode="integrated", tol=1e-15)
    var = img.sum(axis=0) @ ex**2 / img.sum()
    assert var - sx**2 == pytest.approx(1.0 / 12.0, rel=1e-8)


def test_kernel_moment_validation():
    k = GaussianKernel()
    with pytest.raises(ValueError, match="mode"):
        sampled_central_moment(k, 2, 0, mode="area")
    with pytest.raises(ValueError, match="mode"):
        k.moment(1, 0, mode="pixel")
    with pytest.raises(ValueError, match=">= 0"):
        sampled_central_moment(k, -1, 0)
    with pytest.raises(TypeError, match="integer"):
        sampled_moment(k, 1.5, 0)
    with pytest.raises(TypeError, match="integer"):
        sampled_central_moment(k, True, 0)
    with pytest.raises(TypeError, match="GaussianKernel"):
        sampled_central_moment(np.eye(2), 2, 0)
    with pytest.raises(ValueError, match=">= 0"):
        uniform_moment(-2)


def test_covariance_forms_and_errors():
    np.testing.assert_array_equal(covariance(2.0), np.diag([4.0, 4.0]))
    np.testing.assert_array_equal(covariance((1.0, 3.0)), np.diag([1.0, 9.0]))
    assert not covariance(1.0).flags.writeable
    with pytest.raises(TypeError):
        covariance("wide")
    for bad in (0.0, (1.0, -1.0), [[1.0, 2.0], [2.0, 1.0]], [[1.0, 0.5], [0.0, 1.0]], np.ones(3)):
        with pytest.raises(ValueError):
            covariance(bad)


# --- the order bound, and moments that would overflow ----------------------------------------------


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda k: k.moment(500), "p must be <= MAX_MOMENT_ORDER = 16"),
        (lambda k: k.moment(0, 17, mode="integrated"), "q must be <= MAX_MOMENT_ORDER"),
        (lambda k: k.moment(9, 8), "total moment order p \\+ q"),
        (lambda k: sampled_central_moment(k, 2000, 0), "r must be <= MAX_MOMENT_ORDER"),
        (lambda k: sampled_central_moment(k, 10, 10, mode="integrated"), "r \\+ s"),
        (lambda k: uniform_moment(2000), "k must be <= MAX_MOMENT_ORDER"),
    ],
)
def test_kernel_moment_orders_are_bounded(call, match):
    with pytest.raises(ValueError, match=match):
        call(GaussianKernel())


def test_kernel_moment_that_overflows_raises_naming_the_order():
    far = GaussianKernel(sigma=1e9, center=(1e300, 0.0))
    with pytest.raises(ValueError, match="order \\(p, q\\) = \\(2, 0\\).*overflows"):
        far.moment(2)
    with pytest.raises(ValueError, match="overflows"):
        sampled_moment(far, 2, 0, mode="integrated")
    assert np.isfinite(far.moment(1))
    k = GaussianKernel()
    assert np.isfinite(k.moment(16)) and np.isfinite(k.moment(8, 8, mode="integrated"))
    assert np.isfinite(sampled_central_moment(k, 16, 0, mode="integrated"))


def test_kernel_moment_order_of_the_wrong_kind_is_invalid_input():
    from blur_env.errors import InvalidInputError

    for bad in (1.5, True, np.bool_(False), "2", None):
        with pytest.raises(InvalidInputError, match="integer"):
            GaussianKernel().moment(bad)


def test_every_kernel_is_a_kernel_with_flux_and_moments():
    from blur_env import Kernel, SampledKernel

    g = GaussianKernel(((4.0, 1.0), (1.0, 2.0)), 50.0, (3.0, 4.0))
    assert isinstance(g, Kernel)
    assert g.flux == pytest.approx(2 * np.pi * 50.0 * np.sqrt(7.0), rel=1e-14)
    assert g.moment(2, 1, "integrated") == sampled_moment(g, 2, 1, "integrated")
    s = SampledKernel.from_gaussian(GaussianKernel(2.0, 50.0, (3.0, 4.0)), oversampling=8, radius=8.0)
    assert isinstance(s, Kernel)
    for mode in ("point", "integrated"):
        assert sampled_moment(s, 2, 2, mode) == pytest.approx(sampled_moment(GaussianKernel(2.0, 50.0, (3.0, 4.0)),
                                                                             2, 2, mode), rel=1e-6)
    with pytest.raises(TypeError, match="Kernel") as info:
        sampled_moment(object(), 1, 0)
    assert info.value.field == "kernel"
