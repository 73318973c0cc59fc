"""The renderer (eq. 10) against the dense reference; Jacobians, batching, the test vector."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from blur_env import GaussianKernel, image_moment, render, render_dense
from blur_env.errors import InvalidInputError

SETTINGS = settings(max_examples=40, deadline=None, derandomize=True, database=None)


@pytest.fixture(scope="module")
def vectors(paper_vector):
    """The test vector of tests/data/README.md (one frame of the paper's scene)."""
    return paper_vector


def _kernel_sigma(kind: str, rng: np.random.Generator):
    if kind == "scalar":
        return float(rng.uniform(0.5, 8.0))
    sx, sy = rng.uniform(0.5, 8.0, size=2)
    if kind == "pair":
        return (float(sx), float(sy))
    rho = rng.uniform(-0.8, 0.8)
    return np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])


def _random_path(rng: np.random.Generator, Ne: int, shape, kernel: GaussianKernel):
    """Ne spot centres: the first on the sensor, the rest up to a few sigmas beyond its edges."""
    H, W = shape
    sx, sy = kernel.std
    lo = np.array([-4 * sx - 3, -4 * sy - 3])
    hi = np.array([W - 1 + 4 * sx + 3, H - 1 + 4 * sy + 3])
    if rng.random() < 0.5:  # a smooth streak
        start = rng.uniform([0, 0], [W - 1, H - 1])
        t = np.linspace(0.0, 1.0, Ne)[:, None]
        amp = rng.uniform(-1, 1, size=2) * np.array([W, H])
        pos = start + amp * np.sin(rng.uniform(0.5, 6.0) * t + rng.uniform(0, 6.3))
        pos -= pos[0] - start
    else:  # scattered points
        pos = rng.uniform(lo, hi, size=(Ne, 2))
    pos[0] = rng.uniform([-0.5, -0.5], [W - 0.5, H - 0.5])
    return pos


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    Ne=st.integers(1, 60),
    kind=st.sampled_from(["scalar", "pair", "full"]),
    H=st.sampled_from([1, 1, 2, 5, 17, 40]),
    W=st.sampled_from([1, 3, 20, 64, 150]),
    tf=st.sampled_from([1.0, 1e-3]),
)
def test_render_matches_dense(seed, Ne, kind, H, W, tf):
    rng = np.random.default_rng(seed)
    kernel = GaussianKernel(sigma=_kernel_sigma(kind, rng), peak=rng.uniform(1.0, 5e4))
    pos = _random_path(rng, Ne, (H, W), kernel)
    dense = render_dense(pos, kernel, (H, W), tf)
    img = render(pos, kernel, (H, W), tf)
    assert img.shape == (H, W)
    peak = dense.max()
    assert peak > 0
    np.testing.assert_allclose(img, dense, rtol=0, atol=1e-9 * peak)


@pytest.mark.parametrize(
    "sigma", [3.0, (2.0, 5.0), np.array([[4.0, 1.5], [1.5, 2.0]])], ids=["scalar", "pair", "full"]
)
@pytest.mark.parametrize("shape", [(1, 80), (30, 40)])
def test_render_far_off_sensor_is_zero(sigma, shape):
    kernel = GaussianKernel(sigma=sigma, peak=1000.0)
    pos = np.array([[-1e4, 5.0], [1e4, -3e3], [20.0, 1e5]])
    np.testing.assert_array_equal(render(pos, kernel, shape), np.zeros(shape))


def test_render_huge_finite_positions_without_warnings():
    kernel = GaussianKernel(sigma=(1.0, 2.0), peak=1.0)
    pos = np.array([[1e30, 3.0], [5.0, -1e30], [4.0, 4.0]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        img = render(pos, kernel, (20, 30))
    np.testing.assert_allclose(img, render_dense(pos, kernel, (20, 30)), rtol=0, atol=1e-12)


def _fd_jacobian(pos0, T, theta, kernel, shape, mode, h=1e-4):
    P = T.shape[-1]
    cols = []
    for k in range(P):
        e = np.zeros(P)
        e[k] = h
        plus = render(pos0 + T @ (theta + e), kernel, shape, mode=mode)
        minus = render(pos0 + T @ (theta - e), kernel, shape, mode=mode)
        cols.append((plus - minus) / (2 * h))
    return np.stack(cols)


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    Ne=st.integers(1, 30),
    mode_kind=st.sampled_from(
        [("point", "scalar"), ("point", "pair"), ("point", "full"),
         ("integrated", "scalar"), ("integrated", "pair")]
    ),
    shape=st.sampled_from([(1, 60), (12, 30), (25, 25)]),
    P=st.integers(1, 3),
)
def test_tangent_jacobian_matches_finite_differences(seed, Ne, mode_kind, shape, P):
    mode, kind = mode_kind
    rng = np.random.default_rng(seed)
    sigma = _kernel_sigma(kind, rng)
    if kind == "full":
        sigma = sigma + np.eye(2)  # keep the kernel a little wider than a pixel
    kernel = GaussianKernel(sigma=sigma, peak=100.0)
    H, W = shape
    pos0 = rng.uniform([0, 0], [W - 1, H - 1], size=(Ne, 2))
    T = rng.normal(size=(Ne, 2, P)) * 2.0
    theta = rng.normal(size=P) * 0.3
    pos = pos0 + T @ theta
    img, J = render(pos, kernel, shape, tangents=T, mode=mode)
    assert J.shape == (P, H, W)
    np.testing.assert_allclose(img, render(pos, kernel, shape, mode=mode), rtol=1e-13, atol=0)
    fd = _fd_jacobian(pos0, T, theta, kernel, shape, mode)
    scale = np.abs(J).max()
    np.testing.assert_allclose(J, fd, rtol=1e-5, atol=1e-6 * scale)


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    Ne=st.integers(1, 20),
    mode_kind=st.sampled_from(
        [("point", "scalar"), ("point", "pair"), ("point", "full"), ("integrated", "pair")]
    ),
    shape=st.sampled_from([(1, 50), (9, 21), (20, 20)]),
)
def test_path_jacobian_contracts_to_tangent_jacobian(seed, Ne, mode_kind, shape):
    mode, kind = mode_kind
    rng = np.random.default_rng(seed)
    kernel = GaussianKernel(sigma=_kernel_sigma(kind, rng), peak=10.0)
    H, W = shape
    pos = rng.uniform([-3, -3], [W + 2, H + 2], size=(Ne, 2))
    T = rng.normal(size=(Ne, 2, 3))
    img1, Jpath = render(pos, kernel, shape, path_jacobian=True, mode=mode)
    img2, Jt = render(pos, kernel, shape, tangents=T, mode=mode)
    assert Jpath.shape == (Ne, 2, H, W)
    np.testing.assert_allclose(img1, img2, rtol=1e-12, atol=1e-300)
    contracted = np.einsum("nchw,ncp->phw", Jpath, T)
    scale = max(np.abs(Jt).max(), 1e-300)
    np.testing.assert_allclose(contracted, Jt, rtol=1e-10, atol=1e-12 * scale)


@pytest.mark.parametrize("mode", ["point", "integrated"])
@pytest.mark.parametrize(
    ("sigma", "shape"),
    [(3.0, (1, 90)), ((2.0, 4.0), (20, 30)), ((2.0, 4.0), (60, 60)), (1.0, (7, 9))],
)
def test_path_jacobian_matches_finite_differences(mode, sigma, shape):
    rng = np.random.default_rng(7)
    kernel = GaussianKernel(sigma=sigma, peak=50.0)
    H, W = shape
    Ne = 4
    pos = rng.uniform([0, 0], [W - 1, H - 1], size=(Ne, 2))
    _, J = render(pos, kernel, shape, path_jacobian=True, mode=mode)
    h = 1e-4
    for n in range(Ne):
        for c in range(2):
            d = np.zeros_like(pos)
            d[n, c] = h
            plus = render(pos + d, kernel, shape, mode=mode)
            fd = (plus - render(pos - d, kernel, shape, mode=mode)) / (2 * h)
            np.testing.assert_allclose(J[n, c], fd, rtol=1e-5, atol=1e-6 * np.abs(J).max())


@pytest.mark.parametrize("moving_y", [False, True])
def test_row_jacobian_bands_on_and_off_the_sensor(moving_y):
    """The row sensor's tangent Jacobian (one product per frame with the band of columns its
    path covers) equals the contracted path Jacobian (a scatter): frames on the sensor,
    across either edge, wholly beyond it, and a long path whose band spans the sensor."""
    rng = np.random.default_rng(11)
    kernel = GaussianKernel(sigma=5.0, peak=30.0)
    W, Ne, P = 400, 40, 4
    ramp = np.linspace(0.0, 1.0, Ne)
    paths = [200 + 30 * np.sin(6 * ramp), -20 + 40 * ramp, 390 + 25 * ramp, W + 60 + 5 * ramp, -300 + 1000 * ramp]
    pos = np.stack([np.stack([x, 0.3 * np.sin(5 * ramp)], axis=-1) for x in paths])  # (5, Ne, 2)
    T = rng.normal(size=(5, Ne, 2, P))
    if not moving_y:
        T[..., 1, :] = 0.0
    img, J = render(pos, kernel, (1, W), 1e-3, tangents=T)
    _, Jp = render(pos, kernel, (1, W), 1e-3, path_jacobian=True)
    want = np.einsum("bnchw,bncp->bphw", Jp, T)
    scale = np.abs(want).max()
    np.testing.assert_allclose(J, want, rtol=1e-12, atol=1e-14 * scale)
    assert not J[3].any() and np.abs(J[[0, 1, 2, 4]]).max(axis=(1, 2, 3)).min() > 0


@pytest.mark.parametrize("mode", ["point", "integrated"])
@pytest.mark.parametrize(
    ("sigma", "shape"),
    [(4.0, (1, 120)), ((2.0, 3.0), (40, 50)), ((1.0, 6.0), (10, 80)), (2.5, (64, 64))],
)
def test_batch_axis_equals_loop(mode, sigma, shape):
    rng = np.random.default_rng(3)
    kernel = GaussianKernel(sigma=sigma, peak=7.0)
    H, W = shape
    batch = (2, 3)
    Ne, P = 11, 2
    pos = rng.uniform([-5, -5], [W + 4, H + 4], size=batch + (Ne, 2))
    T = rng.normal(size=batch + (Ne, 2, P))
    img = render(pos, kernel, shape, 1e-3, mode=mode)
    img_t, J = render(pos, kernel, shape, 1e-3, tangents=T, mode=mode)
    img_p, Jp = render(pos, kernel, shape, 1e-3, path_jacobian=True, mode=mode)
    assert img.shape == batch + (H, W)
    assert J.shape == batch + (P, H, W)
    assert Jp.shape == batch + (Ne, 2, H, W)
    for idx in np.ndindex(batch):
        one = render(pos[idx], kernel, shape, 1e-3, mode=mode)
        one_t, J1 = render(pos[idx], kernel, shape, 1e-3, tangents=T[idx], mode=mode)
        _, Jp1 = render(pos[idx], kernel, shape, 1e-3, path_jacobian=True, mode=mode)
        np.testing.assert_allclose(img[idx], one, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(img_t[idx], one, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(img_p[idx], one, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(J[idx], J1, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(Jp[idx], Jp1, rtol=1e-12, atol=1e-15)


def test_batch_axis_full_covariance_equals_loop():
    rng = np.random.default_rng(4)
    kernel = GaussianKernel(sigma=[[5.0, 2.0], [2.0, 3.0]], peak=3.0)
    shape = (25, 35)
    pos = rng.uniform([-5, -5], [39, 29], size=(4, 9, 2))
    img = render(pos, kernel, shape)
    dense = render_dense(pos, kernel, shape)
    for b in range(4):
        np.testing.assert_allclose(img[b], render(pos[b], kernel, shape), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(img, dense, rtol=0, atol=1e-9 * dense.max())


@pytest.mark.parametrize("sigma", [2.0, 3.5, (2.0, 6.0), 10.0])
def test_integrated_total_flux_matches_point_mode(sigma):
    kernel = GaussianKernel(sigma=sigma, peak=1000.0)
    shape = (120, 140)
    rng = np.random.default_rng(1)
    pos = rng.uniform([55, 50], [85, 70], size=(25, 2))  # well inside the sensor
    point = render(pos, kernel, shape, 1e-3)
    integ = render(pos, kernel, shape, 1e-3, mode="integrated")
    np.testing.assert_allclose(integ.sum(), point.sum(), rtol=1e-6)
    # both equal the continuous flux Ne Tf a 2 pi sx sy
    sx, sy = kernel.std
    flux = 25 * 1e-3 * 1000.0 * 2 * np.pi * sx * sy
    np.testing.assert_allclose(point.sum(), flux, rtol=1e-6)
    # and the integrated image is a blurred (lower peak) version of the point image
    assert integ.max() <= point.max() * (1 + 1e-12)


@pytest.mark.parametrize("sigma", [(0.7, 1.3), 2.0])
def test_integrated_mode_is_pixel_average(sigma):
    """Integrated mode = the kernel averaged over each unit pixel (midpoint rule, 40 x 40)."""
    kernel = GaussianKernel(sigma=sigma, peak=1.0)
    shape = (12, 20)
    pos = np.array([[7.3, 5.6], [10.2, 4.1], [-0.4, 11.8]])
    integ = render(pos, kernel, shape, mode="integrated")
    n = 40
    offsets = (np.arange(n) + 0.5) / n - 0.5
    acc = np.zeros(shape)
    for ox in offsets:
        for oy in offsets:
            acc += render_dense(pos - np.array([ox, oy]), kernel, shape)
    acc /= n * n
    np.testing.assert_allclose(integ, acc, rtol=0, atol=2e-4 * integ.max())


def test_integrated_row_sensor_flux():
    kernel = GaussianKernel(sigma=4.0, peak=1.0)
    pos = np.array([[40.3, 0.0], [55.7, 0.0]])
    point = render(pos, kernel, (1, 100))
    integ = render(pos, kernel, (1, 100), mode="integrated")
    # along the row both sum to a sqrt(2 pi) s per step; across it the pixel row centre is sampled
    # (point) or integrated over [-1/2, 1/2] and rescaled (integrated): nearly equal for s = 4
    np.testing.assert_allclose(integ.sum(), point.sum(), rtol=1e-2)


def test_integrated_mode_with_correlated_covariance_raises():
    kernel = GaussianKernel(sigma=[[4.0, 1.0], [1.0, 2.0]])
    with pytest.raises(ValueError, match="integrated"):
        render(np.zeros((3, 2)), kernel, (10, 10), mode="integrated")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_positions_raise(bad):
    pos = np.full((4, 2), 5.0)
    pos[2, 1] = bad
    with pytest.raises(ValueError, match="positions"):
        render(pos, GaussianKernel(sigma=2.0), (10, 10))
    with pytest.raises(ValueError, match="positions"):
        render_dense(pos, GaussianKernel(sigma=2.0), (10, 10))


@pytest.mark.parametrize("pos", [np.zeros(2), np.zeros((3, 3)), np.zeros((3, 1))])
def test_bad_position_shape_raises(pos):
    with pytest.raises(ValueError, match="positions"):
        render(pos, GaussianKernel(sigma=2.0), (10, 10))


def test_bad_arguments_raise():
    k = GaussianKernel(sigma=2.0)
    pos = np.zeros((3, 2))
    with pytest.raises(ValueError, match="shape"):
        render(pos, k, (0, 10))
    with pytest.raises(ValueError, match="shape"):
        render(pos, k, (10,))
    with pytest.raises(ValueError, match="mode"):
        render(pos, k, (10, 10), mode="area")
    with pytest.raises(ValueError, match="tangents"):
        render(pos, k, (10, 10), tangents=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="tangents"):
        render(pos, k, (10, 10), tangents=np.zeros((4, 2, 1)))
    with pytest.raises(ValueError, match="path_jacobian"):
        render(pos, k, (10, 10), tangents=np.zeros((3, 2, 1)), path_jacobian=True)


def test_render_is_linear_in_peak_and_tf():
    rng = np.random.default_rng(0)
    pos = rng.uniform(0, 30, size=(10, 2))
    a = render(pos, GaussianKernel(sigma=2.0, peak=1.0), (30, 30), 1.0)
    b = render(pos, GaussianKernel(sigma=2.0, peak=300.0), (30, 30), 1e-3)
    np.testing.assert_allclose(b, 0.3 * a, rtol=1e-12, atol=1e-300)


def test_kernel_centre_is_ignored():
    pos = np.array([[10.0, 4.0], [12.5, 5.0]])
    a = render(pos, GaussianKernel(sigma=2.0, center=(0.0, 0.0)), (10, 30))
    b = render(pos, GaussianKernel(sigma=2.0, center=(20.0, 3.0)), (10, 30))
    np.testing.assert_array_equal(a, b)


def test_pixel_convention_column_is_eta_x():
    """A spot at eta = (c, r) = (7, 2) peaks at image[2, 7]."""
    img = render(np.array([[7.0, 2.0]]), GaussianKernel(sigma=1.0, peak=1.0), (5, 12))
    assert np.unravel_index(np.argmax(img), img.shape) == (2, 7)
    assert img[2, 7] == pytest.approx(1.0)


def test_reproduces_test_vector(vectors):
    v = vectors
    Ne = int(v["exposure_steps"])
    shape = tuple(int(s) for s in v["shape"])
    kernel = GaussianKernel(sigma=float(v["sigma"]), peak=float(v["peak"]), center=v["center"])
    pos = np.zeros((Ne, 2))
    pos[:, 0] = v["center"][0] + v["outputs"][:Ne]
    pos[:, 1] = v["center"][1]
    img = render(pos, kernel, shape, float(v["tf"]))
    assert img.shape == v["image"].shape == (1, 1600)
    np.testing.assert_allclose(img, v["image"], rtol=0, atol=1e-9 * v["image"].max())
    dense = render_dense(pos, kernel, shape, float(v["tf"]))
    np.testing.assert_allclose(dense, v["image"], rtol=0, atol=1e-9 * v["image"].max())
    np.testing.assert_allclose(image_moment(v["image"], 1), v["first_moment"], rtol=1e-12)
    np.testing.assert_allclose(image_moment(img, 1), v["first_moment"], rtol=1e-10)


# --- argument checks: the project's rule (wrong kind: InvalidInputError, out of range: ValueError) -


@pytest.mark.parametrize(
    ("kwargs", "exc", "match"),
    [
        ({"kernel": "k"}, InvalidInputError, "kernel"),
        ({"kernel": None}, InvalidInputError, "kernel"),
        ({"tol": 0}, ValueError, "tol"),
        ({"tol": -1}, ValueError, "tol"),
        ({"tol": 1.0}, ValueError, "tol"),
        ({"tol": float("nan")}, ValueError, "tol"),
        ({"tol": "x"}, InvalidInputError, "tol"),
        ({"tangents": "x"}, InvalidInputError, "tangents"),
        ({"tangents": np.full((3, 2, 1), 1j)}, InvalidInputError, "tangents"),
        ({"tangents": np.full((3, 2, 1), np.nan)}, ValueError, "tangents"),
        ({"tangents": np.full((3, 2, 1), 1e306)}, ValueError, "tangents"),
        ({"tf": -1}, ValueError, "tf"),
        ({"tf": 0}, ValueError, "tf"),
        ({"tf": float("inf")}, ValueError, "tf"),
        ({"tf": 1e305}, ValueError, "tf"),
        ({"tf": "1"}, InvalidInputError, "tf"),
        ({"tf": True}, InvalidInputError, "tf"),
        ({"shape": (1.5, 10)}, InvalidInputError, "shape"),
        ({"shape": (True, 10)}, InvalidInputError, "shape"),
        ({"shape": "ab"}, InvalidInputError, "shape"),
        ({"shape": 10}, InvalidInputError, "shape"),
        ({"shape": (10, 10, 1)}, ValueError, "shape"),
        ({"shape": (-1, 10)}, ValueError, "shape"),
        ({"shape": (2**14, 2**13)}, ValueError, "shape"),
        ({"mode": 1}, InvalidInputError, "mode"),
        ({"mode": ["point"]}, InvalidInputError, "mode"),
        ({"mode": "area"}, ValueError, "mode"),
        ({"path_jacobian": "yes"}, InvalidInputError, "path_jacobian"),
        ({"positions": "x"}, InvalidInputError, "positions"),
        ({"positions": np.full((3, 2), 1j)}, InvalidInputError, "positions"),
        ({"positions": [[0.0, True]] * 3}, InvalidInputError, "positions"),
    ],
)
def test_render_rejects_bad_arguments_naming_them(kwargs, exc, match):
    args = {"positions": np.zeros((3, 2)), "kernel": GaussianKernel(sigma=2.0), "shape": (10, 10)}
    args.update(kwargs)
    positions, kernel, shape = args.pop("positions"), args.pop("kernel"), args.pop("shape")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no numpy warning on the way either
        with pytest.raises(exc, match=match):
            render(positions, kernel, shape, **args)


def test_render_row_sensor_with_a_string_kernel_is_invalid_input():
    with pytest.raises(InvalidInputError, match="kernel"):
        render(np.zeros((3, 2)), "k", (1, 1600))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"kernel": "k"}, "kernel"), ({"tf": -1.0}, "tf"), ({"shape": (0, 3)}, "shape"), ({"tf": 1e305}, "tf")],
)
def test_render_dense_checks_like_render(kwargs, match):
    args = {"kernel": GaussianKernel(sigma=2.0), "shape": (10, 10), "tf": 1.0}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        render_dense(np.zeros((3, 2)), args["kernel"], args["shape"], args["tf"])


def test_render_accepts_numpy_scalars_and_list_shapes():
    k = GaussianKernel(sigma=2.0)
    pos = np.full((3, 2), 4.0)
    want = render(pos, k, (10, 10), 1e-3)
    got = render(pos.tolist(), k, [np.int64(10), 10], np.float32(1e-3), tol=np.float64(1e-11))
    np.testing.assert_allclose(got, want, rtol=1e-6)
    assert np.all(np.isfinite(render(pos, k, (10, 10), 1e300 / k.peak / 10)))  # large but finite


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    sigma=st.floats(0.3, 60.0),
    width=st.integers(1, 4000),
    far=st.booleans(),
)
@example(seed=2, sigma=0.375, width=10, far=False)  # a narrow kernel (once factorized: 70 ulps off)
def test_the_factorized_gaussian_window_equals_the_direct_exponentials(seed, sigma, width, far):
    """A point-sampled window's profile from two short tables of exponentials: each value as
    precise as exp(-d^2 / 2 s^2) itself (whose argument's rounding gives a relative error of
    about |argument| ulps), far-off (clipped) spots included."""
    from blur_env.rendering import _axis_window, _gaussian_window, truncation_radius

    rng = np.random.default_rng(seed)
    span = 1e7 if far else 2.0 * width
    p = rng.uniform(-span, width + span, size=(3, 17))
    idx, pad = _axis_window(p, sigma, width, truncation_radius(17, 1e-11))
    if not pad:  # the window is the whole sensor: the direct path
        return
    d = idx - p[..., None]
    v, dv = _gaussian_window(idx, p, sigma, True)
    x = 0.5 * d * d / sigma**2
    ref = np.exp(-x)
    tol = 1e-15 * (4.0 + x)  # relative
    assert np.all(np.abs(v - ref) <= tol * ref + 1e-300)
    assert np.all(np.abs(dv - d / sigma**2 * ref) <= 2 * tol * np.abs(d / sigma**2 * ref) + 1e-300)


@pytest.mark.parametrize("shape", [(1, 400), (40, 48)])
def test_scratch_buffers_never_leak_into_results(shape):
    """The renderer keeps its large temporaries in per-thread scratch buffers: what it
    returns owns its memory (a later call, of another size or from another thread, leaves
    earlier results as they were), and threads rendering at once give the serial results."""
    import threading

    from blur_env.rendering import _scratch

    rng = np.random.default_rng(3)
    k = GaussianKernel(sigma=6.0, peak=1000.0, center=np.zeros(2))
    H, W = shape

    def scene(B, Ne):
        p = np.stack([rng.uniform(0, W, (B, 1)) + np.cumsum(rng.normal(0, 2, (B, Ne)), 1),
                      rng.uniform(0, H, (B, 1)) + np.cumsum(rng.normal(0, 1, (B, Ne)), 1) * (H > 1)], -1)
        return p, rng.normal(size=(B, Ne, 2, 3))

    scenes = [scene(B, Ne) for B, Ne in [(3, 40), (1, 90), (4, 25), (2, 60)]]
    first = [render(p, k, shape, 0.01, tangents=T) for p, T in scenes]
    keep = [(im.copy(), J.copy()) for im, J in first]
    again = [render(p, k, shape, 0.01, tangents=T) for p, T in reversed(scenes)][::-1]
    for (im, J), (im0, J0), (im2, J2) in zip(first, keep, again):
        assert not any(np.shares_memory(a, b) for a in (im, J) for b in (im2, J2))
        np.testing.assert_array_equal(im, im0)
        np.testing.assert_array_equal(J, J0)
        np.testing.assert_array_equal(im2, im0)
        np.testing.assert_array_equal(J2, J0)
    results = {}

    def work(i):
        results[i] = [render(p, k, shape, 0.01, tangents=T) for p, T in scenes * 5]

    threads = [threading.Thread(target=work, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in range(3):
        for (im, J), (im0, J0) in zip(results[i], keep * 5):
            np.testing.assert_array_equal(im, im0)
            np.testing.assert_array_equal(J, J0)
    assert _scratch("test", (10**7,)).size == 10**7  # beyond the cap: a fresh array, not kept


def test_kernel_jacobian_of_the_gaussian_is_the_derivative_in_its_scale():
    """K = d image / d (log f, log sx, log sy) of kernel.scaled: full and diagonal covariances."""
    for kern, shape, modes in [
        (GaussianKernel((2.0, 3.0), 100.0, (20.0, 15.0)), (30, 40), ("point", "integrated")),
        (GaussianKernel(((4.0, 1.0), (1.0, 2.0)), 100.0, (20.0, 15.0)), (30, 40), ("point",)),
        (GaussianKernel(15.0, 100.0, (800.0, 0.0)), (1, 1600), ("point", "integrated")),
    ]:
        pos = kern.center + np.random.default_rng(0).normal(0.0, 1.0, (5, 2))
        for mode in modes:
            img, K = render(pos, kern, shape, 0.01, mode=mode, kernel_jacobian=True)
            assert np.array_equal(img, render(pos, kern, shape, 0.01, mode=mode)) and np.array_equal(K[0], img)
            h = 1e-5
            for j, (f, s) in enumerate([((np.exp(h), 1.0), (1.0, 1.0)), ((1.0, 1.0), (np.exp(h), 1.0)),
                                        ((1.0, 1.0), (1.0, np.exp(h)))]):
                plus = render(pos, kern.scaled(f[0], s), shape, 0.01, mode=mode)
                minus = render(pos, kern.scaled(1 / f[0], (1 / s[0], 1 / s[1])), shape, 0.01, mode=mode)
                assert np.allclose(K[j], (plus - minus) / (2 * h), rtol=0, atol=1e-6 * np.max(np.abs(K[j])) + 1e-12)


def test_kernel_jacobian_and_render_dense_arguments():
    with pytest.raises(InvalidInputError, match="kernel_jacobian"):
        render(np.zeros((1, 2)), GaussianKernel(1.0, 1.0, (0.0, 0.0)), (3, 3), kernel_jacobian="yes")
    from blur_env import SampledKernel

    with pytest.raises(InvalidInputError, match="GaussianKernel"):
        render_dense(np.zeros((1, 2)), SampledKernel(np.ones((3, 3)), center=(0.0, 0.0)), (3, 3))
