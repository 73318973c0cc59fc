"""Atomic writes: blur_env.files."""

from __future__ import annotations

import errno
import os
import stat

import numpy as np
import pytest
from hostile_files import npy_header, special_file

from blur_env import InvalidInputError
from blur_env.errors import InvalidValueError
from blur_env.files import (
    MAX_NPY_BYTES,
    NotRegularFileError,
    atomic_write,
    atomic_write_bytes,
    atomic_write_text,
    read_npy,
)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_writes_the_content(tmp_path):
    out = tmp_path / "a.bin"
    atomic_write(out, lambda f: (f.write(b"abc"), f.write(b"def")))
    assert out.read_bytes() == b"abcdef"
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left behind


def test_replaces_an_existing_file(tmp_path):
    out = tmp_path / "a.txt"
    out.write_text("old")
    atomic_write_text(str(out), "new\nline\n")
    assert out.read_bytes() == b"new\nline\n"
    atomic_write_bytes(out, bytearray(b"\x00\xff"))
    assert out.read_bytes() == b"\x00\xff"
    assert list(tmp_path.iterdir()) == [out]


def test_text_is_utf8_by_default_and_newlines_are_kept(tmp_path):
    out = tmp_path / "t.txt"
    atomic_write_text(out, "sigma \u03c3\r\n")
    assert out.read_bytes() == "sigma \u03c3\r\n".encode()
    atomic_write_text(out, "\u00e9", encoding="latin-1")
    assert out.read_bytes() == b"\xe9"


def test_a_failing_write_leaves_the_target_and_no_temporary_file(tmp_path):
    out = tmp_path / "keep.txt"
    out.write_text("old content")

    def write(f):
        f.write(b"half of the new")
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError, match="disk on fire"):
        atomic_write(out, write)
    assert out.read_text() == "old content"
    assert list(tmp_path.iterdir()) == [out]


def test_a_failing_first_write_creates_nothing(tmp_path):
    out = tmp_path / "new.txt"
    with pytest.raises(KeyboardInterrupt):
        atomic_write(out, lambda f: (_ for _ in ()).throw(KeyboardInterrupt))
    assert list(tmp_path.iterdir()) == []


def test_a_symlink_is_followed(tmp_path):
    real = tmp_path / "real.txt"
    real.write_text("old")
    link = tmp_path / "link.txt"
    link.symlink_to(real)
    atomic_write_text(link, "new")
    assert link.is_symlink()  # the link stays a link ...
    assert real.read_text() == "new"  # ... and its target is replaced
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.txt", "real.txt"]


def test_a_dangling_symlink_creates_its_target(tmp_path):
    (tmp_path / "sub").mkdir()
    link = tmp_path / "link.txt"
    link.symlink_to(tmp_path / "sub" / "target.txt")
    atomic_write_text(link, "x")
    assert (tmp_path / "sub" / "target.txt").read_text() == "x"
    assert link.is_symlink()


@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_permissions_honour_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        out = tmp_path / "p.txt"
        atomic_write_text(out, "x")
        reference = tmp_path / "plain.txt"
        reference.write_text("x")  # what open() gives
    finally:
        os.umask(old)
    assert _mode(out) == 0o666 & ~umask == _mode(reference)


def test_a_missing_directory_names_the_path(tmp_path):
    out = tmp_path / "no" / "such" / "dir.txt"
    with pytest.raises(FileNotFoundError) as info:
        atomic_write_text(out, "x")
    assert info.value.filename == str(out)
    assert str(out) in str(info.value)
    assert ".tmp" not in str(info.value)


def test_a_directory_target_names_the_path(tmp_path):
    target = tmp_path / "adir"
    target.mkdir()
    with pytest.raises(OSError) as info:
        atomic_write_text(target, "x")
    assert info.value.errno in (errno.EISDIR, errno.ENOTEMPTY, errno.EEXIST)
    assert info.value.filename == str(target)
    assert [p.name for p in tmp_path.iterdir()] == ["adir"]


def test_a_refused_temporary_file_names_the_path(tmp_path, monkeypatch):
    """A directory that refuses new files (read-only to a normal user; root is refused
    nothing, so the refusal is simulated where the temporary file is made)."""
    import blur_env.files as files

    def refuse(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", os.path.join(kwargs["dir"], ".x.txt.tmp"))

    monkeypatch.setattr(files.tempfile, "mkstemp", refuse)
    with pytest.raises(PermissionError) as info:
        atomic_write_text(tmp_path / "x.txt", "x")
    assert info.value.filename == str(tmp_path / "x.txt")
    assert list(tmp_path.iterdir()) == []


def test_wrong_kinds():
    with pytest.raises(InvalidInputError, match="data must be bytes-like, got str"):
        atomic_write_bytes("unused", "text")
    with pytest.raises(InvalidInputError, match="text must be a str, got bytes"):
        atomic_write_text("unused", b"bytes")
    assert not os.path.exists("unused")


def test_a_failing_rename_names_the_path_and_cleans_up(tmp_path, monkeypatch):
    out = tmp_path / "r.txt"
    out.write_text("old")

    def replace(src, dst):
        raise OSError(errno.ENOSPC, "No space left on device", src)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError) as info:
        atomic_write_text(out, "new")
    assert info.value.errno == errno.ENOSPC and info.value.filename == str(out)
    assert out.read_text() == "old"
    assert list(tmp_path.iterdir()) == [out]


# read_npy: an array file that cannot hurt ------------------------------------------------------


def _npy(path, arr, **kw) -> None:
    with open(path, "wb") as f:
        np.save(f, arr, **kw)


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.int16, np.uint8, ">f8"])
@pytest.mark.parametrize("fortran", [False, True])
def test_read_npy_gives_the_array_as_float64(tmp_path, dtype, fortran):
    arr = np.arange(12).reshape(3, 4).astype(dtype)
    _npy(tmp_path / "a.npy", np.asfortranarray(arr) if fortran else arr)
    got = read_npy(tmp_path / "a.npy")
    assert got.dtype == np.float64 and got.flags.writeable
    np.testing.assert_array_equal(got, arr.astype(np.float64))


def test_read_npy_reads_format_2_and_3(tmp_path):
    arr = np.linspace(0.0, 1.0, 6).reshape(2, 3)
    for version in ((2, 0), (3, 0)):
        with open(tmp_path / "a.npy", "wb") as f:
            np.lib.format.write_array(f, arr, version=version)
        np.testing.assert_array_equal(read_npy(tmp_path / "a.npy"), arr)


@pytest.mark.parametrize(
    ("arr", "match"),
    [(np.array(["a", "b"]), r"integers or floats, got dtype <U1"),
     (np.array([1 + 2j]), r"integers or floats, got dtype complex128"),
     (np.array([True]), r"integers or floats, got dtype bool"),
     (np.zeros(2, dtype=[("a", "f8")]), r"integers or floats")],
)
def test_read_npy_refuses_other_kinds_of_data(tmp_path, arr, match):
    _npy(tmp_path / "a.npy", arr)
    with pytest.raises(InvalidInputError, match=match) as info:
        read_npy(tmp_path / "a.npy", field="camera.kernel.file")
    assert info.value.field == "camera.kernel.file" and str(info.value).startswith("camera.kernel.file: ")


def test_read_npy_never_unpickles(tmp_path, monkeypatch):
    import pickle

    _npy(tmp_path / "a.npy", np.array([{"x": 1}], dtype=object), allow_pickle=True)
    monkeypatch.setattr(pickle, "loads", lambda *a, **k: pytest.fail("unpickled"))
    monkeypatch.setattr(pickle, "load", lambda *a, **k: pytest.fail("unpickled"))
    with pytest.raises(InvalidInputError, match=r"got dtype object"):
        read_npy(tmp_path / "a.npy")


@pytest.mark.parametrize("cut", [-3, 1])
def test_read_npy_refuses_a_truncated_or_padded_file(tmp_path, cut):
    _npy(tmp_path / "a.npy", np.ones((3, 4)))
    data = (tmp_path / "a.npy").read_bytes()
    (tmp_path / "a.npy").write_bytes(data[:cut] if cut < 0 else data + b"\0" * cut)
    with pytest.raises(InvalidValueError, match=r"declares \(3, 4\) of float64 \(96 bytes\) but the file holds"):
        read_npy(tmp_path / "a.npy")


def test_read_npy_refuses_what_is_no_npy_file(tmp_path):
    (tmp_path / "a.npy").write_bytes(b"PK\x03\x04 a zip, not an npy")
    with pytest.raises(InvalidInputError, match=r"not a NumPy .npy array file"):
        read_npy(tmp_path / "a.npy")
    (tmp_path / "b.npy").write_bytes(b"\x93NUMPY\x01\x00\xff\x00{'descr': '<f8'")  # a header cut short
    with pytest.raises(InvalidValueError, match=r"broken .npy header"):
        read_npy(tmp_path / "b.npy")


def test_read_npy_caps_the_size_before_reading(tmp_path, monkeypatch):
    _npy(tmp_path / "a.npy", np.ones(100))
    with pytest.raises(InvalidValueError, match=r"holds 800 bytes, more than max_bytes = 799"):
        read_npy(tmp_path / "a.npy", max_bytes=799)
    np.testing.assert_array_equal(read_npy(tmp_path / "a.npy", max_bytes=800), np.ones(100))
    # a header that declares far more than the file holds is refused before any allocation
    (tmp_path / "big.npy").write_bytes(npy_header((2**40,)) + b"\0" * 8)
    monkeypatch.setattr(np, "frombuffer", lambda *a, **k: pytest.fail("read data"))
    with pytest.raises(InvalidValueError, match=r"more than max_bytes"):
        read_npy(tmp_path / "big.npy")
    (tmp_path / "huge.npy").write_bytes(b"\0" * (MAX_NPY_BYTES + 2**16))
    with pytest.raises(InvalidValueError, match=r"the file is \d+ bytes, more than max_bytes"):
        read_npy(tmp_path / "huge.npy")


@pytest.mark.parametrize("kind", ["fifo", "fifo-link", "socket", "device", "directory"])
def test_read_npy_refuses_a_special_file_unopened(tmp_path, kind):
    try:
        path = special_file(kind, tmp_path / "a.npy")
    except PermissionError:
        pytest.skip(f"cannot make a {kind} here")
    with pytest.raises(NotRegularFileError):  # at once: a FIFO's open would block
        read_npy(path)


def test_read_npy_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_npy(tmp_path / "nope.npy")
