"""Camera: validation, the expected frame, noise, stray light (eq. 34)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blur_env import Camera, GaussianKernel, InvalidInputError, StrayLight, ramp, render, ring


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


# stray light that is not one Gaussian: several StrayLight, a static (H, W) array -----------------


@pytest.mark.parametrize("container", [list, tuple])
def test_two_stray_lights_add_their_images(container):
    a = StrayLight(peak=40.0, center=(0.0, 5.0), sigma=(25.0, 10.0))
    b = StrayLight(peak=15.0, center=(60.0, 20.0), sigma=[[30.0, 4.0], [4.0, 9.0]])
    cam = _noiseless(shape=(24, 64), kernel=GaussianKernel(2.0, 2e4, (30.0, 12.0)), background=7.0,
                     stray_light=container([a, b]))
    assert cam.stray_light == (a, b)
    assert isinstance(cam.stray_light, tuple)
    want = a.image((24, 64)) + b.image((24, 64))
    np.testing.assert_allclose(cam.stray_image, want, rtol=1e-14)
    np.testing.assert_allclose(cam.baseline, 7.0 + want, rtol=1e-14)
    assert not cam.stray_image.flags.writeable


def test_one_element_sequence_equals_the_stray_light_itself():
    s = StrayLight(peak=80.0, center=(10.0, 0.0), sigma=50.0)
    np.testing.assert_array_equal(Camera(stray_light=[s]).stray_image, Camera(stray_light=s).stray_image)
    assert Camera(stray_light=s).stray_light is s  # a single StrayLight is kept as is


@pytest.mark.parametrize("mode", ["point", "integrated"])
def test_stray_light_array_is_added_to_expected(mode):
    kernel = GaussianKernel(sigma=(3.0, 2.0), peak=2e4, center=(30.0, 12.0))
    Yd = ramp((24, 64), 5.0, 60.0) + ring((24, 64), (20.0, 10.0), 8.0, 2.0, 30.0)
    cam = Camera(shape=(24, 64), kernel=kernel, background=17.0, stray_light=Yd, mode=mode)
    y = np.random.default_rng(3).normal(scale=4.0, size=(30, 2))
    want = render(kernel.center + y, kernel, (24, 64), 1e-3, mode=mode) + 17.0 + Yd
    np.testing.assert_allclose(cam.expected(y, 1e-3), want, rtol=1e-14, atol=1e-12)
    np.testing.assert_array_equal(cam.stray_image, Yd)
    np.testing.assert_array_equal(cam.baseline, 17.0 + Yd)


def test_stray_light_array_is_a_read_only_float_copy():
    Yd = np.arange(20, dtype=np.int64).reshape(4, 5)
    cam = Camera(shape=(4, 5), kernel=GaussianKernel(1.0, center=(2.0, 2.0)), stray_light=Yd)
    assert cam.stray_light.dtype == np.float64
    assert not cam.stray_light.flags.writeable
    assert not cam.stray_image.flags.writeable
    assert not np.shares_memory(cam.stray_light, Yd)
    Yd[0, 0] = 1000  # the caller's array changes, the camera's does not
    assert cam.stray_light[0, 0] == 0.0 == cam.stray_image[0, 0]
    with pytest.raises(ValueError):
        cam.stray_light[0, 0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        cam.stray_light = None
    # a read-only float input is copied too
    ro = np.ones((4, 5))
    ro.setflags(write=False)
    assert not np.shares_memory(Camera(shape=(4, 5), kernel=cam.kernel, stray_light=ro).stray_light, ro)


def test_stray_light_nested_list_is_an_array():
    rows = [[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]]
    cam = Camera(shape=(2, 3), kernel=GaussianKernel(1.0, center=(1.0, 1.0)), stray_light=rows)
    np.testing.assert_array_equal(cam.stray_image, rows)


def test_all_zero_stray_light_array_is_allowed():
    cam = Camera(stray_light=np.zeros((1, 1600)))
    np.testing.assert_array_equal(cam.baseline, np.full((1, 1600), cam.background))


def test_replace_keeps_or_drops_the_stray_light():
    Yd = ramp((1, 1600), 0.0, 100.0)
    cam = Camera(stray_light=Yd)
    bright = dataclasses.replace(cam, background=200.0)
    np.testing.assert_array_equal(bright.stray_image, Yd)
    assert not bright.stray_light.flags.writeable
    dark = dataclasses.replace(cam, stray_light=None)
    assert dark.stray_light is None
    assert dark.baseline == cam.background
    seq = Camera(stray_light=[StrayLight(), StrayLight(center=(1500.0, 0.0))])
    assert dataclasses.replace(seq, read_noise=1.0).stray_light == seq.stray_light


def _bad(shape=(1, 1600)):
    nan = np.zeros(shape)
    nan[0, 7] = np.nan
    inf = np.zeros(shape)
    inf[0, 3] = np.inf
    neg = np.zeros(shape)
    neg[0, 11] = -0.5
    return {
        "wrong-shape": (np.zeros((2, 1600)), ValueError, r"\(1, 1600\).*\(2, 1600\)"),
        "transposed": (np.zeros((1600, 1)), ValueError, r"\(1600, 1\)"),
        "flat": (np.zeros(1600), ValueError, r"\(1600,\)"),
        "3-d": (np.zeros((1, 1, 1600)), ValueError, r"\(1, 1, 1600\)"),
        "nan": (nan, ValueError, r"finite.*nan.*column 7"),
        "inf": (inf, ValueError, r"finite.*inf.*column 3"),
        "negative": (neg, ValueError, r">= 0.*-0\.5.*column 11"),
        "empty-list": ([], ValueError, r"empty"),
        "empty-tuple": ((), ValueError, r"empty"),
        "mixed-sequence": ([StrayLight(), 5.0], TypeError, r"stray_light\[1\].*5\.0"),
        "mixed-none": ((None, StrayLight()), TypeError, r"stray_light\[0\].*None"),
        "list-of-numbers": ([5.0, 6.0], ValueError, r"shape \(2,\)"),
        "scalar": (50.0, TypeError, r"50\.0.*Camera\.background"),
        "string": ("gauss", TypeError, r"'gauss'"),
        "dict": ({"peak": 50.0}, TypeError, r"peak"),
        "complex": (np.zeros(shape, complex), TypeError, r"complex128"),
        "bool": (np.zeros(shape, bool), TypeError, r"bool"),
        "object": (object(), TypeError, r"object"),
        "ragged": ([[1.0, 2.0], [3.0]], TypeError, r"\[\[1\.0, 2\.0\], \[3\.0\]\]"),
        "kernel": (GaussianKernel(), TypeError, r"GaussianKernel"),
    }


@pytest.mark.parametrize("case", list(_bad()))
def test_bad_stray_light_raises_naming_the_field(case):
    value, exc, detail = _bad()[case]
    with pytest.raises(exc, match=r"Camera\.stray_light") as info:
        Camera(stray_light=value)
    assert info.match(detail)
    if exc is TypeError:
        assert isinstance(info.value, InvalidInputError)


_STRAYS = st.builds(
    StrayLight,
    peak=st.floats(1e-3, 1e4),
    center=st.tuples(st.floats(-50.0, 90.0), st.floats(-20.0, 30.0)),
    sigma=st.one_of(st.floats(0.5, 200.0), st.tuples(st.floats(0.5, 200.0), st.floats(0.5, 200.0))),
)


@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(strays=st.lists(_STRAYS, min_size=1, max_size=3), as_tuple=st.booleans())
def test_stray_image_is_the_sum_of_the_images(strays, as_tuple):
    shape = (6, 40)
    cam = Camera(shape=shape, kernel=GaussianKernel(2.0, center=(20.0, 3.0)),
                 stray_light=tuple(strays) if as_tuple else strays)
    want = np.sum([s.image(shape) for s in strays], axis=0)
    np.testing.assert_allclose(cam.stray_image, want, rtol=1e-12, atol=1e-300)
    assert cam.stray_image.shape == shape
    assert not cam.stray_image.flags.writeable
    assert cam.stray_light == tuple(strays)


# --- the exception rule and the limits that keep frames finite ---------------------------------


@pytest.mark.parametrize("shape", ["ab", None, (5,), (1.5, 2), (True, 3), ("1", "2"), (np.float64(2.0), 3)])
def test_shape_of_the_wrong_kind_raises_invalid_input(shape):
    with pytest.raises(InvalidInputError, match=r"Camera\.shape"):
        Camera(shape=shape)


def test_too_many_pixels_raise_before_allocating():
    with pytest.raises(ValueError, match=r"Camera\.shape must have at most 2\^26"):
        Camera(shape=(10**6, 10**6), kernel=GaussianKernel(center=(0.0, 0.0)))


@pytest.mark.parametrize("mode", [1, None, ["point"], b"point"])
def test_mode_of_the_wrong_kind_raises_invalid_input(mode):
    with pytest.raises(InvalidInputError, match=r"Camera\.mode"):
        Camera(mode=mode)


def test_kernel_of_the_wrong_kind_raises_invalid_input():
    with pytest.raises(InvalidInputError, match=r"Camera\.kernel"):
        Camera(kernel=StrayLight())


@pytest.mark.parametrize("sigma", [1e-200, 1e100, 1e200, (15.0, 1e-200), [[1e200, 0.0], [0.0, 1.0]]])
def test_kernel_sigma_beyond_float_range_raises(sigma):
    with pytest.raises(ValueError, match=r"GaussianKernel\.sigma must be between 1e-09 and 1e\+09 pixels"):
        GaussianKernel(sigma=sigma)


@pytest.mark.parametrize("sigma", [1e-4, (1e7, 15.0)])
def test_kernel_sigma_beyond_the_pixel_range_raises(sigma):
    kernel = GaussianKernel(sigma=sigma)
    with pytest.raises(ValueError, match=r"Camera\.kernel\.sigma"):
        Camera(kernel=kernel)


@pytest.mark.parametrize("sigma", [1e-200, 1e100])
def test_stray_light_sigma_beyond_the_pixel_range_raises(sigma):
    with pytest.raises(ValueError, match=r"StrayLight\.sigma must be between"):
        StrayLight(sigma=sigma)


def test_stray_light_peak_and_array_limits():
    with pytest.raises(ValueError, match=r"Camera\.stray_light\.peak must be at most 1e\+15"):
        Camera(stray_light=StrayLight(peak=1e16))
    with pytest.raises(ValueError, match=r"Camera\.stray_light array must be <= 1e\+15"):
        Camera(stray_light=np.full((1, 1600), 1e300))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"read_noise": 1e308, "gain": None, "bits": None}, r"Camera\.read_noise must be <= 1e\+15"),
        ({"background": 1e39, "bits": None}, r"Camera\.background must be <= 1e\+15"),
        ({"background": 1e20}, r"Camera\.background must be <= 1e\+15"),
        ({"gain": 1e300}, r"Camera\.gain must lie in \[1e-12, 1e\+12\]"),
        ({"gain": 1e-300}, r"Camera\.gain must lie in"),
        ({"background": 1e14, "gain": 100.0}, r"photo-electrons .* Camera\.gain 100 times .*Camera\.background"),
    ],
)
def test_levels_beyond_the_count_limits_raise(kwargs, match):
    with pytest.raises(ValueError, match=match) as info:
        Camera(**kwargs)
    assert not isinstance(info.value, InvalidInputError)


def test_check_exposure_bounds_the_spot():
    cam = Camera(kernel=GaussianKernel(peak=1e22))  # counts per second: fine until exposed
    with pytest.raises(ValueError, match=r"expected counts .*Camera\.kernel\.peak \* Te = 1e\+22 \* 0\.1"):
        cam.check_exposure(0.1)
    cam.check_exposure(1e-8)
    with pytest.raises(ValueError, match="exposure_time"):
        cam.check_exposure(-1.0)


def test_frames_at_the_limits_stay_finite():
    kernel = GaussianKernel(sigma=2.0, peak=9e14 / 0.1, center=(20.0, 0.0))
    cam = Camera(shape=(1, 40), kernel=kernel, background=5e13, gain=1.0, bits=None, read_noise=1e13)
    cam.check_exposure(0.1)
    y = np.zeros((100, 1))
    frame = cam.capture(y, 1e-3, np.random.default_rng(0))
    assert np.all(np.isfinite(frame)) and np.all(np.isfinite(frame.astype(np.float32)))
    assert frame.max() == pytest.approx(9.5e14, rel=0.1)


# --- compare by value, room ----------------------------------------------------------------------


def test_cameras_compare_by_value():
    Yd = ramp((1, 1600), 0.0, 50.0)
    assert Camera() == Camera()
    assert Camera(stray_light=Yd) == Camera(stray_light=Yd.copy())
    assert Camera(stray_light=StrayLight(peak=9.0)) == Camera(stray_light=StrayLight(peak=9.0))
    pair = [StrayLight(), StrayLight(center=(1500.0, 0.0))]
    assert Camera(stray_light=pair) == Camera(stray_light=tuple(StrayLight(**{
        "peak": s.peak, "center": tuple(s.center), "sigma": s.sigma}) for s in pair))
    assert Camera(kernel=GaussianKernel(sigma=15.0)) == Camera(kernel=GaussianKernel(sigma=(15.0, 15.0)))
    for other in [
        Camera(shape=(1, 1601)),
        Camera(kernel=GaussianKernel(peak=1.0)),
        Camera(kernel=GaussianKernel(center=(801.0, 0.0))),
        Camera(read_noise=4.0),
        Camera(gain=None),
        Camera(background=0.0),
        Camera(bits=16),
        Camera(mode="integrated"),
        Camera(stray_light=Yd),
        Camera(stray_light=StrayLight()),
        Camera(stray_light=pair),
    ]:
        assert other != Camera()
    assert Camera(stray_light=Yd) != Camera(stray_light=2 * Yd)
    assert Camera(stray_light=pair) != Camera(stray_light=pair[:1] * 2)
    assert Camera(stray_light=StrayLight()) != Camera(stray_light=[StrayLight()])
    assert Camera() != "camera"
    assert dataclasses.replace(Camera(), read_noise=5.0) == Camera()


def test_cameras_are_unhashable_like_plants():
    with pytest.raises(TypeError):
        hash(Camera())
    assert Camera.__hash__ is None


def test_room_is_the_distance_to_the_nearest_edge_less_the_margin():
    cam = Camera(shape=(50, 200), kernel=GaussianKernel(sigma=(4.0, 2.0), center=(60.0, 30.0)))
    # eta_x: min(60.5, 139.5) = 60.5; eta_y: min(30.5, 19.5) = 19.5
    np.testing.assert_allclose(cam.room(2), [60.5 - 12.0, 19.5 - 6.0])
    np.testing.assert_allclose(cam.room(1), [60.5 - 12.0])
    np.testing.assert_allclose(cam.room(2, margin=0.0), [60.5, 19.5])
    assert Camera(shape=(1, 40), kernel=GaussianKernel(sigma=15.0, center=(20.0, 0.0))).room(1)[0] < 0
    with pytest.raises(ValueError, match="axes"):
        cam.room(3)
    with pytest.raises(InvalidInputError, match="margin"):
        cam.room(1, margin="3")


# --- room's margin, capture's tf and outputs: named, bounded ----------------------------------------


@pytest.mark.parametrize("margin", [1e300, 1e6 * (1 + 1e-9), float("inf")])
def test_room_margin_is_bounded(margin):
    with pytest.raises(ValueError, match="margin"):
        Camera().room(1, margin=margin)


def test_room_largest_margin_is_finite():
    assert np.all(np.isfinite(Camera().room(2, margin=1e6)))


@pytest.mark.parametrize(
    ("kwargs", "tf", "match"),
    [
        ({}, 1e300, "tf=1e\\+300 is too long.*1e\\+15"),  # numpy's Poisson would say "lam value too large"
        ({}, 1e8, "tf=100000000.0 is too long: a pixel's expected photo-electrons"),  # 3e14 counts, x4
        ({"gain": None}, 1e12, "tf=1000000000000.0 is too long: a pixel's expected counts"),
        ({}, -1.0, "tf must be > 0"),
        ({}, 0.0, "tf must be > 0"),
        ({}, float("nan"), "tf must be finite"),
    ],
)
def test_capture_checks_tf_against_the_count_limits(kwargs, tf, match):
    cam = Camera(**kwargs)
    with pytest.raises(ValueError, match=match):
        cam.capture(np.zeros((100, 1)), tf, np.random.default_rng(0))
    with pytest.raises(ValueError, match=match):
        cam.expected(np.zeros((100, 1)), tf)


def test_capture_longest_tf_within_the_limits_is_finite():
    cam = Camera(gain=None, bits=None)
    tf = (1e15 - cam.background) / cam.kernel.peak / 100 * (1 - 1e-9)
    img = cam.capture(np.zeros((100, 1)), tf, np.random.default_rng(0))
    assert np.all(np.isfinite(img))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_outputs_are_named(bad):
    y = np.zeros((100, 1))
    y[7, 0] = bad
    with pytest.raises(ValueError, match="outputs must be finite.*index \\(7, 0\\)"):
        Camera().capture(y, 1e-3, np.random.default_rng(0))
    with pytest.raises(ValueError, match="outputs"):
        Camera().expected(y, 1e-3)


@pytest.mark.parametrize(
    ("y", "exc"), [(np.zeros(1), ValueError), ("x", InvalidInputError), (np.zeros((3, 3)), ValueError)]
)
def test_expected_outputs_shape_and_kind_are_named(y, exc):
    with pytest.raises(exc, match="outputs"):
        Camera().expected(y, 1e-3)


# the axes=2 trap: a row sensor cannot see two axes, and the error says what to use --------


def test_two_axes_on_the_row_sensor_say_how_to_fix_it():
    import gymnasium as gym

    import blur_env  # noqa: F401  (registers TipTiltMirror-v0)

    fix = (r"^axes=2 needs a 2-D sensor, got camera.shape=\(1, 1600\) \(a row sensor\): a two-axis mirror moves "
           r"the spot along eta_x and eta_y, so give a 2-D camera, e.g. camera=Camera\(shape=\(128, 128\), "
           r"kernel=GaussianKernel\(3.0, 30000.0, \(64, 64\)\)\), or start from the two-axis config: "
           r"`blur-env config --axes 2` or examples/configs/two_axis.toml$")
    with pytest.raises(ValueError, match=fix):
        gym.make("TipTiltMirror-v0", axes=2)


def test_the_suggested_two_axis_camera_works():
    """What the message suggests, built and run as written: two axes, a spot on the sensor."""
    import gymnasium as gym

    import blur_env  # noqa: F401

    env = gym.make("TipTiltMirror-v0", axes=2, max_frames=2,
                   camera=Camera(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64, 64))))
    obs, _ = env.reset(seed=0)
    frames = 0
    while frames < 2:
        obs, _, terminated, truncated, info = env.step(np.zeros(2, np.float32))
        frames += bool(info["frame_ready"])
        assert not terminated
    assert obs["image"].shape == (128, 128) and obs["image"].max() > 1000  # the spot is seen
    from pathlib import Path

    from blur_env.config import load_config

    example = Path(__file__).resolve().parents[2] / "examples" / "configs" / "two_axis.toml"
    assert load_config(example)["axes"] == 2


def test_a_large_sensor_without_stray_light_holds_no_image():
    """Its stray-light image is zeros that take no memory (a 2^26-pixel sensor held 512 MiB
    of them): read-only, of the sensor's shape, as before."""
    import tracemalloc

    tracemalloc.start()
    try:
        cam = Camera(shape=(8192, 8192), kernel=GaussianKernel(center=(4096.0, 4096.0)))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 10e6, peak
    assert cam.stray_image.shape == (8192, 8192) and not cam.stray_image.flags.writeable
    assert cam.stray_image[4095, 17] == 0.0 and cam.baseline == cam.background


def test_camera_with_a_sampled_gaussian_frames_the_gaussians():
    from blur_env import SampledKernel

    for mode in ("point", "integrated"):
        g = Camera(mode=mode, read_noise=0.0, gain=None, bits=None)
        s = dataclasses.replace(g, kernel=SampledKernel.from_gaussian(g.kernel))
        assert s != g and s == dataclasses.replace(g, kernel=SampledKernel.from_gaussian(g.kernel))
        y = np.linspace(-20.0, 20.0, 50)[:, None]
        a, b = g.expected(y, 1e-3), s.expected(y, 1e-3)
        assert np.max(np.abs(a - b)) <= 1e-6 * (a.max() - 100.0)
        assert np.allclose(s.room(1), g.room(1), rtol=1e-6)


# stray light that changes from frame to frame (blur_env.stray.Changing) ----------------------

from blur_env import Changing, Linear, Switching, Table  # noqa: E402
from blur_env.noise import apply_noise  # noqa: E402
from blur_env.stray import Ramp, Ring  # noqa: E402

_SQUARE = {"shape": (12, 40), "kernel": GaussianKernel(2.0, 30000.0, (20.0, 6.0))}
_MOVING = Changing(StrayLight(300.0, (5.0, 6.0), (6.0, 3.0)), velocity=(4.0, 0.5), profile=Switching(3.0))


@pytest.mark.parametrize("light, changes", [
    (None, False), (StrayLight(), False), ([StrayLight(), StrayLight(5.0)], False), (Ramp(1.0, 2.0), False),
    (Ring((1.0, 0.0), 2.0, 1.0, 3.0), False), (np.ones((1, 1600)), False),
    (Changing(StrayLight()), True), (Changing(Ramp(1.0, 2.0), profile=Linear(3.0)), True),
])
def test_stray_changes_only_for_a_changing_light(light, changes):
    assert Camera(stray_light=light).stray_changes is changes


def test_a_changing_cameras_stray_image_and_baseline_are_at_t_zero():
    cam = Camera(**_SQUARE, stray_light=_MOVING)
    assert cam.stray_light is _MOVING
    np.testing.assert_array_equal(cam.stray_image, _MOVING.image(cam.shape, 0))
    assert not cam.stray_image.flags.writeable
    np.testing.assert_array_equal(cam.baseline, cam.background + _MOVING.image(cam.shape, 0))
    np.testing.assert_array_equal(cam.stray_frame(), _MOVING.image(cam.shape, 0))
    np.testing.assert_array_equal(cam.stray_frame(4, 99, 7), _MOVING.frame_image(cam.shape, 4, 99, 7))


def test_a_static_lights_frames_are_bit_for_bit_those_of_old():
    cam = Camera(**_SQUARE, stray_light=[StrayLight(50.0, (3.0, 3.0), 5.0), StrayLight(9.0, (30.0, 1.0), 2.0)])
    y = np.random.default_rng(0).normal(0.0, 3.0, (4, 6, 2))
    want = render(cam.positions(y), cam.kernel, cam.shape, 1e-3) + cam.baseline
    for kw in ({}, {"frame": 7}, {"frame": np.arange(4), "first_step": np.arange(4) * 10}):
        np.testing.assert_array_equal(cam.expected(y, 1e-3, **kw), want)
        np.testing.assert_array_equal(cam.capture(y, 1e-3, np.random.default_rng(5), **kw),
                                      apply_noise(want, np.random.default_rng(5), read_noise=cam.read_noise,
                                                  gain=cam.gain, bits=cam.bits))
    assert cam.stray_frame(9, 3, 2) is cam.stray_image


@pytest.mark.parametrize("unit", ["frame", "step"])
def test_a_frames_light_is_that_of_its_index_and_exposure(unit):
    light = dataclasses.replace(_MOVING, unit=unit)
    cam = _noiseless(**_SQUARE, stray_light=light)
    y = np.random.default_rng(1).normal(0.0, 2.0, (6, 2))
    streak = render(cam.positions(y), cam.kernel, cam.shape, 1e-3)
    for j, k0 in ((0, 0), (1, 13), (5, 400), (7, 10**6)):
        light_j = light.frame_image(cam.shape, j, k0, 6)
        np.testing.assert_array_equal(cam.expected(y, 1e-3, frame=j, first_step=k0), streak + (0.0 + light_j))
        np.testing.assert_array_equal(cam.stray_frame(j, k0, 6), light_j)
    # frame 1 of a Switching(3) light is on, frame 2 off (unit "frame"): what the frame shows
    if unit == "frame":
        assert np.max(cam.expected(y, 1e-3, frame=2) - streak) == 0.0
        assert np.max(cam.expected(y, 1e-3, frame=1) - streak) > 100.0


def test_frame_indices_broadcast_over_the_batch():
    cam = Camera(**_SQUARE, stray_light=dataclasses.replace(_MOVING, unit="step"))
    y = np.random.default_rng(2).normal(0.0, 2.0, (2, 3, 5, 2))
    frame = np.array([[0, 1, 2], [3, 1, 0]])
    first = np.array([[0], [40]])  # broadcast along the last batch axis
    out = cam.expected(y, 1e-3, frame=frame, first_step=first)
    assert out.shape == (2, 3) + cam.shape
    for a in range(2):
        for b in range(3):
            np.testing.assert_array_equal(out[a, b], cam.expected(y[a, b], 1e-3, frame=int(frame[a, b]),
                                                                  first_step=int(first[a, 0])))
    rng1, rng2 = np.random.default_rng(3), np.random.default_rng(3)
    np.testing.assert_array_equal(cam.capture(y, 1e-3, rng1, frame=frame, first_step=first),
                                  apply_noise(out, rng2, read_noise=cam.read_noise, gain=cam.gain, bits=cam.bits))


@pytest.mark.parametrize("kw, field, error", [
    ({"frame": -1}, "Camera: frame", ValueError),
    ({"frame": 1.0}, "Camera: frame", InvalidInputError),
    ({"frame": True}, "Camera: frame", InvalidInputError),
    ({"frame": "3"}, "Camera: frame", InvalidInputError),
    ({"frame": np.array([0.5, 1.0])}, "Camera: frame", InvalidInputError),
    ({"frame": np.arange(3)}, "Camera: frame", ValueError),  # the batch is (2,)
    ({"first_step": -4}, "Camera: first_step", ValueError),
    ({"first_step": np.array([2**63 + 5, 0], dtype=np.uint64)}, "Camera: first_step", ValueError),
    ({"first_step": [1, 2, 3]}, "Camera: first_step", ValueError),
])
@pytest.mark.parametrize("light", [None, _MOVING])
def test_bad_frame_indices_are_refused_naming_them(kw, field, error, light):
    cam = Camera(**_SQUARE, stray_light=light)
    with pytest.raises(error) as info:
        cam.expected(np.zeros((2, 4, 2)), 1e-3, **kw)
    assert info.value.field == field
    with pytest.raises(error):
        cam.capture(np.zeros((2, 4, 2)), 1e-3, np.random.default_rng(0), **kw)


def test_stray_frame_refuses_bad_arguments():
    cam = Camera(stray_light=_MOVING)
    for args, field in (((-1,), "frame"), ((0, -1), "first_step"), ((0, 0, 0), "steps"), ((1.5,), "frame")):
        with pytest.raises(ValueError) as info:
            cam.stray_frame(*args)
        assert info.value.field == f"Camera.stray_frame: {field}"


def test_count_limits_use_the_profiles_max_gain_and_the_moving_peak():
    light = StrayLight(1e13, (800.0, 0.0), 50.0)
    Camera(stray_light=Changing(light, profile=Linear(3.0, high=90.0)), gain=None)  # 9e14 + 100: within 1e15
    with pytest.raises(ValueError, match=r"at most 1e\+15") as info:
        Camera(stray_light=Changing(light, profile=Linear(3.0, high=200.0)), gain=None)  # 2e15: the bound itself
    assert info.value.field == "Camera.stray_light"
    with pytest.raises(ValueError, match="expected counts"):  # frame 0 is dark: the gain's largest value counts
        Camera(stray_light=Changing(light, profile=Table([0.0, 99.0])), gain=None).check_exposure(1e9)
    Camera(stray_light=Changing(light, profile=Table([0.0, 1.0])), gain=None).check_exposure(1e9)  # 4e13
    with pytest.raises(ValueError, match="photo-electrons"):  # 4 e/count times 9e14
        Camera(stray_light=Changing(light, profile=Linear(3.0, high=90.0)))
    # a far static light counts its value on the sensor; a moving one may reach the sensor
    far = StrayLight(6e14, (-4000.0, 0.0), 10.0)
    Camera(stray_light=[far, far], gain=None)  # 0 on the sensor
    with pytest.raises(ValueError, match=r"largest value .* at most 1e\+15"):
        Camera(stray_light=Changing((far, far), velocity=(1.0, 0.0)), gain=None)  # 1.2e15
    with pytest.raises(ValueError, match="photo-electrons"):
        Camera(stray_light=Changing(StrayLight(1e12, sigma=5.0), velocity=(3.0, 0.0),
                                    profile=Switching(4.0, low=2.0)), gain=1e3)


def test_a_changing_cameras_gaussians_are_checked_as_a_static_ones():
    with pytest.raises(ValueError) as info:
        Camera(stray_light=Changing(StrayLight(5.0, sigma=1e-5)))
    assert info.value.field == "Camera.stray_light.light.sigma"
    with pytest.raises(ValueError) as info:
        Camera(stray_light=Changing((StrayLight(5.0), StrayLight(2e15))))
    assert info.value.field == "Camera.stray_light.light[1].peak"


def test_cameras_with_changing_light_compare_by_value():
    a = Camera(stray_light=Changing(StrayLight(10.0, (3.0, 0.0), 4.0), velocity=(1.0, 0.0)))
    b = Camera(stray_light=Changing(StrayLight(10.0, [3, 0], 4), velocity=[1, 0]))
    assert a == b and a != Camera(stray_light=StrayLight(10.0, (3.0, 0.0), 4.0))
    assert a != dataclasses.replace(b, stray_light=Changing(StrayLight(10.0, (3.0, 0.0), 4.0), velocity=(2.0, 0.0)))
    assert dataclasses.replace(a, read_noise=1.0).stray_light == a.stray_light
