"""Fuzz (issue 21): hostile recordings and configs never give a traceback, a hang or a memory blow-up.

Hypothesis draws recordings (random dtypes and shapes, values beyond every limit, random
JSON nesting, duplicate keys and members, other compression methods, declared sizes that
lie, zip bombs of up to a GiB, truncations and flipped bytes, special files) and configs
(deep nesting, duplicate keys, values no camera or mirror can have, random bytes, special
files). Each case is loaded in a thread with a 10 s limit under tracemalloc: the load either
succeeds or raises RecordingError / ConfigError (what the CLI maps to exit 2), and numpy's
and Python's allocations peak under 500 MB. A few cases go through ``blur-env estimate`` and
``blur-env compare --config`` in a child process: exit 2, the file named, no traceback.

Deterministic (derandomize) and bounded: about a minute of CPU in all.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import tracemalloc
import warnings

import numpy as np
import pytest
from hostile_files import (
    BZIP2,
    DEFLATED,
    LZMA,
    MODEL,
    STORED,
    fields,
    member,
    npy_bytes,
    npy_header,
    recording_bytes,
    special_file,
    zeros_member,
    zip_bytes,
)
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from blur_env.config import ConfigError, load_config
from estimators.recording.archive import Recording, RecordingError

LIMIT_S = 10.0
LIMIT_BYTES = 500e6
SETTINGS = settings(max_examples=200, deadline=None, derandomize=True, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.function_scoped_fixture])
SPECIAL = ("fifo", "fifo-link", "socket", "device", "directory")


def _bounded(load, path) -> tuple[object, float]:
    """``load(path)`` in a thread within LIMIT_S, under tracemalloc: (result or exception, peak bytes)."""
    out: dict = {}

    def run():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # ModelWarning and friends: legal models, not failures
            try:
                out["value"] = load(path)
            except BaseException as exc:  # noqa: BLE001 - the test judges it
                out["value"] = exc

    tracemalloc.start()
    try:
        thread = threading.Thread(target=run, daemon=True)
        thread.start()
        thread.join(LIMIT_S)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    if thread.is_alive():
        if os.path.exists(path) and not os.path.isfile(path):  # unblock a reader stuck on a FIFO
            try:
                os.close(os.open(os.path.realpath(path), os.O_WRONLY | os.O_NONBLOCK))
            except OSError:
                pass
        pytest.fail(f"{load.__qualname__}({path}) ran past {LIMIT_S} s")
    return out["value"], peak


def _event(value, path) -> None:
    """What became of the case, for --hypothesis-show-statistics."""
    event(f"refused: {str(value)[len(str(path)) + 2:][:28]}" if isinstance(value, BaseException) else "loaded")


def _check(value, peak: float, allowed: type, path) -> None:
    if isinstance(value, BaseException):
        assert isinstance(value, allowed), f"{type(value).__name__}: {value}"
        assert str(value).startswith(f"{path}: "), value
    assert peak < LIMIT_BYTES, peak


# recordings --------------------------------------------------------------------------------

DTYPES = ["<f8", ">f8", "<f4", "<f2", "<u2", "|u1", "<i8", ">i4", "<c16", "|b1", "<U3", "|V8", "<M8[s]", "|S4"]
FILLS = [0.0, 100.0, 4095.0, 5000.0, -1.0, 1e100, 1e300, np.nan, np.inf]


@st.composite
def arrays(draw, shape):
    dtype = np.dtype(draw(st.sampled_from(DTYPES)) if draw(st.integers(0, 3)) == 0 else "<f8")
    if draw(st.integers(0, 5)) == 0:  # a random shape instead of the right one
        shape = tuple(draw(st.lists(st.integers(0, 5), min_size=0, max_size=4)))
    fill = draw(st.sampled_from(FILLS)) if draw(st.booleans()) else 100.0
    with np.errstate(all="ignore"):
        if dtype.kind in "fiucb":
            return np.full(shape, fill).astype(dtype)
        return np.zeros(shape, dtype)


def _nested(depth: int, kind: str) -> str:
    if kind == "list":
        return "[" * depth + "]" * depth
    return '{"a": ' * depth + "1" + "}" * depth


@st.composite
def json_texts(draw, valid: str):
    choice = draw(st.integers(0, 12))
    if choice == 0 or choice > 6:
        return valid
    if choice == 1:
        return _nested(draw(st.sampled_from([1, 63, 64, 65, 1000, 100_000])), draw(st.sampled_from(["list", "obj"])))
    if choice == 2:
        return valid[:-1] + ', ' + valid[1:]  # every top-level key twice
    if choice == 3:
        return valid.replace("0.001", draw(st.sampled_from(["NaN", "Infinity", "-Infinity", "1e400", "1e-300"])))
    if choice == 4:
        return draw(st.text(max_size=40))
    if choice == 5:  # the model's values beyond the limits
        model = json.loads(json.dumps(MODEL))
        model["timing"][draw(st.sampled_from(["tf", "readout_steps", "frame_steps"]))] = draw(
            st.sampled_from([0, -1, 1e-300, 10**10, 1e300, "x", True, None]))
        model["plant"] = draw(st.sampled_from([
            {"preset": "fsm"}, {"A": [[1.0]], "B": [[1.0]], "C": [[1.0]]}, {"A": [[-1.0]], "B": [[0.0]], "C": [[0.0]]},
            {"A": [[-1.0]], "B": [[1.0]], "C": [[1e-40]]}, {"A": [[1e300]], "B": [[1.0]], "C": [[1.0]]}]))
        model["camera"]["bits"] = draw(st.sampled_from([12, False, 1, 40, 12.5]))
        return json.dumps(model)
    if draw(st.booleans()):
        return '"\\' * draw(st.sampled_from([1, 1000, 400_000]))  # escaped quotes: no quadratic scan
    return '{"k": ' + json.dumps("[" * draw(st.integers(0, 5000))) + "}"  # brackets inside a string


def _parts(draw, must: list[str]) -> dict[str, bytes]:
    """The fields' .npy bytes: arrays of random dtypes, shapes and values, hostile JSON."""
    J = draw(st.integers(0, 3))
    parts = fields(frames=np.full((max(J, 1), 1, 1600), 100.0))
    parts["frames"] = npy_bytes(draw(arrays((J, 1, 1600))))
    parts["inputs"] = npy_bytes(draw(arrays((J, 400, 1))))
    if draw(st.booleans()):
        parts["states"] = npy_bytes(draw(arrays((J * 400 + 1, 2))))
    for key, valid in (("model", json.dumps(MODEL)), ("metadata", '{"source": "lab", "tf": 0.001}')):
        text = draw(json_texts(valid))
        parts[key] = npy_bytes(np.array(text))
        if text.count("[") > 64 and not text.startswith('{"k"') or text == valid[:-1] + ", " + valid[1:]:
            must.append(f"{key}: deep or duplicate keys")
        if any(c in text for c in ("NaN", "Infinity", "1e400")):
            must.append(f"{key}: not finite")
    if draw(st.integers(0, 7)) == 0:  # a missing field
        parts.pop(draw(st.sampled_from(sorted(parts))))
    return parts


def _members(draw, parts: dict[str, bytes], must: list[str]) -> list[dict]:
    """The zip members: stored or deflated, maybe one by another method, a duplicate, a bomb,
    a lying declared size or a lying npy header."""
    method = draw(st.sampled_from([STORED, DEFLATED]))
    members = [member(f"{k}.npy", v, method) for k, v in parts.items()]
    if members and draw(st.integers(0, 7)) == 0:  # one member by a method zipfile cannot cap
        i = draw(st.integers(0, len(members) - 1))
        members[i] = member(members[i]["name"], parts[members[i]["name"][:-4]], draw(st.sampled_from([BZIP2, LZMA])))
        must.append("bzip2 or lzma")
    extra = draw(st.integers(0, 10))
    if extra == 1 and members:  # a duplicate member: which one wins?
        members.append(member(draw(st.sampled_from(members))["name"], npy_bytes(np.zeros(3))))
        must.append("a duplicate member")
    elif extra == 2:  # a bomb: declared honestly, up to a GiB
        rows = draw(st.sampled_from([10, 10**4, (1 << 30) // 12800]))
        members = [m for m in members if m["name"] != "frames.npy"] + [zeros_member("frames.npy", (rows, 1, 1600))]
        if rows > 10**4:
            must.append("a bomb")
    elif extra == 3 and members:  # a declared size that lies
        i = draw(st.integers(0, len(members) - 1))
        members[i] = dict(members[i], file_size=draw(st.sampled_from([0, 1, 1 << 30, 2**32 - 1])))
        must.append("a lying size")
    elif extra == 4:  # a header that promises what the member lacks
        members.append(member("stray_light_image.npy", npy_header((10**9, 1600)) + bytes(64)))
        must.append("a lying header")
    return members


def _damaged(draw, data: bytes) -> bytes | None:
    """``data`` truncated, with flipped bytes, or replaced by random bytes; None: undamaged."""
    damage = draw(st.integers(0, 11))
    if damage == 1:
        return data[: draw(st.integers(0, len(data)))]
    if damage == 2:
        flipped = bytearray(data)
        for _ in range(draw(st.integers(1, 3))):
            flipped[draw(st.integers(0, len(flipped) - 1))] ^= draw(st.integers(1, 255))
        return bytes(flipped)
    if damage == 3:
        return draw(st.binary(max_size=200))
    return None


@st.composite
def recordings(draw) -> tuple[bytes, list[str]]:
    """The bytes of an archive, and what in it must make the load refuse (when undamaged:
    damage may hide it, and the archive is then refused or loads)."""
    must: list[str] = []
    data = zip_bytes(_members(draw, _parts(draw, must), must))
    damaged = _damaged(draw, data)
    return (data, must) if damaged is None else (damaged, [])


@pytest.mark.slow
@SETTINGS
@given(case=recordings())
def test_a_hostile_recording_loads_or_is_refused(tmp_path_factory, case):
    data, must = case
    path = tmp_path_factory.mktemp("rec") / "rec.npz"
    path.write_bytes(data)
    value, peak = _bounded(Recording.load, path)
    _event(value, path)
    _check(value, peak, RecordingError, path)
    assert not must or isinstance(value, RecordingError), f"loaded despite {must}"
    if isinstance(value, Recording):  # what loads is usable: finite inputs within the estimators' limit
        assert np.isfinite(value.inputs).all() and np.abs(value.inputs).max(initial=0) <= 1e100


@pytest.mark.parametrize("kind", SPECIAL)
def test_a_special_file_is_refused_as_a_recording_and_as_a_config(tmp_path, kind):
    try:
        path = special_file(kind, tmp_path / "file")
    except PermissionError:
        pytest.skip(f"cannot make a {kind} here")
    for load, allowed in ((Recording.load, RecordingError), (load_config, ConfigError)):
        value, peak = _bounded(load, path)
        assert isinstance(value, allowed), value
        _check(value, peak, allowed, path)
        assert "not a regular file" in str(value)


# configs -----------------------------------------------------------------------------------

VALUES = ["1e-3", "1e-300", "0", "-1", "1e10", "10000000000", "nan", "inf", "true", '"x"', "[1, 2]", "{}",
          "[4096, 4096]", "[8192, 8192]", "[1, 100000000]"]


@st.composite
def configs(draw) -> bytes:
    choice = draw(st.integers(0, 5))
    if choice == 0:  # deep nesting of arrays or inline tables
        depth = draw(st.sampled_from([5, 33, 300, 3000, 100_000]))
        if draw(st.booleans()):
            return ("a = " + "[" * depth + "]" * depth).encode()
        return ("a = " + "{b = " * depth + "1" + "}" * depth).encode()
    if choice == 1:  # a duplicate key
        return b"[timing]\ntf = 1e-3\ntf = 2e-3\n"
    if choice == 2:
        return draw(st.binary(max_size=300))
    if choice == 3:  # a plant that is legal but useless, or no plant at all
        A, B, C = draw(st.sampled_from([("[[1.0]]", "[[1.0]]", "[[1.0]]"), ("[[-1.0]]", "[[0.0]]", "[[0.0]]"),
                                        ("[[-1.0]]", "[[1.0]]", "[[1e-300]]"), ("[[1e300]]", "[[1.0]]", "[[1.0]]")]))
        return f"[plant]\nA = {A}\nB = {B}\nC = {C}\n".encode()
    if choice == 4:  # a section of nested dotted keys
        return ("[" + ".".join(["t"] * draw(st.integers(1, 2000))) + "]\nx = 1\n").encode()
    section, key = draw(st.sampled_from([("timing", "tf"), ("timing", "readout_steps"), ("timing", "frame_steps"),
                                         ("camera", "bits"), ("camera", "shape"), ("camera", "gain"),
                                         ("env", "axes"), ("env", "max_frames"), ("camera.kernel", "sigma")]))
    return f"[{section}]\n{key} = {draw(st.sampled_from(VALUES))}\n".encode()


@pytest.mark.slow
@SETTINGS
@given(data=configs())
def test_a_hostile_config_loads_or_is_refused(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("cfg") / "c.toml"
    path.write_bytes(data)
    value, peak = _bounded(load_config, path)
    _event(value, path)
    _check(value, peak, ConfigError, path)


# through the CLI ---------------------------------------------------------------------------


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "estimators.cli", *args], capture_output=True, text=True,
                          timeout=120, env={**os.environ, "OPENBLAS_NUM_THREADS": "1", "MPLBACKEND": "Agg"})


@pytest.mark.parametrize(
    "case",
    ["fifo", "bomb", "deep-json", "duplicate-member"],
)
@pytest.mark.slow
def test_blur_env_estimate_exits_2_on_a_hostile_recording(tmp_path, case):
    path = tmp_path / "rec.npz"
    if case == "fifo":
        special_file("fifo", path)
    elif case == "bomb":
        path.write_bytes(recording_bytes([zeros_member("frames.npy", ((1 << 30) // 12800, 1, 1600))]))
    elif case == "deep-json":
        path.write_bytes(recording_bytes(metadata="[" * 100_000 + "]" * 100_000))
    else:
        path.write_bytes(zip_bytes([member(f"{k}.npy", v) for k, v in fields().items()]
                                   + [member("frames.npy", npy_bytes(np.zeros((2, 1, 1600))))]))
    proc = _cli("estimate", str(path), "--out", str(tmp_path / "est.npz"))
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and str(path) in proc.stderr, proc.stderr
    assert not (tmp_path / "est.npz").exists()


@pytest.mark.parametrize(
    "text",
    ["a = " + "[" * 3000 + "]" * 3000, "[timing]\ntf = 1e-300\n", "[timing]\nreadout_steps = 10000000000\n",
     "[timing]\ntf = 1e-3\ntf = 2e-3\n"],
    ids=["deep", "tf", "readout", "duplicate"],
)
@pytest.mark.slow
def test_blur_env_compare_exits_2_on_a_hostile_config(tmp_path, text):
    path = tmp_path / "c.toml"
    path.write_text(text)
    proc = _cli("compare", "--config", str(path), "--seeds", "1", "--frames", "3", "--out", str(tmp_path / "o"))
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr and str(path) in proc.stderr, proc.stderr
    assert not (tmp_path / "o").exists()
