"""Writes that cannot hurt (blur_env.files): non-regular targets refused, stale temporaries of
killed writers removed (never a live one's), the manifest of a results directory."""

from __future__ import annotations

import errno
import json
import os
import socket
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import blur_env.files as files
from blur_env.files import (
    MANIFEST,
    atomic_write,
    atomic_write_bytes,
    atomic_write_text,
    existing_kind,
    read_manifest,
    remove_stale_temporaries,
    start_results,
    write_manifest,
)


def _fifo(tmp_path, name="fifo"):
    path = tmp_path / name
    os.mkfifo(path)
    return path


def _socket(tmp_path, name="sock"):
    path = tmp_path / name
    s = socket.socket(socket.AF_UNIX)
    s.bind(str(path))
    s.close()
    return path


# --- targets that are not regular files ---------------------------------------------------------


@pytest.mark.parametrize("make", ["fifo", "socket", "fifo_link", "socket_link", "dir_link"])
def test_a_target_that_is_not_a_regular_file_is_refused_before_anything_is_written(make, tmp_path):
    node = {"fifo": _fifo, "socket": _socket}.get(make.split("_")[0], lambda t: t / "adir")(tmp_path)
    if make == "dir_link":
        node.mkdir()
    target = node
    if make.endswith("_link"):
        target = tmp_path / "link.out"
        target.symlink_to(node)
    called = []
    with pytest.raises(OSError) as info:
        atomic_write(target, lambda f: called.append(f.write(b"x")))
    assert called == []  # refused before the content was made
    assert info.value.filename == str(target)
    assert "not a regular file" in str(info.value) or info.value.errno == errno.EISDIR
    assert existing_kind(node) is not None  # the node is still what it was
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


@pytest.mark.parametrize("numbers", [(1, 3), (1, 7)], ids=["null", "full"])
def test_a_symlink_to_a_device_is_refused_and_the_device_untouched(numbers, tmp_path, device_node):
    device = device_node("dev", *numbers)  # made here: never a link to the machine's /dev
    link = tmp_path / "out.toml"
    link.symlink_to(device)
    for write in (lambda: atomic_write_text(link, "x"), lambda: atomic_write_bytes(link, b"x")):
        with pytest.raises(FileExistsError, match="a character device, not a regular file"):
            write()
    assert stat.S_ISCHR(os.stat(device).st_mode)  # still a device
    assert link.is_symlink() and os.readlink(link) == str(device)


def test_existing_kind_names_each_kind(tmp_path, device_node):
    (tmp_path / "file").write_text("x")
    (tmp_path / "dir").mkdir()
    (tmp_path / "dangling").symlink_to(tmp_path / "nowhere")
    (tmp_path / "null").symlink_to(device_node("dev-null"))
    assert existing_kind(tmp_path / "file") is None
    assert existing_kind(tmp_path / "missing") is None
    assert existing_kind(tmp_path / "dangling") is None  # a write creates its target
    assert existing_kind(tmp_path / "file" / "under") is None  # the write fails on its own
    assert existing_kind(tmp_path / "dir") == "a directory"
    assert existing_kind(_fifo(tmp_path)) == "a FIFO"  # without opening it: that would block
    assert existing_kind(_socket(tmp_path)) == "a socket"
    assert existing_kind(tmp_path / "null") == "a character device"


def test_the_recording_writer_is_safe_too(tmp_path):
    """Library callers go through atomic_write: Recording.save refuses a FIFO."""
    from estimators.experiments.episode import paper_setup
    from estimators.experiments.logs import record

    rec = record(paper_setup(frames=1), 0)
    fifo = _fifo(tmp_path, "rec.npz")
    with pytest.raises(FileExistsError, match="a FIFO"):
        rec.save(fifo)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)


# --- stale temporaries ----------------------------------------------------------------------------


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def _temp(folder, target: str, middle: str, age: float = 0.0):
    path = folder / f".{target}.{middle}.tmp"
    path.write_bytes(b"partial")
    if age:
        t = time.time() - age
        os.utime(path, (t, t))
    return path


def test_stale_temporaries_of_killed_writers_are_removed_live_ones_kept(tmp_path):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        time.sleep(0.05)
        dead = _temp(tmp_path, "rec.npz", f"{_dead_pid()}-abcdefgh")
        live_other = _temp(tmp_path, "rec.npz", f"{sleeper.pid}-abcdefgh")
        ours = _temp(tmp_path, "rec.npz", f"{os.getpid()}-abcdefgh")  # another thread of ours may write it
        reused = _temp(tmp_path, "rec.npz", f"{os.getpid()}-zzzzzzzz", age=10 * 86400)  # before we started
        old_style = _temp(tmp_path, "rec.npz", "k3j2h1g0", age=2 * 86400)  # no pid: by age
        fresh_old_style = _temp(tmp_path, "rec.npz", "q9w8e7r6")
        other_target = _temp(tmp_path, "rec.npz.bak", f"{_dead_pid()}-abcdefgh")
        atomic_write_text(tmp_path / "rec.npz", "new")
        left = {p.name for p in tmp_path.iterdir()}
        assert dead.name not in left and reused.name not in left and old_style.name not in left
        assert {live_other.name, ours.name, fresh_old_style.name, other_target.name, "rec.npz"} == left
        assert (tmp_path / "rec.npz").read_text() == "new"
    finally:
        sleeper.kill()
        sleeper.wait()
    # the sleeper is gone now: its temporary goes with the next write
    assert remove_stale_temporaries(tmp_path / "rec.npz") == [str(live_other)]


def test_a_live_process_with_a_reused_id_does_not_keep_an_older_temporary(tmp_path):
    """A process started after the temporary was last written cannot be its writer."""
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        stale = _temp(tmp_path, "x.json", f"{sleeper.pid}-abcdefgh", age=3600)
        if files._started(sleeper.pid) is None:
            pytest.skip("no process start times here (/proc)")
        assert remove_stale_temporaries(tmp_path / "x.json") == [str(stale)]
    finally:
        sleeper.kill()
        sleeper.wait()


def test_only_regular_files_are_ever_removed(tmp_path):
    node = tmp_path / f".a.txt.{_dead_pid()}-abcdefgh.tmp"
    os.mkfifo(node)
    assert remove_stale_temporaries(tmp_path / "a.txt") == []
    assert stat.S_ISFIFO(os.stat(node).st_mode)


def test_the_writers_temporary_carries_its_pid(tmp_path, monkeypatch):
    seen = []
    real = files.tempfile.mkstemp

    def spy(*a, **k):
        fd, name = real(*a, **k)
        seen.append(os.path.basename(name))
        return fd, name

    monkeypatch.setattr(files.tempfile, "mkstemp", spy)
    atomic_write_text(tmp_path / "rec.npz", "x")
    match = files._OURS.match(seen[0])
    assert match and match["target"] == "rec.npz" and int(match["pid"]) == os.getpid()


@settings(max_examples=200, deadline=None)
@given(target=st.text(st.characters(blacklist_characters="/\x00", blacklist_categories=("Cs",)), min_size=1,
                      max_size=40),
       pid=st.integers(1, 2**22), other=st.text("abc.123-", min_size=1, max_size=12))
def test_a_temporary_name_tells_its_target_and_pid(target, pid, other):
    """For every target name: our temporary's name gives back exactly the target and the
    pid, and the temporary of a longer name that starts with it is never taken for one."""
    name = f".{target}.{pid}-a1b2c3d4.tmp"
    match = files._OURS.match(name)
    assert match and match["target"] == target and int(match["pid"]) == pid
    longer = f".{target}.{other}.{pid}-a1b2c3d4.tmp"
    assert not files._stale(longer, target, 0.0, time.time())


# --- the manifest ---------------------------------------------------------------------------------


def test_the_manifest_is_written_last_and_checks_the_files(tmp_path):
    out = tmp_path / "run"
    start_results(out)  # made with its parents
    (out / "results.json").write_text("{}")
    (out / "tb").mkdir()
    (out / "tb" / "events.1").write_bytes(b"\x00" * 10)
    path = write_manifest(out, ["results.json", str(out / "tb")], ["blur-env", "train"])
    assert path == str(out / MANIFEST)
    manifest = read_manifest(out)
    assert manifest["schema"] == "blur-env-manifest" and manifest["version"] == 1
    assert manifest["command"] == ["blur-env", "train"] and manifest["blur_env"] == "0.1.0"
    assert [(f["path"], f["bytes"]) for f in manifest["files"]] == [("results.json", 2), ("tb/events.1", 10)]
    (out / "tb" / "events.1").unlink()
    with pytest.raises(ValueError, match="'tb/events.1', listed in manifest.json, is missing"):
        read_manifest(out)


def test_the_manifest_works_on_a_relative_folder(tmp_path, monkeypatch):
    """A folder named relative to the working directory (``--out compare``), its files
    relative to it or not: each is joined once."""
    monkeypatch.chdir(tmp_path)
    start_results("run")
    Path("run/a.txt").write_text("abc")
    Path("run/sub").mkdir()
    Path("run/sub/b.txt").write_text("de")
    write_manifest("run", ["a.txt", "sub"], ["blur-env"])
    manifest = read_manifest("run")
    assert [(f["path"], f["bytes"]) for f in manifest["files"]] == [("a.txt", 3), ("sub/b.txt", 2)]
    assert read_manifest(tmp_path / "run") == manifest


def test_the_manifest_lists_only_regular_files_under_a_directory(tmp_path):
    """A FIFO, a socket or a link (here to a FIFO) under a listed directory (train's tb/) is
    left out, never opened: hashing a FIFO would block."""
    (tmp_path / "tb").mkdir()
    (tmp_path / "tb" / "events").write_bytes(b"x")
    fifo = _fifo(tmp_path / "tb", "pipe")
    (tmp_path / "tb" / "link").symlink_to(fifo)
    _socket(tmp_path / "tb")
    outcome = []
    worker = threading.Thread(target=lambda: outcome.append(write_manifest(tmp_path, ["tb"], ["blur-env"])),
                              daemon=True)
    worker.start()
    worker.join(10)
    assert outcome, "write_manifest blocked on a FIFO"
    assert [f["path"] for f in read_manifest(tmp_path)["files"]] == ["tb/events"]


def test_a_new_run_removes_the_old_manifest_first(tmp_path):
    write_manifest(tmp_path, [], ["blur-env"])
    start_results(tmp_path)
    assert not (tmp_path / MANIFEST).exists()
    with pytest.raises(ValueError, match="no manifest.json"):
        read_manifest(tmp_path)


def test_a_manifest_that_is_not_a_regular_file_is_refused(tmp_path):
    fifo = _fifo(tmp_path, MANIFEST)
    with pytest.raises(FileExistsError, match="a FIFO"):
        start_results(tmp_path)
    assert stat.S_ISFIFO(os.stat(fifo).st_mode)


def test_a_damaged_manifest_is_named(tmp_path):
    (tmp_path / MANIFEST).write_text("{not json")
    with pytest.raises(ValueError, match="cannot be read as a manifest"):
        read_manifest(tmp_path)
    (tmp_path / MANIFEST).write_text(json.dumps({"files": []}))
    assert read_manifest(tmp_path) == {"files": []}
