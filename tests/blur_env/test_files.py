"""Atomic writes: blur_env.files."""

from __future__ import annotations

import errno
import os
import stat

import pytest

from blur_env import InvalidInputError
from blur_env.files import atomic_write, atomic_write_bytes, atomic_write_text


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
