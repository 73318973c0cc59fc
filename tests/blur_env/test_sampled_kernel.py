"""SampledKernel: a PSF table, interpolated (truncated SVD of cubic B-splines) and rendered."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import blur_env  # noqa: F401  (registers the env)
from blur_env import Camera, GaussianKernel, InvalidInputError, InvalidValueError, Kernel, SampledKernel, render
from blur_env.kernel import DEFAULT_FLUX, row_central_moment, row_moment, sampled_central_moment, sampled_moment
from blur_env.moments import (
    combined_moment,
    image_moment,
    kernel_moment_function,
    moment_composition_matrix,
    path_moment_vector,
)

SETTINGS = settings(max_examples=25, deadline=None, derandomize=True, database=None)
MODES = ("point", "integrated")


def _quadrature(f, x0: float, x1: float, y0: float, y1: float, pieces: int = 240) -> float:
    """int f over the rectangle by a composite 4-point Gauss-Legendre rule (vectorized)."""
    u, w = np.polynomial.legendre.leggauss(4)

    def nodes(a, b):
        edges = np.linspace(a, b, pieces + 1)
        mid, half = (edges[1:] + edges[:-1]) / 2, (edges[1:] - edges[:-1]) / 2
        return (mid[:, None] + half[:, None] * u).ravel(), (half[:, None] * w).ravel()

    (x, wx), (y, wy) = nodes(x0, x1), nodes(y0, y1)
    X, Y = np.meshgrid(x, y)
    return float(wy @ f(np.stack([X, Y], axis=-1)) @ wx)


def _two_spots(size: int = 41) -> np.ndarray:
    """An asymmetric PSF table: a bright spot and, 6 samples right and 4 down, a dim one."""
    y, x = np.mgrid[0:size, 0:size].astype(float)
    c = size // 2
    return np.exp(-((x - c) ** 2 + (y - c) ** 2) / 8.0) + 0.5 * np.exp(-((x - c - 6) ** 2 + (y - c - 4) ** 2) / 8.0)


def _airy(size: int = 49, oversampling: int = 4, scale: float = 1.2) -> np.ndarray:
    """A diffraction-like PSF (the Airy pattern, first zero at ``1.22 scale`` pixels)."""
    from scipy.special import j1

    y, x = (np.mgrid[0:size, 0:size] - size // 2) / oversampling
    r = np.hypot(x, y) * (np.pi / scale)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(r > 0, 2.0 * j1(r) / r, 1.0)
    return a * a


# --- construction and validation ---------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "error", "field"),
    [
        ({"psf": "abc"}, InvalidInputError, "SampledKernel.psf"),
        ({"psf": [[1.0, 1j]]}, InvalidInputError, "SampledKernel.psf"),
        ({"psf": [[True, 1.0]]}, InvalidInputError, "SampledKernel.psf"),
        ({"psf": [1.0, 2.0]}, InvalidValueError, "SampledKernel.psf"),
        ({"psf": np.zeros((0, 3))}, InvalidValueError, "SampledKernel.psf"),
        ({"psf": [[1.0, -0.5]]}, InvalidValueError, "SampledKernel.psf"),
        ({"psf": [[1.0, np.nan]]}, InvalidValueError, "SampledKernel.psf"),
        ({"psf": np.zeros((3, 3))}, InvalidValueError, "SampledKernel.psf"),
        ({"oversampling": 2.0}, InvalidInputError, "SampledKernel.oversampling"),
        ({"oversampling": 0}, InvalidValueError, "SampledKernel.oversampling"),
        ({"oversampling": 65}, InvalidValueError, "SampledKernel.oversampling"),
        ({"flux": -1.0}, InvalidValueError, "SampledKernel.flux"),
        ({"flux": "1"}, InvalidInputError, "SampledKernel.flux"),
        ({"center": (1.0, np.inf)}, InvalidValueError, "SampledKernel.center"),
        ({"center": "ab"}, InvalidInputError, "SampledKernel.center"),
        ({"origin": (100.0, 2.0)}, InvalidValueError, "SampledKernel.origin"),
        ({"origin": (1.0, 2.0, 3.0)}, InvalidValueError, "SampledKernel.origin"),
        ({"origin": "xy"}, InvalidInputError, "SampledKernel.origin"),
        ({"rtol": 0.0}, InvalidValueError, "SampledKernel.rtol"),
        ({"rtol": 1.0}, InvalidValueError, "SampledKernel.rtol"),
        ({"width": 0.0}, InvalidValueError, "SampledKernel.width"),
        ({"width": (1.0, 2.0, 3.0)}, InvalidValueError, "SampledKernel.width"),
    ],
)
def test_fields_are_validated_naming_the_field(kwargs, error, field):
    args = {"psf": np.ones((5, 5))} | kwargs
    with pytest.raises(error, match=field.split(".")[1]) as info:
        SampledKernel(**args)
    assert info.value.field == field


def test_table_is_a_read_only_copy_and_fields_rebuild_it():
    table = _two_spots()
    k = SampledKernel(table, oversampling=2, flux=5e4, center=(30.0, 20.0), origin=(20.0, 20.0))
    table[0, 0] = 99.0  # the caller's array is not the kernel's
    assert k.psf[0, 0] != 99.0
    with pytest.raises(ValueError):
        k.psf[0, 0] = 1.0
    with pytest.raises(ValueError):
        k.center[0] = 1.0
    again = SampledKernel(k.psf, k.oversampling, k.flux, k.center, k.origin, k.rtol, k.width)
    assert again == k and again is not k and again._tables is not k._tables
    assert k != SampledKernel(k.psf, 2, 5e4, (30.0, 20.0), None)
    assert isinstance(k, Kernel)
    assert SampledKernel(np.ones((3, 3))).flux == DEFAULT_FLUX == pytest.approx(GaussianKernel().flux)
    with pytest.raises(TypeError):
        hash(k)


def test_from_gaussian_validates():
    with pytest.raises(InvalidInputError):
        SampledKernel.from_gaussian("gauss")
    with pytest.raises(InvalidValueError, match="radius"):
        SampledKernel.from_gaussian(GaussianKernel(2.0), radius=0.5)
    with pytest.raises(InvalidValueError, match="2\\^22"):
        SampledKernel.from_gaussian(GaussianKernel(1e3), oversampling=4)


def test_interpolant_passes_through_the_samples_and_has_the_flux():
    table = _two_spots(31)
    k = SampledKernel(table, oversampling=2, flux=7.0, center=(10.0, 12.0), origin=(15.0, 15.0), rtol=1e-12)
    r, c = np.mgrid[0:31, 0:31]
    eta = np.stack([10.0 + (c - 15.0) / 2, 12.0 + (r - 15.0) / 2], axis=-1)
    values = k.intensity(eta)
    scale = values[15, 15] / table[15, 15]  # the samples, up to the flux's scale
    assert np.max(np.abs(values - scale * table)) <= 1e-10 * values.max()
    # the flux is the interpolant's integral, by quadrature over its support
    total = _quadrature(k.intensity, 10 - 9, 10 + 9, 12 - 9, 12 + 9)
    assert total == pytest.approx(7.0, rel=1e-9)
    assert k.peak == pytest.approx(values.max(), rel=1e-3)


def test_rank_is_the_smallest_within_rtol():
    separable = SampledKernel.from_gaussian(GaussianKernel((2.0, 1.0)))
    assert separable.rank == 1
    airy = _airy()
    loose, tight = SampledKernel(airy, 4, rtol=1e-2), SampledKernel(airy, 4, rtol=1e-4)
    assert 1 < loose.rank < tight.rank
    U, S, Vt = np.linalg.svd(airy / airy.max())
    for k in (loose, tight):
        R = k.rank
        err = np.max(np.abs(airy / airy.max() - (U[:, :R] * S[:R]) @ Vt[:R]))
        prev = np.max(np.abs(airy / airy.max() - (U[:, : R - 1] * S[: R - 1]) @ Vt[: R - 1]))
        assert err <= k.rtol < prev


# --- moments ---------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("sigma", [1.0, (2.5, 1.5), ((4.0, 1.0), (1.0, 2.0))])
def test_moments_of_a_sampled_gaussian_are_the_gaussians(sigma, mode):
    g = GaussianKernel(sigma, 100.0, (12.0, 7.0))
    k = SampledKernel.from_gaussian(g, oversampling=8, radius=9.0, rtol=1e-9)
    for r, s in [(0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2), (4, 0), (2, 2), (3, 1), (6, 0)]:
        want = sampled_central_moment(g, r, s, mode)
        got = sampled_central_moment(k, r, s, mode)
        assert got == pytest.approx(want, rel=1e-5, abs=1e-9 * max(1.0, abs(want)))
        assert sampled_moment(k, r, s, mode) == pytest.approx(sampled_moment(g, r, s, mode), rel=1e-5)
        assert k.moment(r, s, mode) == sampled_moment(k, r, s, mode)
    assert np.allclose(k.cov, g.cov, rtol=1e-5, atol=1e-9)
    assert np.allclose(k.std, g.std, rtol=1e-5)
    assert k.flux == pytest.approx(g.flux, rel=1e-12) and k.peak == pytest.approx(g.peak, rel=1e-4)


@pytest.mark.parametrize("mode", MODES)
def test_moments_are_those_the_frame_shows(mode):
    """Image moments (eq. 12) of a still, well-sampled asymmetric spot equal its kernel moments."""
    k = SampledKernel(_two_spots(), 2, 1e5, (40.0, 30.0), origin=(17.0, 23.0))
    img = render(np.array([[40.0, 30.0]]), k, (64, 80), 1.0, mode=mode)
    for p, q in [(1, 0), (0, 1), (2, 0), (1, 1), (0, 2), (3, 0), (2, 1)]:
        assert image_moment(img, p, q) == pytest.approx(sampled_moment(k, p, q, mode), rel=1e-7)
    f = kernel_moment_function(k, mode, about="center")
    assert f(2, 0) == sampled_central_moment(k, 2, 0, mode)


def test_combined_moment_predicts_the_streak_of_a_sampled_kernel():
    k = SampledKernel(_two_spots(), 1, 1e5, (40.0, 30.0))  # rank 2, smooth, 2 px wide spots
    assert k.rank == 2
    rng = np.random.default_rng(0)
    y = np.cumsum(rng.normal(0, 0.5, (30, 2)), axis=0)
    pos = k.center + y
    for mode in MODES:
        img = render(pos, k, (64, 80), 1.0, mode=mode)
        for p, q in [(1, 0), (0, 1), (2, 0), (1, 1)]:
            assert combined_moment(k, y, p, q, mode) == pytest.approx(image_moment(img, p, q), rel=1e-5)


# --- scaled ----------------------------------------------------------------------------------


@SETTINGS
@given(
    f=st.floats(0.2, 5.0),
    sx=st.floats(0.3, 3.0),
    sy=st.floats(0.3, 3.0),
)
def test_scaled_identities(f, sx, sy):
    k = SampledKernel(_two_spots(), 2, 1e5, (40.0, 30.0))
    s = k.scaled(f, (sx, sy))
    assert s._tables is k._tables  # no new factorization
    assert s.flux == pytest.approx(f * sx * sy * k.flux, rel=1e-12)
    assert s.peak == pytest.approx(f * k.peak, rel=1e-12)
    assert np.allclose(s.std, k.std * [sx, sy], rtol=1e-12)
    assert sampled_central_moment(s, 3, 1) == pytest.approx(sampled_central_moment(k, 3, 1) * sx**3 * sy, rel=1e-9)
    # Psi'(eta) = f Psi(eta0 + (eta - eta0) / s)
    eta = k.center + np.array([[1.3, -0.7], [-2.0, 2.5], [0.0, 0.0]])
    assert np.allclose(s.intensity(eta), f * k.intensity(k.center + (eta - k.center) / [sx, sy]), rtol=1e-12)
    # rebuilt from its fields, the same kernel
    again = SampledKernel(s.psf, s.oversampling, s.flux, s.center, s.origin, s.rtol, s.width)
    assert np.allclose(again.intensity(eta), s.intensity(eta), rtol=1e-12)
    g = GaussianKernel((2.0, 3.0), 50.0, (1.0, 2.0))
    gs = g.scaled(f, (sx, sy))
    assert gs.flux == pytest.approx(f * sx * sy * g.flux, rel=1e-12)
    assert gs.peak == pytest.approx(f * g.peak) and np.allclose(gs.std, g.std * [sx, sy])


def test_gaussian_scaled_keeps_the_sigma_form_and_validates():
    assert GaussianKernel(2.0).scaled(1.0, 1.5).sigma == 3.0
    assert GaussianKernel(2.0).scaled(1.0, (1.0, 2.0)).sigma == (2.0, 4.0)
    full = GaussianKernel(((4.0, 1.0), (1.0, 2.0))).scaled(2.0, (2.0, 1.0))
    assert np.allclose(full.cov, [[16.0, 2.0], [2.0, 2.0]])
    for bad in (0.0, -1.0, np.inf):
        with pytest.raises(InvalidValueError):
            GaussianKernel().scaled(bad)
        with pytest.raises(InvalidValueError):
            SampledKernel(np.ones((3, 3))).scaled(1.0, bad)
    with pytest.raises(InvalidInputError):
        SampledKernel(np.ones((3, 3))).scaled("2")


# --- rendering ---------------------------------------------------------------------------------

SCENES = [
    # (Gaussian, sensor, axes): the row sensor, a 2-D dense product, 2-D patches, correlated
    (GaussianKernel(15.0, 300.0, (800.0, 0.0)), (1, 1600), 1),
    (GaussianKernel(2.5, 300.0, (32.0, 30.0)), (64, 64), 2),
    (GaussianKernel((1.5, 2.0), 300.0, (100.0, 90.0)), (200, 220), 2),
    (GaussianKernel(((4.0, 1.0), (1.0, 2.0)), 300.0, (40.0, 30.0)), (70, 80), 2),
]


def _path(g: GaussianKernel, axes: int, batch=(), steps: int = 12, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pos = np.broadcast_to(g.center, batch + (steps, 2)).copy()
    pos[..., :axes] += np.cumsum(rng.normal(0, 1.0, batch + (steps, axes)), axis=-2)
    return pos


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize(("g", "shape", "axes"), SCENES)
def test_from_gaussian_renders_the_gaussians_frames(g, shape, axes, mode):
    if mode == "integrated" and not g.is_diagonal:
        pytest.skip("a correlated Gaussian renders point-sampled only")
    k = SampledKernel.from_gaussian(g, rtol=1e-6)
    for batch in [(), (3,), (2, 2)]:
        pos = _path(g, axes, batch)
        a, b = render(pos, g, shape, 0.01, mode=mode), render(pos, k, shape, 0.01, mode=mode)
        assert a.shape == b.shape == batch + shape
        assert np.max(np.abs(a - b)) <= 1e-4 * a.max()
    T = np.random.default_rng(1).normal(size=pos.shape + (3,))
    _, Ja = render(pos, g, shape, 0.01, mode=mode, tangents=T)
    _, Jb = render(pos, k, shape, 0.01, mode=mode, tangents=T)
    # the spline's slope is a step of accuracy below its values (4 samples per pixel)
    assert np.max(np.abs(Ja - Jb)) <= 5e-4 * np.max(np.abs(Ja))


def _finite_differences(pos, kern, shape, mode, T, h=1e-5):
    def img(p, k):
        return render(p, k, shape, 0.01, mode=mode)

    J = np.stack([(img(pos + h * T[..., j], kern) - img(pos - h * T[..., j], kern)) / (2 * h)
                  for j in range(T.shape[-1])], axis=-3)
    K = []
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        plus = img(pos, kern.scaled(np.exp(e[0]), np.exp(e[1:])))
        minus = img(pos, kern.scaled(np.exp(-e[0]), np.exp(-e[1:])))
        K.append((plus - minus) / (2 * h))
    return J, np.stack(K, axis=-3)


@pytest.mark.parametrize("sampled", [False, True])
@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize(("g", "shape", "axes"), SCENES)
def test_jacobians_equal_central_differences(g, shape, axes, mode, sampled):
    if mode == "integrated" and not g.is_diagonal and not sampled:
        pytest.skip("a correlated Gaussian renders point-sampled only")
    kern = SampledKernel.from_gaussian(g, oversampling=2) if sampled else g
    pos = _path(g, 2, (2,), steps=6)
    pos[..., 1] += 0.3  # off the row's centre: every derivative is non-zero
    T = np.random.default_rng(2).normal(size=pos.shape + (3,))
    img, J, K = render(pos, kern, shape, 0.01, tangents=T, mode=mode, kernel_jacobian=True)
    Jfd, Kfd = _finite_differences(pos, kern, shape, mode, T)
    assert K.shape == (2, 3) + shape and J.shape == (2, 3) + shape
    assert np.max(np.abs(J - Jfd)) <= 1e-6 * np.max(np.abs(J))
    assert np.max(np.abs(K - Kfd)) <= 1e-6 * np.max(np.abs(K))
    assert np.array_equal(K[:, 0], img)
    # the other forms agree with the full one
    img2, K2 = render(pos, kern, shape, 0.01, mode=mode, kernel_jacobian=True)
    assert np.array_equal(img2, img) and np.allclose(K2, K, rtol=0, atol=1e-12 * np.max(np.abs(K)))
    img3, P, K3 = render(pos, kern, shape, 0.01, mode=mode, path_jacobian=True, kernel_jacobian=True)
    assert np.allclose(np.einsum("...iak,...iahw->...khw", T, P), J, atol=1e-10 * np.max(np.abs(J)))
    assert np.allclose(img3, img, atol=1e-12 * img.max()) and np.allclose(K3, K, atol=1e-10 * np.max(np.abs(K)))


def test_kernel_jacobian_leaves_gaussian_outputs_unchanged():
    g, shape, _ = SCENES[0]
    pos = _path(g, 1, (2,))
    T = np.random.default_rng(0).normal(size=pos.shape + (2,))
    T[..., 1, :] = 0.0
    for mode in MODES:
        img, J = render(pos, g, shape, 0.01, tangents=T, mode=mode)
        img2, J2, _ = render(pos, g, shape, 0.01, tangents=T, mode=mode, kernel_jacobian=True)
        assert np.array_equal(img, img2) and np.array_equal(J, J2)
    with pytest.raises(InvalidInputError, match="kernel_jacobian"):
        render(pos, g, shape, kernel_jacobian=1)


@pytest.mark.parametrize("mode", MODES)
def test_a_well_sampled_frame_holds_the_flux(mode):
    k = SampledKernel(_two_spots(41), 1, 2e5, (60.0, 50.0))  # smooth, 2 px wide spots, zero at the edges
    tf, Ne = 1e-3, 40
    pos = _path(GaussianKernel(center=k.center), 2, steps=Ne)
    img = render(pos, k, (100, 120), tf, mode=mode)
    assert img.sum() == pytest.approx(k.flux * tf * Ne, rel=1e-9)
    g = GaussianKernel(15.0, 300.0, (800.0, 0.0))
    path = _path(g, 1, steps=Ne)
    one = render(path, SampledKernel.from_gaussian(g), (1, 1600), tf, mode=mode)
    # a row sensor sees the profile's row: the x factor's flux times the y factor at (or over) row 0
    assert one.sum() == pytest.approx(render(path, g, (1, 1600), tf, mode=mode).sum(), rel=1e-7)
    if mode == "point":
        assert one.sum() == pytest.approx(g.flux * tf * Ne / (np.sqrt(2 * np.pi) * 15.0), rel=1e-7)


@pytest.mark.parametrize("mode", MODES)
def test_an_asymmetric_psf_renders_at_its_place_and_orientation(mode):
    """x is the column, y the row; the origin sits at the centre; the dim spot lies 3 px right, 2 down."""
    table = _two_spots(41)  # bright at sample (20, 20), dim at (26, 24): +3 px in x, +2 px in y
    k = SampledKernel(table, 2, 1e5, center=(30.0, 20.0), origin=(20.0, 20.0))
    img = render(np.array([[30.0, 20.0]]), k, (40, 60), 1.0, mode=mode)
    r, c = np.unravel_index(np.argmax(img), img.shape)
    assert (r, c) == (20, 30)  # the bright spot at the origin, on the centre
    assert img[22, 33] > 10 * img[18, 27]  # the dim one right and below (row + 2, column + 3)
    assert img[22, 33] > 10 * img[22, 27] and img[22, 33] > 10 * img[18, 33]
    # centred on the centroid by default: the first moments are the centre
    k0 = SampledKernel(table, 2, 1e5, center=(30.0, 20.0))
    img0 = render(np.array([[30.0, 20.0]]), k0, (40, 60), 1.0, mode=mode)
    # (up to the aliasing of 1 px wide spots, exp(-2 pi^2) ~ 3e-9)
    assert image_moment(img0, 1, 0) == pytest.approx(30.0, abs=1e-7)
    assert image_moment(img0, 0, 1) == pytest.approx(20.0, abs=1e-7)
    assert k0.resolved_origin[0] > 20.0 and k0.resolved_origin[1] > 20.0  # the dim spot pulls it


def test_a_spot_off_the_table_renders_zero_and_far_spots_are_finite():
    k = SampledKernel(_two_spots(21), 2, 1e5, center=(10.0, 10.0))
    # the support: the table plus 1.5 samples each side, 12 samples = 6 px from the origin
    img = render(np.array([[10.0, 10.0]]), k, (21, 21), 1.0)
    assert np.all(img[:, :3] == 0.0) and np.all(img[:, 18:] == 0.0)
    far = render(np.array([[1e12, -1e12], [10.0, 10.0]]), k, (21, 21), 1.0, path_jacobian=True)
    assert np.all(np.isfinite(far[0])) and np.all(far[1][0] == 0.0)
    assert np.allclose(far[0], img)


def test_integrated_mode_is_the_pixel_integral():
    k = SampledKernel(_two_spots(21), 2, 1.0, center=(5.0, 5.0))
    img = render(np.array([[5.3, 4.8]]), k, (11, 11), 1.0, mode="integrated")
    for r, c in [(5, 5), (4, 6), (6, 7)]:
        want = _quadrature(lambda e: k.intensity(e - [0.3, -0.2]), c - 0.5, c + 0.5, r - 0.5, r + 0.5, 60)
        assert img[r, c] == pytest.approx(want, rel=1e-9)


def test_renderer_rejects_unknown_kernels():
    class Other(Kernel):
        center = np.zeros(2)
        peak = 1.0
        cov = np.eye(2)
        flux = 1.0

        def moment(self, p, q=0, mode="point"):
            return 0.0

        def scaled(self, flux=1.0, width=1.0):
            return self

    with pytest.raises(InvalidInputError, match="renderer knows"):
        render(np.zeros((1, 2)), Other(), (4, 4))
    with pytest.raises(InvalidInputError, match="Camera.kernel"):
        Camera(kernel=Other())


# --- camera, env, bound ------------------------------------------------------------------------


def test_camera_accepts_a_sampled_kernel_and_compares_by_value():
    k = SampledKernel.from_gaussian(GaussianKernel())
    cam = Camera(kernel=k)
    assert cam == Camera(kernel=SampledKernel.from_gaussian(GaussianKernel()))
    assert cam != Camera() and Camera() != cam
    assert cam != Camera(kernel=k.scaled(1.1))
    frame = cam.expected(np.zeros((10, 1)), 1e-3)
    assert frame.max() == pytest.approx(100.0 + k.peak * 1e-2, rel=1e-6)
    with pytest.raises(InvalidValueError, match="standard deviations") as info:
        Camera(kernel=SampledKernel(np.ones((3, 3)), center=(800.0, 0.0), width=1e-5))
    assert info.value.field == "Camera.kernel.width"
    with pytest.raises(InvalidValueError, match="off the sensor"):
        Camera(kernel=SampledKernel(np.ones((3, 3)), center=(2000.0, 0.0)))
    with pytest.raises(ValueError, match="peak"):
        Camera(kernel=k.scaled(1e12)).check_exposure(1.0)
    assert Camera(kernel=k, mode="integrated").mode == "integrated"


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("axes", [1, 2])
def test_env_runs_with_a_sampled_kernel(axes, mode):
    if axes == 1:
        kernel, shape = SampledKernel.from_gaussian(GaussianKernel()), (1, 1600)
    else:
        kernel, shape = SampledKernel(_airy(49, 4, 3.0), 4, 2e6, (64.0, 64.0)), (128, 128)
    env = gym.make("TipTiltMirror-v0", camera=Camera(shape=shape, kernel=kernel, mode=mode), axes=axes, max_frames=2)
    obs, _ = env.reset(seed=0)
    frames, done = 0, False
    while not done:
        obs, reward, term, trunc, info = env.step(np.zeros(axes, np.float32))
        frames += bool(obs["new_frame"])
        done = term or trunc
    env.close()
    assert frames >= 1 and obs["image"].shape == shape and np.isfinite(reward)
    assert obs["image"].max() > 2 * 100.0  # the spot's light, above the background


def test_cramer_rao_bound_with_a_sampled_gaussian_is_the_gaussians():
    from blur_env import Plant, Timing, discretize
    from estimators.core.lifting import lift
    from estimators.core.streak import cramer_rao_bound

    timing = Timing()
    lifted = lift([discretize(Plant.fsm(), timing.tf)], timing, 1)
    g = GaussianKernel()
    inputs = np.zeros((2, timing.frame_steps, 1))
    theta = np.array([0.5, 0.1])
    a = cramer_rao_bound(lifted, Camera(kernel=g), theta, inputs)
    b = cramer_rao_bound(lifted, Camera(kernel=SampledKernel.from_gaussian(g)), theta, inputs)
    assert np.allclose(a, b, rtol=1e-3)


# --- a one-row sensor sees the PSF's cut ---------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("cy", [0.0, 0.6, -1.3])
def test_a_row_sensor_sees_the_psfs_cut(mode, cy):
    """A 1-row camera images the non-separable PSF's cut along its row (at dy = -cy, integrated
    over the row's height): the still frame's moments and eq. 14 of a streak along the row are
    the row moments, not the plane's. (Orders up to 3: a cubic spline sampled at its knots
    reproduces cubics; its 4th moment differs from its samples' by 1/30 sample^4.)"""
    k = SampledKernel(_two_spots(), 1, 1e5, (40.0, cy))  # spots 2 px wide: no aliasing
    img = render(np.array([[40.0, cy]]), k, (1, 80), 1.0, mode=mode)
    for p in (1, 2, 3):
        assert row_moment(k, p, 0, mode, 0.0) == pytest.approx(image_moment(img, p), rel=1e-10)
    assert abs(sampled_moment(k, 1, 0, mode) - image_moment(img, 1)) > 0.02  # the plane's: off
    mu = k.cut_moments(-cy, mode)
    box = 0.0 if mode == "point" else 1.0 / 12.0
    assert mu[0] == 1.0 and row_central_moment(k, 2, 0, mode, 0.0) == pytest.approx(mu[2] + box, rel=1e-14)
    y = np.cumsum(np.random.default_rng(1).normal(0.0, 0.7, (25, 1)), axis=0)
    streak = render(np.column_stack([40.0 + y[:, 0], np.full(25, cy)]), k, (1, 80), 1.0, mode=mode)
    f = kernel_moment_function(k, mode, "origin", row=0.0)
    for p in (1, 2, 3):
        K = moment_composition_matrix([(p, 0)], f, p)
        assert float(path_moment_vector(y, p) @ K[0]) == pytest.approx(image_moment(streak, p), rel=1e-10)
        assert combined_moment(k, y, p, 0, mode, row=0.0) == pytest.approx(image_moment(streak, p), rel=1e-10)
    center = kernel_moment_function(k, mode, "center", row=0.0)
    assert center(1, 1) == pytest.approx(center(1, 0) * -cy, abs=1e-15)


def test_row_moments_follow_the_width_and_refuse_a_dark_row():
    k = SampledKernel(_two_spots(), 1, 1e5, (40.0, 0.0))
    s = k.scaled(1.7, (1.5, 0.8))
    img = render(np.array([[40.0, 0.0]]), s, (1, 80), 1.0, mode="integrated")
    assert row_moment(s, 2, 0, "integrated") == pytest.approx(image_moment(img, 2), rel=1e-10)
    assert s.cut_moments(0.0)[2] == pytest.approx(1.5**2 * k.scaled(1.0, (1.0, 0.8)).cut_moments(0.0)[2], rel=1e-12)
    far = SampledKernel(_two_spots(), 1, 1e5, (40.0, 30.0))  # the table spans +-20 px: row 0 is dark
    with pytest.raises(InvalidValueError, match="sees no light") as info:
        kernel_moment_function(far, "point", row=0.0)
    assert info.value.field == "row"
    with pytest.raises(ValueError, match="sees no light"):
        row_central_moment(far, 1, 0, "integrated", 0.0)


# --- spiky tables ----------------------------------------------------------------------------


def test_a_spiky_table_is_refused_at_construction_naming_the_psf():
    """One bright sample on a 4 x 4 table: the spline through it rings into lobes that leave
    its second moments negative (no std: Camera used to refuse a NaN). SampledKernel refuses
    it, saying why and what to do; the same spike smoothed by one sample is a kernel."""
    import warnings

    from scipy.ndimage import gaussian_filter

    spike = np.zeros((4, 4))
    spike[1, 2] = 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no RuntimeWarning on the way
        with pytest.raises(InvalidValueError, match="too spiky") as info:
            SampledKernel(spike)
    assert info.value.field == "SampledKernel.psf"
    for words in ("negative lobes", "not positive definite", "sample it finer", "smooth it"):
        assert words in str(info.value)
    smooth = SampledKernel(gaussian_filter(np.pad(spike, 3), 1.0, mode="constant"), center=(8.0, 8.0))
    assert np.all(np.isfinite(smooth.std)) and np.all(smooth.std > 0) and smooth.undershoot < 0.01
    assert Camera(shape=(16, 16), kernel=smooth).kernel == smooth


def test_undershoot_measures_the_splines_negative_lobes():
    """A well-sampled table's spline barely undershoots; a spike's rings by 13 % (kept: its
    second moments are positive) and renders those lobes as they are."""
    g = SampledKernel.from_gaussian(GaussianKernel(2.0, 100.0, (20.0, 20.0)))
    assert 0.0 <= g.undershoot < 1e-3
    spike = np.zeros((9, 9))
    spike[4, 4] = 1.0
    k = SampledKernel(spike, center=(20.0, 20.0))
    assert k.undershoot == pytest.approx(0.127, abs=0.005)
    img = render(np.array([[20.5, 20.0]]), k, (40, 40), 1.0)
    assert img.min() < 0 and np.all(k.std > 0)


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("shape", [(64, 64), (20, 24)])  # padded windows; windows that are the whole axis
def test_dense_assembly_of_a_rank_r_kernel_is_the_scatters(mode, shape):
    """The dense product's image, tangent images (parameters in x-then-y blocks, in any order,
    or moving nothing) and kernel Jacobian equal the per-step scatter's (path_jacobian)."""
    H, W = shape
    k = SampledKernel(_two_spots(), 2, 1e5, (W / 2, H / 2))
    assert k.rank > 1
    pos = np.broadcast_to(k.center, (2, 6, 2)) + np.random.default_rng(3).normal(0.0, 1.5, (2, 6, 2))
    img_s, P, K_s = render(pos, k, shape, 0.01, mode=mode, path_jacobian=True, kernel_jacobian=True)
    rng = np.random.default_rng(4)
    blocks = np.zeros(pos.shape + (4,))
    blocks[..., 0, :2] = rng.normal(size=pos.shape[:-1] + (2,))
    blocks[..., 1, 2:] = rng.normal(size=pos.shape[:-1] + (2,))
    for T in (blocks, blocks[..., [2, 0, 3, 1]], np.concatenate([blocks, np.zeros(pos.shape + (1,))], -1),
              rng.normal(size=pos.shape + (3,))):
        img, J, K = render(pos, k, shape, 0.01, tangents=T, mode=mode, kernel_jacobian=True)
        scale = np.max(np.abs(J))
        assert np.allclose(np.einsum("...iak,...iahw->...khw", T, P), J, rtol=0, atol=1e-12 * scale)
        assert np.allclose(img, img_s, rtol=0, atol=1e-12 * img.max())
        assert np.allclose(K, K_s, rtol=0, atol=1e-12 * np.max(np.abs(K)))
        img2, J2 = render(pos, k, shape, 0.01, tangents=T, mode=mode)
        assert np.array_equal(img2, img) and np.array_equal(J2, J)


@pytest.mark.parametrize("mode", ["point", "integrated"])
def test_spline_operator_is_the_renderers_interpolant(mode):
    """``spline_operator`` maps a table axis to what the renderer renders: a separable rank-1
    table ``u v^T`` rendered at rest on a 2-D sensor is ``(A_y v)(A_x u)^T`` times flux."""
    from blur_env.kernel import spline_integrals, spline_operator
    from blur_env.rendering import render

    rng = np.random.default_rng(3)
    u, v = rng.uniform(0.1, 1.0, 9), rng.uniform(0.1, 1.0, 7)
    o = 2
    k = SampledKernel(np.outer(v, u), oversampling=o, flux=1000.0, center=(10.0, 8.0), origin=(4.0, 3.0), rtol=1e-9)
    frame = render(np.array([[10.0, 8.0]]), k, (16, 20), 1.0, mode=mode)
    tx = 4.0 + o * (np.arange(20) - 10.0)  # the pixel centres in the table's sample units
    ty = 3.0 + o * (np.arange(16) - 8.0)
    i0x, _ = spline_integrals(9, o)
    i0y, _ = spline_integrals(7, o)
    scale = 1000.0 / ((i0x @ u) * (i0y @ v))  # the table is normalized to the flux
    expected = scale * np.outer(spline_operator(7, ty, o, mode) @ v, spline_operator(9, tx, o, mode) @ u)
    np.testing.assert_allclose(frame, expected, rtol=1e-9, atol=1e-9 * expected.max())
    with pytest.raises(ValueError, match="spline_operator: n"):
        spline_operator(0, tx)


# --- the factors' evaluation and the width images' fast paths ------------------------------


def _bspline(t: np.ndarray) -> np.ndarray:
    """The centred uniform cubic B-spline B3 (support |t| < 2), from its definition."""
    a = np.abs(t)
    return np.where(a < 1, 2 / 3 - a * a + a**3 / 2, np.where(a < 2, (2 - a) ** 3 / 6, 0.0))


@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), R=st.integers(1, 4), n=st.integers(1, 30))
def test_factor_evaluation_is_the_bspline_sum(seed, R, n):
    """The power-basis tables of every factor (``_Axis.evaluate_many``, all factors at once)
    give the spline ``X_r(t) = sum_k c_rk B3(t - k)``, its slope and its antiderivative from
    -inf, as the per-row evaluation with the B-spline weights does, on and beyond the support."""
    from blur_env.kernel import _Axis

    rng = np.random.default_rng(seed)
    coef = rng.normal(size=(R, n))
    axis = _Axis(coef)
    t = rng.uniform(-6.0, n + 5.0, size=(2, 17))
    t[0, :4] = [-3.0, n + 2.0, 0.0, float(n - 1)]  # the clip's ends and knots
    value, slope, integral = axis.evaluate_many(t, "value", "slope", "integral")
    assert value.shape == (2, R, 17)
    k = np.arange(n)
    direct = np.einsum("rk,awk->arw", coef, _bspline(t[..., None] - k))
    top = np.max(np.abs(coef))
    assert np.max(np.abs(value - direct)) <= 1e-13 * top
    rows = np.broadcast_to(t[:, None, :], (2, R, 17)).reshape(2 * R, 17)
    per_row = _Axis(np.tile(coef, (2, 1)))  # row s of ``rows`` with factor s mod R
    for got, kind in ((value, "value"), (slope, "slope"), (integral, "integral")):
        ref = per_row.evaluate_rows(rows, kind)[0].reshape(2, R, 17)
        assert np.max(np.abs(got - ref)) <= 1e-13 * top * (n + 4)
    h = 1e-6  # the slope is the value's derivative, the value the antiderivative's
    inner = np.clip(t, -1.5, n + 0.5)
    plus, minus = axis.evaluate(inner + h), axis.evaluate(inner - h)
    assert np.allclose(axis.evaluate(inner, "slope"), (plus - minus) / (2 * h), atol=1e-6 * top)
    up, down = axis.evaluate(inner + h, "integral"), axis.evaluate(inner - h, "integral")
    assert np.allclose(axis.evaluate(inner), (up - down) / (2 * h), atol=1e-6 * top)
    # nothing before the support, every coefficient's unit integral after it
    low, high = (np.broadcast_to(m[:, None, :], integral.shape) for m in (t < -3.0, t >= n + 2.0))
    total = np.broadcast_to(coef.sum(axis=1)[None, :, None], integral.shape)
    assert np.all(integral[low] == 0.0)
    assert np.allclose(integral[high], total[high], rtol=0, atol=1e-13 * top * (n + 4))


@pytest.mark.parametrize("sampled", [False, True])
@pytest.mark.parametrize("mode", MODES)
def test_a_row_through_the_spot_has_no_y_width_image(mode, sampled):
    """On a row sensor whose row is the spot's centre line (the usual row: every step at
    eta_y = 0) the width images are the derivatives in the kernel's scales, with and without
    tangents (they share the path Jacobian's bands), the y one exactly zero point-sampled
    (the renderer leaves its band out)."""
    g = GaussianKernel(15.0, 300.0, (800.0, 0.0))
    kern = SampledKernel.from_gaussian(g, oversampling=2) if sampled else g
    shape = (1, 1600)
    pos = _path(g, 1, (2,), steps=8)
    assert np.all(pos[..., 1] == 0.0)
    T = np.random.default_rng(3).normal(size=pos.shape + (2,))
    T[..., 1, :] = 0.0
    img, J, K = render(pos, kern, shape, 0.01, tangents=T, mode=mode, kernel_jacobian=True)
    img2, K2 = render(pos, kern, shape, 0.01, mode=mode, kernel_jacobian=True)
    img3, J3 = render(pos, kern, shape, 0.01, tangents=T, mode=mode)
    assert np.array_equal(img, img2) and np.array_equal(img, img3) and np.array_equal(J, J3)
    assert np.array_equal(K, K2) and np.array_equal(K[:, 0], img)
    if mode == "point":  # the profile's y derivative at its centre; a pixel's integral does change
        assert not np.any(K[:, 2])
    Jfd, Kfd = _finite_differences(pos, kern, shape, mode, T)
    assert np.max(np.abs(J - Jfd)) <= 1e-6 * np.max(np.abs(J))
    assert np.max(np.abs(K - Kfd)) <= 1e-6 * np.max(np.abs(K))


@SETTINGS
@given(
    f=st.floats(0.2, 5.0),
    sx=st.floats(0.3, 3.0),
    sy=st.floats(0.3, 3.0),
    form=st.sampled_from(["scalar", "pair", "int", "matrix"]),
)
def test_gaussian_scaled_is_the_constructors_kernel(f, sx, sy, form):
    """``GaussianKernel.scaled`` (which skips the constructor's checks for factors already
    checked) makes the kernel the constructor makes of its sigma and peak, every field equal
    to the last bit, read-only like the constructor's."""
    sigma = {"scalar": 2.5, "pair": (2.5, 1.5), "int": 3, "matrix": ((4.0, 1.0), (1.0, 2.0))}[form]
    g = GaussianKernel(sigma, 30000.0, (10.0, 3.0))
    for width in (sx, (sx, sy)):
        s = g.scaled(f, width)
        ref = GaussianKernel(sigma=s.sigma, peak=g.peak * f, center=g.center)
        for name in ("peak", "center", "cov"):
            a, b = np.asarray(getattr(s, name)), np.asarray(getattr(ref, name))
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), name
        assert type(s.sigma) is type(ref.sigma) and np.array_equal(s.sigma, ref.sigma)
        assert not s.cov.flags.writeable and not s.center.flags.writeable
        assert np.array_equal(s.std, ref.std) and s.is_diagonal == ref.is_diagonal


def test_gaussian_scaled_beyond_the_limits_names_the_field():
    with pytest.raises(InvalidValueError, match="GaussianKernel.sigma") as err:
        GaussianKernel(5e8).scaled(1.0, 10.0)  # sigma 5e9 px: beyond SIGMA_LIMITS
    assert err.value.field == "GaussianKernel.sigma"
    with pytest.raises(InvalidValueError, match="GaussianKernel.peak") as err:
        GaussianKernel(2.0, 1e300).scaled(1e10)  # the peak overflows
    assert err.value.field == "GaussianKernel.peak"
