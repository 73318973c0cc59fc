"""The ``blur-env`` command end to end: compare, sweep (joblib and Dask), record, estimate, config."""

import csv
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from estimators import cli
from estimators.experiments import parallel as parallel_module
from estimators.recording.archive import Recording

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PAPER_TOML = os.path.join(ROOT, "examples", "configs", "paper.toml")


def run(argv, capsys):
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.slow
def test_compare_writes_json_and_figures(tmp_path, capsys):
    out = tmp_path / "cmp"
    code, stdout, err = run(["compare", "--frames", "5", "--seeds", "2", "--out", str(out), "--json", "--no-progress"],
                            capsys)
    assert code == 0
    data = json.loads(stdout)  # the table went to stderr
    assert list(data["estimators"]) == ["mbe1", "mbe2", "ibe_prior", "ibe_post", "ibe_plain"]
    assert data["config"]["seeds"] == [0, 1] and data["config"]["frames"] == 5
    assert "IBE a posteriori" in err
    assert json.loads((out / "results.json").read_text()) == data
    for name in ("fig9_output.png", "fig10_cost.png", "fig11_errors.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    assert not [p for p in os.listdir(out) if p.startswith(".")]  # no temporary file left


def test_compare_with_a_config_and_a_subset(tmp_path, capsys):
    code, stdout, _ = run(["compare", "--config", PAPER_TOML, "--frames", "4", "--seeds", "1", "--seed", "7",
                           "--estimators", "mbe1,ibe_post", "--out", "", "--brief", "--no-progress"], capsys)
    assert code == 0
    assert "MBE1" in stdout and "MBE2" not in stdout and "over 1 seeds" in stdout


@pytest.mark.parametrize("argv, message", [
    (["compare", "--estimators", "nope"], "--estimators"),
    (["compare", "--seeds", "0"], "--seeds"),
    (["compare", "--frames", "x"], "--frames"),
    (["sweep", "nope"], "invalid choice"),
    (["sweep", "noise", "--jobs", "0"], "--jobs"),
    (["estimate", "x.npz", "--estimator", "kalman", "--out", "e.npz"], "--estimator"),
    (["record", "--out", "run.txt"], "must end in .npz"),
])
def test_bad_arguments_exit_2_naming_the_option(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_out_that_is_a_file_is_refused_before_the_run(tmp_path, capsys):
    f = tmp_path / "taken"
    f.write_text("keep me")
    with pytest.raises(SystemExit) as exc:
        cli.main(["compare", "--out", str(f)])
    assert exc.value.code == 2 and "not a directory" in capsys.readouterr().err
    assert f.read_text() == "keep me"


def test_a_bad_config_names_the_file_and_the_key(tmp_path, capsys):
    bad = tmp_path / "rig.toml"
    bad.write_text("[camera]\nread_noize = 3\n")
    commands = (["compare"], ["sweep", "noise", "--quick"], ["simulate"], ["record", "--out", str(tmp_path / "r.npz")])
    for command in commands:
        with pytest.raises(SystemExit) as exc:
            cli.main(command + ["--config", str(bad)])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and "rig.toml" in err and "read_noize" in err
    bad.write_text("[camera\n")
    with pytest.raises(SystemExit):
        cli.main(["compare", "--config", str(bad)])
    assert "not valid TOML" in capsys.readouterr().err
    assert not (tmp_path / "r.npz").exists()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["stray-far", "stray-overlap", "noise"])
def test_each_quick_sweep_writes_csv_config_and_figure(name, tmp_path, capsys):
    out = tmp_path / name
    code, stdout, _ = run(["sweep", name, "--quick", "--seeds", "2", "--frames", "6", "--jobs", "1",
                           "--out", str(out), "--no-progress"], capsys)
    assert code == 0 and f"sweep {name}" in stdout
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0])[:9] == ["sweep", "estimator", "value", "seeds", "e1_mean", "e1_std", "e2_mean", "e2_std",
                                 "seconds_per_update"]
    assert {r["sweep"] for r in rows} == {name} and {r["seeds"] for r in rows} == {"2"}
    assert all(float(r["e2_mean"]) >= 0 for r in rows)
    if name == "noise":
        assert all(float(r["crlb1"]) > 0 for r in rows)
    config = json.loads((out / "config.json").read_text())
    assert config["sweep"] == name and config["quick"] is True
    assert (out / f"sweep_{name}.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.slow
def test_sweep_on_a_dask_cluster_matches_joblib(tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    argv = ["sweep", "stray-overlap", "--quick", "--seeds", "2", "--frames", "6", "--json", "--no-progress",
            "--out", ""]
    code, stdout, _ = run(argv + ["--jobs", "2"], capsys)
    assert code == 0
    local = json.loads(stdout)["rows"]
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=None) as cluster:
        code, stdout, _ = run(argv + ["--scheduler", cluster.scheduler_address], capsys)
    assert code == 0
    remote = json.loads(stdout)["rows"]
    strip = lambda rows: [{k: v for k, v in r.items() if k != "seconds_per_update"} for r in rows]  # noqa: E731
    assert strip(remote) == strip(local)


def test_an_unreachable_scheduler_fails_cleanly(capsys, monkeypatch):
    pytest.importorskip("distributed")
    monkeypatch.setattr(parallel_module, "SCHEDULER_TIMEOUT", 1)
    code, _, err = run(["sweep", "noise", "--quick", "--seeds", "1", "--frames", "4", "--no-progress", "--out", "",
                        "--scheduler", "tcp://127.0.0.1:9"], capsys)
    assert code == 1 and "--scheduler 'tcp://127.0.0.1:9'" in err


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("rec") / "run.npz"
    assert cli.main(["record", "--out", str(path), "--frames", "5", "--seed", "2"]) == 0
    return path


@pytest.mark.parametrize("estimator", ["ibe", "mbe1", "mbe2"])
def test_record_then_estimate(recording, estimator, tmp_path, capsys):
    capsys.readouterr()
    rec = Recording.load(recording)
    assert rec.n_frames == 5 and rec.has_truth and rec.metadata["seed"] == 2
    out = tmp_path / "est.npz"
    code, stdout, _ = run(["estimate", str(recording), "--estimator", estimator, "--out", str(out)], capsys)
    assert code == 0 and "RMS error against the truth" in stdout
    with np.load(out, allow_pickle=False) as f:
        traj, x_post = f["trajectory"], f["x_post"]
        assert traj.shape == (5 * 400 + 1, 2) and x_post.shape == (5, 2)
        if estimator != "mbe1" or "trajectory_cov" in f.files:
            assert f["trajectory_cov"].shape == (5 * 400 + 1, 2, 2)
        rms_output = f["rms_output"]
    assert (tmp_path / "est.png").read_bytes()[:4] == b"\x89PNG"
    limit = {"ibe": 0.5, "mbe2": 5.0, "mbe1": 150.0}[estimator]  # px, frames 3..4
    assert rms_output[3:].mean() < limit


@pytest.mark.parametrize("damage", ["truncate", "garbage", "empty", "missing", "pickle"])
def test_a_damaged_recording_exits_2_without_a_traceback(recording, damage, tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    data = recording.read_bytes()
    if damage == "truncate":
        bad.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        bad.write_bytes(np.random.default_rng(0).bytes(4096))
    elif damage == "empty":
        bad.write_bytes(b"")
    elif damage == "pickle":  # an object array: numpy would only load it as a pickle
        with np.load(recording, allow_pickle=False) as f:
            parts = {k: f[k] for k in f.files}
        parts["frames"] = np.array([{"not": "an array"}], dtype=object)
        np.savez(bad, **parts)
    code, stdout, err = run(["estimate", str(bad), "--out", str(tmp_path / "e.npz")], capsys)
    assert code == 2 and "bad.npz" in err and "Traceback" not in err
    assert "allow_pickle" not in err  # numpy's advice to unpickle: never for a recording
    assert not (tmp_path / "e.npz").exists()


def test_the_installed_command_has_no_traceback_on_a_bad_file(tmp_path):
    exe = shutil.which("blur-env") or pytest.skip("blur-env is not on PATH")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"PK\x03\x04 not really")
    proc = subprocess.run([exe, "estimate", str(bad), "--out", str(tmp_path / "e.npz")], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "bad.npz" in proc.stderr


def test_config_round_trips_through_toml(tmp_path, capsys):
    toml = tmp_path / "setup.toml"
    assert cli.main(["config", "--out", str(toml)]) == 0
    code, stdout, _ = run(["compare", "--config", str(toml), "--frames", "3", "--seeds", "1", "--out", "",
                           "--brief", "--no-progress"], capsys)
    assert code == 0 and "IBE" in stdout


def test_simulate_takes_a_config(tmp_path, capsys):
    code, stdout, _ = run(["simulate", "--config", PAPER_TOML, "--frames", "2", "--out", ""], capsys)
    assert code == 0 and "frames delivered : 2" in stdout


def test_help_lists_the_commands(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for name in ("compare", "sweep", "simulate", "record", "estimate", "config"):
        assert name in text


def test_the_module_runs_as_a_script():
    proc = subprocess.run([sys.executable, "-m", "estimators.cli", "sweep", "--help"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0 and "--scheduler" in proc.stdout


TWO_AXIS_TOML = os.path.join(ROOT, "examples", "configs", "two_axis.toml")


@pytest.mark.slow
def test_the_two_axis_example_runs_through_every_command(tmp_path, capsys):
    code, stdout, _ = run(["compare", "--config", TWO_AXIS_TOML, "--frames", "4", "--seeds", "2", "--out", "",
                           "--brief", "--no-progress"], capsys)
    assert code == 0 and "IBE a posteriori" in stdout
    rec = tmp_path / "two.npz"
    assert run(["record", "--config", TWO_AXIS_TOML, "--frames", "3", "--out", str(rec)], capsys)[0] == 0
    assert Recording.load(rec).axes == 2
    assert run(["estimate", str(rec), "--out", str(tmp_path / "e.npz"), "--figure", str(tmp_path / "e.svg")],
               capsys)[0] == 0
    assert (tmp_path / "e.svg").read_text().lstrip().startswith("<?xml")
    code, stdout, _ = run(["simulate", "--config", TWO_AXIS_TOML, "--frames", "3", "--out", ""], capsys)
    assert code == 0 and "frames delivered : 3" in stdout


def test_estimate_refuses_to_overwrite_its_recording(recording, tmp_path, capsys):
    own = tmp_path / "own.npz"
    own.write_bytes(recording.read_bytes())
    with pytest.raises(SystemExit) as exc:
        cli.main(["estimate", str(own), "--out", str(own)])
    assert exc.value.code == 2 and "--out" in (err := capsys.readouterr().err) and "is the recording" in err
    assert Recording.load(own) == Recording.load(recording)


def test_config_out_must_be_toml_and_says_what_it_wrote(tmp_path, capsys):
    keep = tmp_path / "notes.txt"
    keep.write_text("mine")
    with pytest.raises(SystemExit):
        cli.main(["config", "--out", str(keep)])
    assert keep.read_text() == "mine" and "must end in .toml" in capsys.readouterr().err
    code, stdout, _ = run(["config", "--out", str(tmp_path / "s.toml")], capsys)
    assert code == 0 and "wrote" in stdout


def test_scheduler_needs_dask_and_a_valid_address(tmp_path, capsys, monkeypatch):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as exc:
        cli.main(["sweep", "noise", "--quick", "--scheduler", "not an address", "--out", str(out)])
    assert exc.value.code == 2 and "--scheduler 'not an address'" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "distributed.comm", None)  # as if Dask were not installed
    with pytest.raises(SystemExit) as exc:
        cli.main(["sweep", "noise", "--quick", "--scheduler", "tcp://127.0.0.1:8786", "--out", str(out)])
    assert exc.value.code == 2 and "pip install 'blur-env[dask]'" in capsys.readouterr().err
    assert not out.exists()  # nothing made before the run


def test_few_frames_say_which_frames_the_steady_state_is(capsys):
    code, stdout, _ = run(["compare", "--frames", "2", "--seeds", "1", "--out", "", "--brief", "--no-progress",
                           "--estimators", "ibe"], capsys)
    assert code == 0 and "mean over frames 0 .. 1" in stdout
    assert "IBE a priori" in stdout and "IBE a posteriori" in stdout and "MBE1" not in stdout


def test_an_out_under_a_file_is_named_as_such(recording, capsys):
    with pytest.raises(SystemExit):
        cli.main(["compare", "--out", str(recording / "sub")])
    assert "is a file, not a directory" in capsys.readouterr().err


def test_a_closed_pipe_and_ctrl_c_are_no_traceback():
    """``blur-env compare | head`` closes stdout early; Ctrl-C interrupts: both exit quietly."""
    for error, status in (("BrokenPipeError", 141), ("KeyboardInterrupt", 130)):
        code = (
            "import sys\nfrom estimators import cli\n"
            f"def fail(args, sub):\n    raise {error}()\n"
            "cli._dispatch = fail\nsys.exit(cli.main(['config']))\n"
        )
        proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        assert proc.returncode == status and "Traceback" not in proc.stderr


@pytest.mark.slow
def test_control_writes_json_and_a_figure(tmp_path, capsys):
    out = tmp_path / "ctl"
    code, stdout, err = run(["control", "--frames", "4", "--seeds", "1", "--scenarios", "none,drift",
                             "--controllers", "zero,oracle_lqr,ibe_lqr,frame_rate", "--jobs", "1", "--json",
                             "--out", str(out), "--no-progress"], capsys)
    assert code == 0
    data = json.loads(stdout)
    assert set(data["scenarios"]) == {"none", "drift"}
    assert set(data["scenarios"]["drift"]) == {"zero", "oracle_lqr", "ibe_lqr", "frame_rate"}
    assert {"rms_px", "effort"} <= set(data["scenarios"]["none"]["ibe_lqr"])
    assert "oracle_lqr" in err  # the table
    assert json.loads((out / "results.json").read_text()) == data
    assert (out / "control.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(SystemExit) as exc:
        cli.main(["control", "--controllers", "pid"])
    assert exc.value.code == 2 and "--controllers" in capsys.readouterr().err
