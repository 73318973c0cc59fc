"""Camera: validation, the expected frame, noise, stray light (eq. 34)."""

from __future__ import annotations

import numpy as np
import pytest

from blur_env import Camera, GaussianKernel, StrayLight, render


def _noiseless(**kw) -> Camera:
    return Camera(**{"read_noise": 0.0, "gain": None, "bits": None, "background": 0.0, **kw})


def test_defaults_are_the_papers_row_sensor():
    c = Camera()
    assert c.shape == (1, 1600)
    np.testing.assert_array_equal(c.kernel.center, [800.0, 0.0])
    np.testing.assert_allclose(c.kernel.std, [15.0, 15.0])
    assert c.saturation == 4095.0
    np.testing.assert_array_equal(c.stray_image, np.zeros((1, 1600)))


@pytest.mark.parametrize("shape", [(0, 10), (1, 0), (-1, 5)])
def test_empty_shape_raises(shape):
    with pytest.raises(ValueError, match=r"Camera\.shape"):
        Camera(shape=shape, kernel=GaussianKernel(center=(0.0, 0.0)))


@pytest.mark.parametrize("shape", [(5,), (1, 2, 3), "ab", None])
def test_malformed_shape_raises(shape):
    with pytest.raises(ValueError, match=r"Camera\.shape"):
        Camera(shape=shape)


@pytest.mark.parametrize(
    "center", [(1600.0, 0.0), (-0.6, 0.0), (800.0, 0.6), (800.0, -1.0), (2000.0, 5.0)]
)
def test_kernel_centre_off_sensor_raises(center):
    with pytest.raises(ValueError, match=r"Camera\.kernel\.center"):
        Camera(shape=(1, 1600), kernel=GaussianKernel(center=center))


def test_kernel_centre_on_the_edge_is_allowed():
    Camera(shape=(1, 1600), kernel=GaussianKernel(center=(-0.5, 0.5)))
    Camera(shape=(10, 20), kernel=GaussianKernel(center=(19.5, 9.5)))


@pytest.mark.parametrize(
    "sigma",
    [0.0, -1.0, (2.0, 0.0), (-1.0, 3.0), [[1.0, 2.0], [2.0, 1.0]], [[0.0, 0.0], [0.0, 1.0]],
     float("nan")],
)
def test_bad_sigma_raises_through_kernel(sigma):
    with pytest.raises(ValueError, match=r"GaussianKernel\.sigma"):
        GaussianKernel(sigma=sigma)


def test_asymmetric_or_misshaped_sigma_raises():
    with pytest.raises(ValueError, match=r"GaussianKernel\.sigma"):
        GaussianKernel(sigma=[[1.0, 0.5], [0.4, 1.0]])
    with pytest.raises(ValueError, match=r"GaussianKernel\.sigma"):
        GaussianKernel(sigma=[1.0, 2.0, 3.0])


@pytest.mark.parametrize("peak", [0.0, -1.0, float("inf")])
def test_bad_peak_raises(peak):
    with pytest.raises(ValueError, match=r"GaussianKernel\.peak"):
        GaussianKernel(peak=peak)


@pytest.mark.parametrize("value", [-1.0, float("nan"), float("inf")])
@pytest.mark.parametrize("field", ["read_noise", "background"])
def test_negative_or_non_finite_levels_raise(field, value):
    with pytest.raises(ValueError, match=rf"Camera\.{field}"):
        Camera(**{field: value})


@pytest.mark.parametrize("gain", [0, 0.0, -2.0, float("nan")])
def test_bad_gain_raises(gain):
    with pytest.raises(ValueError, match=r"Camera\.gain"):
        Camera(gain=gain)


@pytest.mark.parametrize("bits", [0, -8, 33])
def test_bad_bits_raise_value_error(bits):
    with pytest.raises(ValueError, match=r"Camera\.bits"):
        Camera(bits=bits)


@pytest.mark.parametrize("bits", [12.0, True, "12"])
def test_non_integer_bits_raise(bits):
    with pytest.raises((TypeError, ValueError), match=r"Camera\.bits"):
        Camera(bits=bits)


def test_bad_kernel_stray_light_and_mode_raise():
    with pytest.raises(TypeError, match=r"Camera\.kernel"):
        Camera(kernel=15.0)
    with pytest.raises(TypeError, match=r"Camera\.stray_light"):
        Camera(stray_light=50.0)
    with pytest.raises(ValueError, match=r"Camera\.mode"):
        Camera(mode="area")
    with pytest.raises(ValueError, match=r"Camera\.mode"):
        Camera(
            shape=(20, 20),
            mode="integrated",
            kernel=GaussianKernel(sigma=[[2.0, 0.5], [0.5, 2.0]], center=(10, 10)),
        )


@pytest.mark.parametrize("mode", ["point", "integrated"])
def test_expected_is_background_plus_render_plus_stray_light(mode):
    kernel = GaussianKernel(sigma=(3.0, 2.0), peak=2e4, center=(30.0, 12.0))
    stray = StrayLight(peak=40.0, center=(0.0, 5.0), sigma=(25.0, 10.0))
    cam = Camera(shape=(24, 64), kernel=kernel, background=17.0, stray_light=stray, mode=mode)
    rng = np.random.default_rng(0)
    y = rng.normal(scale=4.0, size=(30, 2))
    tf = 1e-3
    pos = kernel.center + y
    want = render(pos, kernel, (24, 64), tf, mode=mode) + 17.0 + stray.image((24, 64))
    np.testing.assert_allclose(cam.expected(y, tf), want, rtol=1e-14, atol=1e-12)
    np.testing.assert_allclose(cam.stray_image, stray.image((24, 64)))


def test_one_axis_outputs_move_along_eta_x():
    cam = Camera()
    y = np.array([[-3.0], [7.5]])
    pos = cam.positions(y)
    np.testing.assert_array_equal(pos, [[797.0, 0.0], [807.5, 0.0]])
    want = render(pos, cam.kernel, cam.shape, 1e-3) + cam.background
    np.testing.assert_allclose(cam.expected(y, 1e-3), want, rtol=1e-14)


def test_positions_batch_and_two_axes():
    cam = Camera(shape=(50, 60), kernel=GaussianKernel(sigma=2.0, center=(30.0, 25.0)))
    y = np.arange(24, dtype=float).reshape(3, 4, 2)
    pos = cam.positions(y)
    assert pos.shape == (3, 4, 2)
    np.testing.assert_array_equal(pos, y + np.array([30.0, 25.0]))


def test_capture_noise_statistics():
    kernel = GaussianKernel(sigma=5.0, peak=1e5, center=(50.0, 0.0))
    cam = Camera(shape=(1, 100), kernel=kernel, read_noise=3.0, gain=2.0, background=20.0,
                 bits=None)
    y = np.zeros((10, 1))
    E = cam.expected(y, 1e-3)
    model_var = E / 2.0 + 9.0  # Poisson in electrons (gain 2) plus read noise 3
    rng = np.random.default_rng(11)
    draws = np.stack([cam.capture(y, 1e-3, rng) for _ in range(4000)])
    np.testing.assert_allclose(draws.mean(axis=0), E, rtol=0.01)
    np.testing.assert_allclose(draws.var(axis=0), model_var, rtol=0.12)
    z = (draws - E) / np.sqrt(model_var)
    assert abs(z.mean()) < 0.01
    assert z.var() == pytest.approx(1.0, rel=0.02)


def test_capture_with_adc_saturates_and_rounds():
    kernel = GaussianKernel(sigma=5.0, peak=1e7, center=(50.0, 0.0))  # saturates at the centre
    cam = Camera(shape=(1, 100), kernel=kernel, bits=10)
    img = cam.capture(np.zeros((10, 1)), 1e-3, np.random.default_rng(0))
    assert img.max() == 1023.0 == cam.saturation
    assert img.min() >= 0.0
    np.testing.assert_array_equal(img, np.round(img))


def test_noiseless_capture_equals_expected():
    cam = _noiseless()
    y = np.linspace(-50, 50, 100)[:, None]
    np.testing.assert_array_equal(cam.capture(y, 1e-3, np.random.default_rng(0)),
                                  cam.expected(y, 1e-3))


def test_same_seed_same_image():
    cam = Camera()
    y = np.linspace(-50, 50, 100)[:, None]
    a = cam.capture(y, 1e-3, np.random.default_rng(5))
    b = cam.capture(y, 1e-3, np.random.default_rng(5))
    c = cam.capture(y, 1e-3, np.random.default_rng(6))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_on_sensor():
    cam = Camera(shape=(10, 20), kernel=GaussianKernel(sigma=1.0, center=(5.0, 5.0)))
    y = np.array([[0.0, 0.0], [14.5, 4.5], [14.6, 0.0], [-5.5, -5.5], [0.0, -5.6]])
    np.testing.assert_array_equal(cam.on_sensor(y), [True, True, False, True, False])


@pytest.mark.parametrize(
    "sigma", [100.0, (30.0, 7.0), [[400.0, 30.0], [30.0, 16.0]]], ids=["scalar", "pair", "full"]
)
def test_stray_light_image_formula(sigma):
    s = StrayLight(peak=123.0, center=(3.5, -2.0), sigma=sigma)
    H, W = 9, 40
    img = s.image((H, W))
    assert img.shape == (H, W)
    P = np.linalg.inv(s.cov)
    for r in range(H):
        for c in range(W):
            d = np.array([c - 3.5, r + 2.0])
            np.testing.assert_allclose(img[r, c], 123.0 * np.exp(-0.5 * d @ P @ d), rtol=1e-12)


def test_stray_light_defaults_and_validation():
    s = StrayLight()
    assert s.peak == 50.0
    np.testing.assert_array_equal(s.center, [0.0, 0.0])
    np.testing.assert_allclose(s.std, [100.0, 100.0])
    assert s.image((1, 10))[0, 0] == pytest.approx(50.0)
    with pytest.raises(ValueError, match=r"StrayLight\.peak"):
        StrayLight(peak=0.0)
    with pytest.raises(ValueError, match=r"StrayLight\.sigma"):
        StrayLight(sigma=-1.0)
    with pytest.raises(ValueError, match=r"StrayLight\.center"):
        StrayLight(center=(0.0, np.nan))
    with pytest.raises(ValueError, match=r"StrayLight\.center"):
        StrayLight(center=(0.0, 1.0, 2.0))
