"""Moments: eq. 12 of rendered streaks against eq. 14 (kernel moments with path moments)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blur_env import (
    GaussianKernel,
    combined_moment,
    image_moment,
    image_moments,
    path_moment,
    render,
)
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.kernel import gaussian_central_moment, sampled_central_moment, sampled_moment
from blur_env.moments import (
    kernel_moment_function,
    moment_composition_matrix,
    moment_orders,
    path_moment_vector,
)

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None)

ORDERS_2D = [(p, q) for p in range(4) for q in range(4) if 1 <= p + q <= 3]


def _path(rng: np.random.Generator, Ne: int, axes: int, amplitude: float) -> np.ndarray:
    t = np.arange(Ne)[:, None] / max(Ne, 1)
    freq = rng.uniform(0.5, 8.0, size=axes)
    phase = rng.uniform(0, 2 * np.pi, size=axes)
    y = amplitude * np.sin(2 * np.pi * freq * t + phase) * np.exp(-rng.uniform(0, 2) * t)
    return y + rng.normal(scale=0.3, size=(Ne, axes))


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    Ne=st.integers(1, 50),
    kind=st.sampled_from(["scalar", "pair", "full"]),
)
def test_eq14_identity_2d(seed, Ne, kind):
    rng = np.random.default_rng(seed)
    s = rng.uniform(1.5, 4.0, size=2)
    if kind == "scalar":
        sigma = float(s[0])
    elif kind == "pair":
        sigma = (float(s[0]), float(s[1]))
    else:
        rho = rng.uniform(-0.7, 0.7)
        sigma = np.array([[s[0] ** 2, rho * s[0] * s[1]], [rho * s[0] * s[1], s[1] ** 2]])
    center = rng.uniform(44.0, 52.0, size=2)
    kernel = GaussianKernel(sigma=sigma, peak=rng.uniform(10.0, 1e4), center=center)
    y = _path(rng, Ne, 2, amplitude=10.0)
    img = render(kernel.center + y, kernel, (96, 96), 1e-3)
    for p, q in ORDERS_2D:
        np.testing.assert_allclose(
            image_moment(img, p, q), combined_moment(kernel, y, p, q), rtol=1e-7,
            err_msg=f"m_{p}{q}",
        )


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), Ne=st.integers(1, 100), sigma=st.floats(1.5, 20.0))
def test_eq14_identity_row_sensor(seed, Ne, sigma):
    rng = np.random.default_rng(seed)
    kernel = GaussianKernel(sigma=sigma, peak=3e4, center=(400.0 + rng.uniform(-5, 5), 0.0))
    y = _path(rng, Ne, 1, amplitude=100.0)
    pos = np.zeros((Ne, 2))
    pos[:, 0] = kernel.center[0] + y[:, 0]
    img = render(pos, kernel, (1, 800), 1e-3)
    for p in (1, 2, 3):
        np.testing.assert_allclose(
            image_moment(img, p), combined_moment(kernel, y, p), rtol=1e-7, err_msg=f"m_{p}0"
        )


def test_kernel_moments_are_gaussian_moments():
    k = GaussianKernel(sigma=[[4.0, 1.0], [1.0, 9.0]], center=(3.0, -2.0))
    assert k.moment(0, 0) == pytest.approx(1.0)
    assert k.moment(1, 0) == pytest.approx(3.0)
    assert k.moment(0, 1) == pytest.approx(-2.0)
    assert k.moment(2, 0) == pytest.approx(9.0 + 4.0)
    assert k.moment(1, 1) == pytest.approx(3.0 * -2.0 + 1.0)
    assert k.moment(0, 2) == pytest.approx(4.0 + 9.0)
    assert k.moment(3, 0) == pytest.approx(27.0 + 3 * 3.0 * 4.0)
    cov = np.array([[4.0, 1.0], [1.0, 9.0]])
    assert gaussian_central_moment(cov, 4, 0) == pytest.approx(3 * 16.0)
    assert gaussian_central_moment(cov, 2, 2) == pytest.approx(4.0 * 9.0 + 2 * 1.0)
    assert gaussian_central_moment(cov, 1, 0) == 0.0
    assert gaussian_central_moment(cov, 2, 1) == 0.0


def test_kernel_moments_match_monte_carlo():
    rng = np.random.default_rng(0)
    cov = np.array([[2.0, -0.8], [-0.8, 1.5]])
    k = GaussianKernel(sigma=cov, center=(1.0, 0.5))
    x = rng.multivariate_normal(k.center, cov, size=400_000)
    for p, q in ORDERS_2D:
        mc = np.mean(x[:, 0] ** p * x[:, 1] ** q)
        assert k.moment(p, q) == pytest.approx(mc, rel=0.03, abs=0.03)


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), Ne=st.integers(1, 40), axes=st.sampled_from([1, 2]))
def test_path_moment_is_time_average_of_powers(seed, Ne, axes):
    rng = np.random.default_rng(seed)
    y = rng.normal(scale=5.0, size=(Ne, axes))
    yu = y[:, 0]
    yv = y[:, 1] if axes == 2 else np.zeros(Ne)
    for p in range(4):
        for q in range(4):
            np.testing.assert_allclose(
                path_moment(y, p, q), np.mean(yu**p * yv**q), rtol=1e-12, atol=1e-300
            )


def test_delta_kernel_limit_combined_moment_is_path_moment():
    """With a (near) delta kernel at the origin eq. 14 reduces to eq. 13."""
    rng = np.random.default_rng(2)
    y = rng.normal(scale=3.0, size=(20, 2))
    k = GaussianKernel(sigma=1e-6, center=(0.0, 0.0))
    for p, q in ORDERS_2D:
        np.testing.assert_allclose(
            combined_moment(k, y, p, q), path_moment(y, p, q), rtol=1e-9, atol=1e-9
        )


def test_delta_kernel_limit_image_moments_are_path_moments():
    """A very narrow spot at integer pixels: the image moments are time averages of powers."""
    rng = np.random.default_rng(5)
    y = rng.integers(0, 30, size=(25, 2)).astype(float)
    k = GaussianKernel(sigma=0.05, center=(0.0, 0.0))
    img = render(y, k, (30, 30))
    for p, q in ORDERS_2D:
        np.testing.assert_allclose(image_moment(img, p, q), path_moment(y, p, q), rtol=1e-12)


def test_batched_path_and_combined_moments():
    rng = np.random.default_rng(3)
    y = rng.normal(size=(4, 3, 10, 2))
    k = GaussianKernel(sigma=(2.0, 3.0), center=(10.0, 20.0))
    pm = path_moment(y, 2, 1)
    cm = combined_moment(k, y, 2, 1)
    assert pm.shape == cm.shape == (4, 3)
    for idx in np.ndindex(4, 3):
        assert pm[idx] == pytest.approx(path_moment(y[idx], 2, 1), rel=1e-12)
        assert cm[idx] == pytest.approx(combined_moment(k, y[idx], 2, 1), rel=1e-12)


@pytest.mark.parametrize(("order", "axes"), [(1, 1), (3, 1), (1, 2), (2, 2), (3, 2)])
def test_image_moments_matches_individual_calls(order, axes):
    rng = np.random.default_rng(order * 10 + axes)
    shape = (1, 50) if axes == 1 else (20, 30)
    img = rng.uniform(0.0, 10.0, size=(3,) + shape)
    m = image_moments(img, order, axes)
    orders = moment_orders(order, axes)
    assert m.shape == (3, len(orders))
    for b in range(3):
        for col, (p, q) in enumerate(orders):
            np.testing.assert_allclose(m[b, col], image_moment(img[b], p, q), rtol=1e-12)
    np.testing.assert_allclose(image_moments(img[0], order, axes), m[0], rtol=1e-12)


def test_moment_orders():
    assert moment_orders(1, 1) == [(1, 0)]
    assert moment_orders(3, 1) == [(1, 0), (2, 0), (3, 0)]
    assert moment_orders(1, 2) == [(1, 0), (0, 1)]
    assert moment_orders(2, 2) == [(1, 0), (0, 1), (2, 0), (1, 1), (0, 2)]
    o3 = moment_orders(3, 2)
    assert len(o3) == 9
    assert set(o3) == set(ORDERS_2D)
    with pytest.raises(ValueError, match="order"):
        moment_orders(0, 1)


def test_image_moment_definition_and_pixel_convention():
    img = np.zeros((4, 6))
    img[1, 4] = 2.0  # row 1 (eta_y), column 4 (eta_x)
    img[3, 2] = 1.0
    assert image_moment(img, 1, 0) == pytest.approx((2 * 4 + 1 * 2) / 3)
    assert image_moment(img, 0, 1) == pytest.approx((2 * 1 + 1 * 3) / 3)
    assert image_moment(img, 1, 1) == pytest.approx((2 * 4 * 1 + 1 * 2 * 3) / 3)
    assert image_moment(img, 0, 0) == pytest.approx(1.0)


def test_image_moment_of_empty_image_is_nan():
    with np.errstate(all="raise"):
        assert np.isnan(image_moment(np.zeros((1, 10)), 1))
        assert np.all(np.isnan(image_moments(np.zeros((2, 1, 10)), 2)))


def test_image_moment_bad_shape_raises():
    with pytest.raises(ValueError, match="image"):
        image_moment(np.ones(10), 1)


# eq. 14 as a matrix -----------------------------------------------------------------------------
def _centered_moments(img: np.ndarray, center, orders) -> np.ndarray:
    """Eq. 12 in coordinates eta - eta0: sum (eta_x - x0)^p (eta_y - y0)^q Y / sum Y."""
    H, W = img.shape
    ex = np.arange(W) - center[0]
    ey = np.arange(H) - center[1]
    return np.array([(ey**q) @ img @ (ex**p) for p, q in orders]) / img.sum()


def _random_kernel(rng: np.random.Generator, mode: str, center) -> GaussianKernel:
    s = rng.uniform(1.5, 4.0, size=2)
    if mode == "integrated" or rng.random() < 0.5:  # the pixel-integrated renderer is diagonal
        sigma = (float(s[0]), float(s[1]))
    else:
        rho = rng.uniform(-0.7, 0.7)
        sigma = np.array([[s[0] ** 2, rho * s[0] * s[1]], [rho * s[0] * s[1], s[1] ** 2]])
    return GaussianKernel(sigma=sigma, peak=rng.uniform(10.0, 1e4), center=center)


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    Ne=st.integers(1, 50),
    mode=st.sampled_from(["point", "integrated"]),
    order=st.integers(1, 4),
)
def test_composition_matrix_predicts_rendered_moments_2d(seed, Ne, mode, order):
    """K vec(mdelta) equals eq. 12 of the noise-free rendered frame, both sampling modes,
    about the pixel origin (raw kernel moments) and about eta0 (central ones)."""
    rng = np.random.default_rng(seed)
    kernel = _random_kernel(rng, mode, rng.uniform(44.0, 52.0, size=2))
    y = _path(rng, Ne, 2, amplitude=10.0)
    img = render(kernel.center + y, kernel, (96, 96), 1e-3, mode=mode, tol=1e-13)
    orders = moment_orders(order, 2)
    pm = path_moment_vector(y, order)

    K = moment_composition_matrix(orders, kernel_moment_function(kernel, mode))
    assert K.shape == (len(orders), (order + 1) ** 2)
    np.testing.assert_allclose(K @ pm, image_moments(img, order, 2), rtol=1e-8)

    Kc = moment_composition_matrix(orders, kernel_moment_function(kernel, mode, about="center"))
    want = _centered_moments(img, kernel.center, orders)
    scale = np.array([16.0 ** (p + q) for p, q in orders])  # the streak's reach about eta0
    np.testing.assert_allclose(Kc @ pm / scale, want / scale, rtol=1e-8, atol=1e-12)


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    Ne=st.integers(1, 100),
    sigma=st.floats(1.5, 20.0),
    mode=st.sampled_from(["point", "integrated"]),
)
def test_composition_matrix_predicts_rendered_moments_row_sensor(seed, Ne, sigma, mode):
    rng = np.random.default_rng(seed)
    kernel = GaussianKernel(sigma=sigma, peak=3e4, center=(400.0 + rng.uniform(-5, 5), 0.0))
    y = _path(rng, Ne, 1, amplitude=100.0)
    img = render(kernel.center + np.pad(y, ((0, 0), (0, 1))), kernel, (1, 800), 1e-3, mode=mode)
    orders = moment_orders(4, 1)
    K = moment_composition_matrix(orders, kernel_moment_function(kernel, mode, about="center"))
    want = _centered_moments(img, kernel.center, orders)
    scale = np.array([(150.0 + 3 * sigma) ** p for p, _ in orders])  # the streak's reach
    np.testing.assert_allclose(K @ path_moment_vector(y, 4) / scale, want / scale, rtol=1e-7,
                               atol=1e-12)
    for p, q in orders:
        np.testing.assert_allclose(
            combined_moment(kernel, y, p, q, mode=mode), image_moment(img, p, q), rtol=1e-7
        )


def test_integrated_mode_moments_differ_from_point_mode():
    """The pixel box matters: the point-mode prediction misses 1/12 in the variance."""
    kernel = GaussianKernel(sigma=(2.0, 2.0), center=(40.0, 40.0))
    y = np.array([[0.3, -0.2], [1.7, 0.9], [3.1, 2.2]])
    img = render(kernel.center + y, kernel, (80, 80), mode="integrated")
    orders = [(2, 0), (0, 2)]
    got = _centered_moments(img, kernel.center, orders)
    pm = path_moment_vector(y, 2)
    point = moment_composition_matrix(orders, kernel_moment_function(kernel, "point", "center"))
    box = moment_composition_matrix(orders, kernel_moment_function(kernel, "integrated", "center"))
    np.testing.assert_allclose(box @ pm, got, rtol=1e-10)
    np.testing.assert_allclose(got - point @ pm, [1.0 / 12.0] * 2, rtol=1e-8)


def test_composition_matrix_entries():
    km = {(a, b): 10.0 * a + b + 1.0 for a in range(4) for b in range(4)}
    K = moment_composition_matrix([(1, 0), (2, 1)], lambda a, b: km[(a, b)])
    assert K.shape == (2, 16)  # order 3: mdelta[r, s], r, s <= 3
    want = np.zeros((2, 16))
    want[0, 0 * 4 + 0] = km[(1, 0)]  # C(1,0) mPsi_10 md_00
    want[0, 1 * 4 + 0] = km[(0, 0)]  # C(1,1) mPsi_00 md_10
    for r in range(3):
        for s in range(2):
            want[1, r * 4 + s] = [1, 2, 1][r] * km[(2 - r, 1 - s)]
    np.testing.assert_array_equal(K, want)
    assert moment_composition_matrix([(1, 0)], lambda a, b: 1.0, order=2).shape == (1, 9)


def test_composition_matrix_with_delta_kernel_selects_path_moments():
    delta = lambda a, b: 1.0 if a == b == 0 else 0.0  # noqa: E731
    orders = moment_orders(3, 2)
    K = moment_composition_matrix(orders, delta)
    y = np.random.default_rng(4).normal(size=(7, 2))
    np.testing.assert_allclose(K @ path_moment_vector(y, 3), [path_moment(y, p, q) for p, q in orders])


def test_kernel_moment_function_is_the_sampled_moment():
    k = GaussianKernel(sigma=(2.0, 3.0), center=(5.0, 7.0))
    for mode in ("point", "integrated"):
        f, g = kernel_moment_function(k, mode), kernel_moment_function(k, mode, about="center")
        for r, s in [(0, 0), (2, 0), (1, 1), (2, 2), (3, 1)]:
            assert f(r, s) == sampled_moment(k, r, s, mode)
            assert g(r, s) == sampled_central_moment(k, r, s, mode)
    assert combined_moment(k, np.zeros((3, 2)), 2, 0) == pytest.approx(25.0 + 4.0)
    assert combined_moment(k, np.zeros((3, 2)), 2, 0, mode="integrated") == pytest.approx(
        25.0 + 4.0 + 1.0 / 12.0
    )


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), Ne=st.integers(1, 30), axes=st.sampled_from([1, 2]))
def test_path_moment_vector_layout(seed, Ne, axes):
    rng = np.random.default_rng(seed)
    y = rng.normal(scale=4.0, size=(3, Ne, axes))
    v = path_moment_vector(y, 3)
    assert v.shape == (3, 16)
    for r in range(4):
        for s in range(4):
            np.testing.assert_allclose(v[:, r * 4 + s], path_moment(y, r, s), rtol=1e-12, atol=1e-300)


def test_composition_validation():
    with pytest.raises(ValueError, match="at least one"):
        moment_composition_matrix([], lambda a, b: 1.0)
    with pytest.raises(ValueError, match=">= 0"):
        moment_composition_matrix([(-1, 0)], lambda a, b: 1.0)
    with pytest.raises(ValueError, match="below"):
        moment_composition_matrix([(3, 0)], lambda a, b: 1.0, order=2)
    with pytest.raises(ValueError, match="about"):
        kernel_moment_function(GaussianKernel(), about="centre")
    with pytest.raises(ValueError, match="mode"):
        kernel_moment_function(GaussianKernel(), mode="area")
    with pytest.raises(TypeError, match="GaussianKernel"):
        kernel_moment_function(np.eye(2))
    with pytest.raises(ValueError, match="outputs"):
        path_moment_vector(np.zeros(5), 2)
    with pytest.raises(ValueError, match="image"):
        image_moments(np.ones(4), 1)


# --- orders bounded, images and outputs real and finite, no silent inf/NaN ------------------------

K_DEFAULT = GaussianKernel()
IMG = np.ones((1, 20))


@pytest.mark.parametrize(
    ("call", "exc", "match"),
    [
        (lambda: GaussianKernel().moment(500), ValueError, "MAX_MOMENT_ORDER"),
        (lambda: combined_moment(K_DEFAULT, np.zeros((100, 1)), 300), ValueError, "p must be <= 16"),
        (lambda: image_moment(IMG, -1), ValueError, "p must be >= 0"),
        (lambda: image_moment(np.ones((1, 1600)), 400), ValueError, "p must be <= 16"),
        (lambda: image_moment(IMG, 9, 8), ValueError, "p \\+ q"),
        (lambda: path_moment([[100.0]], 1000), ValueError, "p must be <= 16"),
        (lambda: path_moment_vector(np.zeros((3, 1)), 17), ValueError, "order must be <= 16"),
        (lambda: image_moment(IMG, 1.5), InvalidInputError, "p must be an integer"),
        (lambda: image_moment(IMG, True), InvalidInputError, "p must be an integer"),
        (lambda: image_moment(IMG, 1, np.bool_(True)), InvalidInputError, "q must be an integer"),
        (lambda: image_moments(IMG, 2, axes=3), ValueError, "axes"),
        (lambda: image_moments(IMG, 2, axes=1.0), InvalidInputError, "axes"),
        (lambda: image_moments(IMG, 17), ValueError, "order"),
        (lambda: moment_orders(0, 1), ValueError, "order"),
        (lambda: moment_orders(2.0, 1), InvalidInputError, "order"),
        (lambda: image_moment("x", 1), InvalidInputError, "image"),
        (lambda: image_moments("x", 1), InvalidInputError, "image"),
        (lambda: combined_moment(K_DEFAULT, "x", 1), InvalidInputError, "outputs"),
        (lambda: path_moment("x", 1), InvalidInputError, "outputs"),
        (lambda: image_moment(np.full((1, 5), 1j), 1), InvalidInputError, "image"),
        (lambda: image_moment(np.ones((1, 5), dtype=bool), 1), InvalidInputError, "image"),
        (lambda: image_moment(np.full((1, 5), np.nan), 1), ValueError, "image must be finite"),
        (lambda: image_moment(np.array([[1.0, np.inf]]), 1), ValueError, "image must be finite"),
        (lambda: combined_moment(K_DEFAULT, np.full((100, 1), np.nan), 1), ValueError, "outputs must be finite"),
        (lambda: path_moment(np.full((3, 2), np.inf), 1), ValueError, "outputs must be finite"),
        (lambda: path_moment(np.zeros((0, 1)), 1), ValueError, "outputs"),
        # finite input whose moment leaves the float range: ValueError naming the order
        (lambda: path_moment([[1e300]], 2), ValueError, "order \\(p, q\\) = \\(2, 0\\)"),
        (lambda: path_moment_vector([[1e300]], 2), ValueError, "overflows"),
        (lambda: combined_moment(K_DEFAULT, [[1e300]], 2), ValueError, "overflows"),
        (lambda: image_moment(np.full((1, 1600), 1e306), 0), ValueError, "order \\(p, q\\) = \\(0, 0\\)"),
        (lambda: image_moments(np.full((1, 1600), 1e306), 2), ValueError, "overflows"),
        (lambda: kernel_moment_function(K_DEFAULT, mode=1), InvalidInputError, "mode"),
        (lambda: kernel_moment_function(K_DEFAULT, about=np.zeros(2)), InvalidInputError, "about"),
        (lambda: kernel_moment_function("k"), InvalidInputError, "kernel"),
        (lambda: moment_composition_matrix(5, lambda a, b: 1.0), InvalidInputError, "orders"),
        (lambda: moment_composition_matrix([(1, 0, 0)], lambda a, b: 1.0), InvalidInputError, "orders"),
        (lambda: moment_composition_matrix([(1.0, 0)], lambda a, b: 1.0), InvalidInputError, "p"),
        (lambda: moment_composition_matrix([(1, 0)], lambda a, b: float("inf")), ValueError, "not finite"),
    ],
)
def test_moment_functions_refuse_bad_input_naming_it(call, exc, match):
    with np.errstate(all="raise"):  # no numpy overflow on the way either
        with pytest.raises(exc, match=match):
            call()


def test_highest_orders_stay_finite_and_zero_sum_is_nan():
    y = np.random.default_rng(0).normal(0.0, 3.0, (100, 2))
    assert np.isfinite(image_moment(np.ones((1, 1600)), 16))
    assert np.isfinite(image_moment(np.ones((30, 40)), 8, 8))
    assert np.isfinite(path_moment(y, 16))
    assert np.isfinite(combined_moment(K_DEFAULT, y[:, :1], 16))
    assert np.all(np.isfinite(image_moments(np.ones((30, 40)), 16, axes=2)))
    assert np.isnan(image_moment(np.zeros((1, 5)), 1))  # documented: the image sums to zero
    assert np.all(np.isnan(image_moments(np.zeros((2, 1, 5)), 2)))
    from blur_env.moments import MAX_MOMENT_ORDER

    assert MAX_MOMENT_ORDER == 16


def test_kernel_moment_function_of_a_sampled_kernel():
    from blur_env import GaussianKernel, SampledKernel

    g = GaussianKernel((2.0, 1.5), 100.0, (30.0, 20.0))
    s = SampledKernel.from_gaussian(g, oversampling=8, radius=8.0, rtol=1e-9)
    y = np.random.default_rng(0).normal(0.0, 3.0, (40, 2))
    for mode in ("point", "integrated"):
        for about in ("origin", "center"):
            fg, fs = kernel_moment_function(g, mode, about), kernel_moment_function(s, mode, about)
            for r, q in [(1, 0), (2, 0), (1, 1), (0, 3), (4, 0)]:
                assert fs(r, q) == pytest.approx(fg(r, q), rel=1e-6, abs=1e-9)
        assert combined_moment(s, y, 2, 1, mode) == pytest.approx(combined_moment(g, y, 2, 1, mode), rel=1e-6)


@SETTINGS
@given(
    sx=st.floats(0.5, 40.0),
    sy=st.floats(0.5, 40.0),
    cx=st.floats(-50.0, 2000.0),
    cy=st.floats(-3.0, 3.0),
    row=st.floats(-2.0, 2.0),
    mode=st.sampled_from(["point", "integrated"]),
)
def test_row_moments_of_a_separable_gaussian_are_the_planes_bit_for_bit(sx, sy, cx, cy, row, mode):
    """A diagonal Gaussian is separable: the row's cut has the plane's x moments, exactly (the
    moment estimators' fingerprint on a row sensor does not move)."""
    k = GaussianKernel((sx, sy), 100.0, (cx, cy))
    for about in ("origin", "center"):
        plane, cut = kernel_moment_function(k, mode, about), kernel_moment_function(k, mode, about, row=row)
        for r in range(7):
            assert cut(r, 0) == plane(r, 0)
    center = kernel_moment_function(k, mode, "center", row=row)
    assert center(2, 1) == pytest.approx(center(2, 0) * (row - cy), rel=1e-12, abs=1e-300)
    assert kernel_moment_function(k, mode, "origin", row=row)(0, 2) == pytest.approx(row * row, rel=1e-12)


def test_row_moments_of_a_correlated_gaussian_are_its_cuts():
    """Point-sampled on a row, a correlated Gaussian shows its conditional Gaussian along the
    row: mean Sxy dy / Syy, variance Sxx - Sxy^2 / Syy (the plane's are off)."""
    cov = [[9.0, 3.0], [3.0, 4.0]]
    k = GaussianKernel(cov, 100.0, (60.0, 1.5))  # the row y = 0 is dy = -1.5 from the centre
    img = render(np.array([[60.0, 1.5]]), k, (1, 120), 1.0, tol=1e-14)
    f = kernel_moment_function(k, "point", "origin", row=0.0)
    for p in (1, 2, 3, 4):
        assert f(p, 0) == pytest.approx(image_moment(img, p), rel=1e-10)
    c = kernel_moment_function(k, "point", "center", row=0.0)
    assert c(1, 0) == pytest.approx(3.0 / 4.0 * -1.5, rel=1e-12)
    assert c(2, 0) - c(1, 0) ** 2 == pytest.approx(9.0 - 9.0 / 4.0, rel=1e-12)
    assert abs(kernel_moment_function(k, "point")(1, 0) - image_moment(img, 1)) > 1.0
    with pytest.raises(InvalidValueError, match="diagonal") as info:
        kernel_moment_function(k, "integrated", row=0.0)
    assert info.value.field == "mode"


def test_kernel_moment_function_refuses_a_bad_row():
    k = GaussianKernel(2.0, 100.0, (30.0, 0.0))
    with pytest.raises(InvalidInputError) as info:
        kernel_moment_function(k, "point", row="0")
    assert info.value.field == "row"
    for bad in (float("nan"), float("inf")):
        with pytest.raises(InvalidValueError) as info:
            kernel_moment_function(k, "point", row=bad)
        assert info.value.field == "row"
    with pytest.raises(ValueError, match="about"):
        kernel_moment_function(k, "point", about="middle", row=0.0)
