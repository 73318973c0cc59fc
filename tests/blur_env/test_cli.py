"""The command line: blur-env simulate (results in --out DIR, the picture's name --picture)."""

from __future__ import annotations

import json
import os
import stat

import gymnasium as gym
import numpy as np
import pytest

import blur_env.cli as cli
from blur_env.files import read_manifest

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _names(folder) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_simulate_writes_png_and_manifest_and_prints_summary(tmp_path, capsys):
    out = tmp_path / "run"
    assert cli.main(["simulate", "--frames", "3", "--out", str(out)]) == 0
    assert (out / "simulate.png").read_bytes()[:8] == PNG_MAGIC
    text = capsys.readouterr().out
    assert "frames delivered : 3" in text
    assert "fast steps       : 1200 (truncated)" in text
    assert "output range (px)" in text
    assert text.splitlines()[-1] == f"wrote {out / 'simulate.png'}, {out / 'manifest.json'}"
    assert _names(out) == ["manifest.json", "simulate.png"]  # no temporary file left behind
    manifest = read_manifest(out)  # every file as listed: a complete run
    assert [f["path"] for f in manifest["files"]] == ["simulate.png"]
    assert manifest["command"] == ["blur-env", "simulate", "--frames", "3", "--out", str(out)]
    assert manifest["blur_env"] == "0.1.0"


def test_simulate_reports_the_envs_own_rate_and_says_what_is_timed(tmp_path, capsys):
    assert cli.main(["simulate", "--frames", "2", "--out", ""]) == 0
    line = next(t for t in capsys.readouterr().out.splitlines() if t.startswith("env.step rate"))
    assert "fast steps/s (env.step alone" in line and "the loop with the excitation" in line
    assert float(line.split(":")[1].split()[0]) > 0
    result = cli.run_episode(gym.make("TipTiltMirror-v0", max_frames=2), 0)
    assert 0 < result["seconds"] <= result["loop_seconds"]  # env.step's time is part of the loop's


def test_the_excitation_per_frame_is_the_excitation_per_step():
    """One vectorized call per frame period drives the env exactly as a call per step."""
    env = gym.make("TipTiltMirror-v0", max_frames=2)
    result = cli.run_episode(env, 4)
    env.reset(seed=4)
    base = env.unwrapped
    outputs = []
    for k in range(result["steps"]):
        _, _, _, _, info = env.step(cli.excitation(k, base.timing.tf, base.axes))
        outputs.append(info["output"])
    np.testing.assert_array_equal(result["outputs"], np.array(outputs))
    assert result["agent_steps"] == result["steps"] == 800


def test_with_control_steps_the_counts_are_fast_steps_and_the_excitation_keeps_its_time():
    """An agent step of M fast steps holds the excitation at its first fast step: the same
    path as the per-step excitation sampled every M steps, and the fast steps counted."""
    held = cli.run_episode(gym.make("TipTiltMirror-v0", max_frames=3, control_steps=10), 2)
    assert held["steps"] == 1200 and held["agent_steps"] == 120
    fine = cli.run_episode(gym.make("TipTiltMirror-v0", max_frames=3), 2)
    # the same swing (a zero-order hold of 10 ms on 1 and 7 Hz changes it by a few percent)
    assert np.ptp(held["outputs"]) == pytest.approx(np.ptp(fine["outputs"]), rel=0.1)


def test_simulate_two_axes(tmp_path, capsys):
    out = tmp_path / "two"
    assert cli.main(["simulate", "--frames", "2", "--axes", "2", "--seed", "3", "--out", str(out)]) == 0
    assert (out / "simulate.png").read_bytes()[:8] == PNG_MAGIC
    assert "frames delivered : 2" in capsys.readouterr().out


def test_simulate_without_picture_writes_nothing_and_says_so(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["simulate", "--frames", "1", "--out", ""]) == 0
    text = capsys.readouterr().out
    assert "frames delivered : 1" in text
    assert text.splitlines()[-1] == "wrote nothing (--out '')"
    assert list(tmp_path.iterdir()) == []


def test_the_default_out_is_the_simulate_directory(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["simulate", "--frames", "1"]) == 0
    assert _names(tmp_path) == ["simulate"]
    assert _names(tmp_path / "simulate") == ["manifest.json", "simulate.png"]
    assert capsys.readouterr().out.splitlines()[-1] == "wrote simulate/simulate.png, simulate/manifest.json"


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


def test_out_makes_missing_parents(tmp_path, capsys):
    out = tmp_path / "missing" / "deeper"
    assert cli.main(["simulate", "--frames", "1", "--out", str(out)]) == 0
    assert _names(out) == ["manifest.json", "simulate.png"]


def test_out_under_a_file_fails_before_the_run(tmp_path, capsys, monkeypatch):
    (tmp_path / "file.txt").write_text("keep")
    err = _fails_before_the_run(["simulate", "--out", str(tmp_path / "file.txt" / "sub")], capsys, monkeypatch,
                                "--out")
    assert "is a file, not a directory" in err
    err = _fails_before_the_run(["simulate", "--out", str(tmp_path / "file.txt")], capsys, monkeypatch, "--out")
    assert "exists and is not a directory" in err
    assert (tmp_path / "file.txt").read_text() == "keep"


def test_a_picture_that_is_a_directory_fails_before_the_run(tmp_path, capsys, monkeypatch):
    (tmp_path / "simulate.png").mkdir()
    err = _fails_before_the_run(["simulate", "--out", str(tmp_path)], capsys, monkeypatch, "--out")
    assert "is an existing directory" in err
    assert _names(tmp_path) == ["simulate.png"]


@pytest.mark.parametrize("name", ["s.xyz", "s", "s.pgf"])
def test_picture_with_an_unknown_suffix_fails_before_the_run(name, tmp_path, capsys, monkeypatch):
    err = _fails_before_the_run(["simulate", "--out", str(tmp_path), "--picture", name], capsys, monkeypatch,
                                "--picture")
    assert "the suffix names the picture's format" in err and "png" in err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("name", ["sub/s.png", "..", "", "/tmp/s.png"])
def test_picture_must_be_a_plain_file_name(name, tmp_path, capsys, monkeypatch):
    err = _fails_before_the_run(["simulate", "--out", str(tmp_path), "--picture", name], capsys, monkeypatch,
                                "--picture")
    assert "a file name inside --out" in err
    assert list(tmp_path.iterdir()) == []


def test_out_into_an_unwritable_directory_fails_before_the_run(tmp_path, capsys, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir()
    real = os.access
    # the permission itself, as the OS reports it (root may write anywhere: ask, don't chmod)
    monkeypatch.setattr(cli.os, "access", lambda p, mode: False if str(p) == str(locked) else real(p, mode))
    for out in (locked, locked / "new" / "dir"):
        err = _fails_before_the_run(["simulate", "--out", str(out)], capsys, monkeypatch, "--out")
        assert "not writable" in err
    assert list(locked.iterdir()) == []


@pytest.mark.parametrize(
    ("suffix", "magic"), [(".pdf", b"%PDF"), (".svg", b"<?xml"), (".PNG", PNG_MAGIC), (".eps", b"%!PS")]
)
def test_picture_is_written_in_the_format_its_suffix_names(suffix, magic, tmp_path, capsys):
    name = f"s{suffix}"
    assert cli.main(["simulate", "--frames", "1", "--out", str(tmp_path), "--picture", name]) == 0
    assert (tmp_path / name).read_bytes()[: len(magic)] == magic
    assert _names(tmp_path) == sorted(["manifest.json", name])  # no temporary file left behind


def test_existing_picture_is_replaced_atomically(tmp_path, capsys, monkeypatch):
    out = tmp_path / "simulate.png"
    out.write_bytes(b"old")
    replaced = []
    real_replace = os.replace

    def spy(src, dst):
        assert os.path.dirname(src) == str(tmp_path)  # the temporary file lies beside the target
        if dst == str(out):
            assert out.read_bytes() == b"old"  # untouched until the complete picture is renamed
        replaced.append(dst)
        real_replace(src, dst)

    monkeypatch.setattr(cli.os, "replace", spy)
    assert cli.main(["simulate", "--frames", "1", "--out", str(tmp_path)]) == 0
    assert replaced == [str(out), str(tmp_path / "manifest.json")]  # the manifest last
    assert out.read_bytes()[:8] == PNG_MAGIC
    assert _names(tmp_path) == ["manifest.json", "simulate.png"]


def test_a_rerun_removes_the_old_manifest_before_it_writes(tmp_path, capsys, monkeypatch):
    assert cli.main(["simulate", "--frames", "1", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "manifest.json").is_file()
    import matplotlib.figure

    def broken(self, *a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", broken)
    assert cli.main(["simulate", "--frames", "1", "--out", str(tmp_path)]) == 1
    assert "cannot write the picture" in capsys.readouterr().err
    assert _names(tmp_path) == ["simulate.png"]  # the old picture, no manifest: a cut run
    with pytest.raises(ValueError, match="no manifest.json"):
        read_manifest(tmp_path)


def test_failed_write_leaves_the_old_picture_and_no_temporary_file(tmp_path, capsys, monkeypatch):
    out = tmp_path / "simulate.png"
    out.write_bytes(b"old")
    import matplotlib.figure

    def broken(self, *a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", broken)
    assert cli.main(["simulate", "--frames", "1", "--out", str(tmp_path)]) == 1
    assert "cannot write the picture" in capsys.readouterr().err
    assert out.read_bytes() == b"old"
    assert list(tmp_path.iterdir()) == [out]


# --- --frames bounded, the existing targets, symlinks, temporary names ----------------------------


@pytest.mark.parametrize("value", ["1000000000000", str(cli.MAX_FRAMES + 1)])
def test_too_many_frames_is_an_argument_error(value, capsys, monkeypatch):
    err = _fails_before_the_run(["simulate", "--frames", value], capsys, monkeypatch, "argument --frames")
    assert f"must be <= {cli.MAX_FRAMES}" in err


def test_read_only_existing_picture_is_refused_before_the_run(tmp_path, capsys, monkeypatch):
    out = tmp_path / "simulate.png"
    out.write_bytes(b"old")
    out.chmod(0o444)
    real = os.access
    # root may write a 0444 file: ask the OS's answer for others (os.access), don't rely on chmod
    monkeypatch.setattr(cli.os, "access", lambda p, mode: False if str(p) == str(out) else real(p, mode))
    err = _fails_before_the_run(["simulate", "--out", str(tmp_path)], capsys, monkeypatch, "--out")
    assert "is not writable" in err
    assert out.read_bytes() == b"old"
    assert list(tmp_path.iterdir()) == [out]


def _special(tmp_path, what: str, device_node):
    """A node that is not a regular file, made in ``tmp_path``: a FIFO, a socket, or a
    character device node (never the machine's /dev)."""
    node = tmp_path / f"node-{what}"
    if what == "device":
        return device_node(node.name)
    if what == "fifo":
        os.mkfifo(node)
    elif what == "socket":
        import socket

        s = socket.socket(socket.AF_UNIX)
        s.bind(str(node))
        s.close()
    return node


@pytest.mark.parametrize(("what", "kind"), [("fifo", "a FIFO"), ("socket", "a socket"),
                                            ("device", "a character device")])
@pytest.mark.parametrize("name", ["simulate.png", "manifest.json"])
def test_outputs_that_are_not_regular_files_are_refused(what, kind, name, tmp_path, capsys, monkeypatch,
                                                        device_node):
    node = _special(tmp_path, what, device_node)
    link = tmp_path / name
    link.symlink_to(node)  # through a symlink too
    err = _fails_before_the_run(["simulate", "--out", str(tmp_path)], capsys, monkeypatch, "--out")
    assert f"is {kind}, not a regular file" in err and name in err
    assert link.is_symlink()
    if what == "device":
        assert stat.S_ISCHR(os.stat(node).st_mode)  # the device is untouched
    assert _names(tmp_path) == sorted([name, node.name])


def test_symlink_picture_writes_through_to_its_target(tmp_path, capsys):
    target = tmp_path / "real" / "target.png"
    target.parent.mkdir()
    target.write_bytes(b"old")
    out = tmp_path / "out"
    out.mkdir()
    (out / "link.png").symlink_to(target)
    assert cli.main(["simulate", "--frames", "1", "--out", str(out), "--picture", "link.png"]) == 0
    link = out / "link.png"
    assert link.is_symlink() and os.readlink(link) == str(target)  # the link stays a link
    assert target.read_bytes()[:8] == PNG_MAGIC
    assert list(target.parent.iterdir()) == [target]  # no temporary file left beside the target
    assert read_manifest(out)["files"][0]["path"] == "link.png"


def test_svgz_gzip_header_names_the_picture_not_a_temporary_file(tmp_path, capsys):
    assert cli.main(["simulate", "--frames", "1", "--out", str(tmp_path), "--picture", "pic.svgz"]) == 0
    data = (tmp_path / "pic.svgz").read_bytes()
    assert data[:2] == b"\x1f\x8b" and data[3] & 0x08  # gzip, with a file name field
    name = data[10 : data.index(b"\x00", 10)]
    assert name == b"pic.svgz"
    import gzip

    assert gzip.decompress(data)[:5] == b"<?xml"


def test_failed_write_names_the_picture_not_the_temporary_file(tmp_path, capsys, monkeypatch):
    import blur_env.files as files

    make_temporary = files.tempfile.mkstemp

    def failing(*a, **k):  # as /proc refuses new files, even to root
        fd, name = make_temporary(*a, **k)
        os.close(fd)
        os.unlink(name)
        raise FileNotFoundError(2, "No such file or directory", name)

    monkeypatch.setattr(files.tempfile, "mkstemp", failing)
    assert cli.main(["simulate", "--frames", "1", "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert f"cannot write the picture {str(tmp_path / 'simulate.png')!r}: No such file or directory" in err
    assert ".simulate.png." not in err  # the temporary file's name
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="needs Linux's /proc")
def test_out_under_proc_fails_cleanly_naming_the_path(capsys):
    # root passes the directory check (os.access says /proc is writable) and fails on writing
    try:
        code = cli.main(["simulate", "--frames", "1", "--out", "/proc"])
    except SystemExit as exc:  # not root: refused before the run
        code = exc.code
    assert code == (1 if os.access("/proc", os.W_OK) else 2)
    err = capsys.readouterr().err
    assert "Traceback" not in err and "'/proc/simulate.png'" in err
    assert "/proc/.simulate.png." not in err


def test_checks_before_the_run_name_the_option(tmp_path, capsys):
    """check_distinct: an output that is an input or another output, by path and by hard link."""
    import argparse

    parser = argparse.ArgumentParser(prog="t")
    a = tmp_path / "a.toml"
    a.write_text("x")
    hard = tmp_path / "hard.png"
    os.link(a, hard)
    for outputs, inputs, match in [
        ([("--figure", str(hard))], [("--config", str(a))], "--figure"),
        ([("--out", str(tmp_path / "x.npz")), ("--figure", str(tmp_path / "." / "x.npz"))], [], "the same file"),
    ]:
        with pytest.raises(SystemExit):
            cli.check_distinct(parser, outputs, inputs)
        assert match in capsys.readouterr().err
    cli.check_distinct(parser, [("--out", str(tmp_path / "new.npz"))], [("--config", str(a))])  # distinct: fine
    assert a.read_text() == "x"


# --- the picture, as a reader sees it -------------------------------------------------------------


def _figure(frames: int, axes: int):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kwargs = {"max_frames": frames, "axes": axes}
    if axes == 2:
        kwargs["camera"] = cli.Camera(shape=(128, 128), kernel=cli.GaussianKernel(3.0, 30000.0, (64, 64)))
    result = cli.run_episode(gym.make("TipTiltMirror-v0", **kwargs), 0, keep_frames=200 if axes == 1 else 24)
    if axes == 1:
        return plt, cli._plot_rows(plt, result["frames"], result["paths"], "t", result["n_frames"])
    assert len(result["frames"]) == 24 and result["n_frames"] == frames  # only what the picture draws is kept
    return plt, cli._plot_tiles(plt, result["frames"], result["paths"], "t", result["n_frames"])


def test_a_long_row_episode_draws_its_first_frames_and_says_so(tmp_path, capsys):
    """250 frames: the first 200 drawn (a figure shows a few hundred rows), the title says so."""
    assert cli.main(["simulate", "--frames", "250", "--out", str(tmp_path)]) == 0
    assert "frames delivered : 250" in capsys.readouterr().out
    plt, fig = _figure(250, 1)
    try:
        assert "(frames 0 .. 199 shown)" in fig.axes[0].get_title()
        assert fig.axes[0].images[0].get_array().shape == (200, 1600)
    finally:
        plt.close(fig)


@pytest.mark.parametrize("axes", [1, 2])
def test_the_picture_says_what_it_plots(axes):
    plt, fig = _figure(3 if axes == 1 else 30, axes)
    try:
        texts = [t.get_text() for legend in fig.legends for t in legend.get_texts()]
        assert texts == ["true spot path during the exposure"]
        labels = [ax.get_ylabel() for ax in fig.axes] + [ax.get_xlabel() for ax in fig.axes]
        assert "pixel value (counts)" in labels  # the colorbar says what the grey is
        if axes == 1:
            assert "pixel" in fig.axes[0].get_xlabel() and "frame j" in fig.axes[0].get_ylabel()
        else:
            shown = [ax for ax in fig.axes[:-1] if ax.get_visible()]
            assert len(shown) == 24 and shown[0].get_title() == "frame 0"
            assert "frames 0 .. 23 shown" in fig._suptitle.get_text()
            assert "pixel" in fig._supxlabel.get_text() and "pixel" in fig._supylabel.get_text()
    finally:
        plt.close(fig)


def test_manifest_lists_every_file_with_its_sha256(tmp_path, capsys):
    assert cli.main(["simulate", "--frames", "1", "--out", str(tmp_path)]) == 0
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    import hashlib

    entry = manifest["files"][0]
    data = (tmp_path / "simulate.png").read_bytes()
    assert entry == {"path": "simulate.png", "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    (tmp_path / "simulate.png").write_bytes(data[:-1])  # a cut or changed file
    with pytest.raises(ValueError, match="'simulate.png' differs"):
        read_manifest(tmp_path)


def test_check_out_is_the_public_check_both_commands_make(tmp_path, capsys):
    """``check_out`` (blur_env.cli's, which ``blur-env simulate`` calls too): the picture's
    format, None without --out, exit 2 naming --picture for a bad name."""
    import argparse

    parser = argparse.ArgumentParser(prog="simulate")
    parser.add_argument("--out")
    parser.add_argument("--picture", default=cli.PICTURE)
    assert "check_out" in cli.__all__
    assert cli.check_out(parser, parser.parse_args(["--out", str(tmp_path / "run")])) == "png"
    assert cli.check_out(parser, parser.parse_args(["--out", str(tmp_path), "--picture", "a.SVG"])) == "svg"
    assert cli.check_out(parser, parser.parse_args(["--out", ""])) is None
    with pytest.raises(SystemExit) as exited:
        cli.check_out(parser, parser.parse_args(["--out", str(tmp_path), "--picture", "a.txt"]))
    assert exited.value.code == 2 and "--picture 'a.txt'" in capsys.readouterr().err
