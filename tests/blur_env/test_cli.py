"""The command line: blur-env simulate."""

from __future__ import annotations

import os

import numpy as np
import pytest

import blur_env.cli as cli

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def test_simulate_writes_png_and_prints_summary(tmp_path, capsys):
    out = tmp_path / "s.png"
    assert cli.main(["simulate", "--frames", "3", "--out", str(out)]) == 0
    assert out.is_file()
    assert out.read_bytes()[:8] == PNG_MAGIC
    text = capsys.readouterr().out
    assert "frames delivered : 3" in text
    assert "fast steps       : 1200 (truncated)" in text
    assert "output range (px)" in text
    assert str(out) in text
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left behind


def test_simulate_two_axes(tmp_path, capsys):
    out = tmp_path / "two.png"
    assert cli.main(["simulate", "--frames", "2", "--axes", "2", "--seed", "3",
                     "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == PNG_MAGIC
    assert "frames delivered : 2" in capsys.readouterr().out


def test_simulate_without_picture(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["simulate", "--frames", "1", "--out", ""]) == 0
    text = capsys.readouterr().out
    assert "frames delivered : 1" in text
    assert "picture" not in text
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv", [["simulate", "--frames", "0"], ["simulate", "--axes", "3"], []])
def test_bad_arguments_exit(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2


def test_excitation():
    a = cli.excitation(np.arange(1000), 1e-3, 2)
    assert a.shape == (1000, 2) and a.dtype == np.float32
    assert np.abs(a).max() <= 0.5 + 1e-6
    assert a[0, 0] == 0.0 and a[0, 1] == pytest.approx(0.5)
    assert cli.excitation(5, 1e-3, 1).shape == (1,)


# --- arguments checked before the run ------------------------------------------------------------


def _fails_before_the_run(argv, capsys, monkeypatch, match):
    ran = []
    monkeypatch.setattr(cli, "run_episode", lambda *a, **k: ran.append(1))
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert match in err, err
    assert ran == []  # nothing ran
    return err


@pytest.mark.parametrize(("value", "match"), [("-1", "must be >= 0, got -1"), ("x", "must be an integer")])
def test_bad_seed_is_an_argument_error(value, match, capsys, monkeypatch):
    err = _fails_before_the_run(["simulate", "--seed", value], capsys, monkeypatch, "argument --seed")
    assert match in err


def test_out_into_a_missing_directory_fails_before_the_run(tmp_path, capsys, monkeypatch):
    out = tmp_path / "missing" / "s.png"
    err = _fails_before_the_run(["simulate", "--out", str(out)], capsys, monkeypatch, "--out")
    assert "does not exist" in err
    assert not (tmp_path / "missing").exists()


def test_out_onto_a_directory_fails_before_the_run(tmp_path, capsys, monkeypatch):
    (tmp_path / "pics.png").mkdir()
    for out in (tmp_path, tmp_path / "pics.png"):
        err = _fails_before_the_run(["simulate", "--out", str(out)], capsys, monkeypatch, "--out")
        assert "is an existing directory" in err
    assert [p.name for p in tmp_path.iterdir()] == ["pics.png"]


@pytest.mark.parametrize("name", ["s.xyz", "s", "s.pgf"])
def test_out_with_an_unknown_suffix_fails_before_the_run(name, tmp_path, capsys, monkeypatch):
    err = _fails_before_the_run(["simulate", "--out", str(tmp_path / name)], capsys, monkeypatch, "--out")
    assert "the suffix names the picture's format" in err and "png" in err
    assert list(tmp_path.iterdir()) == []


def test_out_into_an_unwritable_directory_fails_before_the_run(tmp_path, capsys, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir()
    real = os.access
    # the permission itself, as the OS reports it (root may write anywhere: ask, don't chmod)
    monkeypatch.setattr(cli.os, "access", lambda p, mode: False if str(p) == str(locked) else real(p, mode))
    err = _fails_before_the_run(["simulate", "--out", str(locked / "s.png")], capsys, monkeypatch, "--out")
    assert "not writable" in err
    assert list(locked.iterdir()) == []


@pytest.mark.parametrize(
    ("suffix", "magic"), [(".pdf", b"%PDF"), (".svg", b"<?xml"), (".PNG", PNG_MAGIC), (".eps", b"%!PS")]
)
def test_out_is_written_in_the_format_its_suffix_names(suffix, magic, tmp_path, capsys):
    out = tmp_path / f"s{suffix}"
    assert cli.main(["simulate", "--frames", "1", "--out", str(out)]) == 0
    assert out.read_bytes()[: len(magic)] == magic
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left behind


def test_existing_picture_is_replaced_atomically(tmp_path, capsys, monkeypatch):
    out = tmp_path / "s.png"
    out.write_bytes(b"old")
    replaced = []
    real_replace = os.replace

    def spy(src, dst):
        assert os.path.dirname(src) == str(tmp_path)  # the temporary file lies beside the target
        assert out.read_bytes() == b"old"  # untouched until the complete picture is renamed
        replaced.append((src, dst))
        real_replace(src, dst)

    monkeypatch.setattr(cli.os, "replace", spy)
    assert cli.main(["simulate", "--frames", "1", "--out", str(out)]) == 0
    assert len(replaced) == 1 and replaced[0][1] == str(out)
    assert out.read_bytes()[:8] == PNG_MAGIC
    assert list(tmp_path.iterdir()) == [out]


def test_failed_write_leaves_the_old_picture_and_no_temporary_file(tmp_path, capsys, monkeypatch):
    out = tmp_path / "s.png"
    out.write_bytes(b"old")
    import matplotlib.figure

    def broken(self, *a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", broken)
    assert cli.main(["simulate", "--frames", "1", "--out", str(out)]) == 1
    assert "cannot write the picture" in capsys.readouterr().err
    assert out.read_bytes() == b"old"
    assert list(tmp_path.iterdir()) == [out]


# --- --frames bounded, --out's existing target, symlinks, temporary names -------------------------


@pytest.mark.parametrize("value", ["1000000000000", str(cli.MAX_FRAMES + 1)])
def test_too_many_frames_is_an_argument_error(value, capsys, monkeypatch):
    err = _fails_before_the_run(["simulate", "--frames", value], capsys, monkeypatch, "argument --frames")
    assert f"must be <= {cli.MAX_FRAMES}" in err


def test_read_only_existing_picture_is_refused_before_the_run(tmp_path, capsys, monkeypatch):
    out = tmp_path / "ro.png"
    out.write_bytes(b"old")
    out.chmod(0o444)
    real = os.access
    # root may write a 0444 file: ask the OS's answer for others (os.access), don't rely on chmod
    monkeypatch.setattr(cli.os, "access", lambda p, mode: False if str(p) == str(out) else real(p, mode))
    err = _fails_before_the_run(["simulate", "--out", str(out)], capsys, monkeypatch, "--out")
    assert "is not writable" in err
    assert out.read_bytes() == b"old"
    assert list(tmp_path.iterdir()) == [out]


def test_out_that_is_not_a_regular_file_is_refused(tmp_path, capsys, monkeypatch):
    link = tmp_path / "null.png"
    link.symlink_to(os.devnull)
    err = _fails_before_the_run(["simulate", "--out", str(link)], capsys, monkeypatch, "--out")
    assert "is not a regular file" in err
    assert link.is_symlink()


def test_symlink_out_writes_through_to_its_target(tmp_path, capsys):
    target = tmp_path / "real" / "target.png"
    target.parent.mkdir()
    target.write_bytes(b"old")
    link = tmp_path / "link.png"
    link.symlink_to(target)
    assert cli.main(["simulate", "--frames", "1", "--out", str(link)]) == 0
    assert link.is_symlink() and os.readlink(link) == str(target)  # the link stays a link
    assert target.read_bytes()[:8] == PNG_MAGIC
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.png", "real"]
    assert list(target.parent.iterdir()) == [target]  # no temporary file left beside the target


def test_svgz_gzip_header_names_the_picture_not_a_temporary_file(tmp_path, capsys):
    out = tmp_path / "pic.svgz"
    assert cli.main(["simulate", "--frames", "1", "--out", str(out)]) == 0
    data = out.read_bytes()
    assert data[:2] == b"\x1f\x8b" and data[3] & 0x08  # gzip, with a file name field
    name = data[10 : data.index(b"\x00", 10)]
    assert name == b"pic.svgz"
    import gzip

    assert gzip.decompress(data)[:5] == b"<?xml"


def test_failed_write_names_the_out_path_not_the_temporary_file(tmp_path, capsys, monkeypatch):
    out = tmp_path / "s.png"
    import blur_env.files as files

    tempfile_factory = files.tempfile.NamedTemporaryFile

    def failing(*a, **k):  # as /proc refuses new files, even to root
        f = tempfile_factory(*a, **k)
        name = f.name
        f.close()
        os.unlink(name)
        raise FileNotFoundError(2, "No such file or directory", name)

    monkeypatch.setattr(files.tempfile, "NamedTemporaryFile", failing)
    assert cli.main(["simulate", "--frames", "1", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert f"cannot write the picture {str(out)!r}: No such file or directory" in err
    assert ".s.png." not in err  # the temporary file's name
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux's /proc")
def test_out_under_proc_fails_cleanly_naming_the_path(capsys):
    # root passes the directory check (os.access says /proc is writable) and fails on writing
    try:
        code = cli.main(["simulate", "--frames", "1", "--out", "/proc/x.png"])
    except SystemExit as exc:  # not root: refused before the run
        code = exc.code
    assert code == (1 if os.access("/proc", os.W_OK) else 2)
    err = capsys.readouterr().err
    assert "Traceback" not in err and "'/proc/x.png'" in err
    assert "/proc/.x.png." not in err
