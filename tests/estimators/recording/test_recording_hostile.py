"""Recordings that cannot hurt (issue 21): special files, zip bombs, lying and duplicate members,
hostile JSON, and values that no camera, mirror or estimator can have.

Every crafted file is small on disk and lives in the test's temporary directory; the special
files (FIFOs, sockets, device nodes) are made there too, never a real device.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import threading
import tracemalloc

import numpy as np
import pytest
from hostile_files import (
    BZIP2,
    DEFLATED,
    LZMA,
    MODEL,
    fields,
    load_in_child,
    member,
    npy_bytes,
    npy_header,
    recording_bytes,
    special_file,
    zeros_member,
    zip_bytes,
)
from hypothesis import given, settings
from hypothesis import strategies as st

from blur_env import InvalidInputError
from blur_env.validation import ModelWarning
from estimators.core.base import MAX_INPUT
from estimators.recording.archive import (
    MAX_JSON_CHARS,
    MAX_JSON_DEPTH,
    MAX_RECORDING_BYTES,
    MAX_STATE,
    Recording,
    RecordingError,
    RecordingKindError,
    _Capped,
    _json_depth,
)

J_GIB = (1 << 30) // (1600 * 8)  # frames of the row sensor in 1 GiB of float64


def _write(tmp_path, data: bytes, name: str = "rec.npz"):
    path = tmp_path / name
    path.write_bytes(data)
    return path


def _refused(path, match: str, kind: type = RecordingError, **load) -> str:
    with pytest.raises(kind, match=match) as info:
        Recording.load(path, **load)
    message = str(info.value)
    assert message.startswith(f"{path}: "), message
    return message


def _model(**changes) -> str:
    model = json.loads(json.dumps(MODEL))
    for path, value in changes.items():
        *head, last = path.split("__")
        table = model
        for key in head:
            table = table.setdefault(key, {})
        table[last] = value
    return json.dumps(model)


# special files -----------------------------------------------------------------------------


def _load_with_timeout(path, timeout: float = 10.0):
    """``Recording.load(path)`` in a thread: what it raised, or a failure if it still runs
    after ``timeout`` s (then a FIFO's writing end is opened and closed, which unblocks a
    reader stuck in open(), so that a regression fails instead of hanging the suite)."""
    result: dict = {}

    def run():
        try:
            Recording.load(path)
            result["value"] = "loaded"
        except Exception as exc:  # noqa: BLE001 - the test inspects whatever it was
            result["value"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    thread.join(timeout)
    if thread.is_alive():
        target = os.path.realpath(path)
        fd = os.open(target, os.O_WRONLY | os.O_NONBLOCK)
        os.close(fd)
        thread.join(5.0)
        pytest.fail(f"Recording.load({path}) blocked for {timeout} s")
    return result["value"]


@pytest.mark.parametrize(
    ("kind", "what"),
    [("fifo", "a FIFO"), ("fifo-link", "a FIFO"), ("socket", "a socket"), ("device", "a character device"),
     ("directory", "a directory")],
)
def test_a_special_file_is_refused_before_it_is_opened(tmp_path, kind, what):
    try:
        path = special_file(kind, tmp_path / "rec.npz")
    except PermissionError:  # mknod needs CAP_MKNOD
        pytest.skip(f"cannot make {what} here")
    exc = _load_with_timeout(path)
    assert isinstance(exc, RecordingError) and not isinstance(exc, RecordingKindError), exc
    assert str(exc).startswith(f"{path}: not a recording: {what}"), exc
    assert "not a regular file" in str(exc)


def test_a_path_swapped_for_a_fifo_while_it_is_opened_is_refused(tmp_path, monkeypatch):
    """The kind is checked on the path, then again on the descriptor (opened non-blocking):
    a FIFO put in place between the two checks neither blocks nor is read."""
    regular = tmp_path / "regular.npz"
    regular.write_bytes(recording_bytes())
    fifo = special_file("fifo", tmp_path / "rec.npz")
    real_stat = os.stat
    monkeypatch.setattr(os, "stat", lambda p, *a, **k: real_stat(regular if str(p) == str(fifo) else p, *a, **k))
    exc = _load_with_timeout(fifo)
    assert isinstance(exc, RecordingError) and "a FIFO, not a regular file (it was replaced" in str(exc)


def test_a_dangling_symlink_is_a_missing_file(tmp_path):
    path = tmp_path / "rec.npz"
    os.symlink(tmp_path / "gone.npz", path)
    _refused(path, r"cannot read the recording: No such file")


# sizes: bombs, lying directories, limits ---------------------------------------------------


def test_a_zip_bomb_is_refused_before_it_is_inflated(tmp_path):
    """1 GiB of frames in 1.3 MB on disk (honest sizes, a valid archive): refused from the
    zip directory, in a child whose peak memory stays under 500 MB (np.load took 1.1 GB)."""
    path = _write(tmp_path, recording_bytes([zeros_member("frames.npy", (J_GIB, 1, 1600)),
                                             zeros_member("inputs.npy", (J_GIB, 400, 1))]))
    assert path.stat().st_size < 2e6
    outcome, peak = load_in_child("recording", path)
    assert outcome == (f"refused: {path}: field 'frames' declares {J_GIB * 12800 + 128} bytes, more than "
                       f"max_bytes = {MAX_RECORDING_BYTES}"), outcome
    assert peak < 500, peak
@pytest.mark.slow


def test_a_recording_at_the_size_limit_loads_in_well_under_500_mb(tmp_path):
    """The worst a consistent file can ask: 128 MiB of float64 frames and inputs. Loading
    adopts the arrays it reads (one copy), so the child peaks near the limit plus the
    interpreter, not at twice the limit."""
    J = MAX_RECORDING_BYTES // (2000 * 8)
    path = _write(tmp_path, recording_bytes([zeros_member("frames.npy", (J, 1, 1600)),
                                             zeros_member("inputs.npy", (J, 400, 1))]))
    outcome, peak = load_in_child("recording", path)
    assert outcome == "loaded", outcome
    assert peak < 400, peak


def test_one_byte_more_than_max_bytes_is_refused(tmp_path):
    """max_bytes is exact: every array as its float64 copy (at least 8 bytes a value)."""
    path = _write(tmp_path, recording_bytes(states=np.zeros((801, 2))))
    with np.load(path, allow_pickle=False) as z:
        need = sum(z[k].size * max(z[k].dtype.itemsize, 8) for k in z.files)
    assert Recording.load(path, max_bytes=need).has_truth
    _refused(path, rf"field '\w+' holds .* more than the \d+ bytes that max_bytes = {need - 1} leaves",
             max_bytes=need - 1)


def test_max_bytes_counts_the_float64_copy(tmp_path):
    """uint8 frames of 3 200 bytes become 25 600 bytes of float64: that is what counts."""
    path = _write(tmp_path, recording_bytes(frames=np.full((2, 1, 1600), 100, np.uint8)))
    assert Recording.load(path).frames.dtype == np.float64
    _refused(path, r"field 'frames' holds 3200 values of uint8 \(25600 bytes as float64\), more than the \d+ "
                   r"bytes that max_bytes = 20000 leaves", max_bytes=20000)


def test_max_bytes_is_checked():
    with pytest.raises(ValueError, match=r"max_bytes must be >= 1, got 0"):
        Recording.load("x.npz", max_bytes=0)
    with pytest.raises(InvalidInputError, match="max_bytes must be an integer"):
        Recording.load("x.npz", max_bytes=1e9)


def test_a_file_larger_than_any_recording_is_refused_unread(tmp_path):
    path = _write(tmp_path, bytes(4_000_000))
    _refused(path, r"the file is 4000000 bytes, more than a recording of at most max_bytes = 1000000 bytes can be",
             max_bytes=1_000_000)


def test_a_declared_size_smaller_than_the_data_is_a_damaged_member(tmp_path):
    """The directory says 12 928 bytes; the deflate stream holds 1 GiB. zipfile stops at the
    declared size, the capped stream would too, and the CRC of the whole gives it away: the
    reader never holds more than the declared bytes."""
    lying = zeros_member("frames.npy", (1, 1, 1600), nbytes=1 << 30, file_size=len(npy_header((1, 1, 1600))) + 12800)
    path = _write(tmp_path, recording_bytes([lying, member("inputs.npy", npy_bytes(np.zeros((1, 400, 1))))]))
    tracemalloc.start()
    try:
        _refused(path, r"field 'frames' is corrupted or truncated: Bad CRC-32")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 50e6, peak


def test_a_declared_size_larger_than_the_data_is_a_truncated_member(tmp_path):
    data = npy_bytes(np.full((2, 1, 1600), 100.0))
    path = _write(tmp_path, recording_bytes([member("frames.npy", data, DEFLATED, file_size=len(data) + 8000)]))
    _refused(path, r"field 'frames'(: its npy header declares .* but the member holds 33600| is corrupted)")


def test_a_header_that_declares_more_than_the_member_holds(tmp_path):
    data = npy_header((10**6, 1, 1600)) + bytes(25600)
    path = _write(tmp_path, recording_bytes([member("frames.npy", data)]))
    _refused(path, r"field 'frames': its npy header declares \(1000000, 1, 1600\) of float64 \(12800000000 bytes "
                   r"of data\) but the member holds 25600")


def test_a_ratio_deflate_cannot_give_is_a_lie(tmp_path):
    data = npy_bytes(np.full((2, 1, 1600), 100.0))
    m = member("frames.npy", data, DEFLATED)
    path = _write(tmp_path, recording_bytes([dict(m, file_size=2000 * m["compress_size"])]))
    _refused(path, r"field 'frames' declares \d+ bytes from \d+ stored ones, more than its method can give "
                   r"\(deflate expands at most 1032-fold\)")


def test_the_capped_stream_never_yields_more_than_declared():
    stream = _Capped(io.BytesIO(bytes(100)), 60, "frames")
    assert len(stream.read(50)) == 50
    with pytest.raises(RecordingError, match=r"field 'frames' inflates beyond its declared 60 bytes"):
        stream.read(50)
    assert len(_Capped(io.BytesIO(bytes(60)), 60, "x").read()) == 60


@pytest.mark.parametrize(("method", "name"), [(BZIP2, 12), (LZMA, 14)])
def test_other_compression_methods_are_refused(tmp_path, method, name):
    """bzip2 and LZMA inflate a whole block at once (zipfile cannot cap them): numpy writes
    stored or deflated members, and nothing else is read."""
    data = npy_bytes(np.full((2, 1, 1600), 100.0))
    path = _write(tmp_path, recording_bytes([member("frames.npy", data, method=method)]))
    _refused(path, rf"field 'frames' is compressed with zip method {name}; a recording's members are stored or "
                   r"deflated")


def test_an_encrypted_member_is_refused(tmp_path):
    path = _write(tmp_path, recording_bytes([member("frames.npy", npy_bytes(np.zeros((2, 1, 1600))), flags=1)]))
    _refused(path, r"field 'frames' is encrypted")


def test_too_many_members(tmp_path):
    extra = [member(f"x{i}.npy", npy_bytes(np.zeros(1))) for i in range(11)]
    path = _write(tmp_path, recording_bytes(extra))
    _refused(path, r"the archive has 17 members; a recording has at most 16")


def test_a_huge_zip_directory_is_refused_before_it_is_parsed(tmp_path):
    extra = [member("a" * 40000 + f"{i}.npy", npy_bytes(np.zeros(1))) for i in range(2)]
    path = _write(tmp_path, recording_bytes(extra))
    _refused(path, r"the zip directory is \d+ bytes, more than the 65536 a recording's at most 16 members take")


# duplicate and foreign members -------------------------------------------------------------


def test_duplicate_members_are_refused_not_the_last_taken(tmp_path):
    second = member("frames.npy", npy_bytes(np.full((2, 1, 1600), 3000.0)))
    path = _write(tmp_path, zip_bytes([member(f"{k}.npy", v) for k, v in fields().items()] + [second]))
    _refused(path, r"field 'frames' is stored 2 times in the archive \(members 'frames.npy', 'frames.npy'\): a "
                   r"recording holds each field once")


def test_a_member_with_and_without_npy_is_a_duplicate(tmp_path):
    path = _write(tmp_path, recording_bytes([member("frames", npy_bytes(np.zeros((2, 1, 1600))))]))
    _refused(path, r"field 'frames' is stored 2 times in the archive \(members 'frames.npy', 'frames'\)")


def test_a_pickle_member_is_refused_unread(tmp_path):
    data = npy_header((2,), "|O") + b"\x80\x04N." * 4
    path = _write(tmp_path, recording_bytes([member("frames.npy", data)]))
    _refused(path, r"field 'frames' holds Python objects \(a pickle\), which a recording never does")


@pytest.mark.parametrize("version", [(3, 0), (9, 9)])
def test_an_unknown_npy_version_is_refused(tmp_path, version):
    data = bytearray(npy_bytes(np.zeros((2, 1, 1600))))
    data[6:8] = bytes(version)
    path = _write(tmp_path, recording_bytes([member("frames.npy", bytes(data))]))
    _refused(path, rf"field 'frames' is an .npy array of format version \({version[0]}, {version[1]}\)")


def test_a_negative_dimension_is_refused(tmp_path):
    data = npy_header((-2, -1, 1600)) + bytes(25600)
    path = _write(tmp_path, recording_bytes([member("frames.npy", data)]))
    _refused(path, r"field 'frames': its npy header declares a negative dimension, shape \(-2, -1, 1600\)")


def test_a_fortran_order_member_loads(tmp_path):
    frames = np.asfortranarray(np.arange(2 * 1 * 1600, dtype=float).reshape(2, 1, 1600) % 4000)
    path = _write(tmp_path, recording_bytes(frames=frames))
    np.testing.assert_array_equal(Recording.load(path).frames, frames)


# hostile JSON ------------------------------------------------------------------------------


@pytest.mark.parametrize("key", ["model", "metadata"])
def test_json_nested_100000_levels_is_refused_without_recursion(tmp_path, key):
    deep = "[" * 100_000 + "]" * 100_000
    path = _write(tmp_path, recording_bytes(**{key: deep}))
    _refused(path, rf"field '{key}' is nested deeper than {MAX_JSON_DEPTH} levels")


def test_json_depth_limit_is_exact_and_strings_do_not_count(tmp_path):
    ok = {"note": "[{" * 50_000, "deep": json.loads("[" * (MAX_JSON_DEPTH - 1) + "]" * (MAX_JSON_DEPTH - 1))}
    path = _write(tmp_path, recording_bytes(metadata=json.dumps(ok)))
    assert Recording.load(path).metadata == ok
    too_deep = '{"deep": ' + "[" * MAX_JSON_DEPTH + "]" * MAX_JSON_DEPTH + "}"
    path = _write(tmp_path, recording_bytes(metadata=too_deep))
    _refused(path, rf"field 'metadata' is nested deeper than {MAX_JSON_DEPTH} levels")


@pytest.mark.parametrize(
    ("key", "text", "dup"),
    [
        ("metadata", '{"seed": 1, "seed": 2}', "seed"),
        ("metadata", '{"a": {"b": 1, "b": 1}}', "b"),
        ("model", _model()[:-1] + ', "timing": {"tf": 0.5}}', "timing"),
        ("model", _model().replace('"frame_steps": 400', '"frame_steps": 400, "frame_steps": 300'), "frame_steps"),
    ],
)
def test_duplicate_json_keys_are_refused(tmp_path, key, text, dup):
    path = _write(tmp_path, recording_bytes(**{key: text}))
    _refused(path, rf"field '{key}' has the JSON key '{dup}' twice in one object")


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ('{"x": NaN}', "holds NaN, which strict JSON has not"),
        ('{"x": Infinity}', "holds Infinity, which strict JSON has not"),
        ('{"x": [-Infinity]}', "holds -Infinity, which strict JSON has not"),
        ('{"x": 1e400}', "holds the number 1e400, beyond the float range"),
        ('{"x": ' + "9" * 5000 + "}", "is not valid JSON: Exceeds the limit"),
    ],
)
def test_non_finite_json_numbers_are_refused(tmp_path, text, match):
    path = _write(tmp_path, recording_bytes(metadata=text))
    _refused(path, rf"field 'metadata' {match}")


def test_nan_in_the_model_is_refused_at_the_json(tmp_path):
    path = _write(tmp_path, recording_bytes(model=_model().replace('"tf": 0.001', '"tf": NaN')))
    _refused(path, r"field 'model' holds NaN")


def test_a_json_field_longer_than_the_limit_is_refused_unread(tmp_path):
    text = json.dumps({"x": "a" * MAX_JSON_CHARS})
    path = _write(tmp_path, recording_bytes(metadata=text))
    _refused(path, rf"field 'metadata' holds {len(text)} characters, more than MAX_JSON_CHARS = {MAX_JSON_CHARS}")


def test_a_code_point_beyond_unicode_is_refused(tmp_path):
    """numpy would make a broken str of it (SystemError on first use)."""
    data = npy_header((), "<U2") + np.array([0xFFFFFFFF, 65], "<u4").tobytes()
    path = _write(tmp_path, recording_bytes([member("metadata.npy", data)]))
    _refused(path, r"field 'metadata' is no unicode text: it holds the code point 0xffffffff, beyond U\+10FFFF")


# values no camera, mirror or estimator can have ----------------------------------------------


def test_inputs_beyond_the_estimators_limit_are_refused_at_load(tmp_path):
    U = np.zeros((2, 400, 1))
    U[1, 7, 0] = -1e300
    path = _write(tmp_path, recording_bytes(inputs=U))
    _refused(path, r"inputs must be at most 1e\+100 in magnitude \(the estimators' limit, beyond which the lifted "
                   r"states overflow\): beyond are 1 value\(s\), the first -1e\+300 at index \(1, 7, 0\)")
    U[1, 7, 0] = -MAX_INPUT
    path = _write(tmp_path, recording_bytes(inputs=U))
    assert Recording.load(path).inputs.min() == -MAX_INPUT


def test_states_whose_errors_would_overflow_are_refused(tmp_path):
    X = np.zeros((801, 2))
    X[5, 1] = 1e300
    path = _write(tmp_path, recording_bytes(states=X))
    _refused(path, r"states must be at most 1e\+100 in magnitude \(the env's bound on a state; an estimate's squared "
                   r"error must stay finite\): beyond are 1 value\(s\), the first 1e\+300 at index \(5, 1\)")
    X[5, 1] = MAX_STATE
    path = _write(tmp_path, recording_bytes(states=X))
    assert Recording.load(path).states.max() == MAX_STATE


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"timing__tf": 1e-300}, r"model: timing.tf must lie in \[1e-09, 1000\] s"),
        ({"timing__readout_steps": 10**10}, r"model: timing.readout_steps must be at most 100 frame periods"),
        ({"plant": {"A": [[-1.0]], "B": [[1.0]], "C": [[1e-40]]}},
         r"model: plant \(axis 0\): the exposed outputs' gain \|C A\^i\| is 1e-40, outside 1e-30..1e\+30: no "
         r"estimator can use it"),
    ],
)
def test_a_model_no_camera_mirror_or_estimator_can_have(tmp_path, change, match):
    path = _write(tmp_path, recording_bytes(model=_model(**change)))
    _refused(path, match)


@pytest.mark.parametrize("value", [4096.0, 1e6, -1.0])
def test_frames_outside_the_adc_range_are_refused(tmp_path, value):
    frames = np.full((2, 1, 1600), 100.0)
    frames[1, 0, 3] = value
    frames[0, 0, 0] = np.nan  # a missing pixel is no count
    path = _write(tmp_path, recording_bytes(frames=frames))
    _refused(path, rf"frames must lie within the camera's ADC range 0 .. 2\^bits - 1 = 4095 \(camera.bits = 12\), "
                   rf"or be NaN: outside are 1 value\(s\), the first {value!r} at index \(1, 0, 3\); frames that "
                   "exceed full scale cannot come from this camera")


def test_full_scale_itself_and_a_camera_without_adc_load(tmp_path):
    frames = np.full((2, 1, 1600), 100.0)
    frames[0, 0, :10] = 4095.0
    assert Recording.load(_write(tmp_path, recording_bytes(frames=frames))).frames.max() == 4095.0
    frames[1] = 1e6
    path = _write(tmp_path, recording_bytes(frames=frames, model=_model(camera__bits=False)), "no_adc.npz")
    assert Recording.load(path).camera.bits is None


def test_an_unstable_plant_is_warned_about_naming_the_file_and_the_eigenvalue(tmp_path):
    plant = {"A": [[0.0, -400.0], [1.0, 5.0]], "B": [[1.0], [0.0]], "C": [[0.0, 900.0]]}
    path = _write(tmp_path, recording_bytes(model=_model(plant=plant)))
    with pytest.warns(ModelWarning, match=rf"^{path}: model: plant.A is unstable: its eigenvalue 2.5\+19.8431j has a "
                                          r"positive real part"):
        rec = Recording.load(path)
    assert rec.plants[0].A[1, 1] == 5.0  # legal: loaded


def test_a_zero_output_matrix_is_warned_about_and_refused(tmp_path):
    plant = {"A": [[0.0, -400.0], [1.0, -0.6]], "B": [[1.0], [0.0]], "C": [[0.0, 0.0]]}
    path = _write(tmp_path, recording_bytes(model=_model(plant=plant)))
    with pytest.warns(ModelWarning, match=rf"^{path}: model: plant.C is zero"):
        _refused(path, r"model: plant \(axis 0\): the exposed outputs' gain \|C A\^i\| is 0")


def test_a_zero_input_matrix_is_warned_about_and_loads(tmp_path):
    plant = {"A": [[0.0, -400.0], [1.0, -0.6]], "B": [[0.0], [0.0]], "C": [[0.0, 900.0]]}
    path = _write(tmp_path, recording_bytes(model=_model(plant=plant)))
    with pytest.warns(ModelWarning, match=rf"^{path}: model: plant.B is zero, got B=\[\[0.0\], \[0.0\]\]"):
        assert Recording.load(path).plants[0].B.sum() == 0
@pytest.mark.slow


def test_estimate_on_a_recording_the_estimators_cannot_use_exits_2(tmp_path):
    """The issue's case: inputs of 1e300 loaded, then `estimate` died with a ValueError
    traceback. Refused at load, the CLI's exit 2 names the file and the field."""
    path = _write(tmp_path, recording_bytes(inputs=np.full((2, 400, 1), 1e300)))
    out = tmp_path / "est.npz"
    proc = subprocess.run([sys.executable, "-m", "estimators.cli", "estimate", str(path), "--out", str(out)],
                          capture_output=True, text=True, timeout=120,
                          env={**os.environ, "OPENBLAS_NUM_THREADS": "1", "MPLBACKEND": "Agg"})
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and f"{path}: inputs must be at most 1e+100" in proc.stderr
    assert not out.exists()


def _depth(value) -> int:
    """The nesting of a parsed JSON value, computed on the value (the identity's other side)."""
    if isinstance(value, dict):
        return 1 + max(map(_depth, value.values()), default=0)
    if isinstance(value, list):
        return 1 + max(map(_depth, value), default=0)
    return 0


JSON_VALUES = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(alphabet='[]{}"\\ab,:', max_size=8),
    lambda children: st.lists(children, max_size=3) | st.dictionaries(st.text('[]{}"\\k', max_size=4), children,
                                                                       max_size=3),
    max_leaves=30,
)


@settings(max_examples=200, deadline=None, derandomize=True, database=None)
@given(JSON_VALUES)
def test_the_depth_scan_is_the_depth_of_the_parsed_value(value):
    """Brackets, quotes and backslashes inside strings never count: for every JSON text the
    scan before parsing gives the nesting of what json.loads returns."""
    assert _json_depth(json.dumps(value)) == _depth(value)


def test_runs_of_escaped_quotes_are_scanned_in_linear_time(tmp_path):
    """'"\\"\\"\\"...' made a regular expression for strings backtrack quadratically (a hang):
    the scan is linear, and the file is refused within the 10 s of the issue."""
    path = _write(tmp_path, recording_bytes(metadata='"\\' * (MAX_JSON_CHARS // 2)))
    exc = _load_with_timeout(path)
    assert isinstance(exc, RecordingError) and "field 'metadata' is not valid JSON" in str(exc), exc


# a sampled kernel's table (kernel_psf) is a member like the others --------------------------------

SAMPLED_MODEL = json.dumps({**MODEL, "camera": {"shape": [1, 1600], "kernel": {
    "type": "sampled", "oversampling": 1, "flux": 4.0e7, "center": [800.0, 0.0]}}})


def test_an_honest_sampled_recording_loads(tmp_path):
    d = np.arange(-45, 46)
    table = np.exp(-0.5 * (d[None, :] ** 2 + d[:, None] ** 2) / 225.0)
    path = _write(tmp_path, recording_bytes(model=SAMPLED_MODEL, kernel_psf=table))
    kernel = Recording.load(path).camera.kernel
    assert np.array_equal(kernel.psf, table) and kernel.flux == 4.0e7


def test_a_kernel_table_bomb_is_refused_before_it_is_inflated(tmp_path):
    """2 GiB of table in about 2 MB on disk: refused from the zip directory, in a child whose
    peak memory stays small."""
    path = _write(tmp_path, recording_bytes([zeros_member("kernel_psf.npy", (2**14, 2**14))], model=SAMPLED_MODEL))
    assert path.stat().st_size < 4e6
    outcome, peak = load_in_child("recording", path)
    assert outcome.startswith(f"refused: {path}: field 'kernel_psf' declares {2**31 + 128} bytes, more than "
                              f"max_bytes = {MAX_RECORDING_BYTES}"), outcome
    assert peak < 500, peak


def test_a_kernel_table_within_the_budget_but_beyond_max_psf_samples_is_refused(tmp_path):
    """2^22 + 1 samples (32 MiB, within the 128 MiB budget): refused before the kernel factorizes it."""
    path = _write(tmp_path, recording_bytes([zeros_member("kernel_psf.npy", (2049, 2049))], model=SAMPLED_MODEL))
    _refused(path, r"field 'kernel_psf' holds 4198401 samples, more than MAX_PSF_SAMPLES = 4194304")


def test_a_pickled_kernel_table_is_refused_unread(tmp_path):
    data = npy_header((2, 2), "|O") + b"\x80\x04N." * 4
    path = _write(tmp_path, recording_bytes([member("kernel_psf.npy", data)], model=SAMPLED_MODEL))
    _refused(path, r"field 'kernel_psf' holds Python objects \(a pickle\), which a recording never does")
