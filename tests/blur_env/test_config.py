"""Hardware configs in TOML: blur_env.config."""

from __future__ import annotations

import dataclasses
import os
import pickle
import re
import threading
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from hostile_files import special_file
from hypothesis import given, settings
from hypothesis import strategies as st

import blur_env  # noqa: F401  (registers TipTiltMirror-v0)
from blur_env import (
    BandLimited,
    Camera,
    GaussianKernel,
    InvalidInputError,
    Plant,
    SampledKernel,
    StrayLight,
    Timing,
    TipTiltMirrorEnv,
    Vibration,
    White,
    ramp,
    ring,
)
from blur_env.config import (
    MAX_CONFIG_BYTES,
    MAX_CONFIG_PIXELS,
    MAX_DEPTH,
    MAX_PSF_SAMPLES,
    SCHEMA,
    VERSION,
    ConfigError,
    ConfigKindError,
    config_from_dict,
    config_to_dict,
    dumps_toml,
    load_config,
)
from blur_env.errors import InvalidValueError
from blur_env.files import MAX_NPY_BYTES
from blur_env.stray import Ramp, StrayPattern
from blur_env.validation import ModelWarning

try:
    import tomllib
except ModuleNotFoundError:  # Python < 3.11
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = sorted((ROOT / "examples" / "configs").glob("*.toml"))
STIFF = Plant(A=[[0.0, -3600.0], [1.0, -1.8]], B=[[1.0], [0.0]], C=[[0.0, 900.0]])
SMALL = Camera(shape=(32, 32), kernel=GaussianKernel(3.0, 30000.0, (16, 16)))


def _through_toml(kwargs: dict) -> dict:
    """config_to_dict, written as TOML, read by tomllib, loaded: the full round trip."""
    return config_from_dict(tomllib.loads(dumps_toml(config_to_dict(**kwargs))), "roundtrip.toml")


def _assert_same(kwargs: dict, loaded: dict) -> None:
    for key, value in kwargs.items():
        got = loaded[key]
        if isinstance(value, np.ndarray):
            np.testing.assert_array_equal(got, value)
        else:
            assert got == value, key


# loading -------------------------------------------------------------------------------


def test_examples_exist():
    assert {p.name for p in EXAMPLES} >= {"paper.toml", "two_axis.toml"}


@pytest.mark.parametrize("path", EXAMPLES, ids=lambda p: p.name)
def test_examples_load_and_step(path):
    kwargs = load_config(path)
    env = gym.make("TipTiltMirror-v0", **kwargs)
    obs, info = env.reset(seed=0)
    u = env.unwrapped.timing
    frames = 0
    for _ in range(u.start_step + u.exposure_steps + u.readout_steps):
        obs, reward, terminated, truncated, info = env.step(np.zeros(kwargs["axes"], np.float32))
        frames += info["frame_ready"]
    assert frames == 1 and obs["image"].shape == kwargs["camera"].shape and np.isfinite(reward)
    env.close()
    _assert_same(kwargs, _through_toml(kwargs))  # what ran can be written back


def test_paper_example_is_the_env_default_from_ta():
    """The paper's setup: the env's defaults with the acquisition from Ta = 1 s."""
    kwargs = load_config(ROOT / "examples" / "configs" / "paper.toml")
    assert kwargs == config_from_dict({"timing": {"start_step": 1000}})
    env = TipTiltMirrorEnv()
    assert kwargs["plant"] == Plant.fsm() and kwargs["camera"] == env.camera
    assert kwargs["timing"] == Timing(start_step=1000)


def test_two_axis_example():
    kwargs = load_config(str(ROOT / "examples" / "configs" / "two_axis.toml"))
    second = Plant(A=[[0.0, -900.0], [1.0, -0.9]], B=[[1.0], [0.0]], C=[[0.0, 900.0]])  # 30 rad/s
    assert kwargs["axes"] == 2 and kwargs["plant"] == [Plant.fsm(), second]
    assert kwargs["camera"] == Camera(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64.0, 64.0)),
                                      stray_light=[StrayLight(peak=20.0, center=(0.0, 0.0), sigma=40.0)])
    assert kwargs["disturbance"] == BandLimited(std=0.5, cutoff=5.0)
    assert kwargs["timing"].readout_steps == 20 and kwargs["max_frames"] == 10


def test_defaults_are_the_envs():
    kwargs = config_from_dict({})
    assert list(kwargs) == ["plant", "timing", "camera", "axes", "disturbance", "max_frames", "reference",
                            "reward_scale", "action_penalty", "action_scale", "init_spread", "control_steps",
                            "exit_penalty", "reward_width"]
    assert kwargs["plant"] == Plant.fsm() and kwargs["timing"] == Timing() and kwargs["camera"] == Camera()
    assert kwargs["axes"] == 1 and kwargs["disturbance"] is None and kwargs["max_frames"] == 30
    assert kwargs["reference"] is None and kwargs["reward_scale"] is None and kwargs["action_scale"] is None
    assert kwargs["reward_width"] is None
    assert kwargs["action_penalty"] == 0.0 and kwargs["init_spread"] == 0.25


def test_false_is_none_where_none_means_off():
    kwargs = config_from_dict({"camera": {"gain": False, "bits": False}, "env": {"max_frames": False}})
    assert kwargs["camera"].gain is None and kwargs["camera"].bits is None and kwargs["max_frames"] is None


def test_one_or_several_stray_lights():
    one = {"peak": 50, "center": [0, 0], "sigma": 100}
    cam = config_from_dict({"camera": {"stray_light": [one, {**one, "peak": 20}]}})["camera"]
    assert cam == Camera(stray_light=[StrayLight(50, (0, 0), 100), StrayLight(20, (0, 0), 100)])
    single = config_from_dict({"camera": {"stray_light": one}})["camera"]
    assert isinstance(single.stray_light, StrayLight)  # a table: one StrayLight; an array of tables: a tuple
    assert single == Camera(stray_light=StrayLight(50, (0, 0), 100)) != cam


@pytest.mark.parametrize(
    ("spec", "image"),
    [
        ({"kind": "ramp", "low": 10.0, "high": 50.0}, ramp((1, 1600), 10.0, 50.0)),
        ({"kind": "ramp", "low": 5, "high": 0, "axis": 1}, ramp((1, 1600), 5, 0)),
        ({"kind": "ring", "center": [800, 0], "radius": 200.0, "width": 30.0, "peak": 40.0},
         ring((1, 1600), (800, 0), 200.0, 30.0, 40.0)),
    ],
)
def test_stray_light_patterns(spec, image):
    kwargs = config_from_dict({"camera": {"stray_light_pattern": spec}})
    camera = kwargs["camera"]
    assert camera.stray_light == StrayPattern.from_dict(spec)  # the pattern, as a value
    np.testing.assert_array_equal(camera.stray_image, image)  # rendered bit for bit as the function does
    written = config_to_dict(camera=camera)["camera"]["stray_light_pattern"]
    assert written == camera.stray_light.to_dict()  # every parameter, defaults too
    assert all(written[k] == v for k, v in spec.items())
    _assert_same(kwargs, _through_toml(kwargs))


def test_array_stray_light_is_python_only():
    cam = Camera(stray_light=np.full((1, 1600), 3.0))
    with pytest.raises(InvalidValueError, match="array stray light is Python-only") as info:
        config_to_dict(camera=cam)
    assert info.value.field == "camera.stray_light" and "blur_env.stray.Ramp or Ring" in str(info.value)


def test_a_pattern_is_written_back_by_value_not_by_identity():
    """No registry of the arrays a load built: a pattern goes with the camera as a value. A
    camera built in Python from a Ramp writes the same config as one loaded from it, a copy
    made by dataclasses.replace too; an array equal to the pattern's image is an array,
    Python-only, whether it came from a load or from ramp()."""
    spec = {"kind": "ramp", "low": 10.0, "high": 50.0, "axis": 1}
    loaded = config_from_dict({"camera": {"stray_light_pattern": spec}})["camera"]
    built = Camera(stray_light=Ramp(10, 50))
    replaced = dataclasses.replace(loaded, read_noise=2.0)
    assert built == loaded and replaced.stray_light == built.stray_light
    for camera in (loaded, built, replaced):
        assert config_to_dict(camera=camera)["camera"]["stray_light_pattern"] == spec
    for image in (np.array(loaded.stray_image), ramp((1, 1600), 10.0, 50.0)):
        camera = Camera(stray_light=image)
        assert camera != loaded and np.array_equal(camera.stray_image, loaded.stray_image)
        with pytest.raises(ValueError, match="array stray light is Python-only"):
            config_to_dict(camera=camera)
    assert pickle.loads(pickle.dumps(loaded)) == loaded  # a value: it pickles (a process pool sends it)


_PATTERN_PARAMS = {
    "ramp": st.fixed_dictionaries(
        {"low": st.floats(0, 1e6), "high": st.floats(0, 1e6)}, optional={"axis": st.sampled_from([0, 1])}),
    "ring": st.fixed_dictionaries({
        "center": st.tuples(st.floats(-1e4, 1e4), st.floats(-1e4, 1e4)).map(list),
        "radius": st.floats(0, 1e4), "width": st.floats(1e-3, 1e4), "peak": st.floats(1e-3, 1e6)}),
}


@settings(max_examples=60, deadline=None)
@given(kind=st.sampled_from(sorted(_PATTERN_PARAMS)), data=st.data(),
       shape=st.tuples(st.integers(1, 12), st.integers(1, 40)))
def test_any_pattern_round_trips_through_toml_by_value(kind, data, shape):
    """A pattern -> config dict -> TOML -> config -> pattern: equal, and the same image bits."""
    spec = {"kind": kind, **data.draw(_PATTERN_PARAMS[kind])}
    pattern = StrayPattern.from_dict(spec)
    camera = Camera(shape=shape, kernel=GaussianKernel(1.0, 100.0, ((shape[1] - 1) / 2, (shape[0] - 1) / 2)),
                    stray_light=pattern)
    back = _through_toml({"camera": camera, "axes": 2 if shape[0] > 1 else 1})["camera"]
    assert back == camera and back.stray_light == pattern and hash(back.stray_light) == hash(pattern)
    assert np.array_equal(back.stray_image, pattern.image(shape))
    assert np.array_equal(pattern.image(shape), (ramp if kind == "ramp" else ring)(shape, **spec_args(spec)))


def spec_args(spec: dict) -> dict:
    return {k: v for k, v in spec.items() if k != "kind"}


def test_the_loaded_objects_are_those_the_env_takes():
    kwargs = config_from_dict({
        "plant": {"axis": [{"preset": "fsm"}, {"A": STIFF.A.tolist(), "B": [1, 0], "C": [0, 900]}]},
        "camera": {"shape": [32, 32], "kernel": {"sigma": [3, 4], "center": [16, 16]}},
        "disturbance": {"kind": "vibration", "frequencies": [5, 50], "amplitudes": [1, 2]},
        "env": {"axes": 2, "reference": [1.0, -1.0], "action_scale": [10, 20], "reward_scale": 2.5},
    })
    assert kwargs["plant"] == [Plant.fsm(), STIFF]
    assert np.array_equal(kwargs["camera"].kernel.cov, np.diag([9.0, 16.0]))
    assert kwargs["disturbance"] == Vibration(frequencies=(5.0, 50.0), amplitudes=(1.0, 2.0))
    env = gym.make("TipTiltMirror-v0", **kwargs)
    np.testing.assert_array_equal(env.unwrapped.action_scale, [10.0, 20.0])
    env.reset(seed=1)
    env.step(np.zeros(2, np.float32))


# writing and round trips -----------------------------------------------------------------

ROUND_TRIPS = {
    "defaults": {},
    "objects": {"plant": Plant.fsm(), "timing": Timing(), "camera": Camera(), "axes": 1},
    "two axes": {
        "plant": [Plant.fsm(), STIFF], "camera": SMALL, "axes": 2, "reference": [0.5, -0.25],
        "action_scale": [3.0, 4.0], "disturbance": White(std=0.5),
    },
    "one plant for two axes": {"plant": STIFF, "camera": SMALL, "axes": 2},
    "plant with D and Bw": {"plant": Plant(A=[[-5.0]], B=[[2.0]], C=[[3.0]], D=[[0.5]], Bw=[[0.25]])},
    "third order": {"plant": Plant(A=[[-1, 0, 0], [1, -2, 0], [0, 1, -3]], B=[1, 0, 0], C=[0, 0, 50])},
    "camera without noise": {
        "camera": Camera(read_noise=0.0, gain=None, bits=None, background=0.0, mode="integrated"),
        "max_frames": None,
    },
    "kernel covariance": {"camera": Camera(shape=(16, 64), kernel=GaussianKernel([[4.0, 1.0], [1.0, 9.0]], 1e4,
                                                                                (30.5, 8.0))), "axes": 2},
    "stray lights": {"camera": Camera(stray_light=[StrayLight(50, (0, 0), 100), StrayLight(5, (900, 0), [20, 1])])},
    "one stray light": {"camera": Camera(stray_light=StrayLight(peak=1.5, center=(1599.0, 0.0), sigma=1e3))},
    "timing": {"timing": Timing(tf=2.5e-4, frame_steps=40, exposure_steps=7, start_step=13, readout_steps=50)},
    "vibration": {"disturbance": Vibration(frequencies=(1.0, 2.5), amplitudes=(3.0, -1.0))},
    "band limited": {"disturbance": BandLimited(std=0.1, cutoff=100.0), "init_spread": 0.0},
    "disturbance dict": {"disturbance": {"kind": "white", "std": 2}},
    "env numbers": {"reward_scale": 7.0, "action_penalty": 1e-3, "reference": 12.0, "max_frames": 5},
}


@pytest.mark.parametrize("kwargs", ROUND_TRIPS.values(), ids=ROUND_TRIPS.keys())
def test_round_trip(kwargs):
    loaded = _through_toml(kwargs)
    expected = dict(kwargs)
    if isinstance(expected.get("disturbance"), dict):
        expected["disturbance"] = White(std=2.0)
    _assert_same(expected, loaded)
    assert config_from_dict(config_to_dict(**kwargs)) == config_from_dict(config_to_dict(**loaded))
    gym.make("TipTiltMirror-v0", **loaded).reset(seed=0)


def test_config_to_dict_is_plain_and_toml_able():
    d = config_to_dict(plant=[Plant.fsm(), STIFF], camera=SMALL, axes=2, reference=np.array([1.0, 2.0]),
                       max_frames=None, disturbance=Vibration())
    assert d["schema"] == SCHEMA and d["version"] == VERSION
    assert d["env"] == {"axes": 2, "max_frames": False, "reference": [1.0, 2.0]}
    assert d["plant"]["axis"][1]["A"] == [[0.0, -3600.0], [1.0, -1.8]]
    assert d["disturbance"] == {"kind": "vibration", "frequencies": [5.0], "amplitudes": [20.0]}

    def plain(v):
        if isinstance(v, dict):
            return all(isinstance(k, str) and plain(x) for k, x in v.items())
        if isinstance(v, list):
            return all(plain(x) for x in v)
        return type(v) in (int, float, str, bool)

    assert plain(d)
    assert tomllib.loads(dumps_toml(d)) == d


@settings(max_examples=40, deadline=None)
@given(
    tf=st.floats(1e-5, 1.0),
    exposure=st.integers(1, 50),
    extra=st.integers(1, 200),
    read_noise=st.floats(0.0, 50.0),
    background=st.floats(0.0, 1e4),
    sigma=st.floats(0.5, 40.0),
    peak=st.floats(1.0, 1e5),
    cx=st.floats(0.0, 1599.0),
    std=st.floats(0.0, 10.0),
    spread=st.floats(0.0, 1.0),
)
def test_round_trip_property(tf, exposure, extra, read_noise, background, sigma, peak, cx, std, spread):
    kwargs = {
        "timing": Timing(tf=tf, frame_steps=exposure + extra, exposure_steps=exposure),
        "camera": Camera(read_noise=read_noise, background=background,
                         kernel=GaussianKernel(sigma, peak, (cx, 0.0))),
        "disturbance": BandLimited(std=std, cutoff=10.0),
        "init_spread": spread,
    }
    _assert_same(kwargs, _through_toml(kwargs))


def test_config_to_dict_refuses_what_is_no_config():
    with pytest.raises(TypeError, match="render_mode is a run-time choice"):
        config_to_dict(render_mode="rgb_array")
    with pytest.raises(TypeError, match="unexpected keyword 'cam'"):
        config_to_dict(cam=Camera())
    with pytest.raises(InvalidInputError, match="plant must be a Plant"):
        config_to_dict(plant="fsm")
    with pytest.raises(InvalidInputError, match="camera must be a Camera"):
        config_to_dict(camera={"shape": [1, 10]})
    with pytest.raises(ConfigError, match=r"<config_to_dict>: env.axes=2 needs a 2-D sensor"):
        config_to_dict(axes=2)


# the TOML writer -----------------------------------------------------------------------


def test_dumps_toml_values():
    data = {
        "title": 'quote " backslash \\ tab \t newline \n del \x7f \u00e9',
        "i": -(2**63), "f": 1e-300, "g": -0.0, "h": float("inf"), "flag": True,
        "nested": [[1, 2.5], []], "np": np.float32(0.5), "ni": np.int64(3), "arr": np.arange(3),
        "weird key": 1,
        "t": {"a": 1, "sub": {"b": [{"c": 1}, {"c": 2, "deep": {"d": "x"}}]}},
        "rows": [{"x": 1}, {"x": 2}],
        "empty": {},
    }
    back = tomllib.loads(dumps_toml(data))
    assert back["title"] == data["title"] and back["i"] == -(2**63) and back["f"] == 1e-300
    assert str(back["g"]) == "-0.0" and back["h"] == float("inf") and back["flag"] is True
    assert back["nested"] == [[1, 2.5], []] and back["np"] == 0.5 and back["ni"] == 3 and back["arr"] == [0, 1, 2]
    assert back["weird key"] == 1 and back["empty"] == {}
    assert back["t"] == {"a": 1, "sub": {"b": [{"c": 1}, {"c": 2, "deep": {"d": "x"}}]}}
    assert back["rows"] == [{"x": 1}, {"x": 2}]
    assert np.isnan(tomllib.loads(dumps_toml({"n": float("nan")}))["n"])


@pytest.mark.parametrize("x", [0.1, 1 / 3, 1e16, 5e-324, 1.7976931348623157e308, 123456789.125])
def test_dumps_toml_floats_round_trip_exactly(x):
    assert tomllib.loads(dumps_toml({"x": x}))["x"] == x


def test_dumps_toml_refuses_what_toml_cannot_hold():
    with pytest.raises(InvalidInputError, match=r"camera.gain = None has no TOML form \(TOML has no null"):
        dumps_toml({"camera": {"gain": None}})
    with pytest.raises(ValueError, match="beyond TOML's 64-bit integers"):
        dumps_toml({"big": 2**63})
    with pytest.raises(InvalidInputError, match="mixes tables and values"):
        dumps_toml({"a": [{"x": 1}, 2]})
    with pytest.raises(InvalidInputError, match="keys must be strings"):
        dumps_toml({1: 2})
    with pytest.raises(InvalidInputError, match="data must be a mapping"):
        dumps_toml([1])


# errors ----------------------------------------------------------------------------------


def _error(data, source="setup.toml", match=None, kind=False) -> str:
    with pytest.raises(ConfigError) as info:
        config_from_dict(data, source)
    message = str(info.value)
    assert message.startswith(f"{source}: "), message
    if match is not None:
        assert re.search(match, message), message
    assert isinstance(info.value, ConfigKindError) == kind, message
    if kind:
        assert isinstance(info.value, InvalidInputError) and isinstance(info.value, TypeError)
    return message


@pytest.mark.parametrize(
    ("data", "key"),
    [
        ({"camra": {}}, "camra"),
        ({"plant": {"presett": "fsm"}}, "plant.presett"),
        ({"plant": {"axis": [{"preset": "fsm"}, {"preset": "fsm", "E": 1}]}}, r"plant.axis\[1\].E"),
        ({"timing": {"N": 400}}, "timing.N"),
        ({"camera": {"kernal": {}}}, "camera.kernal"),
        ({"camera": {"kernel": {"sigma": 3, "mean": 1}}}, "camera.kernel.mean"),
        ({"camera": {"stray_light": {"peak": 1, "radius": 3}}}, "camera.stray_light.radius"),
        ({"camera": {"stray_light": [{"peak": 1}, {"width": 3}]}}, r"camera.stray_light\[1\].width"),
        ({"camera": {"stray_light_pattern": {"kind": "ramp", "low": 1, "high": 2, "radius": 3}}},
         "camera.stray_light_pattern.radius"),
        ({"disturbance": {"kind": "white", "cutoff": 3}}, "disturbance.cutoff"),
        ({"env": {"render_mode": "human"}}, "env.render_mode"),
    ],
)
def test_unknown_keys_at_every_level(data, key):
    message = _error(data, match=rf"unknown key '{key}'; known ")
    assert "known" in message


def test_unknown_key_lists_the_known_ones():
    message = _error({"camera": {"kernal": {}}})
    assert message == (
        "setup.toml: unknown key 'camera.kernal'; known in [camera]: shape, read_noise, gain, background, bits, "
        "mode, kernel, stray_light, stray_light_pattern, stray_light_changing"
    )


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"camera": {"read_noise": "5"}}, r"camera.read_noise must be a real number, got '5'"),
        ({"camera": {"kernel": {"peak": "bright"}}}, r"camera.kernel.peak must be a real number"),
        ({"camera": {"kernel": {"sigma": [3, "4"]}}}, r"camera.kernel.sigma must be a number, a pair or a 2x2"),
        ({"camera": {"shape": [1.0, 1600.0]}}, r"camera.shape must be a pair of integers"),
        ({"camera": {"shape": "1x1600"}}, r"camera.shape must be a pair"),
        ({"camera": {"gain": True}}, r"camera.gain must be a number \(photo-electrons per count\) or false"),
        ({"camera": {"bits": True}}, r"camera.bits must be an integer \(ADC bits\) or false"),
        ({"camera": {"bits": 12.0}}, r"camera.bits must be an integer, got 12.0"),
        ({"camera": {"mode": 1}}, r"camera.mode must be 'point' or 'integrated'"),
        ({"camera": 5}, r"camera must be a table \[camera\], got 5"),
        ({"camera": {"kernel": 15}}, r"camera.kernel must be a table \[camera.kernel\], got 15"),
        ({"camera": {"stray_light": [1, 2]}}, r"camera.stray_light must be a table .*Python-only"),
        ({"timing": {"frame_steps": 400.5}}, r"timing.frame_steps must be an integer, got 400.5"),
        ({"timing": {"tf": True}}, r"timing.tf must be a real number, got True"),
        ({"timing": []}, r"timing must be a table \[timing\]"),
        ({"plant": {"preset": 1}}, r"plant.preset must be a string"),
        ({"plant": {"A": [["a"]], "B": [1], "C": [1]}}, r"plant.A must hold real numbers only"),
        ({"plant": {"A": [[1, 2], [3]], "B": [1, 0], "C": [1, 0]}}, r"plant.A must be a regular array"),
        ({"plant": {"axis": {"preset": "fsm"}}}, r"plant.axis must be an array of tables \[\[plant.axis\]\]"),
        ({"disturbance": {"kind": 1}},
         r"disturbance.kind must be one of \['band_limited', 'drift', 'vibration', 'white'\]"),
        ({"disturbance": {"kind": "white", "std": "1"}}, r"disturbance.std must be a real number"),
        ({"env": {"axes": "2"}}, r"env.axes must be 1 or 2, got '2'"),
        ({"env": {"axes": True}}, r"env.axes must be 1 or 2, got True"),
        ({"env": {"max_frames": True}}, r"env.max_frames must be an integer or false \(no truncation\), got true"),
        ({"env": {"max_frames": 3.0}}, r"env.max_frames must be an integer, got 3.0"),
        ({"env": {"reference": "a"}}, r"env.reference must hold real numbers only"),
        ({"env": {"init_spread": [1]}}, r"env.init_spread must be a real number"),
        ({"schema": 1}, r"schema must be 'blur-env-config', got 1"),
        ({"version": "1"}, r"version must be an integer \(1\), got '1'"),
        ({"version": True}, r"version must be an integer \(1\), got true"),
    ],
)
def test_wrong_kinds(data, match):
    _error(data, match=match, kind=True)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"camera": {"kernel": {"sigma": -3}}}, r"^setup.toml: camera.kernel.sigma must be > 0, got -3.0$"),
        ({"camera": {"kernel": {"center": [2000, 0]}}}, r"camera.kernel.center \(2000.0, 0.0\) is off the sensor"),
        ({"camera": {"kernel": {"peak": 0}}}, r"camera.kernel.peak must be > 0"),
        ({"camera": {"read_noise": -1}}, r"camera.read_noise must be >= 0"),
        ({"camera": {"gain": 1e20}}, r"camera.gain must lie in"),
        ({"camera": {"bits": 40}}, r"camera.bits must be <= 32, got 40"),
        ({"camera": {"mode": "area"}}, r"camera.mode must be 'point' or 'integrated', got 'area'"),
        ({"camera": {"shape": [0, 10]}}, r"camera.shape must be a non-empty sensor"),
        ({"camera": {"stray_light": {"peak": -1}}}, r"camera.stray_light.peak must be > 0"),
        ({"camera": {"stray_light": [{"peak": 1}, {"sigma": 0}]}}, r"camera.stray_light\[1\].sigma must be > 0"),
        ({"camera": {"stray_light": []}}, r"camera.stray_light must not be empty"),
        ({"camera": {"stray_light_pattern": {"kind": "ramp", "low": -1, "high": 3}}},
         r"camera.stray_light_pattern.low must be >= 0"),
        ({"camera": {"stray_light_pattern": {"kind": "ramp", "low": 1}}},
         r"camera.stray_light_pattern of kind 'ramp' needs low and high; missing high"),
        ({"camera": {"stray_light_pattern": {"kind": "ring", "center": [0, 0], "radius": 1, "width": 0, "peak": 1}}},
         r"camera.stray_light_pattern.width must be > 0"),
        ({"camera": {"stray_light_pattern": {"low": 1}}}, r"camera.stray_light_pattern.kind is required"),
        ({"camera": {"stray_light_pattern": {"kind": "blob"}}}, r"camera.stray_light_pattern.kind must be one of"),
        ({"camera": {"stray_light": {"peak": 1}, "stray_light_pattern": {"kind": "ramp", "low": 1, "high": 2}}},
         r"camera: give either stray_light \(Gaussians\) or stray_light_pattern, not both"),
        ({"camera": {"background": 1e14, "kernel": {"peak": 1e17}}},
         r"^setup.toml: camera with timing \(Te = Timing.exposure_time = 0.1 s\): .* Camera.kernel.peak"),
        ({"timing": {"exposure_steps": 400}}, r"timing.exposure_steps must be < frame_steps"),
        ({"timing": {"tf": 0}}, r"timing.tf must be > 0"),
        ({"timing": {"tf": 1e-300}}, r"^setup.toml: timing.tf must lie in \[1e-09, 1000\] s \(a fast period of 1 ns "
                                     r"to 17 minutes\), got 1e-300$"),
        ({"timing": {"readout_steps": 10**10}}, r"^setup.toml: timing.readout_steps must be at most 100 frame periods "
                                                r"\(100 \* frame_steps = 40000 fast steps\), got 10000000000$"),
        ({"timing": {"start_step": -1}}, r"timing.start_step must be >= 0, got -1"),
        ({"plant": {"preset": "mirror"}}, r"plant.preset must be one of \['fsm'\], got 'mirror'"),
        ({"plant": {"preset": "fsm", "Bw": [1, 0]}}, r"plant: give either preset or the matrices .*not both"),
        ({"plant": {"A": [[1.0]], "B": [[1.0]]}}, r"plant needs preset = 'fsm' or the matrices A, B and C .*missing C"),
        ({"plant": {"A": [[1.0]], "B": [[1.0], [2.0]], "C": [[1.0]]}}, r"plant.B has shape \(2, 1\), expected"),
        ({"plant": {"axis": []}}, r"plant.axis must not be empty: one \[\[plant.axis\]\] table per axis"),
        ({"plant": {"axis": [{"preset": "fsm"}], "preset": "fsm"}}, r"plant.preset: with \[\[plant.axis\]\] tables"),
        ({"plant": {"axis": [{"preset": "fsm"}, {"A": [[1.0, 0.0], [0.0, 1.0]], "B": [1, 0], "C": [1, 0]}]},
          "env": {"axes": 1}},
         r"plant.axis: got 2 \[\[plant.axis\]\] table\(s\) for env.axes = 1"),
        ({"plant": {"axis": [{"preset": "fsm"}, {"A": [[-1.0]], "B": [1], "C": [1]}]},
          "camera": {"shape": [32, 32], "kernel": {"center": [16, 16], "sigma": 3}}, "env": {"axes": 2}},
         r"plant: every axis needs the same order n, got \[2, 1\]"),
        ({"disturbance": {"std": 1}}, r"disturbance.kind is required, one of"),
        ({"disturbance": {"kind": "pink"}}, r"disturbance.kind must be one of .*got 'pink'"),
        ({"disturbance": {"kind": "white", "std": -1}}, r"disturbance.std must be >= 0"),
        ({"disturbance": {"kind": "vibration", "frequencies": [1, 2], "amplitudes": [1]}},
         r"disturbance.amplitudes must match frequencies"),
        ({"disturbance": {"kind": "white", "std": 1e99}}, r"^setup.toml: disturbance White\(std=1e\+99\) moves"),
        ({"env": {"axes": 2}}, r"env.axes=2 needs a 2-D sensor, got camera.shape=\(1, 1600\)"),
        ({"env": {"axes": 3}}, r"env.axes must be 1 or 2, got 3"),
        ({"env": {"max_frames": 0}}, r"env.max_frames must be >= 1, got 0"),
        ({"env": {"reward_scale": -1}}, r"env.reward_scale must be > 0"),
        ({"env": {"action_scale": 1e200}}, r"env.action_scale 1e\+200 of axis 0"),
        ({"env": {"reference": [1, 2]}}, r"env.reference must be finite with 1 value\(s\)"),
        ({"env": {"init_spread": -1}}, r"env.init_spread must be >= 0"),
        ({"version": 2}, r"version 2 is not supported: this blur-env reads config version 1"),
        ({"schema": "blur-env-recording"}, r"schema must be 'blur-env-config', got 'blur-env-recording'"),
    ],
)
@pytest.mark.filterwarnings("ignore::blur_env.validation.ModelWarning")  # an unstable axis on the way
def test_values_out_of_range(data, match):
    _error(data, match=match)


@pytest.mark.parametrize(
    ("data", "field"),
    [
        ({"camera": {"kernel": {"sigma": -3}}}, "camera.kernel.sigma"),
        ({"camera": {"kernel": {"peak": "bright"}}}, "camera.kernel.peak"),
        ({"camera": {"read_noise": -1}}, "camera.read_noise"),
        ({"camera": {"bits": 40}}, "camera.bits"),
        ({"camera": {"stray_light": [{"peak": 1}, {"sigma": 0}]}}, "camera.stray_light[1].sigma"),
        ({"camera": {"stray_light_pattern": {"kind": "ring", "center": [0, 0], "radius": 1, "width": 0, "peak": 1}}},
         "camera.stray_light_pattern.width"),
        ({"camera": {"stray_light_pattern": {"kind": "ramp", "low": 1, "high": 2, "axis": 2}}},
         "camera.stray_light_pattern.axis"),
        ({"plant": {"axis": [{"preset": "fsm"}, {"A": [[1.0]], "B": [[1.0], [2.0]], "C": [[1.0]]}]}},
         "plant.axis[1].B"),
        ({"timing": {"tf": 0}}, "timing.tf"),
        ({"timing": {"start_step": -1}}, "timing.start_step"),
        ({"disturbance": {"kind": "white", "std": -1}}, "disturbance.std"),
        ({"env": {"max_frames": 0}}, "env.max_frames"),
        ({"env": {"init_spread": "wide"}}, "env.init_spread"),
        ({"env": {"axes": 3}}, "env.axes"),
        ({"camera": {"gain": True}}, "camera.gain"),
        ({"version": 2}, "version"),
    ],
)
def test_a_config_error_carries_its_key_path(data, field):
    """The key path is the error's ``field`` (and the source its ``source``), the message
    starts with it: from the part's own error's field (``GaussianKernel.sigma`` built from
    ``[camera.kernel]``), not from its text."""
    with pytest.raises(ConfigError) as info:
        config_from_dict(data, "setup.toml")
    assert info.value.field == field and info.value.source == "setup.toml"
    assert str(info.value).startswith(f"setup.toml: {field}"), str(info.value)


def test_the_key_path_comes_from_the_field_not_from_the_text(monkeypatch):
    """Only the field the error names is relabelled (other mentions in the text stay as the
    part wrote them); an error naming no field is prefixed with its table, its text intact."""
    import blur_env.config as config

    def fails(error):
        def make(**kwargs):
            raise error
        return make

    error = InvalidValueError("Timing.tf must be below Timing.tf_max", "Timing.tf")
    monkeypatch.setattr(config, "Timing", fails(error))
    message = _error({"timing": {"tf": 1.0}}, match=r"^setup.toml: timing.tf must be below Timing.tf_max$")
    monkeypatch.setattr(config, "Timing", fails(ValueError("Timing.tf is odd")))
    assert _error({"timing": {"tf": 1.0}}) == "setup.toml: timing: Timing.tf is odd" != message
    monkeypatch.setattr(config, "Timing", fails(InvalidInputError("Other.x must be a number", "Other.x")))
    assert _error({"timing": {}}, kind=True) == "setup.toml: timing: Other.x must be a number"


def test_config_errors_pickle_with_their_key_path():
    with pytest.raises(ConfigError) as info:
        config_from_dict({"camera": {"kernel": {"peak": "x"}}}, "a.toml")
    back = pickle.loads(pickle.dumps(info.value))
    assert type(back) is ConfigKindError and str(back) == str(info.value)
    assert (back.field, back.source) == ("camera.kernel.peak", "a.toml")


def test_the_whole_config_must_be_a_table():
    _error([1, 2], match="the config must be a table of sections", kind=True)
    with pytest.raises(InvalidInputError, match="source must be a str"):
        config_from_dict({}, source=1)


# files -----------------------------------------------------------------------------------


@pytest.mark.parametrize("text, message", [
    ("[camera.kernel]\nsigma = -3\n", "camera.kernel.sigma must be > 0, got -3.0$"),
    ("version = 2\n", "version 2 is not supported"),
])
def test_load_config_names_the_file(tmp_path, text, message):
    path = tmp_path / "setup.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: {message}"):
        load_config(path)


def test_a_missing_file(tmp_path):
    path = tmp_path / "nope.toml"
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: cannot read the config: No such file"):
        load_config(path)
    with pytest.raises(ConfigError, match="not a config: a directory, not a regular file"):
        load_config(tmp_path)  # a directory


def test_bad_toml_syntax_names_the_line(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text('schema = "blur-env-config"\n\n[camera]\nread_noise = = 5\n')
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: not valid TOML: .*line 4"):
        load_config(str(path))
    path.write_text("[camera]\n[camera]\n")  # a table defined twice
    with pytest.raises(ConfigError, match=r"not valid TOML: .*line 2"):
        load_config(path)


def test_not_utf8(tmp_path):
    path = tmp_path / "latin.toml"
    path.write_bytes(b'name = "\xe9"\n')
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: not valid TOML"):
        load_config(path)


def test_unknown_key_in_a_file(tmp_path):
    path = tmp_path / "setup.toml"
    path.write_text("[camera.kernal]\nsigma = 3\n")
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: unknown key 'camera.kernal'; known in"):
        load_config(path)


def test_load_config_path_kind():
    with pytest.raises(InvalidInputError, match="path must be a str or a path"):
        load_config(3)  # never a file descriptor


def test_written_config_loads(tmp_path):
    kwargs = {"plant": [Plant.fsm(), STIFF], "camera": SMALL, "axes": 2, "disturbance": Vibration(),
              "max_frames": None}
    path = tmp_path / "ran.toml"
    path.write_text(dumps_toml(config_to_dict(**kwargs)))
    _assert_same(kwargs, load_config(path))


# files and configs that cannot hurt (issue 21) ---------------------------------------------


def _load_within(path, timeout: float = 10.0):
    """load_config(path) in a thread: what it raised, or a failure after ``timeout`` s (a FIFO's
    writing end is then opened and closed, which unblocks a stuck reader)."""
    out: dict = {}

    def run():
        try:
            out["value"] = load_config(path)
        except Exception as exc:  # noqa: BLE001 - the test inspects it
            out["value"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(timeout)
    if thread.is_alive():
        os.close(os.open(os.path.realpath(path), os.O_WRONLY | os.O_NONBLOCK))
        pytest.fail(f"load_config({path}) blocked for {timeout} s")
    return out["value"]


@pytest.mark.parametrize(
    ("kind", "what"),
    [("fifo", "a FIFO"), ("fifo-link", "a FIFO"), ("socket", "a socket"), ("device", "a character device"),
     ("directory", "a directory")],
)
def test_a_special_file_as_the_config_is_refused_unopened(tmp_path, kind, what):
    try:
        path = special_file(kind, tmp_path / "setup.toml")
    except PermissionError:
        pytest.skip(f"cannot make {what} here")
    exc = _load_within(path)
    assert isinstance(exc, ConfigError), exc
    assert str(exc).startswith(f"{path}: not a config: {what}") and "not a regular file" in str(exc), exc


def test_a_config_larger_than_the_limit_is_refused(tmp_path):
    path = tmp_path / "setup.toml"
    path.write_bytes(b"# " + b"x" * MAX_CONFIG_BYTES + b"\n")
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: not a config: more than MAX_CONFIG_BYTES = "
                                          rf"{MAX_CONFIG_BYTES} bytes"):
        load_config(path)
    path.write_bytes(b"# " + b"x" * (MAX_CONFIG_BYTES - 3) + b"\n")
    assert load_config(path)["timing"] == Timing()


@pytest.mark.parametrize(
    "text",
    ["a = " + "[" * 3000 + "]" * 3000, "a = " + "{b = " * 3000 + "1" + "}" * 3000,
     "[plant]\nA = " + "[" * 100_000 + "]" * 100_000],
    ids=["arrays", "inline tables", "100 000 levels"],
)
def test_toml_nested_thousands_of_levels_is_a_config_error(tmp_path, text):
    """tomllib raises RecursionError on them: a ConfigError naming the file instead."""
    path = tmp_path / "setup.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: not a usable config: arrays or inline tables "
                                          rf"nested too deeply for the TOML reader \(a config nests at most "
                                          rf"{MAX_DEPTH} levels\)$"):
        load_config(path)


def test_nesting_beyond_max_depth_names_the_key_path(tmp_path):
    deep = 1.0
    for _ in range(MAX_DEPTH):
        deep = [deep]
    _error({"plant": {"A": deep, "B": [1.0], "C": [1.0]}},
           match=rf"^setup.toml: plant.A(\[0\]){{{MAX_DEPTH - 2}}} is nested deeper than {MAX_DEPTH} levels")
    path = tmp_path / "setup.toml"
    path.write_text("A = " + "[" * 40 + "]" * 40)  # within what tomllib parses, beyond MAX_DEPTH
    with pytest.raises(ConfigError, match=r"A(\[0\])+ is nested deeper than 32 levels"):
        load_config(path)


def test_the_deepest_part_of_the_schema_is_within_max_depth():
    kernel = {"sigma": [[9.0, 1.0], [1.0, 4.0]], "peak": 30000.0, "center": [800.0, 0.0]}
    assert config_from_dict({"camera": {"kernel": kernel}})["camera"].kernel.cov.tolist() == [[9.0, 1.0], [1.0, 4.0]]


@pytest.mark.parametrize(
    ("text", "key", "match"),
    [
        ("[plant]\nA = [[-1.0]]\nB = [[1.0]]\nC = [[0.0]]\n", "plant.C", r"plant.C is zero, got C=\[\[0.0\]\]: the "
                                                          r"state never reaches the output, so the spot never moves"),
        ("[plant]\nA = [[-1.0]]\nB = [[0.0]]\nC = [[1.0]]\n", "plant.B", r"plant.B is zero, got B=\[\[0.0\]\]: the "
                                                          r"inputs \(the actions\) never move the mirror's state"),
        ("[[plant.axis]]\npreset = 'fsm'\n[[plant.axis]]\nA = [[0.0, -900.0], [1.0, 0.9]]\nB = [[1.0], [0.0]]\n"
         "C = [[0.0, 900.0]]\n[camera]\nshape = [32, 32]\n[camera.kernel]\ncenter = [16.0, 16.0]\nsigma = 3.0\n"
         "[env]\naxes = 2\n", "plant.axis[1].A", r"plant.axis\[1\].A is unstable: its eigenvalue 0.45\+29.9966j has "
                                                 r"a positive real part"),
    ],
    ids=["C = 0", "B = 0", "unstable axis 1"],
)
def test_a_legal_but_useless_plant_is_warned_about_naming_the_file_and_key(tmp_path, text, key, match):
    path = tmp_path / "setup.toml"
    path.write_text(text)
    with pytest.warns(ModelWarning, match=rf"^{re.escape(str(path))}: {match}") as record:
        kwargs = load_config(path)
    assert kwargs["plant"] is not None  # legal: loaded
    assert [w.message.field for w in record] == [key]  # the key path as an attribute, as errors carry it


def test_the_paper_config_warns_about_nothing():
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelWarning)
        for path in EXAMPLES:
            load_config(path)


def test_a_config_sensor_beyond_max_config_pixels_is_refused(tmp_path):
    """A 70-byte file asking for 2^26 pixels made the load take 770 MB (the env it is checked
    with): a config's sensor has at most 2^24 pixels; Python may build larger ones."""
    path = tmp_path / "setup.toml"
    path.write_text("[camera]\nshape = [8192, 8192]\n[camera.kernel]\ncenter = [4096.0, 4096.0]\n")
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(path))}: camera.shape must have at most 2\^24 = "
                                          rf"{MAX_CONFIG_PIXELS} pixels in a config \(e.g. 4096 x 4096\), got "
                                          r"\[8192, 8192\]"):
        load_config(path)
    assert Camera(shape=(8192, 8192), kernel=GaussianKernel(center=(4096.0, 4096.0))).shape == (8192, 8192)
    kw = config_from_dict({"camera": {"shape": [4096, 4096], "kernel": {"center": [2048.0, 2048.0]}}}, check_env=False)
    assert kw["camera"].shape == (4096, 4096)


def test_check_env_false_checks_the_model_but_builds_no_env(monkeypatch):
    """What a recording's model needs: the parts and their fit, no env (it runs none)."""
    import blur_env.config as config

    def no_env(**kwargs):
        raise AssertionError("the env was built")

    monkeypatch.setattr(config, "TipTiltMirrorEnv", no_env)
    assert config_from_dict({"timing": {"frame_steps": 50, "exposure_steps": 10}}, check_env=False)["timing"] == \
        Timing(frame_steps=50, exposure_steps=10)
    with pytest.raises(ConfigError, match=r"env.axes=2 needs a 2-D sensor"):
        config_from_dict({"env": {"axes": 2}}, check_env=False)
    with pytest.raises(AssertionError, match="the env was built"):
        config_from_dict({})


# sampled kernels: [camera.kernel] type = "sampled" ----------------------------------------------


def _two_gaussians(o: int = 2) -> np.ndarray:
    """An asymmetric table (two offset Gaussians, o samples per pixel): a PSF no Gaussian is."""
    d = np.arange(-8 * o, 8 * o + 1) / o
    x, y = d[None, :], d[:, None]
    return np.exp(-0.5 * ((x + 1.0) ** 2 + y**2) / 2.0) + 0.4 * np.exp(-0.5 * ((x - 2.5) ** 2 + (y - 1.0) ** 2))


def _sampled_camera(**kernel) -> Camera:
    fields = {"oversampling": 2, "flux": 2.0e5, "center": (16.0, 16.0), **kernel}
    return Camera(shape=(32, 32), kernel=SampledKernel(fields.pop("psf", _two_gaussians()), **fields))


def test_a_sampled_kernel_from_a_file_beside_the_config(tmp_path, monkeypatch):
    folder = tmp_path / "lab"
    folder.mkdir()
    psf = _two_gaussians()
    np.save(folder / "psf.npy", psf.astype(np.float32))  # any integer or float dtype
    (folder / "setup.toml").write_text(
        '[camera]\nshape = [32, 32]\n[camera.kernel]\ntype = "sampled"\nfile = "psf.npy"\noversampling = 2\n'
        "flux = 2.0e5\ncenter = [16.0, 15.5]\norigin = [15.0, 16.0]\nrtol = 1e-4\n[env]\naxes = 2\n"
    )
    monkeypatch.chdir(tmp_path)  # the file is found beside the config, not in the working directory
    kernel = load_config(Path("lab") / "setup.toml")["camera"].kernel
    assert kernel == SampledKernel(psf.astype(np.float32).astype(np.float64), oversampling=2, flux=2.0e5,
                                   center=(16.0, 15.5), origin=(15.0, 16.0), rtol=1e-4)


def test_type_gaussian_is_the_default_and_a_gaussian_is_written_as_before():
    given = config_from_dict({"camera": {"kernel": {"type": "gaussian", "sigma": 3.0, "center": [800.0, 0.0]}}})
    assert given["camera"] == Camera(kernel=GaussianKernel(3.0))
    assert config_to_dict(camera=Camera())["camera"]["kernel"] == {
        "sigma": 15.0, "peak": 30000.0, "center": [800.0, 0.0]}  # no type key: files written before stay the same


SAMPLED = {
    "origin at the centroid": {},
    "origin given": {"origin": (15.5, 17.0)},
    "rtol and oversampling": {"rtol": 1e-5, "oversampling": 3},
    "scaled": {"width": (1.1, 0.9), "flux": 1.5e5},
}


@pytest.mark.parametrize("kernel", SAMPLED.values(), ids=SAMPLED.keys())
@pytest.mark.parametrize("mode", ["point", "integrated"])
def test_a_sampled_kernel_round_trips_through_toml(kernel, mode):
    camera = dataclasses.replace(_sampled_camera(**kernel), mode=mode)
    kwargs = {"camera": camera, "axes": 2}
    d = config_to_dict(**kwargs)
    table = d["camera"]["kernel"]
    assert list(table)[:2] == ["type", "psf"] and table["type"] == "sampled"
    assert ("origin" in table) == ("origin" in kernel) and ("width" in table) == ("width" in kernel)
    loaded = _through_toml(kwargs)
    assert loaded["camera"] == camera and loaded["camera"].kernel == camera.kernel  # load(dump(x)) == x
    np.testing.assert_array_equal(loaded["camera"].kernel.psf, camera.kernel.psf)
    gym.make("TipTiltMirror-v0", **loaded).reset(seed=0)


@settings(max_examples=25, deadline=None)
@given(
    h=st.integers(5, 15),
    w=st.integers(5, 15),
    spread=st.tuples(st.floats(1.0, 4.0), st.floats(1.0, 4.0)),
    noise=st.lists(st.floats(0.0, 1.0), min_size=225, max_size=225),
    scale=st.floats(1e-3, 1e6),
    oversampling=st.integers(1, 4),
    flux=st.floats(1e3, 1e5),
    cx=st.floats(10.0, 22.0),
    rtol=st.floats(1e-6, 0.5),
)
def test_any_sampled_kernel_round_trips_by_value(h, w, spread, noise, scale, oversampling, flux, cx, rtol):
    # a blob of any size and scale over a noise floor of arbitrary values: every float must survive
    y, x = np.arange(h)[:, None] - (h - 1) / 2, np.arange(w)[None, :] - (w - 1) / 2
    blob = np.exp(-0.5 * ((x / spread[0]) ** 2 + (y / spread[1]) ** 2))
    table = scale * (blob + 0.01 * np.array(noise[: h * w]).reshape(h, w))
    camera = Camera(shape=(32, 32), kernel=SampledKernel(table, oversampling=oversampling, flux=flux,
                                                         center=(cx, 16.0), rtol=rtol))
    loaded = _through_toml({"camera": camera, "axes": 2})["camera"]
    assert loaded == camera


def test_the_sampled_example_is_the_table_beside_it():
    kwargs = load_config(ROOT / "examples" / "configs" / "sampled_psf.toml")
    kernel = kwargs["camera"].kernel
    table = np.load(ROOT / "examples" / "configs" / "sampled_psf.npy")
    assert isinstance(kernel, SampledKernel) and np.array_equal(kernel.psf, table)
    assert kernel.oversampling == 2 and kernel.flux == 580000.0 and kernel.center.tolist() == [32.0, 32.0]
    peak = kernel.peak * kwargs["timing"].exposure_time + kwargs["camera"].background
    assert 2000.0 < peak < kwargs["camera"].saturation  # bright, and within the ADC


@pytest.mark.parametrize(
    ("kernel", "field", "match", "kind"),
    [
        ({"type": "airy"}, "camera.kernel.type", r"camera.kernel.type must be one of \['gaussian', 'sampled'\], "
                                                 r"got 'airy'", False),
        ({"type": 1}, "camera.kernel.type", r"camera.kernel.type must be one of", True),
        ({"type": "sampled"}, "camera.kernel.psf", r"needs its table as either psf .* or file .*, got neither",
         False),
        ({"type": "sampled", "psf": [[1.0]], "file": "a.npy"}, "camera.kernel.file", r"got both", False),
        ({"psf": [[1.0]]}, "camera.kernel.psf", r"camera.kernel.psf is a key of a sampled kernel: add type = "
                                                r"\"sampled\"", False),
        ({"type": "sampled", "psf": [[1.0]], "sigma": 3.0}, "camera.kernel.sigma",
         r"unknown key 'camera.kernel.sigma'; known in \[camera.kernel\]: type, psf, file, oversampling", False),
        ({"type": "sampled", "psf": [[1.0, -2.0]]}, "camera.kernel.psf",
         r"camera.kernel.psf must be non-negative: 1 sample\(s\) are not, the first -2.0", False),
        ({"type": "sampled", "psf": [[0.0, 0.0]]}, "camera.kernel.psf", r"camera.kernel.psf must not be all zero",
         False),
        ({"type": "sampled", "psf": [[1.0, 2.0], [3.0]]}, "camera.kernel.psf",
         r"camera.kernel.psf must be a regular array", True),
        ({"type": "sampled", "psf": [["a"]]}, "camera.kernel.psf", r"camera.kernel.psf", True),
        ({"type": "sampled", "psf": "psf.npy"}, "camera.kernel.psf",
         r"camera.kernel.psf must be an array of rows .*, got 'psf.npy'", True),
        ({"type": "sampled", "psf": [[1.0]], "oversampling": 0}, "camera.kernel.oversampling",
         r"camera.kernel.oversampling must be >= 1, got 0", False),
        ({"type": "sampled", "psf": [[1.0]], "oversampling": 2.0}, "camera.kernel.oversampling",
         r"camera.kernel.oversampling must be an integer", True),
        ({"type": "sampled", "psf": [[1.0]], "flux": -1.0}, "camera.kernel.flux", r"camera.kernel.flux must be > 0",
         False),
        ({"type": "sampled", "psf": [[1.0]], "rtol": 2.0}, "camera.kernel.rtol", r"camera.kernel.rtol must be in "
                                                                               r"\(0, 1\)", False),
        ({"type": "sampled", "psf": [[1.0]], "origin": [5.0, 0.0]}, "camera.kernel.origin",
         r"camera.kernel.origin must lie on the table", False),
        ({"type": "sampled", "psf": [[1.0]], "center": [2000.0, 0.0]}, "camera.kernel.center",
         r"camera.kernel.center .* off the sensor", False),
        ({"type": "sampled", "file": 3}, "camera.kernel.file", r"camera.kernel.file must be the name of an .npy "
                                                              r"file", True),
        ({"type": "sampled", "file": ""}, "camera.kernel.file", r"camera.kernel.file must be the name", False),
    ],
)
def test_sampled_kernel_errors_name_the_key(kernel, field, match, kind):
    with pytest.raises(ConfigError) as info:
        config_from_dict({"camera": {"kernel": kernel}}, "setup.toml")
    assert info.value.field == field and re.search(match, str(info.value)), str(info.value)
    assert str(info.value).startswith("setup.toml: ") and isinstance(info.value, ConfigKindError) == kind


def test_an_inline_table_beyond_max_psf_samples_is_refused_before_it_is_read(monkeypatch):
    import blur_env.config as config

    monkeypatch.setattr(config, "MAX_PSF_SAMPLES", 15)
    monkeypatch.setattr(config, "SampledKernel", lambda *a, **k: pytest.fail("the table was built"))
    with pytest.raises(ConfigError, match=r"camera.kernel.psf holds 16 samples, more than MAX_PSF_SAMPLES = 15"):
        config_from_dict({"camera": {"kernel": {"type": "sampled", "psf": [[1.0] * 4] * 4}}})
    assert MAX_PSF_SAMPLES == 2**22


def _file_error(tmp_path, name: str = "psf.npy", folder=None) -> ConfigError:
    text = f'[camera]\nshape = [32, 32]\n[camera.kernel]\ntype = "sampled"\nfile = "{name}"\ncenter = [16.0, 16.0]\n'
    (tmp_path / "setup.toml").write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(tmp_path / "setup.toml")
    assert info.value.field == "camera.kernel.file" and str(info.value).startswith(f"{tmp_path / 'setup.toml'}: ")
    return info.value


def test_a_psf_file_that_is_missing_or_no_array_names_the_key_and_the_file(tmp_path):
    exc = _file_error(tmp_path)
    assert re.search(r"camera.kernel.file = 'psf.npy': cannot read '.*psf.npy': No such file", str(exc)), exc
    np.save(tmp_path / "psf.npy", np.array(["a", "b"]))
    exc = _file_error(tmp_path)
    assert isinstance(exc, ConfigKindError) and "must hold integers or floats, got dtype <U1" in str(exc)
    np.save(tmp_path / "psf.npy", np.array([[1.0, -1.0]]))
    exc = _file_error(tmp_path)
    assert re.search(r"camera.kernel.file must be non-negative: .* \(the table read from 'psf.npy'\)", str(exc))
    (tmp_path / "psf.npy").write_bytes(b"\x93NUMPY\x01\x00" + b"\x00" * 4)
    assert "broken .npy header" in str(_file_error(tmp_path))


def test_a_psf_file_larger_than_the_limit_is_refused_unread(tmp_path, monkeypatch):
    import blur_env.files as files

    (tmp_path / "psf.npy").write_bytes(b"\0" * (MAX_NPY_BYTES + 2**16))
    monkeypatch.setattr(files.np, "frombuffer", lambda *a, **k: pytest.fail("read the data"))
    assert re.search(r"the file is \d+ bytes, more than max_bytes = 33554432", str(_file_error(tmp_path)))


@pytest.mark.parametrize("kind", ["fifo", "fifo-link", "socket", "device", "directory"])
def test_a_special_file_as_the_psf_is_refused_unopened(tmp_path, kind):
    try:
        special_file(kind, tmp_path / "psf.npy")
    except PermissionError:
        pytest.skip(f"cannot make a {kind} here")
    text = '[camera]\nshape = [32, 32]\n[camera.kernel]\ntype = "sampled"\nfile = "psf.npy"\ncenter = [16.0, 16.0]\n'
    (tmp_path / "setup.toml").write_text(text)
    exc = _load_within(tmp_path / "setup.toml")  # a FIFO would block the open: it must not be opened
    assert isinstance(exc, ConfigError) and exc.field == "camera.kernel.file", exc
    assert "not a regular file" in str(exc), exc


def test_a_config_without_a_folder_names_no_files(tmp_path):
    np.save(tmp_path / "psf.npy", _two_gaussians())
    data = {"camera": {"shape": [32, 32], "kernel": {"type": "sampled", "file": str(tmp_path / "psf.npy"),
                                                     "center": [16.0, 16.0]}}, "env": {"axes": 2}}
    assert isinstance(config_from_dict(data, folder=tmp_path)["camera"].kernel, SampledKernel)
    with pytest.raises(ConfigError, match=r"camera.kernel.file = '.*psf.npy': this config cannot name files"):
        config_from_dict(data, folder=None)
    with pytest.raises(InvalidInputError, match=r"folder must be a str, a path or None"):
        config_from_dict(data, folder=3)


# stray light that changes: [camera.stray_light_changing] ------------------------------------------

from blur_env import Changing, Linear, Switching, Table  # noqa: E402
from blur_env.stray import Ring  # noqa: E402

CHANGING = [
    Changing(StrayLight(300.0, (100.0, 0.0), 150.0), velocity=(50.0, 0.0), profile=Switching(3.0, low=0.1)),
    Changing((StrayLight(30.0, (1.0, 0.0), [10.0, 3.0]), StrayLight(20.0, (5.0, 0.0), [[100.0, 2.0], [2.0, 50.0]])),
             velocity=(-0.5, 0.0), unit="step", profile=Table([0.0, 1.0, 2.5])),
    Changing(Ramp(10.0, 50.0), profile=Linear(12.0, start=2.0, low=0.5, high=1.5)),
    Changing(Ring((10.0, 0.0), 5.0, 2.0, 40.0), velocity=(1.0, 0.25), unit="step"),
    Changing(StrayLight(5.0)),
]


@pytest.mark.parametrize("light", CHANGING, ids=["switching", "gaussians-table", "ramp-linear", "ring", "plain"])
def test_a_changing_light_round_trips_through_toml(light, tmp_path):
    kwargs = {"camera": Camera(stray_light=light)}
    data = config_to_dict(**kwargs)
    assert data["camera"]["stray_light_changing"] == light.to_dict()
    assert "stray_light" not in data["camera"] and "stray_light_pattern" not in data["camera"]
    path = tmp_path / "changing.toml"
    path.write_text(dumps_toml(data))
    back = load_config(path)
    assert back["camera"] == kwargs["camera"] and back["camera"].stray_changes
    assert back["camera"].stray_light == light
    # the env it builds shows the frames' changing light
    env = TipTiltMirrorEnv(**back)
    env.reset(seed=0)


def test_the_documented_changing_light_loads():
    text = """
[camera.stray_light_changing]
velocity = [50.0, 0.0]        # px per frame
unit = "frame"

[camera.stray_light_changing.light]
kind = "gaussian"
peak = 300.0
center = [0.0, 0.0]
sigma = 150.0

[camera.stray_light_changing.profile]
kind = "switching"
period = 3.0
on = 1.0
"""
    import tomllib

    kwargs = config_from_dict(tomllib.loads(text), "doc.toml")
    light = kwargs["camera"].stray_light
    assert light == Changing(StrayLight(300.0, (0.0, 0.0), 150.0), velocity=(50.0, 0.0),
                             profile=Switching(3.0, on=1.0))
    several = {"camera": {"stray_light_changing": {
        "light": [{"kind": "gaussian", "peak": 10.0}, {"kind": "gaussian", "peak": 5.0, "center": [3, 0]}]}}}
    assert config_from_dict(several, "s.toml")["camera"].stray_light.light[1].peak == 5.0


_CHG = "camera.stray_light_changing"


@pytest.mark.parametrize(
    ("changing", "match", "kind"),
    [
        ({}, rf"{_CHG}.light is required", False),
        ({"light": {"kind": "gaussian"}, "speed": 1}, rf"unknown key '{_CHG}.speed'; known in \[{_CHG}\]: light, "
         "velocity, profile, unit", False),
        ({"light": {"peak": 1.0}}, rf"{_CHG}.light.kind is required", False),
        ({"light": {"kind": "blob"}}, rf"{_CHG}.light.kind must be one of \['gaussian', 'ramp', 'ring'\]", False),
        ({"light": {"kind": "gaussian", "peak": -1.0}}, rf"{_CHG}.light.peak must be > 0", False),
        ({"light": {"kind": "gaussian", "sigma": 1e-9}}, rf"{_CHG}.light.sigma must give a finite", False),
        ({"light": [{"kind": "gaussian", "peak": 1.0}, {"kind": "gaussian", "peak": 2e15}]},
         rf"{_CHG}.light\[1\].peak must be at most 1e\+15", False),
        ({"light": [{"kind": "ring", "center": [0, 0], "radius": 1, "width": 1, "peak": 1}]},
         rf"{_CHG}.light\[0\].kind must be 'gaussian' in a list", False),
        ({"light": {"kind": "ramp", "low": 1, "high": 2}, "velocity": [1.0, 0.0]},
         rf"{_CHG}.velocity must be \(0, 0\) for a Ramp", False),
        ({"light": {"kind": "gaussian"}, "velocity": [1.0]}, rf"{_CHG}.velocity must be a finite pair", False),
        ({"light": {"kind": "gaussian"}, "velocity": "fast"}, rf"{_CHG}.velocity must be a pair", True),
        ({"light": {"kind": "gaussian"}, "unit": "hour"}, rf"{_CHG}.unit must be one of \['frame', 'step'\]", False),
        ({"light": {"kind": "gaussian"}, "unit": 3}, rf"{_CHG}.unit must be one of", True),
        ({"light": {"kind": "gaussian"}, "profile": {"kind": "switching", "period": -1.0}},
         rf"{_CHG}.profile.period must be > 0", False),
        ({"light": {"kind": "gaussian"}, "profile": {"kind": "switching", "period": 2.0, "on": 3.0}},
         rf"{_CHG}.profile.on must be at most", False),
        ({"light": {"kind": "gaussian"}, "profile": {"kind": "table", "values": []}},
         rf"{_CHG}.profile.values must not be empty", False),
        ({"light": {"kind": "gaussian"}, "profile": {"kind": "table", "values": [1.0, -1.0]}},
         rf"{_CHG}.profile.values must be finite and >= 0", False),
        ({"light": {"kind": "gaussian"}, "profile": {"kind": "tabel"}}, rf"{_CHG}.profile.kind must be one of", False),
        ({"light": {"kind": "gaussian"}, "profile": {"kind": "linear", "duration": 2, "slope": 1}},
         rf"{_CHG}.profile.slope is no parameter of a linear", False),
        ({"light": {"kind": "gaussian"}, "profile": 3}, rf"{_CHG}.profile must be a table", True),
        ({"light": {"kind": "gaussian", "peak": 1e14}, "profile": {"kind": "linear", "duration": 1, "high": 20}},
         rf"{_CHG}'s largest value .* must be at most 1e\+15", False),
    ],
)
def test_a_bad_changing_light_names_its_key_path(changing, match, kind):
    _error({"camera": {"stray_light_changing": changing}}, match=match, kind=kind)


def test_a_changing_light_with_a_static_one_is_refused():
    for other in ({"stray_light": {"peak": 1.0}}, {"stray_light_pattern": {"kind": "ramp", "low": 1, "high": 2}}):
        _error({"camera": {**other, "stray_light_changing": {"light": {"kind": "gaussian"}}}},
               match=r"camera: give stray_light(_pattern)? or stray_light_changing .*not both")
