"""One output rule for every ``blur-env`` command, and outputs that cannot hurt.

Results directories (compare, sweep, control, train, simulate): ``--out DIR``, a default of
``./COMMAND`` (``./sweep-NAME``), made with its parents, ``manifest.json`` last; ``--out ''``
writes nothing and says so. Files (record, estimate, config): parents made. Every command
ends with "wrote ...". Before the run (exit 2): no target that is not a regular file (FIFOs
and symlinks to devices made here, never a real device written), no output that is an
input or another output, no deleted working directory.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys

import pytest

from blur_env.files import read_manifest
from estimators import cli

FAST = {
    "compare": ["compare", "--frames", "3", "--seeds", "1", "--estimators", "mbe1", "--no-progress"],
    "sweep": ["sweep", "noise", "--quick", "--seeds", "1", "--frames", "4", "--jobs", "1", "--estimators", "mbe1",
              "--no-progress"],
    "control": ["control", "--frames", "2", "--seeds", "1", "--scenarios", "none", "--controllers", "zero",
                "--jobs", "1", "--no-progress"],
    "simulate": ["simulate", "--frames", "1"],
}
DEFAULT_DIRS = {"compare": "compare", "sweep": "sweep-noise", "control": "control", "simulate": "simulate"}
NAMES = {"compare": cli.OUTPUT_NAMES["compare"], "control": cli.OUTPUT_NAMES["control"],
         "sweep": tuple(n.format(name="noise") for n in cli.OUTPUT_NAMES["sweep"]), "simulate": (cli.PICTURE,)}


def _last_line(text: str) -> str:
    return text.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.npz"
    assert cli.main(["record", "--out", str(path), "--frames", "3", "--seed", "1"]) == 0
    return path


@pytest.fixture
def no_run(monkeypatch):
    """Every command's work replaced by a failure: a check that passes lets the test fail."""
    from blur_env import cli as simulator_cli
    from estimators.experiments import closed_loop, comparison, logs, sweeps, training

    def ran(*args, **kwargs):
        raise AssertionError("the run started")

    for module, name in [(comparison, "compare"), (sweeps, "sweep"), (closed_loop, "control_benchmark"),
                         (training, "train"), (logs, "record"), (logs, "estimate"), (simulator_cli, "run_episode")]:
        monkeypatch.setattr(module, name, ran)


def _refused(argv, capsys, *matches) -> str:
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2, err
    assert "Traceback" not in err
    for match in matches:
        assert match in err, err
    return err


# --- results directories ------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("command", list(FAST))
def test_each_results_command_writes_its_default_directory_with_a_manifest_last(command, tmp_path, capsys,
                                                                                 monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main(FAST[command]) == 0
    folder = DEFAULT_DIRS[command]
    assert os.listdir(tmp_path) == [folder]
    manifest = read_manifest(tmp_path / folder)  # complete: every file as listed
    listed = [f["path"] for f in manifest["files"]]
    assert sorted(listed) == sorted(NAMES[command])  # what OUTPUT_NAMES declares, exactly
    assert sorted(os.listdir(tmp_path / folder)) == sorted([*listed, "manifest.json"])
    assert manifest["command"] == ["blur-env", *FAST[command]]
    shown = ", ".join(f"{folder}/{n}" for n in [*listed, "manifest.json"])
    assert _last_line(capsys.readouterr().out) == f"wrote {shown}"


@pytest.mark.parametrize("command", list(FAST))
def test_out_nothing_writes_nothing_and_says_so(command, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert cli.main([*FAST[command], "--out", ""]) == 0
    assert os.listdir(tmp_path) == []
    assert _last_line(capsys.readouterr().out) == "wrote nothing (--out '')"


@pytest.mark.slow
@pytest.mark.parametrize("command", ["compare", "sweep", "control"])
def test_with_json_stdout_is_the_json_and_wrote_goes_to_stderr(command, tmp_path, capsys):
    out = tmp_path / "a" / "b"  # a is missing: made with its parents
    assert cli.main([*FAST[command], "--json", "--out", str(out)]) == 0
    stdout, err = capsys.readouterr()
    json.loads(stdout)  # pure JSON
    assert _last_line(err).startswith(f"wrote {out}/") and _last_line(err).endswith(f"{out}/manifest.json")
    read_manifest(out)


def test_train_writes_its_directory_with_a_manifest(tmp_path, capsys):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "runs" / "agent"
    assert cli.main(["train", "--steps", "64", "--n-envs", "1", "--frames", "2", "--scenario", "none",
                     "--eval-every", "0", "--out", str(out), "--no-progress"]) == 0
    listed = [f["path"] for f in read_manifest(out)["files"]]
    assert listed[:3] == list(cli.OUTPUT_NAMES["train"])
    assert all(p.startswith("tb/") for p in listed[3:])
    assert _last_line(capsys.readouterr().out).endswith(f"{out}/manifest.json")


def test_train_needs_a_directory(capsys, no_run):
    _refused(["train", "--out", ""], capsys, "train needs a directory")


def test_a_cut_run_has_no_manifest(tmp_path, capsys, monkeypatch):
    """A sweep interrupted while writing (Ctrl-C, here in the figure) leaves results.csv and
    config.json but no manifest: a reader tells it from a complete run."""
    from estimators.experiments import figures

    out = tmp_path / "sweep"
    assert cli.main([*FAST["sweep"], "--out", str(out)]) == 0
    read_manifest(out)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(figures, "sweep_figure", interrupted)
    assert cli.main([*FAST["sweep"], "--out", str(out)]) == 130
    assert "manifest.json" not in os.listdir(out) and "results.csv" in os.listdir(out)
    with pytest.raises(ValueError, match="no manifest.json"):
        read_manifest(out)


# --- files ----------------------------------------------------------------------------------


def test_record_estimate_and_config_make_parents_and_end_with_wrote(recording, tmp_path, capsys):
    capsys.readouterr()
    rec = tmp_path / "a" / "b" / "run.npz"
    assert cli.main(["record", "--frames", "2", "--out", str(rec)]) == 0
    assert _last_line(capsys.readouterr().out) == f"wrote {rec}"
    est = tmp_path / "c" / "e.npz"
    assert cli.main(["estimate", str(recording), "--estimator", "mbe1", "--out", str(est)]) == 0
    assert _last_line(capsys.readouterr().out) == f"wrote {est}, {tmp_path / 'c' / 'e.png'}"
    assert (tmp_path / "c" / "e.png").read_bytes()[:4] == b"\x89PNG"
    toml = tmp_path / "d" / "e" / "rig.toml"
    assert cli.main(["config", "--out", str(toml)]) == 0
    assert _last_line(capsys.readouterr().out) == f"wrote {toml}" and toml.is_file()
    assert cli.main(["config"]) == 0
    assert capsys.readouterr().out.startswith("schema")  # stdout is the config, nothing else


def test_a_rerun_removes_a_killed_writers_temporary(tmp_path, capsys):
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()  # a process id that is gone: as a writer killed with kill -9
    stale = tmp_path / f".rec.npz.{proc.pid}-abcdefgh.tmp"
    stale.write_bytes(b"half a recording")
    assert cli.main(["record", "--frames", "1", "--out", str(tmp_path / "rec.npz")]) == 0
    assert os.listdir(tmp_path) == ["rec.npz"]


# --- targets that cannot hurt -----------------------------------------------------------------


def _node(tmp_path, kind: str, device_node):
    """A FIFO, or a character device node made in ``tmp_path`` (never the machine's /dev)."""
    if kind != "fifo":
        return device_node(f"node-{kind}")
    node = tmp_path / f"node-{kind}"
    os.mkfifo(node)
    return node


def _link(tmp_path, name: str, kind: str, device_node):
    target = _node(tmp_path, kind, device_node)
    link = tmp_path / name
    link.parent.mkdir(parents=True, exist_ok=True)
    link.symlink_to(target)
    return link


FILE_TARGETS = [
    (["config", "--out", "{link}"], "out.toml"),
    (["record", "--out", "{link}"], "out.npz"),
    (["estimate", "{recording}", "--out", "{link}"], "out.npz"),
    (["estimate", "{recording}", "--out", "{tmp}/e.npz", "--figure", "{link}"], "fig.png"),
    (["simulate", "--out", "", "--video", "{link}"], "v.gif"),
]
DIR_TARGETS = [
    (["compare", "--out", "{tmp}/d"], "d/results.json"),
    (["compare", "--out", "{tmp}/d"], "d/manifest.json"),
    (["sweep", "noise", "--out", "{tmp}/d"], "d/results.csv"),
    (["sweep", "stray-far", "--out", "{tmp}/d"], "d/sweep_stray-far.png"),
    (["control", "--out", "{tmp}/d"], "d/control.png"),
    (["train", "--out", "{tmp}/d"], "d/model.zip"),
    (["train", "--out", "{tmp}/d"], "d/tb"),
    (["simulate", "--out", "{tmp}/d"], "d/simulate.png"),
]


@pytest.mark.parametrize("kind", ["fifo", "device"])
@pytest.mark.parametrize(("argv", "name"), FILE_TARGETS + DIR_TARGETS)
def test_an_output_that_is_not_a_regular_file_is_refused_before_the_run(argv, name, kind, recording, tmp_path,
                                                                         capsys, no_run, device_node):
    if argv[0] == "train":
        pytest.importorskip("stable_baselines3")
    link = _link(tmp_path, name, kind, device_node)
    argv = [a.format(link=link, recording=recording, tmp=tmp_path) for a in argv]
    what = "a FIFO" if kind == "fifo" else "a character device"
    _refused(argv, capsys, f"is {what}, not a {'directory' if name.endswith('/tb') else 'regular file'}")
    assert link.is_symlink()
    node = tmp_path / f"node-{kind}"
    assert (stat.S_ISFIFO if kind == "fifo" else stat.S_ISCHR)(os.stat(node).st_mode)  # untouched


def test_config_out_linked_to_dev_full_is_refused(tmp_path, capsys, device_node):
    full = device_node("full", 1, 7)  # /dev/full's numbers, made here
    link = tmp_path / "full.toml"
    link.symlink_to(full)  # the case: it used to replace /dev/full with a text file
    _refused(["config", "--out", str(link)], capsys, "a character device")
    assert stat.S_ISCHR(os.stat(full).st_mode)


def test_a_fifo_recording_is_refused_without_blocking(tmp_path, capsys, no_run):
    fifo = tmp_path / "rec.npz"
    os.mkfifo(fifo)
    _refused(["estimate", str(fifo), "--out", str(tmp_path / "e.npz")], capsys, "is a FIFO, not a file")


# --- no output is an input, nor another output ------------------------------------------------


def test_the_figure_may_not_be_the_recording(recording, tmp_path, capsys, no_run):
    """The issue's case: estimate rec.png --out o.npz --figure rec.png overwrote the recording."""
    rec = tmp_path / "rec.png"
    rec.write_bytes(recording.read_bytes())
    _refused(["estimate", str(rec), "--out", str(tmp_path / "o.npz"), "--figure", str(rec)], capsys,
             "--figure", "is the recording", "an input")
    assert rec.read_bytes() == recording.read_bytes()


def test_a_hard_link_to_the_input_is_the_input(recording, tmp_path, capsys, no_run):
    rec = tmp_path / "rec.npz"
    rec.write_bytes(recording.read_bytes())
    os.link(rec, tmp_path / "alias.npz")
    _refused(["estimate", str(rec), "--out", str(tmp_path / "alias.npz")], capsys, "--out", "is the recording")
    assert rec.read_bytes() == recording.read_bytes()


def test_an_output_linked_to_the_config_is_refused(tmp_path, capsys, no_run):
    toml = tmp_path / "rig.toml"
    assert cli.main(["config", "--out", str(toml)]) == 0
    capsys.readouterr()
    before = toml.read_text()
    _refused(["config", "--config", str(toml), "--out", str(toml)], capsys, "--out", "is --config")
    (tmp_path / "link.npz").symlink_to(toml)
    _refused(["record", "--config", str(toml), "--out", str(tmp_path / "link.npz")], capsys, "is --config")
    out = tmp_path / "cmp"
    out.mkdir()
    (out / "results.json").symlink_to(toml)
    _refused(["compare", "--config", str(toml), "--out", str(out)], capsys, "--out's results.json", "is --config")
    assert toml.read_text() == before


def test_control_may_not_write_into_its_policy(tmp_path, capsys, no_run):
    agent = tmp_path / "agent"
    agent.mkdir()
    for name in cli.POLICY_FILES:
        (agent / name).write_text("{}")
    _refused(["control", "--policy", str(agent), "--out", str(agent)], capsys, "--out", "--policy")
    _refused(["control", "--policy", str(tmp_path / "nowhere")], capsys, "--policy", "does not exist")
    (agent / "model.zip").unlink()
    _refused(["control", "--policy", str(agent)], capsys, "not a blur-env train directory", "model.zip")


def test_outputs_may_not_collide(recording, tmp_path, capsys, no_run):
    (tmp_path / "fig.png").symlink_to(tmp_path / "o.npz")
    _refused(["estimate", str(recording), "--out", str(tmp_path / "o.npz"), "--figure", str(tmp_path / "fig.png")],
             capsys, "--figure", "--out", "the same file")
    out = tmp_path / "sim"
    out.mkdir()
    (tmp_path / "v.gif").symlink_to(out / "simulate.png")
    _refused(["simulate", "--out", str(out), "--video", str(tmp_path / "v.gif")], capsys, "--video", "the same file")


# --- a deleted working directory --------------------------------------------------------------


@pytest.mark.parametrize("argv", [["sweep", "noise", "--quick", "--out", "x"], ["compare"], ["config"],
                                  ["record", "--out", "r.npz"]])
def test_a_deleted_working_directory_is_exit_2_with_a_message(argv, tmp_path):
    gone = tmp_path / "gone"
    gone.mkdir()
    code = (f"import os, sys\nos.chdir({str(gone)!r})\nos.rmdir({str(gone)!r})\n"
            f"from estimators import cli\nsys.exit(cli.main({argv!r}))\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 2, proc.stderr
    assert "the working directory no longer exists" in proc.stderr and "Traceback" not in proc.stderr


def test_simulate_lists_its_video_in_the_manifest(tmp_path, capsys):
    out, video = tmp_path / "sim", tmp_path / "clips" / "v.gif"  # clips/ is made
    assert cli.main(["simulate", "--frames", "2", "--out", str(out), "--video", str(video), "--estimator",
                     "mbe1"]) == 0
    assert [f["path"] for f in read_manifest(out)["files"]] == ["simulate.png", "../clips/v.gif"]
    assert _last_line(capsys.readouterr().out) == f"wrote {out / 'simulate.png'}, {video}, {out / 'manifest.json'}"


def test_estimate_max_mib_refuses_a_recording_beyond_it_before_reading(tmp_path, capsys):
    """100 frames of 1600 px are 1.2 MiB as float64 (2.1 MiB with the inputs and the truth):
    beyond --max-mib 1, within 3."""
    rec, out = tmp_path / "long.npz", tmp_path / "e.npz"
    assert cli.main(["record", "--out", str(rec), "--frames", "100"]) == 0
    capsys.readouterr()
    assert cli.main(["estimate", str(rec), "--out", str(out), "--figure", "", "--estimator", "mbe1",
                     "--max-mib", "1"]) == 2
    err = capsys.readouterr().err
    assert "1048576" in err and "(--max-mib 1: raise it to read a larger recording you trust)" in err, err
    assert not out.exists()
    assert cli.main(["estimate", str(rec), "--out", str(out), "--figure", "", "--estimator", "mbe1",
                     "--max-mib", "3"]) == 0
    with pytest.raises(SystemExit) as exc:  # argparse: a count of at least 1 MiB
        cli.main(["estimate", str(rec), "--out", str(out), "--max-mib", "0"])
    assert exc.value.code == 2


def test_a_model_warning_is_one_line_naming_the_command(tmp_path, capsys):
    """A config with C = 0 (the spot never moves) is legal but useless: one line on stderr."""
    cfg = tmp_path / "still.toml"
    assert cli.main(["config", "--out", str(cfg)]) == 0
    text = cfg.read_text()
    assert "C = [[0.0, 900.0]]" in text
    cfg.write_text(text.replace("C = [[0.0, 900.0]]", "C = [[0.0, 0.0]]"))
    capsys.readouterr()
    assert cli.main(["config", "--config", str(cfg)]) == 0
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if "warning" in line]
    assert len(lines) == 1 and lines[0].startswith(f"blur-env config: warning: {cfg}: plant.C is zero"), err
    assert "ModelWarning" not in err and ".py:" not in err


def test_record_refuses_before_the_run_what_estimate_would_refuse(tmp_path, capsys, no_run):
    """1000 two-axis frames of 128 x 128, their inputs and truth are 143 MiB: beyond estimate's default."""
    out = tmp_path / "big.npz"
    with pytest.raises(SystemExit) as exc:
        cli.main(["record", "--axes", "2", "--frames", "1000", "--out", str(out)])
    err = capsys.readouterr().err
    assert exc.value.code == 2 and "more than --max-mib 128" in err and "pass --max-mib 144" in err, err
    assert not out.exists()


def test_sigterm_mid_write_leaves_no_temporary_and_exits_143(tmp_path, capsys, monkeypatch):
    """``kill`` (SIGTERM) while the recording is being written: the temporary is removed,
    the old file stays, the exit status is 128 + 15 (without the handler the process would
    end at once and leave the temporary behind)."""
    import signal
    import time

    import blur_env.files as files

    out = tmp_path / "run.npz"
    out.write_bytes(b"old")

    def killed(tmp, path):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)  # the handler raises here

    monkeypatch.setattr(files, "commit_temporary", killed)
    before = signal.getsignal(signal.SIGTERM)
    assert cli.main(["record", "--out", str(out), "--frames", "1"]) == 143
    assert "stopped by signal 15; no partial file was written" in capsys.readouterr().err
    assert sorted(os.listdir(tmp_path)) == ["run.npz"] and out.read_bytes() == b"old"
    assert signal.getsignal(signal.SIGTERM) is before  # restored after the command


def test_a_symlink_loop_is_refused_as_an_output_and_as_an_input(tmp_path, capsys):
    a, b = tmp_path / "a.toml", tmp_path / "b.toml"
    a.symlink_to(b)
    b.symlink_to(a)
    _refused(["config", "--out", str(a)], capsys, "is a symbolic link loop, not a regular file")
    assert a.is_symlink() and os.readlink(a) == str(b)  # the link was not replaced
    _refused(["config", "--config", str(a)], capsys, "is a symbolic link loop, not a file")


def test_a_dangling_link_is_written_through_into_its_missing_directory(tmp_path, capsys):
    link, target = tmp_path / "rec.npz", tmp_path / "new" / "sub" / "x.npz"
    link.symlink_to(target)
    assert cli.main(["record", "--out", str(link), "--frames", "1"]) == 0
    assert link.is_symlink() and target.is_file()


@pytest.mark.parametrize("command", [["compare"], ["sweep", "noise"], ["control"], ["record", "--out", "{tmp}/r.npz"]])
def test_a_world_no_estimator_can_use_is_refused_before_the_run(command, tmp_path, capsys, no_run):
    """C = 0 (the spot never moves): a ModelWarning at load, then exit 2 before any episode."""
    cfg = tmp_path / "still.toml"
    assert cli.main(["config", "--out", str(cfg)]) == 0
    cfg.write_text(cfg.read_text().replace("C = [[0.0, 900.0]]", "C = [[0.0, 0.0]]"))
    argv = [a.format(tmp=tmp_path) for a in command] + ["--config", str(cfg), "--out", str(tmp_path / "o")]
    if command[0] == "record":
        argv = argv[:-2]
    _refused(argv, capsys, "the world's model: plant (axis 0): the exposed outputs' gain |C A^i| is 0")


@pytest.mark.parametrize("command", [["compare"], ["sweep", "noise"]])
def test_a_world_the_inputs_cannot_move_has_no_eq_33(command, tmp_path, capsys, no_run):
    cfg = tmp_path / "stuck.toml"
    assert cli.main(["config", "--out", str(cfg)]) == 0
    text = cfg.read_text()
    assert "B = [[1.0], [0.0]]" in text
    cfg.write_text(text.replace("B = [[1.0], [0.0]]", "B = [[0.0], [0.0]]"))
    _refused([*command, "--config", str(cfg), "--out", ""], capsys, "the world's plant has B = 0")
