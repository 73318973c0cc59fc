"""Stray-light patterns (blur_env.stray): ramp and ring against their formulas, validation; Ramp and Ring
as values (equality, round trips, the images they build, a Camera holding them)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import blur_env
from blur_env import Camera, GaussianKernel, InvalidInputError, StrayLight, ramp, ring
from blur_env.errors import InvalidValueError
from blur_env.stray import PATTERNS, Ramp, Ring, StrayPattern


def test_helpers_are_exported():
    assert blur_env.ramp is blur_env.stray.ramp
    assert blur_env.ring is blur_env.stray.ring
    assert {"ramp", "ring"} <= set(blur_env.__all__)


@pytest.mark.parametrize("low, high", [(0.0, 100.0), (80.0, 10.0), (25.0, 25.0)])
def test_ramp_along_columns_matches_the_formula(low, high):
    H, W = 3, 9
    img = ramp((H, W), low, high)
    assert img.shape == (H, W) and img.dtype == np.float64
    for r in range(H):
        for c in range(W):
            assert img[r, c] == pytest.approx(low + (high - low) * c / (W - 1), rel=1e-14, abs=1e-12)
    assert img[0, 0] == low and img[0, -1] == pytest.approx(high, rel=1e-14)


def test_ramp_along_rows_matches_the_formula():
    H, W = 6, 4
    img = ramp((H, W), 10.0, 40.0, axis=0)
    want = 10.0 + 30.0 * np.arange(H)[:, None] / (H - 1) * np.ones((1, W))
    np.testing.assert_allclose(img, want, rtol=1e-14)


def test_ramp_of_one_pixel_along_the_axis_is_low():
    np.testing.assert_array_equal(ramp((1, 5), 7.0, 9.0, axis=0), np.full((1, 5), 7.0))
    np.testing.assert_array_equal(ramp((4, 1), 7.0, 9.0), np.full((4, 1), 7.0))


def test_ramp_mean_is_the_midpoint_and_the_array_is_fresh():
    a = ramp((1, 1600), 0.0, 200.0)
    assert a.mean() == pytest.approx(100.0, rel=1e-12)
    assert a.flags.writeable and a.flags.c_contiguous
    a[0, 0] = 5.0
    assert ramp((1, 1600), 0.0, 200.0)[0, 0] == 0.0


@pytest.mark.parametrize(
    "center, radius, width, peak",
    [((20.0, 4.0), 6.0, 1.5, 30.0), ((-3.0, 10.0), 12.0, 4.0, 5.0), ((7.3, 2.2), 0.0, 2.0, 1.0)],
)
def test_ring_matches_the_formula(center, radius, width, peak):
    H, W = 9, 30
    img = ring((H, W), center, radius, width, peak)
    assert img.shape == (H, W) and img.dtype == np.float64
    for r in range(H):
        for c in range(W):
            dist = math.hypot(c - center[0], r - center[1])
            want = peak * math.exp(-0.5 * ((dist - radius) / width) ** 2)
            assert img[r, c] == pytest.approx(want, rel=1e-12, abs=1e-300)


def test_ring_on_a_row_sensor_is_two_bumps():
    img = ring((1, 200), (100.0, 0.0), 40.0, 3.0, 50.0)[0]
    assert img[60] == pytest.approx(50.0) and img[140] == pytest.approx(50.0)
    assert img[100] < 1e-30  # the centre is dark
    peaks = [i for i in range(1, 199) if img[i] > img[i - 1] and img[i] > img[i + 1]]
    assert peaks == [60, 140]


def test_ring_of_radius_zero_is_a_round_stray_light():
    shape = (12, 25)
    np.testing.assert_allclose(
        ring(shape, (10.0, 5.0), 0.0, 4.0, 60.0),
        StrayLight(peak=60.0, center=(10.0, 5.0), sigma=4.0).image(shape),
        rtol=1e-12,
    )


def test_helpers_feed_the_camera():
    shape = (16, 32)
    Yd = ramp(shape, 0.0, 20.0) + ring(shape, (16.0, 8.0), 5.0, 1.0, 40.0)
    cam = Camera(shape=shape, kernel=GaussianKernel(2.0, center=(16.0, 8.0)), stray_light=Yd)
    np.testing.assert_array_equal(cam.stray_image, Yd)


@pytest.mark.parametrize("shape", [(0, 5), (3, -1)])
def test_empty_shape_raises(shape):
    with pytest.raises(ValueError, match="ramp: shape"):
        ramp(shape, 0.0, 1.0)
    with pytest.raises(ValueError, match="ring: shape"):
        ring(shape, (0.0, 0.0), 1.0, 1.0, 1.0)


@pytest.mark.parametrize("shape", [(5,), (1, 2, 3), "ab", None, (1.0, 5), (True, 5)])
def test_malformed_shape_raises(shape):
    with pytest.raises(InvalidInputError, match="ramp: shape"):
        ramp(shape, 0.0, 1.0)
    with pytest.raises(InvalidInputError, match="ring: shape"):
        ring(shape, (0.0, 0.0), 1.0, 1.0, 1.0)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"low": -1.0}, "low"),
        ({"high": -1.0}, "high"),
        ({"low": math.nan}, "low"),
        ({"high": math.inf}, "high"),
        ({"low": "a"}, "low"),
        ({"axis": 2}, "axis"),
        ({"axis": -1}, "axis"),
        ({"axis": 1.0}, "axis"),
        ({"axis": True}, "axis"),
    ],
)
def test_bad_ramp_arguments_raise_naming_them(kwargs, field):
    args = {"low": 0.0, "high": 1.0, **kwargs}
    with pytest.raises(ValueError, match=f"ramp: {field}"):
        ramp((2, 3), **args)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"center": (1.0,)}, "center"),
        ({"center": (1.0, math.nan)}, "center"),
        ({"center": "ab"}, "center"),
        ({"radius": -1.0}, "radius"),
        ({"radius": math.inf}, "radius"),
        ({"width": 0.0}, "width"),
        ({"width": -2.0}, "width"),
        ({"peak": 0.0}, "peak"),
        ({"peak": math.nan}, "peak"),
    ],
)
def test_bad_ring_arguments_raise_naming_them(kwargs, field):
    args = {"center": (1.0, 1.0), "radius": 2.0, "width": 1.0, "peak": 5.0, **kwargs}
    with pytest.raises((ValueError, TypeError), match=f"ring: {field}"):
        ring((4, 4), **args)


def test_ring_centre_of_the_wrong_kind_raises_invalid_input():
    for center in ["ab", ("1", 2), (True, 0.0), (1j, 0.0)]:
        with pytest.raises(InvalidInputError, match="ring: center"):
            ring((1, 10), center, 1.0, 1.0, 1.0)


def test_too_many_pixels_raise_before_allocating():
    with pytest.raises(ValueError, match=r"ramp: shape must have at most 2\^26"):
        ramp((10**6, 10**6), 0.0, 1.0)
    with pytest.raises(ValueError, match=r"ring: shape must have at most 2\^26"):
        ring((10**6, 10**6), (0.0, 0.0), 1.0, 1.0, 1.0)


def test_narrow_ring_is_exactly_zero_off_its_crest_without_warnings():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        img = ring((1, 10), (0.0, 0.0), 3.0, 1e-300, 5.0)
    np.testing.assert_array_equal(img[0], [0, 0, 0, 5.0, 0, 0, 0, 0, 0, 0])


# the patterns as values --------------------------------------------------------------------

RAMPS = st.builds(Ramp, low=st.floats(0, 1e6), high=st.floats(0, 1e6), axis=st.sampled_from([0, 1]))
RINGS = st.builds(
    Ring,
    center=st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)),
    radius=st.floats(0, 1e4),
    width=st.floats(1e-3, 1e4),
    peak=st.floats(1e-3, 1e6),
)
SHAPES = st.tuples(st.integers(1, 8), st.integers(1, 30))


def test_the_patterns_are_the_kinds_of_a_config():
    assert dict(PATTERNS) == {"ramp": Ramp, "ring": Ring}
    assert all(cls.kind == kind and issubclass(cls, StrayPattern) for kind, cls in PATTERNS.items())
    with pytest.raises(TypeError):
        PATTERNS["blob"] = Ramp  # a constant, not a registry to add to


@settings(max_examples=80, deadline=None)
@given(pattern=st.one_of(RAMPS, RINGS), shape=SHAPES)
def test_a_pattern_round_trips_by_value_and_builds_the_functions_image(pattern, shape):
    d = pattern.to_dict()
    assert d["kind"] == pattern.kind and list(d)[1:] == [f.name for f in dataclasses.fields(pattern)]
    back = StrayPattern.from_dict(d)
    assert back == pattern and hash(back) == hash(pattern) and back is not pattern
    img = pattern.image(shape)
    args = {k: v for k, v in d.items() if k != "kind"}
    want = ramp(shape, **args) if pattern.kind == "ramp" else ring(shape, **args)
    assert img.dtype == np.float64 and img.shape == shape and img.flags.writeable
    assert np.array_equal(img, want) and np.array_equal(back.image(shape), img)  # the same bits


def test_equal_parameters_are_equal_patterns_of_any_numeric_type():
    assert Ramp(10, 50) == Ramp(10.0, 50.0, axis=1) == Ramp(np.float32(10), np.int64(50))
    assert Ramp(10, 50) != Ramp(10, 50, axis=0) and Ramp(1, 2) != Ring((1, 2), 1, 1, 1)
    assert Ring([3, 4], 1, 2, 5) == Ring(np.array([3.0, 4.0]), 1.0, 2.0, 5.0)
    assert Ring((-0.0, 0.0), 0, 1, 1) == Ring((0.0, 0.0), 0, 1, 1)
    assert len({Ramp(1, 2), Ramp(1.0, 2.0), Ring((0, 0), 1, 1, 1)}) == 2
    assert Ring([3, 4], 1, 2, 5).center == (3.0, 4.0)


def test_a_pattern_is_immutable():
    r = Ramp(1, 2)
    with pytest.raises(AttributeError):
        r.low = 5.0


def test_the_image_is_fresh_each_time():
    r = Ring((4.0, 2.0), 2.0, 1.0, 9.0)
    a = r.image((5, 9))
    a[:] = -1.0
    assert np.all(r.image((5, 9)) >= 0)


@pytest.mark.parametrize(
    ("make", "field", "error"),
    [
        (lambda: Ramp(-1, 2), "Ramp.low", InvalidValueError),
        (lambda: Ramp(1, math.inf), "Ramp.high", InvalidValueError),
        (lambda: Ramp("1", 2), "Ramp.low", InvalidInputError),
        (lambda: Ramp(1, 2, axis=2), "Ramp.axis", InvalidValueError),
        (lambda: Ramp(1, 2, axis=True), "Ramp.axis", InvalidInputError),
        (lambda: Ring((1.0,), 1, 1, 1), "Ring.center", InvalidValueError),
        (lambda: Ring((1.0, math.nan), 1, 1, 1), "Ring.center", InvalidValueError),
        (lambda: Ring(("a", 1), 1, 1, 1), "Ring.center", InvalidInputError),
        (lambda: Ring((0, 0), -1, 1, 1), "Ring.radius", InvalidValueError),
        (lambda: Ring((0, 0), 1, 0, 1), "Ring.width", InvalidValueError),
        (lambda: Ring((0, 0), 1, 1, 0), "Ring.peak", InvalidValueError),
        (lambda: Ramp(1, 2).image((0, 3)), "Ramp.image: shape", InvalidValueError),
        (lambda: Ring((0, 0), 1, 1, 1).image("ab"), "Ring.image: shape", InvalidInputError),
        (lambda: ramp((2, 3), -1, 1), "ramp: low", InvalidValueError),
        (lambda: ring((2, 3), (0, 0), 1, 1, 0), "ring: peak", InvalidValueError),
        (lambda: ring((2, 3), (0, math.inf), 1, 1, 1), "ring: center", InvalidValueError),
        (lambda: ramp((2.0, 3), 0, 1), "ramp: shape", InvalidInputError),
    ],
)
def test_a_bad_parameter_is_refused_at_construction_naming_its_field(make, field, error):
    with pytest.raises(error) as info:
        make()
    assert info.value.field == field and str(info.value).startswith(f"{field} must")


@pytest.mark.parametrize(
    ("data", "field", "match"),
    [
        ({"low": 1, "high": 2}, "kind", r"^kind is required, one of \['ramp', 'ring'\]$"),
        ({"kind": "blob"}, "kind", r"^kind must be one of \['ramp', 'ring'\], got 'blob'$"),
        ({"kind": 1}, "kind", r"^kind must be one of"),
        ({"kind": "ramp", "low": 1, "high": 2, "radius": 3}, "radius",
         r"^radius is no parameter of a ramp; known: kind, low, high, axis$"),
        ({"kind": "ring", "center": [0, 0], "radius": 1}, "width",
         r"^width is required for a ring; missing width, peak$"),
        ({"kind": "ramp", "low": -1, "high": 2}, "Ramp.low", r"^Ramp.low must be >= 0"),
    ],
)
def test_from_dict_refuses_a_bad_dict_naming_the_key(data, field, match):
    with pytest.raises(ValueError, match=match) as info:
        StrayPattern.from_dict(data)
    assert info.value.field == field
    assert isinstance(info.value, InvalidInputError) == (data.get("kind") == 1)


def test_from_dict_needs_a_mapping():
    with pytest.raises(InvalidInputError, match="must be a dict with a 'kind'"):
        StrayPattern.from_dict([("kind", "ramp")])


def test_a_camera_holds_a_pattern_as_its_value_and_renders_it():
    shape = (16, 32)
    kernel = GaussianKernel(2.0, center=(16.0, 8.0))
    pattern = Ring((16.0, 8.0), 5.0, 1.0, 40.0)
    cam = Camera(shape=shape, kernel=kernel, stray_light=pattern)
    assert cam.stray_light is pattern  # kept, as a StrayLight is
    np.testing.assert_array_equal(cam.stray_image, ring(shape, (16.0, 8.0), 5.0, 1.0, 40.0))
    assert not cam.stray_image.flags.writeable
    assert cam == Camera(shape=shape, kernel=kernel, stray_light=Ring([16, 8], 5, 1, 40))
    assert cam != Camera(shape=shape, kernel=kernel, stray_light=pattern.image(shape))  # a value, not its array
    assert cam != Camera(shape=shape, kernel=kernel, stray_light=Ring((16.0, 8.0), 5.0, 1.0, 41.0))
    np.testing.assert_array_equal(cam.baseline, cam.background + pattern.image(shape))


def test_a_camera_checks_a_patterns_image_as_an_arrays():
    with pytest.raises(ValueError, match=r"Camera.stray_light array must be <= 1e\+15") as info:
        Camera(stray_light=Ramp(0, 1e16))
    assert info.value.field == "Camera.stray_light"
