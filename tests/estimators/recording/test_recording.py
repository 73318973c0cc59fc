"""Recordings: estimators.recording.archive (the .npz format of docs/recording.md)."""

from __future__ import annotations

import dataclasses
import json
import re

import gymnasium as gym
import numpy as np
import pytest

import blur_env  # noqa: F401  (registers TipTiltMirror-v0)
from blur_env import (
    Camera,
    GaussianKernel,
    InvalidInputError,
    Plant,
    Ramp,
    Ring,
    SampledKernel,
    StrayLight,
    Timing,
    ramp,
)
from blur_env.config import config_from_dict, config_to_dict
from estimators import IBE, MBE1, MomentEKF
from estimators.recording.archive import SCHEMA, VERSION, Recording, RecordingError, RecordingKindError

SMALL = Camera(shape=(32, 32), kernel=GaussianKernel(3.0, 30000.0, (16, 16)))
STIFF = Plant(A=[[0.0, -3600.0], [1.0, -1.8]], B=[[1.0], [0.0]], C=[[0.0, 900.0]])


def _record(seed: int = 0, **env_kwargs) -> Recording:
    """A recording of the env under zero actions, truth included: frame j's period inputs are
    the steps s0 + jN .. s0 + jN + N - 1, its states x(j, k) those of steps s0 + jN + k."""
    env = gym.make("TipTiltMirror-v0", **env_kwargs)
    base = env.unwrapped
    _, info = env.reset(seed=seed)
    states, inputs, frames = [info["state"]], [], []
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(np.zeros(base.axes, np.float32))
        inputs.append(info["input"])
        states.append(info["state"])
        if info["frame_ready"]:
            frames.append(obs["image"])
        done = terminated or truncated
    t = base.timing
    s0, J = t.start_step, len(frames)
    U = np.array(inputs)[s0 : s0 + J * t.frame_steps].reshape(J, t.frame_steps, base.axes)
    X = np.array(states)[s0 : s0 + J * t.frame_steps + 1]
    config = config_to_dict(**env_kwargs)
    return Recording(
        frames=np.array(frames), inputs=U, timing=t, camera=base.camera, plants=tuple(base.plants), states=X,
        metadata={"source": "TipTiltMirror-v0", "seed": seed, "actions": "zero", "config": config},
    )


@pytest.fixture(scope="module")
def rec() -> Recording:
    return _record(max_frames=3)


@pytest.fixture(scope="module")
def rec2() -> Recording:
    return _record(seed=1, plant=[Plant.fsm(), STIFF], camera=SMALL, axes=2, max_frames=2)


@pytest.fixture()
def saved(tmp_path, rec):
    path = tmp_path / "rec.npz"
    rec.save(path)
    return path


def _arrays(path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _rewrite(path, **changes) -> None:
    """The archive at ``path`` with fields replaced (None: removed), written by plain numpy."""
    arrays = _arrays(path)
    for key, value in changes.items():
        if value is None:
            arrays.pop(key)
        else:
            arrays[key] = value
    with open(path, "wb") as f:
        np.savez_compressed(f, **arrays)


def _load_error(path, match: str, kind: bool = False) -> str:
    with pytest.raises(RecordingError) as info:
        Recording.load(path)
    message = str(info.value)
    assert message.startswith(f"{path}: "), message
    assert re.search(match, message), message
    assert isinstance(info.value, RecordingKindError) == kind, message
    return message


# the recording itself ------------------------------------------------------------------


def test_a_recording_of_the_env(rec):
    assert rec.n_frames == 3 and rec.axes == 1 and rec.has_truth
    assert rec.frames.shape == (3, 1, 1600) and rec.frames.dtype == np.float64
    assert rec.inputs.shape == (3, 400, 1) and rec.states.shape == (1201, 2)
    assert rec.plants == (Plant.fsm(),) and rec.timing == Timing() and rec.camera == Camera()
    assert not rec.frames.flags.writeable and not rec.inputs.flags.writeable and not rec.states.flags.writeable
    with pytest.raises(dataclasses.FrozenInstanceError):
        rec.frames = None
    assert repr(rec).startswith("Recording(3 frames of 1 x 1600, N = 400, axes = 1, with truth")


def test_model_kwargs(rec2):
    kw = rec2.model_kwargs()
    assert kw == {"plant": [Plant.fsm(), STIFF], "timing": rec2.timing, "camera": SMALL, "axes": 2}
    for cls in (IBE, MBE1, MomentEKF):
        est = cls(**kw)
        assert est.axes == 2 and est.camera == SMALL and est.plants == [Plant.fsm(), STIFF]


def test_metadata_is_kept_as_its_json_round_trip():
    r = Recording(frames=np.zeros((1, 1, 1600)), inputs=np.zeros((1, 400, 1)), timing=Timing(), camera=Camera(),
                  plants=[Plant.fsm()], metadata={"shape": (1, 1600), "seed": np.int64(3), "gain": np.float32(0.5)})
    assert r.metadata == {"shape": [1, 1600], "seed": 3, "gain": 0.5}
    assert r.plants == (Plant.fsm(),) and not r.has_truth


def test_frames_beyond_full_scale_are_fine_without_an_adc():
    cam = Camera(bits=None)
    r = Recording(frames=np.full((1, 1, 1600), 1e6), inputs=np.zeros((1, 400, 1)), timing=Timing(), camera=cam,
                  plants=(Plant.fsm(),))
    assert r.frames.max() == 1e6


def test_nan_frames_are_allowed():
    frames = np.zeros((2, 1, 1600))
    frames[0] = np.nan  # a missed frame
    frames[1, 0, 5] = np.nan  # a dead pixel
    r = Recording(frames=frames, inputs=np.zeros((2, 400, 1)), timing=Timing(), camera=Camera(), plants=(Plant.fsm(),))
    assert np.isnan(r.frames[0]).all() and r == r


def _kw(**changes):
    kw = {"frames": np.zeros((2, 1, 1600)), "inputs": np.zeros((2, 400, 1)), "timing": Timing(), "camera": Camera(),
          "plants": (Plant.fsm(),)}
    kw.update(changes)
    return kw


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"frames": np.zeros((1, 1600))}, r"frames must be \(J, H, W\), got shape \(1, 1600\)"),
        ({"frames": np.zeros((0, 1, 1600)), "inputs": np.zeros((0, 400, 1))}, r"at least one frame, got J = 0"),
        ({"frames": np.zeros((2, 1, 800))}, r"frames are 1 x 800 pixels but camera.shape = \(1, 1600\)"),
        ({"frames": np.full((2, 1, 1600), np.inf)}, r"frames must be finite or NaN \(missing\): infinite are 3200"),
        ({"inputs": np.zeros((2, 300, 1))}, r"^inputs has 300 steps per frame but timing.frame_steps = 400$"),
        ({"inputs": np.zeros((3, 400, 1))}, r"inputs has 3 frame period\(s\) but frames has 2 frame\(s\)"),
        ({"inputs": np.zeros((2, 400))}, r"inputs must be \(J, N, axes\) = \(2, 400, axes\), got shape \(2, 400\)"),
        ({"inputs": np.zeros((2, 400, 3))}, r"inputs must have 1 or 2 axes"),
        ({"inputs": np.full((2, 400, 1), np.nan)}, r"inputs must be finite: not finite are 800 value\(s\), the first"),
        ({"plants": (Plant.fsm(), Plant.fsm())}, r"plants has 2 plant\(s\) but inputs has 1 axis$"),
        ({"inputs": np.zeros((2, 400, 2)), "plants": (Plant.fsm(), Plant.fsm())},
         r"model: axes=2 needs a 2-D sensor"),
        ({"camera": SMALL, "frames": np.zeros((2, 32, 32)), "inputs": np.zeros((2, 400, 2)),
          "plants": (Plant.fsm(), Plant(A=[[-1.0]], B=[1.0], C=[1.0]))}, r"model: plant: every axis needs the same"),
        ({"states": np.zeros((800, 2))}, r"states must be \(J N \+ 1, axes n\) = \(801, 2\) .*got shape \(800, 2\)"),
        ({"states": np.zeros((801, 3))}, r"states must be .* = \(801, 2\)"),
        ({"states": np.full((801, 2), np.nan)}, r"states must be finite"),
        ({"metadata": {"x": float("nan")}}, r"metadata must be JSON-able"),
        ({"inputs": np.full((2, 400, 1), 1e300)}, r"^inputs must be at most 1e\+100 in magnitude \(the estimators'"),
        ({"states": np.full((801, 2), -1e300)}, r"^states must be at most 1e\+100 in magnitude"),
        ({"frames": np.full((2, 1, 1600), 4096.0)},
         r"^frames must lie within the camera's ADC range 0 .. 2\^bits - 1 = 4095 \(camera.bits = 12\), or be NaN: "
         r"outside are 3200"),
        ({"frames": np.full((2, 1, 1600), -0.5)}, r"^frames must lie within the camera's ADC range"),
        ({"plants": (Plant(A=[[-1.0]], B=[1.0], C=[1e-35]),)},
         r"^model: plant \(axis 0\): the exposed outputs' gain \|C A\^i\| is 1e-35, outside 1e-30..1e\+30: no "
         r"estimator can use it"),
        ({"metadata": {"x": object()}}, r"metadata must be JSON-able"),
    ],
)
def test_inconsistent_recordings(changes, match):
    with pytest.raises(RecordingError, match=match) as info:
        Recording(**_kw(**changes))
    assert not isinstance(info.value, RecordingKindError)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"frames": np.zeros((2, 1, 1600), complex)}, r"frames must hold real numbers, got dtype complex128"),
        ({"frames": np.zeros((2, 1, 1600), bool)}, r"frames must hold real numbers, got dtype bool"),
        ({"frames": [[[0.5, True]]]}, r"frames must be an array of real numbers"),
        ({"inputs": "zeros"}, r"inputs must be an array of real numbers, got str"),
        ({"timing": {"frame_steps": 400}}, r"timing must be a Timing"),
        ({"camera": None}, r"camera must be a Camera"),
        ({"plants": Plant.fsm()}, r"plants must be a sequence of Plant, one per axis \(e.g. \(plant,\) \* axes\)"),
        ({"plants": ["fsm"]}, r"plants must be a sequence of Plant"),
        ({"states": [["a", "b"]]}, r"states must be an array of real numbers"),
        ({"metadata": [1, 2]}, r"metadata must be a dict"),
    ],
)
def test_wrong_kinds(changes, match):
    with pytest.raises(RecordingKindError, match=match) as info:
        Recording(**_kw(**changes))
    assert isinstance(info.value, InvalidInputError) and isinstance(info.value, TypeError)


# saving and loading ----------------------------------------------------------------------


def test_round_trip(saved, rec):
    back = Recording.load(saved)
    assert back == rec
    np.testing.assert_array_equal(back.frames, rec.frames)
    np.testing.assert_array_equal(back.inputs, rec.inputs)
    np.testing.assert_array_equal(back.states, rec.states)
    assert back.timing == rec.timing and back.camera == rec.camera and back.plants == rec.plants
    assert back.metadata == rec.metadata
    assert config_from_dict(back.metadata["config"])["max_frames"] == 3  # the config it was made with


def test_the_file_is_plain_numpy(saved, rec):
    arrays = _arrays(saved)  # allow_pickle=False: nothing but arrays
    assert sorted(arrays) == ["frames", "inputs", "metadata", "model", "schema", "states", "version"]
    assert str(arrays["schema"]) == SCHEMA == "blur-env-recording" and int(arrays["version"]) == VERSION == 1
    assert arrays["frames"].dtype == np.float64 and arrays["inputs"].shape == (3, 400, 1)
    model = json.loads(str(arrays["model"]))
    assert model["schema"] == "blur-env-config" and model["env"] == {"axes": 1}
    assert config_from_dict(model)["camera"] == rec.camera
    assert json.loads(str(arrays["metadata"]))["seed"] == 0


def test_without_truth(tmp_path, rec):
    bare = dataclasses.replace(rec, states=None, metadata={})
    assert not bare.has_truth
    path = tmp_path / "bare.npz"
    bare.save(path)
    assert "states" not in _arrays(path)
    back = Recording.load(path)
    assert back == bare and back.states is None and back.metadata == {}


def test_two_axes_on_a_small_sensor(tmp_path, rec2):
    assert rec2.axes == 2 and rec2.frames.shape == (2, 32, 32) and rec2.states.shape == (801, 4)
    path = tmp_path / "two.npz"
    rec2.save(str(path))
    back = Recording.load(str(path))
    assert back == rec2 and back.plants == (Plant.fsm(), STIFF)


def test_array_stray_light_is_stored_as_an_image(tmp_path):
    image = ramp((1, 1600), 10.0, 40.0)
    cam = Camera(stray_light=image)
    r = Recording(**_kw(camera=cam))
    path = tmp_path / "stray.npz"
    r.save(path)
    arrays = _arrays(path)
    np.testing.assert_array_equal(arrays["stray_light_image"], image)
    assert "stray_light" not in json.loads(str(arrays["model"]))["camera"]
    assert Recording.load(path) == r


@pytest.mark.parametrize("pattern", [Ramp(10.0, 40.0), Ring((800.0, 0.0), 300.0, 20.0, 50.0)])
def test_a_stray_light_pattern_is_stored_by_value(tmp_path, pattern):
    # a pattern is a value: the recording keeps its parameters (no image) and loads it back equal
    cam = Camera(stray_light=pattern)
    r = Recording(**_kw(camera=cam))
    r.save(tmp_path / "p.npz")
    arrays = _arrays(tmp_path / "p.npz")
    assert "stray_light_image" not in arrays
    back = Recording.load(tmp_path / "p.npz")
    assert back == r and back.camera.stray_light == pattern
    np.testing.assert_array_equal(back.camera.stray_light.image((1, 1600)), pattern.image((1, 1600)))


def test_gaussian_stray_light_is_in_the_model(tmp_path):
    cam = Camera(stray_light=[StrayLight(50, (0, 0), 100), StrayLight(5, (900, 0), 30)])
    r = Recording(**_kw(camera=cam))
    r.save(tmp_path / "g.npz")
    assert "stray_light_image" not in _arrays(tmp_path / "g.npz")
    assert Recording.load(tmp_path / "g.npz").camera == cam


def test_other_real_dtypes_load_as_float64(saved, rec):
    _rewrite(saved, frames=np.round(rec.frames).astype(np.uint16), inputs=rec.inputs.astype(np.float32))
    back = Recording.load(saved)
    assert back.frames.dtype == np.float64 and back.inputs.dtype == np.float64
    np.testing.assert_array_equal(back.frames, np.round(rec.frames))


def test_save_is_atomic(saved, rec, monkeypatch):
    before = saved.read_bytes()

    def broken(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", broken)
    with pytest.raises(OSError) as info:
        dataclasses.replace(rec, metadata={"new": True}).save(saved)
    assert info.value.filename == str(saved)
    assert saved.read_bytes() == before
    assert list(saved.parent.iterdir()) == [saved]  # no temporary file left behind


def test_save_keeps_the_name_as_given(tmp_path, rec):
    path = tmp_path / "run1.rec"
    rec.save(path)
    assert list(tmp_path.iterdir()) == [path]
    assert Recording.load(path) == rec


def test_save_to_a_missing_directory_names_the_path(tmp_path, rec):
    path = tmp_path / "no" / "rec.npz"
    with pytest.raises(FileNotFoundError) as info:
        rec.save(path)
    assert info.value.filename == str(path)


# damaged and foreign files ---------------------------------------------------------------


def test_a_missing_file(tmp_path):
    _load_error(tmp_path / "nope.npz", r"cannot read the recording: No such file")


def test_a_truncated_file(saved):
    data = saved.read_bytes()
    saved.write_bytes(data[: len(data) // 2])
    _load_error(saved, r"not a readable .npz archive \(truncated, corrupted or another format\)|corrupted or truncated")


def test_random_bytes(saved):
    saved.write_bytes(np.random.default_rng(0).bytes(5000))
    _load_error(saved, r"not a readable .npz archive")


def test_an_empty_file(saved):
    saved.write_bytes(b"")
    _load_error(saved, r"not a readable .npz archive .*: No data left in file")


def test_a_npy_file(saved):
    with open(saved, "wb") as f:
        np.save(f, np.zeros(3))
    _load_error(saved, r"a single .npy array, not an .npz archive")


def test_every_damaged_byte_is_a_recording_error(saved):
    data = bytearray(saved.read_bytes())
    rng = np.random.default_rng(1)
    for offset in rng.choice(len(data), size=60, replace=False):
        damaged = bytearray(data)
        damaged[offset] ^= 0xFF
        saved.write_bytes(bytes(damaged))
        try:
            Recording.load(saved)  # a flip in slack (a zip comment, padding) may go unnoticed
        except RecordingError as exc:
            assert str(exc).startswith(f"{saved}: ")
    for cut in (10, 100, len(data) - 30, len(data) - 1):
        saved.write_bytes(bytes(data[:cut]))
        with pytest.raises(RecordingError):
            Recording.load(saved)


def test_damaged_npy_headers_are_recording_errors(saved):
    """An uncompressed archive (np.savez) exposes each member's npy header, which numpy parses
    before any CRC check: every damage there is a RecordingError too."""
    arrays = _arrays(saved)
    with open(saved, "wb") as f:
        np.savez(f, **arrays)
    Recording.load(saved)  # stored members load as well as compressed ones
    data = saved.read_bytes()
    heads = [m.start() for m in re.finditer(rb"\x93NUMPY", data)]
    rng = np.random.default_rng(7)
    for _ in range(300):
        damaged = bytearray(data)
        at = heads[int(rng.integers(len(heads)))] + int(rng.integers(0, 128))
        damaged[at] = int(rng.integers(0, 256))
        saved.write_bytes(bytes(damaged))
        try:
            Recording.load(saved)  # a changed padding byte is harmless
        except RecordingError as exc:
            assert str(exc).startswith(f"{saved}: ")


def test_a_corrupted_member(saved):
    data = bytearray(saved.read_bytes())
    start = data.index(b"frames.npy") + len(b"frames.npy") + 200  # inside the compressed frames
    data[start : start + 50] = bytes(50)
    saved.write_bytes(bytes(data))
    _load_error(saved, r"field 'frames' is corrupted or truncated")


@pytest.mark.parametrize(
    ("changes", "match", "kind"),
    [
        ({"frames": None}, r"missing field\(s\) 'frames'$", False),
        ({"model": None, "metadata": None}, r"missing field\(s\) 'model', 'metadata'", False),
        ({"schema": None}, r"not a blur-env recording: no 'schema' field", False),
        ({"schema": np.array("blur-env-config")}, r"not a blur-env recording: schema 'blur-env-config'", False),
        ({"schema": np.array(1)}, r"field 'schema' must be a string", True),
        ({"version": None}, r"missing field 'version'", False),
        ({"version": np.array(2)}, r"recording version 2 is not supported \(written by a newer blur-env\): "
                                   r"this blur-env reads version 1", False),
        ({"version": np.array(0)}, r"recording version 0 is not supported: this", False),
        ({"version": np.array("1")}, r"field 'version' must be an integer", True),
        ({"extra": np.zeros(2)}, r"unknown field\(s\) \['extra'\]; a version 1 recording holds", False),
        ({"inputs": np.zeros((3, 300, 1))}, r"inputs has 300 steps per frame but timing.frame_steps = 400", False),
        ({"frames": np.zeros((3, 1, 800))}, r"frames are 1 x 800 pixels but camera.shape = \(1, 1600\)", False),
        ({"states": np.zeros((1200, 2))}, r"states must be \(J N \+ 1, axes n\) = \(1201, 2\)", False),
        ({"frames": np.zeros((3, 1, 1600), complex)}, r"frames must hold real numbers, got dtype complex128", True),
        ({"model": np.array("{not json")}, r"field 'model' is not valid JSON", False),
        ({"model": np.array("[1, 2]")}, r"field 'model' must be a JSON object", True),
        ({"model": np.array(json.dumps({"plant": {"preset": "fsm"}, "camera": {}}))},
         r"field 'model' lacks timing", False),
        ({"model": np.array(json.dumps({"plant": {}, "timing": {}, "camera": {}, "disturbance": {"kind": "white"}}))},
         r"field 'model' may hold only plant, timing, camera and env.axes, got disturbance", False),
        ({"model": np.array(json.dumps({"plant": {}, "timing": {}, "camera": {}, "env": {"max_frames": 3}}))},
         r"may hold only .*got env.max_frames", False),
        ({"model": np.array(json.dumps({"plant": {"preset": "fsm"}, "timing": {"frame_steps": 300},
                                        "camera": {}}))},
         r"inputs has 400 steps per frame but timing.frame_steps = 300", False),
        ({"model": np.array(json.dumps({"plant": {"preset": "fsm"}, "timing": {},
                                        "camera": {"kernel": {"sigma": -3}}}))},
         r"model: camera.kernel.sigma must be > 0, got -3.0", False),
        ({"model": np.array(json.dumps({"plant": {"preset": "fsm"}, "timing": {}, "camera": {"read_noise": "5"}}))},
         r"model: camera.read_noise must be a real number", True),
        ({"model": np.array(json.dumps({"plant": {"preset": "fsm"}, "timing": {}, "camera": {}, "env": {"axes": 2}}))},
         r"model: env.axes=2 needs a 2-D sensor", False),
        ({"model": np.array(b"bytes")}, r"field 'model' must be a string", True),
        ({"metadata": np.array("nope")}, r"field 'metadata' is not valid JSON", False),
        ({"metadata": np.array("[]")}, r"field 'metadata' must be a JSON object", True),
        ({"stray_light_image": np.zeros((1, 5))}, r"field 'stray_light_image': .*must have the sensor's shape", False),
    ],
)
def test_bad_fields(saved, changes, match, kind):
    _rewrite(saved, **changes)
    _load_error(saved, match, kind)


def test_model_and_inputs_disagree_on_the_axes(saved, rec):
    model = config_to_dict(plant=[Plant.fsm(), Plant.fsm()], timing=Timing(), camera=SMALL, axes=2)
    _rewrite(saved, model=np.array(json.dumps(model)), frames=np.zeros((3, 32, 32)))
    _load_error(saved, r"the model's env.axes = 2 but inputs has 1 axis$")


def test_load_path_kind():
    with pytest.raises(InvalidInputError, match="path must be a str or a path"):
        Recording.load(0)


def test_a_directory(tmp_path):
    _load_error(tmp_path, r"not a recording: a directory, not a regular file")


# estimators on a recording -----------------------------------------------------------------


def test_estimators_run_on_a_saved_recording(saved, rec):
    back = Recording.load(saved)
    N, n_frames = back.timing.frame_steps, back.n_frames
    ibe = IBE(**back.model_kwargs()).run(back.frames, back.inputs)
    assert ibe.trajectory.shape == back.states.shape == (n_frames * N + 1, 2)
    assert ibe.x_post.shape == (n_frames, 2)
    # the image-blur estimator recovers the fast-rate path from frames and inputs alone
    err = np.abs(ibe.trajectory - back.states)
    assert err[:, 1].max() < 0.02 * np.abs(back.states[:, 1]).max() + 1e-3
    mbe = MBE1(**back.model_kwargs()).run(back.frames, back.inputs)
    assert mbe.trajectory.shape == back.states.shape and np.isfinite(mbe.trajectory).all()


def test_missed_frames_are_predicted_through(tmp_path, rec):
    frames = np.array(rec.frames)
    frames[1] = np.nan
    r = dataclasses.replace(rec, frames=frames)
    r.save(tmp_path / "missed.npz")
    back = Recording.load(tmp_path / "missed.npz")
    assert np.isnan(back.frames[1]).all()
    result = IBE(**back.model_kwargs()).run(back.frames, back.inputs)
    assert result.diagnostics[1].skipped and np.isfinite(result.trajectory).all()


def test_the_truth_is_where_the_docs_say(rec):
    """states[j N + k] is x(j, k): propagating x(j, 0) with the frame's inputs gives x(j + 1, 0)."""
    from estimators import lift

    lifted = lift(rec.plants, rec.timing)
    N = rec.timing.frame_steps
    for j in range(rec.n_frames):
        np.testing.assert_allclose(lifted.next_start(rec.states[j * N], rec.inputs[j]), rec.states[(j + 1) * N],
                                   rtol=1e-9, atol=1e-12)


def test_a_file_written_by_another_tool(tmp_path):
    """The docs/recording.md recipe: plain numpy, a preset plant, uint16 frames."""
    frames = np.full((2, 1, 1600), 100, dtype=np.uint16)
    inputs = np.zeros((2, 400, 1), dtype=np.float32)
    model = {
        "plant": {"preset": "fsm"},
        "timing": {"tf": 1e-3, "frame_steps": 400, "exposure_steps": 100},
        "camera": {"shape": [1, 1600], "kernel": {"sigma": 15.0, "peak": 30000.0, "center": [800.0, 0.0]}},
        "env": {"axes": 1},
    }
    path = tmp_path / "mine.npz"
    np.savez_compressed(
        path, schema=np.array("blur-env-recording"), version=np.array(1),
        frames=frames, inputs=inputs, model=np.array(json.dumps(model)),
        metadata=np.array(json.dumps({"source": "lab camera 3"})),
    )
    rec = Recording.load(path)
    assert rec.plants == (Plant.fsm(),) and rec.camera == Camera() and rec.timing == Timing()
    assert rec.frames.dtype == np.float64 and rec.metadata == {"source": "lab camera 3"} and not rec.has_truth


# a sampled kernel: its table is the member kernel_psf ---------------------------------------------


def _asymmetric_table(o: int = 2) -> np.ndarray:
    d = np.arange(-8 * o, 8 * o + 1) / o
    x, y = d[None, :], d[:, None]
    return np.exp(-0.5 * ((x + 1.0) ** 2 + y**2) / 2.0) + 0.4 * np.exp(-0.5 * ((x - 2.5) ** 2 + (y - 1.0) ** 2))


SAMPLED_CAMERAS = {
    "row, centroid origin": Camera(kernel=SampledKernel.from_gaussian(GaussianKernel(), oversampling=1)),
    "2-D, asymmetric, origin given": Camera(shape=(32, 32), kernel=SampledKernel(
        _asymmetric_table(), oversampling=2, flux=2.0e5, center=(16.0, 15.0), origin=(14.0, 17.5), rtol=1e-4)),
    "2-D, integrated, scaled": Camera(shape=(32, 32), mode="integrated", kernel=SampledKernel(
        _asymmetric_table(), oversampling=2, flux=2.0e5, center=(16.0, 16.0)).scaled(1.1, (0.95, 1.05))),
}


def _sampled_recording(camera: Camera) -> Recording:
    axes = 1 if camera.shape[0] == 1 else 2
    J = 2
    return Recording(frames=np.full((J, *camera.shape), 100.0), inputs=np.zeros((J, 400, axes)), timing=Timing(),
                     camera=camera, plants=(Plant.fsm(),) * axes, metadata={"kernel": "sampled"})


@pytest.fixture()
def sampled_saved(tmp_path):
    path = tmp_path / "sampled.npz"
    _sampled_recording(SAMPLED_CAMERAS["2-D, asymmetric, origin given"]).save(path)
    return path


@pytest.mark.parametrize("camera", SAMPLED_CAMERAS.values(), ids=SAMPLED_CAMERAS.keys())
def test_a_sampled_kernel_is_saved_as_its_table_and_its_fields(tmp_path, camera):
    r = _sampled_recording(camera)
    r.save(tmp_path / "s.npz")
    arrays = _arrays(tmp_path / "s.npz")
    np.testing.assert_array_equal(arrays["kernel_psf"], camera.kernel.psf)
    assert arrays["kernel_psf"].dtype == np.float64
    table = json.loads(str(arrays["model"]))["camera"]["kernel"]
    assert table["type"] == "sampled" and "psf" not in table and "file" not in table
    assert table["oversampling"] == camera.kernel.oversampling and table["flux"] == camera.kernel.flux
    back = Recording.load(tmp_path / "s.npz")
    assert back == r and back.camera == camera and back.camera.kernel == camera.kernel
    assert back.camera.kernel.rank == camera.kernel.rank


def test_a_gaussian_recording_has_no_table(saved):
    assert "kernel_psf" not in _arrays(saved)


def test_estimators_run_on_a_saved_sampled_recording(tmp_path):
    camera = Camera(shape=(32, 32), kernel=SampledKernel.from_gaussian(GaussianKernel(2.0, 30000.0, (16, 16))))
    r = _record(seed=2, camera=camera, axes=2, max_frames=3)
    r.save(tmp_path / "s.npz")
    back = Recording.load(tmp_path / "s.npz")
    assert back == r
    for est in (MBE1, MomentEKF):
        result = est(**back.model_kwargs()).run(back.frames, back.inputs)
        assert np.isfinite(result.trajectory).all()


@pytest.mark.parametrize(
    ("changes", "match", "kind"),
    [
        ({"kernel_psf": None}, r"field 'model' has a sampled camera.kernel \(type = 'sampled'\) but the recording "
                               r"has no field 'kernel_psf'", False),
        ({"kernel_psf": np.zeros((3, 3, 3))}, r"field 'kernel_psf' must be a 2-D table \(h, w\) of samples, got "
                                               r"shape \(3, 3, 3\)", False),
        ({"kernel_psf": np.ones(5)}, r"field 'kernel_psf' must be a 2-D table", False),
        ({"kernel_psf": np.ones((3, 3), complex)}, r"kernel_psf must hold real numbers, got dtype complex128", True),
        ({"kernel_psf": np.ones((3, 3), bool)}, r"kernel_psf must hold real numbers, got dtype bool", True),
        ({"kernel_psf": np.array([["a"]])}, r"kernel_psf must hold real numbers", True),
        ({"kernel_psf": -np.ones((33, 33))}, r"field 'kernel_psf' \(camera.kernel.psf\): camera.kernel.psf must be "
                                             r"non-negative: 1089 sample\(s\) are not", False),
        ({"kernel_psf": np.full((33, 33), np.nan)}, r"field 'kernel_psf' \(camera.kernel.psf\): .*must be finite",
         False),
        ({"kernel_psf": np.zeros((33, 33))}, r"field 'kernel_psf' \(camera.kernel.psf\): .*must not be all zero",
         False),
        ({"kernel_psf": np.ones((4, 4))}, r"camera.kernel.origin must lie on the table", False),
    ],
)
def test_bad_kernel_tables(sampled_saved, changes, match, kind):
    _rewrite(sampled_saved, **changes)
    _load_error(sampled_saved, match, kind)


def _model_kernel(path, **changes) -> str:
    model = json.loads(str(_arrays(path)["model"]))
    model["camera"]["kernel"].update(changes)
    return json.dumps(model)


def test_the_model_holds_no_table_and_names_no_file(sampled_saved, tmp_path):
    np.save(tmp_path / "psf.npy", _asymmetric_table())
    for key, value in (("psf", [[1.0]]), ("file", str(tmp_path / "psf.npy"))):
        model = _model_kernel(sampled_saved, **{key: value})
        saved_model = str(_arrays(sampled_saved)["model"])
        _rewrite(sampled_saved, model=np.array(model))
        _load_error(sampled_saved, rf"field 'model' holds camera.kernel.{key}: a recording stores a sampled "
                                   r"kernel's table as the field 'kernel_psf', and names no files")
        _rewrite(sampled_saved, model=np.array(saved_model))
    # without the member either, a file name is still refused, never opened
    _rewrite(sampled_saved, kernel_psf=None, model=np.array(_model_kernel(sampled_saved, file="psf.npy")))
    _load_error(sampled_saved, r"holds camera.kernel.file")


def test_a_table_without_a_sampled_kernel_is_refused(saved):
    _rewrite(saved, kernel_psf=np.ones((3, 3)))
    _load_error(saved, r"field 'kernel_psf' is given but the model's camera.kernel is no sampled kernel")


def test_a_table_beyond_max_psf_samples_is_refused_before_the_kernel_is_built(sampled_saved, monkeypatch):
    import estimators.recording.archive as archive

    monkeypatch.setattr(archive, "MAX_PSF_SAMPLES", 1000)
    monkeypatch.setattr(archive, "config_from_dict", lambda *a, **k: pytest.fail("the kernel was built"))
    _load_error(sampled_saved, r"field 'kernel_psf' holds 1089 samples, more than MAX_PSF_SAMPLES = 1000")


def test_a_kernel_table_of_another_dtype_loads_as_float64(sampled_saved):
    table = np.round(1000 * _asymmetric_table()).astype(np.uint16)
    _rewrite(sampled_saved, kernel_psf=table)
    kernel = Recording.load(sampled_saved).camera.kernel
    assert kernel.psf.dtype == np.float64 and np.array_equal(kernel.psf, table)


def test_metadata_beyond_what_load_reads_is_refused_at_construction():
    from estimators.recording.archive import MAX_JSON_CHARS

    with pytest.raises(RecordingError, match=r"metadata is \d+ characters as JSON, more than MAX_JSON_CHARS"):
        Recording(**_kw(metadata={"x": "a" * MAX_JSON_CHARS}))


def test_a_simulated_world_with_a_large_table_records_and_loads(tmp_path):
    """blur-env record's recording: the world's setup in the metadata summarizes a table too
    large for JSON (the 721 x 721 of the paper's Gaussian at 4 samples a pixel), and loads."""
    import hashlib

    from estimators.experiments.episode import SETUP_PSF_SAMPLES, paper_setup, setup_dict
    from estimators.experiments.logs import record

    kernel = SampledKernel.from_gaussian(GaussianKernel())
    assert kernel.psf.size > SETUP_PSF_SAMPLES
    kwargs = paper_setup(frames=2, camera=Camera(kernel=kernel))
    setup = setup_dict(kwargs)
    assert setup["camera"]["kernel"]["psf"] == {
        "shape": [721, 721], "sha256": hashlib.sha256(np.ascontiguousarray(kernel.psf)).hexdigest()}
    assert "summarized" in setup["note"]
    r = record(kwargs, 0, config=setup)
    r.save(tmp_path / "big.npz")
    back = Recording.load(tmp_path / "big.npz")
    assert back == r and back.camera.kernel == kernel
    small = paper_setup(frames=2, camera=Camera(kernel=SampledKernel.from_gaussian(GaussianKernel(), oversampling=1,
                                                                                  radius=2.0)))
    assert np.array_equal(setup_dict(small)["camera"]["kernel"]["psf"], small["camera"].kernel.psf)  # inline
