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


# time-varying stray light: Changing and its profiles ----------------------------------------

import pickle  # noqa: E402
import warnings  # noqa: E402

from blur_env import Changing, Linear, Profile, Switching, Table  # noqa: E402
from blur_env.stray import PROFILES  # noqa: E402

DIAGONAL = StrayLight(80.0, (20.0, 6.0), (9.0, 4.0))
CORRELATED = StrayLight(50.0, (30.0, 3.0), [[64.0, 12.0], [12.0, 9.0]])
RING = Ring((25.0, 5.0), 6.0, 2.0, 30.0)
RAMP = Ramp(5.0, 40.0)

LIGHTS = st.sampled_from([DIAGONAL, CORRELATED, (DIAGONAL, CORRELATED), RING, RAMP,
                          StrayLight(5.0, (-400.0, 2.0), 3.0)])  # the last far off the sensor
PROFILE_ST = st.one_of(
    st.none(),
    st.builds(Switching, st.floats(0.5, 9.0), phase=st.floats(-5.0, 5.0), low=st.floats(0.0, 2.0)),
    st.builds(Linear, st.floats(0.5, 20.0), low=st.floats(0.0, 2.0), high=st.floats(0.0, 3.0),
              start=st.floats(-5.0, 10.0)),
    st.builds(Table, st.lists(st.floats(0.0, 5.0), min_size=1, max_size=8)),
)
TIMES = st.floats(-50.0, 500.0, allow_nan=False)


def test_changing_and_its_profiles_are_exported():
    for name in ("Changing", "Switching", "Linear", "Table", "Profile"):
        assert getattr(blur_env, name) is getattr(blur_env.stray, name) and name in blur_env.__all__
    assert dict(PROFILES) == {"switching": Switching, "linear": Linear, "table": Table}


@settings(max_examples=60, deadline=None)
@given(light=LIGHTS, t=TIMES, unit=st.sampled_from(["frame", "step"]), shape=st.sampled_from([(1, 50), (9, 40)]),
       k0=st.integers(0, 10**6), steps=st.integers(1, 30))
def test_a_still_steady_changing_is_its_static_light_bit_for_bit(light, t, unit, shape, k0, steps):
    static = Camera(shape=shape, kernel=GaussianKernel(2.0, center=(20.0, 0.0)), stray_light=light).stray_image
    c = Changing(light, unit=unit)
    np.testing.assert_array_equal(c.image(shape, t), static)
    np.testing.assert_array_equal(c.frame_image(shape, 3, k0, steps), static)


@settings(max_examples=60, deadline=None)
@given(light=LIGHTS, profile=PROFILE_ST, t=TIMES, vx=st.floats(-30.0, 30.0), vy=st.floats(-3.0, 3.0))
def test_the_image_at_t_is_the_moved_light_times_the_gain(light, profile, t, vx, vy):
    shape = (9, 40)
    if isinstance(light, Ramp):
        vx = vy = 0.0
    c = Changing(light, velocity=(vx, vy), profile=profile)
    g = 1.0 if profile is None else float(profile.gain(t))
    lights = light if isinstance(light, tuple) else (light,)
    want = np.zeros(shape)
    for s in lights:
        if isinstance(s, StrayLight):
            moved = StrayLight(s.peak, (s.center[0] + vx * t, s.center[1] + vy * t), s.sigma)
            with np.errstate(under="ignore", over="ignore"):
                want += moved.image(shape)
        elif isinstance(s, Ring):
            want += ring(shape, (s.center[0] + vx * t, s.center[1] + vy * t), s.radius, s.width, s.peak)
        else:
            want += s.image(shape)
    np.testing.assert_allclose(c.image(shape, t), g * want, rtol=1e-12, atol=1e-300)
    assert np.max(c.image(shape, t)) <= c.peak_bound() * (1 + 1e-12)


@settings(max_examples=60, deadline=None)
@given(light=LIGHTS, profile=PROFILE_ST, v=st.tuples(st.floats(-20.0, 20.0), st.floats(-2.0, 2.0)),
       k0=st.integers(0, 300), steps=st.integers(1, 40), shape=st.sampled_from([(1, 60), (7, 45)]))
def test_a_step_frame_is_the_mean_of_the_images_at_its_steps(light, profile, v, k0, steps, shape):
    if isinstance(light, Ramp):
        v = (0.0, 0.0)
    c = Changing(light, velocity=v, profile=profile, unit="step")
    want = np.mean([c.image(shape, k) for k in range(k0, k0 + steps)], axis=0)
    got = c.frame_image(shape, 5, k0, steps)
    scale = max(c.peak_bound(), 1e-300)
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12 * scale)
    # unit "frame": the light at t = j, whatever the exposure
    f = Changing(light, velocity=v, profile=profile, unit="frame")
    np.testing.assert_array_equal(f.frame_image(shape, 5, k0, steps), f.image(shape, 5))


def test_a_large_sensors_step_mean_is_summed_in_bounded_chunks(monkeypatch):
    # a chunk smaller than the exposure: the chunked sum equals the one-stack sum
    import blur_env.stray as stray

    shape = (12, 30)
    for light in (CORRELATED, RING):
        c = Changing(light, velocity=(1.5, 0.25), profile=Linear(10.0), unit="step")
        whole = c.frame_image(shape, 0, 3, 17)
        monkeypatch.setattr(stray, "_CHUNK_ELEMENTS", 2 * 12 * 30)  # 2 steps a chunk
        np.testing.assert_allclose(c.frame_image(shape, 0, 3, 17), whole, rtol=1e-13, atol=1e-14)
        monkeypatch.undo()


@pytest.mark.parametrize("light", [StrayLight(40.0, (900.0, 1.0), (2.0, 1.5)),
                                   StrayLight(40.0, (900.0, 2.0), [[4.0, 1.0], [1.0, 2.0]]),
                                   Ring((900.0, 2.0), 3.0, 0.5, 20.0), Ring((2500.0, 2.0), 600.0, 0.5, 20.0)])
def test_a_narrow_lights_step_mean_on_a_wide_sensor_is_exact(light):
    # only the pixels near the swept path are computed: the rest is exactly 0 anyway
    shape = (5, 2000)
    c = Changing(light, velocity=(3.0, 0.05), profile=Switching(7.0), unit="step")
    got = c.frame_image(shape, 0, 4, 30)
    want = np.mean([c.image(shape, k) for k in range(4, 34)], axis=0)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-13)
    assert np.count_nonzero(got) < got.size and got.max() > 0


def test_a_moving_reflection_smears_along_its_path():
    shape = (1, 400)
    light = StrayLight(100.0, (50.0, 0.0), 5.0)
    smear = Changing(light, velocity=(2.0, 0.0), unit="step").frame_image(shape, 0, 0, 100)
    # the mean of a 5 px blob swept over 200 px: flat ~ peak sqrt(2 pi) 5 / 200 on its path
    assert smear[0, 150] == pytest.approx(100.0 * math.sqrt(2 * math.pi) * 5.0 / 200.0, rel=1e-3)
    assert smear.max() < 0.2 * light.peak and smear[0, 0] < 1e-10 and smear[0, 300] < 1e-10
    # the light's total is kept: the mean of images of equal sums
    assert smear.sum() == pytest.approx(light.image(shape).sum(), rel=1e-9)


@pytest.mark.parametrize("light", [StrayLight(40.0, (10.0, 2.0), 3.0), CORRELATED, RING,
                                   (DIAGONAL, StrayLight(4.0, (1.0, 1.0), [[4.0, 3.9], [3.9, 4.0]]))])
@pytest.mark.parametrize("unit", ["frame", "step"])
def test_a_light_moved_off_the_sensor_is_exactly_zero_without_warnings(light, unit):
    shape = (6, 40)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for v in ((1e5, 0.0), (-3e5, 7e4), (1e300, -1e300), (1e306, 1e306)):
            c = Changing(light, velocity=v, unit=unit)
            for t in (10.0, 1e3, 1e9):
                img = c.image(shape, t)
                assert np.all(img == 0.0), (v, t)
            frame = c.frame_image(shape, 10, 10**6, 25)
            assert np.all(frame == 0.0) and not np.any(np.isnan(frame))


def test_a_light_partly_on_the_sensor_is_not_cut():
    # 60 sigmas off: 0 by underflow; the guard (64 sigmas) leaves such a light to the formula
    shape = (1, 20)
    c = Changing(StrayLight(1e15, (0.0, 0.0), 1.0), velocity=(-37.0, 0.0))
    img = c.image(shape, 1.0)  # centre 37 px (sigmas) off: exp(-37^2 / 2) * 1e15 is tiny but not 0
    assert 0 < img[0, 0] == pytest.approx(1e15 * math.exp(-0.5 * 37.0**2), rel=1e-12)


@pytest.mark.parametrize(
    "profile, t, want",
    [
        (Switching(4.0), [0, 1, 1.999, 2, 3.5, 4, 6, -1, -2.5], [1, 1, 1, 0, 0, 1, 0, 0, 1]),
        (Switching(3.0, on=1.0, phase=1.0, low=0.25), [0, 1, 1.5, 2, 4, 5], [0.25, 1, 1, 0.25, 1, 0.25]),
        (Switching(2.0, on=2.0), [0, 0.5, 1.99, 7], [1, 1, 1, 1]),
        (Switching(2.0, on=0.0, low=0.5), [0, 1, 3], [0.5, 0.5, 0.5]),
        (Linear(12.0), [-3, 0, 3, 6, 12, 100], [0, 0, 0.25, 0.5, 1, 1]),
        (Linear(4.0, low=2.0, high=0.0, start=10.0), [0, 10, 11, 14, 20], [2, 2, 1.5, 0, 0]),
        (Table([0.0, 1.0, 3.0]), [-1, 0, 0.99, 1, 1.5, 2, 2.5, 100], [0, 0, 0, 1, 1, 3, 3, 3]),
    ],
)
def test_profiles_follow_their_formulas(profile, t, want):
    got = profile.gain(np.array(t, dtype=float))
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert profile.gain(t[0]).shape == ()
    assert profile.max_gain == pytest.approx(max(want) if not isinstance(profile, Table) else max(profile.values))


def test_max_gain_is_the_largest_value_the_profile_takes():
    assert Switching(2.0, low=0.5).max_gain == 1.0
    assert Switching(2.0, low=3.0).max_gain == 3.0
    assert Switching(2.0, on=2.0, low=3.0).max_gain == 1.0  # never off
    assert Switching(2.0, on=0.0, low=0.5).max_gain == 0.5  # never on
    assert Linear(3.0, low=4.0, high=1.0).max_gain == 4.0
    assert Table([0.0, 7.0, 2.0]).max_gain == 7.0


@settings(max_examples=80, deadline=None)
@given(period=st.floats(0.1, 1e3), frac=st.floats(0.0, 1.0), phase=st.floats(-1e3, 1e3),
       cycles=st.integers(0, 1000))
def test_switchings_mean_over_a_period_is_on_over_period(period, frac, phase, cycles):
    on = frac * period
    M = 4000  # a uniform grid of M points over one period, starting anywhere
    t = phase + cycles * period + (np.arange(M) + 0.5) * period / M
    mean = Switching(period, on=on, phase=phase).gain(t).mean()
    assert abs(mean - on / period) <= 2.0 / M + 1e-9
    # integer periods seen per frame: exactly on / period
    P = max(1, round(period))
    n_on = min(P, round(frac * P))
    frames = np.arange(cycles, cycles + P)
    assert Switching(float(P), on=float(n_on)).gain(frames).mean() == pytest.approx(n_on / P, abs=1e-15)


def test_peak_bound_is_the_max_gain_times_the_largest_value():
    assert Changing(DIAGONAL, velocity=(3.0, 0.0)).peak_bound() == 80.0
    assert Changing((DIAGONAL, CORRELATED), profile=Linear(5.0, high=2.0)).peak_bound() == 260.0
    assert Changing(RING, profile=Switching(2.0, low=1.5)).peak_bound() == 45.0
    assert Changing(RAMP, profile=Table([0.5, 2.0])).peak_bound() == 80.0


@settings(max_examples=40, deadline=None)
@given(light=LIGHTS, profile=PROFILE_ST, v=st.tuples(st.floats(-40.0, 40.0), st.floats(-4.0, 4.0)),
       t=st.lists(TIMES, min_size=1, max_size=5))
def test_a_moving_light_never_passes_its_peak_bound(light, profile, v, t):
    if isinstance(light, Ramp):
        v = (0.0, 0.0)
    c = Changing(light, velocity=v, profile=profile)
    top = max(float(np.max(c.image((9, 40), s))) for s in t)
    assert top <= c.peak_bound() * (1 + 1e-12)


@pytest.mark.parametrize(
    "make, field, error",
    [
        (lambda: Switching(-1.0), "Switching.period", InvalidValueError),
        (lambda: Switching(0.0), "Switching.period", InvalidValueError),
        (lambda: Switching(2.0, on=3.0), "Switching.on", InvalidValueError),
        (lambda: Switching(2.0, on=-1.0), "Switching.on", InvalidValueError),
        (lambda: Switching(2.0, phase=math.nan), "Switching.phase", InvalidValueError),
        (lambda: Switching(2.0, low=-0.5), "Switching.low", InvalidValueError),
        (lambda: Switching("2"), "Switching.period", InvalidInputError),
        (lambda: Linear(0.0), "Linear.duration", InvalidValueError),
        (lambda: Linear(2.0, high=math.inf), "Linear.high", InvalidValueError),
        (lambda: Linear(2.0, low=-1.0), "Linear.low", InvalidValueError),
        (lambda: Linear(2.0, start=math.nan), "Linear.start", InvalidValueError),
        (lambda: Table([]), "Table.values", InvalidValueError),
        (lambda: Table([1.0, -2.0]), "Table.values", InvalidValueError),
        (lambda: Table([1.0, math.nan]), "Table.values", InvalidValueError),
        (lambda: Table([[1.0, 2.0]]), "Table.values", InvalidValueError),
        (lambda: Table("12"), "Table.values", InvalidInputError),
        (lambda: Table([True, 1.0]), "Table.values", InvalidInputError),
        (lambda: Changing(DIAGONAL, unit="hour"), "Changing.unit", InvalidValueError),
        (lambda: Changing(DIAGONAL, unit=1), "Changing.unit", InvalidInputError),
        (lambda: Changing(RAMP, velocity=(1.0, 0.0)), "Changing.velocity", InvalidValueError),
        (lambda: Changing(DIAGONAL, velocity=(math.nan, 0.0)), "Changing.velocity", InvalidValueError),
        (lambda: Changing(DIAGONAL, velocity=(1.0, 2.0, 3.0)), "Changing.velocity", InvalidValueError),
        (lambda: Changing(DIAGONAL, velocity="fast"), "Changing.velocity", InvalidInputError),
        (lambda: Changing(np.ones((1, 5))), "Changing.light", InvalidInputError),
        (lambda: Changing([[1.0, 2.0]]), "Changing.light", InvalidInputError),
        (lambda: Changing(Changing(DIAGONAL)), "Changing.light", InvalidInputError),
        (lambda: Changing(()), "Changing.light", InvalidValueError),
        (lambda: Changing([DIAGONAL, RING]), "Changing.light[1]", InvalidInputError),
        (lambda: Changing(None), "Changing.light", InvalidInputError),
        (lambda: Changing(DIAGONAL, profile={"kind": "switching", "period": 2.0}), "Changing.profile",
         InvalidInputError),
        (lambda: Changing(DIAGONAL).image((1, 5), math.nan), "Changing.image: t", InvalidValueError),
        (lambda: Changing(DIAGONAL).image((0, 5), 1.0), "Changing.image: shape", InvalidValueError),
        (lambda: Changing(DIAGONAL).frame_image((1, 5), -1, 0, 3), "Changing.frame_image: frame", InvalidValueError),
        (lambda: Changing(DIAGONAL).frame_image((1, 5), 0, 1.0, 3), "Changing.frame_image: first_step",
         InvalidInputError),
        (lambda: Changing(DIAGONAL).frame_image((1, 5), 0, 0, 0), "Changing.frame_image: steps", InvalidValueError),
    ],
)
def test_bad_changing_light_is_refused_naming_its_field(make, field, error):
    with pytest.raises(error) as info:
        make()
    assert info.value.field == field and str(info.value).startswith(field), str(info.value)


def test_a_changing_is_a_value():
    a = Changing([DIAGONAL, CORRELATED], velocity=(1, 2), profile=Table([1, 2]), unit="step")
    b = Changing((StrayLight(80.0, [20, 6], (9.0, 4.0)), StrayLight(50.0, (30.0, 3.0), CORRELATED.cov)),
                 velocity=(1.0, 2.0), profile=Table((1.0, 2.0)), unit="step")
    assert isinstance(a.light, tuple) and a.velocity == (1.0, 2.0) and a.profile.values == (1.0, 2.0)
    assert a == b and hash(a) == hash(b) and len({a, b}) == 1
    assert a != dataclasses.replace(b, unit="frame") and a != dataclasses.replace(b, velocity=(1.0, 2.5))
    assert a != dataclasses.replace(b, profile=None) and a != Changing(DIAGONAL) and a != DIAGONAL
    assert pickle.loads(pickle.dumps(a)) == a
    assert Switching(4.0) == Switching(4.0, on=2.0) and Switching(4.0).on == 2.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        a.unit = "frame"  # type: ignore[misc]


@pytest.mark.parametrize("changing", [
    Changing(DIAGONAL, velocity=(50.0, 0.0), profile=Switching(3.0)),
    Changing((DIAGONAL, CORRELATED), velocity=(-1.0, 0.5), profile=Table([0.0, 1.0, 2.5]), unit="step"),
    Changing(RAMP, profile=Linear(12.0, low=0.5, high=2.0, start=3.0)),
    Changing(RING, velocity=(0.25, 0.0)),
])
def test_a_changing_round_trips_through_its_dict(changing):
    d = changing.to_dict()
    assert list(d)[0] == "light" and d["unit"] == changing.unit
    assert Changing.from_dict(d) == changing
    if changing.profile is not None:
        assert Profile.from_dict(d["profile"]) == changing.profile and d["profile"]["kind"] == changing.profile.kind


@pytest.mark.parametrize(
    ("data", "field", "error"),
    [
        ({"velocity": [1.0, 0.0]}, "Changing.light", InvalidValueError),
        ({"light": {"peak": 1.0}}, "Changing.light.kind", InvalidValueError),
        ({"light": {"kind": 3}}, "Changing.light.kind", InvalidInputError),
        ({"light": {"kind": "gaussian", "peak": -1.0}}, "Changing.light.peak", InvalidValueError),
        ({"light": {"kind": "gaussian", "radius": 1.0}}, "Changing.light.radius", InvalidValueError),
        ({"light": {"kind": "ring", "center": [0, 0], "radius": 1}}, "Changing.light.width", InvalidValueError),
        ({"light": [{"kind": "ramp", "low": 1, "high": 2}]}, "Changing.light[0].kind", InvalidValueError),
        ({"light": []}, "Changing.light", InvalidValueError),
        ({"light": "blob"}, "Changing.light", InvalidInputError),
        ({"light": {"kind": "gaussian"}, "speed": 3}, "Changing.speed", InvalidValueError),
        ({"light": {"kind": "gaussian"}, "profile": {"kind": "switching"}}, "Changing.profile.period",
         InvalidValueError),
        ({"light": {"kind": "gaussian"}, "profile": {"kind": "linear", "duration": -1}}, "Changing.profile.duration",
         InvalidValueError),
        ({"light": {"kind": "gaussian"}, "profile": {"period": 1}}, "Changing.profile.kind", InvalidValueError),
        ({"light": {"kind": "gaussian"}, "profile": 3}, "Changing.profile", InvalidInputError),
        ({"light": {"kind": "ramp", "low": 1, "high": 2}, "velocity": [1, 0]}, "Changing.velocity",
         InvalidValueError),
    ],
)
def test_changing_from_dict_refuses_a_bad_dict_naming_the_field(data, field, error):
    with pytest.raises(error) as info:
        Changing.from_dict(data)
    assert info.value.field == field and str(info.value).startswith(field), str(info.value)


def test_from_dict_of_a_profile_names_the_key():
    with pytest.raises(InvalidValueError, match=r"^kind must be one of \['linear', 'switching', 'table'\]"):
        Profile.from_dict({"kind": "ramp"})
    with pytest.raises(InvalidValueError, match=r"^values is required for a table"):
        Profile.from_dict({"kind": "table"})
    with pytest.raises(InvalidInputError, match="must be a dict"):
        Changing.from_dict([("light", {})])
