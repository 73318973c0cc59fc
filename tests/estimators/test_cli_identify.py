"""``blur-env identify`` and ``blur-env estimate --model``: the model file written and used, the
CLI's conventions (exit 2 before any work, "wrote PATH", --json, the help list)."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest

from blur_env import Plant
from blur_env.config import config_to_dict, dumps_toml, load_config
from estimators import cli
from estimators.recording.archive import Recording
from estimators.sysid import identify as sysid_identify


def run(argv, capsys):
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A recording whose model is off: the world is the paper's, the recording's plant 5 %
    stiffer and 20 % more damped."""
    folder = tmp_path_factory.mktemp("rec")
    true = folder / "true.npz"
    assert cli.main(["record", "--out", str(true), "--frames", "6", "--seed", "3"]) == 0
    rec = Recording.load(true)
    w, z = 20.0 * 1.05, 0.015 * 1.2
    off = Plant(A=[[0.0, -w * w], [1.0, -2 * z * w]], B=[[w * w / 400.0], [0.0]], C=[[0.0, 900.0]])
    path = folder / "off.npz"
    Recording(frames=rec.frames, inputs=rec.inputs, timing=rec.timing, camera=rec.camera, plants=(off,),
              states=rec.states, metadata=rec.metadata).save(path)
    return path


@pytest.fixture
def no_identify(monkeypatch):
    """identify's work replaced by a failure: a check that passes lets the test fail."""
    import estimators.sysid as sysid

    def ran(*args, **kwargs):
        raise AssertionError("the identification started")

    monkeypatch.setattr(sysid, "identify", ran)


def test_identify_writes_the_model_and_estimate_uses_it(recording, tmp_path, capsys):
    capsys.readouterr()
    model = tmp_path / "sub" / "model.toml"
    code, out, err = run(["identify", str(recording), "--out", str(model)], capsys)
    assert code == 0, err
    assert out.splitlines()[-1] == f"wrote {model}"
    assert "axis0.natural_frequency" in out and "+-" in out
    kwargs = load_config(model)  # --config and --model read the same file
    ident = sysid_identify(Recording.load(recording))
    assert kwargs["plant"][0] == ident.plants[0] and kwargs["camera"] == ident.camera
    assert abs(ident.params["axis0.natural_frequency"] - 20.0) < 0.05
    errors = {}
    for name, extra in (("recording", []), ("model", ["--model", str(model)])):
        est = tmp_path / f"{name}.npz"
        code, out, err = run(["estimate", str(recording), "--out", str(est), "--figure", "", *extra], capsys)
        assert code == 0, err
        assert ("with the model of" in out) == bool(extra)
        with np.load(est) as f:
            errors[name] = float(f["rms_output"][3:].mean())
    assert errors["model"] < errors["recording"] / 5, errors


def test_identify_json_and_frames(recording, tmp_path, capsys):
    capsys.readouterr()
    model = tmp_path / "m.toml"
    code, out, err = run(["identify", str(recording), "--out", str(model), "--frames", "3", "--json"], capsys)
    assert code == 0, err
    data = json.loads(out)
    assert data["frames"] == 3 and list(data["params"]) == data["names"] and len(data["cov"]) == len(data["names"])
    assert err.splitlines()[-1] == f"wrote {model}"


def _strict_json(text: str):
    """json.loads refusing NaN and Infinity (Python's default reads them: other parsers do not)."""
    def refuse(name):
        raise AssertionError(f"not JSON: {name}")
    return json.loads(text, parse_constant=refuse)


def test_the_json_is_valid_with_a_repeated_poles_nan(recording, tmp_path, capsys, monkeypatch):
    """A derived figure without a std (a repeated pole's NaN) is null in --json (a bare NaN is
    not JSON), nan in the report and the TOML header; --json gives derived_cov too."""
    import estimators.sysid as sysid
    from estimators.sysid.result import Identification

    rec = Recording.load(recording)
    cov = np.diag([1e-4, 1e-6, 1e-6, 1e-6])
    derived_cov = np.array([[np.nan, np.nan, np.nan], [np.nan, np.nan, np.nan], [np.nan, np.nan, 1e-6]])
    result = Identification(
        plants=rec.plants, camera=rec.camera, timing=rec.timing, axes=1,
        names=("axis0.a0", "axis0.a1", "axis0.b0", "axis0.b1"), values=np.array([400.0, 40.0, 900.0, 0.0]),
        cov=cov, x0=np.zeros((3, 2)), cost=1.0, iterations=2, converged=True, frames=3, chi2_dof=float("nan"),
        parametrization="canonical", derived_names=("axis0.rate1", "axis0.rate2", "axis0.gain"),
        derived_values=np.array([20.0, 20.0, 2.25]), derived_cov=derived_cov)
    monkeypatch.setattr(sysid, "identify", lambda *a, **k: result)
    model = tmp_path / "m.toml"
    code, out, err = run(["identify", str(recording), "--out", str(model), "--json", "--frames", "3",
                          "--plant", "canonical"], capsys)
    assert code == 0, err
    data = _strict_json(out)
    assert data["derived_std"] == {"axis0.rate1": None, "axis0.rate2": None, "axis0.gain": pytest.approx(1e-3)}
    assert data["derived_cov"][2] == [None, None, pytest.approx(1e-6)] and data["chi2_dof"] is None
    assert np.array_equal(data["cov"], cov) and "+- nan" in err and "+- nan" in model.read_text()


def test_the_json_of_a_real_fit_is_strict(recording, tmp_path, capsys):
    model = tmp_path / "m.toml"
    code, out, err = run(["identify", str(recording), "--out", str(model), "--frames", "3", "--json",
                          "--plant", "canonical", "--force"], capsys)
    assert code == 0, err
    data = _strict_json(out)
    k = len(data["derived"])
    assert k == 3 and len(data["derived_cov"]) == k and all(len(row) == k for row in data["derived_cov"])
    assert data["derived_std"]["axis0.gain"] == pytest.approx(data["derived_cov"][2][2] ** 0.5)


@pytest.mark.parametrize("argv, message", [
    (["--out", "model.npz"], "--out"),
    (["--frames", "1"], "--frames"),
])
def test_bad_identify_arguments_exit_2_before_the_work(argv, message, recording, tmp_path, capsys, no_identify,
                                                       monkeypatch):
    monkeypatch.chdir(tmp_path)
    argv = ["identify", str(recording), *(["--out", "m.toml"] if "--out" not in argv else []), *argv]
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


def test_identify_refuses_a_missing_or_short_recording_and_writes_nothing(recording, tmp_path, capsys, no_identify):
    out = tmp_path / "m.toml"
    code, _, err = run(["identify", str(tmp_path / "none.npz"), "--out", str(out)], capsys)
    assert code == 2 and "none.npz" in err
    code, _, err = run(["identify", str(recording), "--out", str(out), "--frames", "7"], capsys)
    assert code == 2 and "--frames 7 is more than the recording's 6 frames" in err
    assert not out.exists()
    twin = tmp_path / "rec.toml"  # a recording under a name --out's suffix check lets through
    twin.write_bytes(recording.read_bytes())
    with pytest.raises(SystemExit) as exc:  # the output may not be the input: the identity check says so
        cli.main(["identify", str(twin), "--out", str(twin)])
    assert exc.value.code == 2 and "is the recording" in capsys.readouterr().err
    assert twin.read_bytes() == recording.read_bytes()


def test_estimate_refuses_a_bad_or_unfitting_model_before_the_run(recording, tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant]\nA = 3\n")
    with pytest.raises(SystemExit) as exc:
        cli.main(["estimate", str(recording), "--out", str(tmp_path / "e.npz"), "--model", str(bad)])
    assert exc.value.code == 2 and "--model" in capsys.readouterr().err
    two = tmp_path / "two.toml"
    from estimators.experiments.episode import paper_setup

    two.write_text(dumps_toml(config_to_dict(**paper_setup(axes=2))))
    code, _, err = run(["estimate", str(recording), "--out", str(tmp_path / "e.npz"), "--model", str(two)], capsys)
    assert code == 2 and "env.axes = 2" in err
    with pytest.raises(SystemExit) as exc:
        cli.main(["estimate", str(recording), "--out", str(tmp_path / "e.npz"), "--model", str(tmp_path / "no.toml")])
    assert exc.value.code == 2 and "does not exist" in capsys.readouterr().err
    npz = tmp_path / "model.npz"  # a model under a name --out's suffix check lets through
    npz.write_text(dumps_toml(config_to_dict(**paper_setup())))
    before = npz.read_bytes()
    with pytest.raises(SystemExit) as exc:  # the estimate may not overwrite the model it reads
        cli.main(["estimate", str(recording), "--out", str(npz), "--model", str(npz), "--figure", ""])
    assert exc.value.code == 2 and "is --model" in capsys.readouterr().err
    assert npz.read_bytes() == before
    assert not (tmp_path / "e.npz").exists()


def test_estimate_refuses_a_model_in_other_state_coordinates(recording, tmp_path, capsys, monkeypatch):
    """A model whose C differs from the recording's: its states mean something else."""
    rec = Recording.load(recording)
    p = rec.plants[0]
    other = tmp_path / "other.toml"
    other.write_text(dumps_toml(config_to_dict(plant=Plant(A=p.A, B=p.B * 2, C=p.C / 2), timing=rec.timing,
                                               camera=rec.camera)))
    import estimators.experiments.logs as logs

    monkeypatch.setattr(logs, "estimate", lambda *a, **k: (_ for _ in ()).throw(AssertionError("ran")))
    code, _, err = run(["estimate", str(recording), "--out", str(tmp_path / "e.npz"), "--model", str(other)],
                       capsys)
    assert code == 2 and "output matrix C" in err and "other coordinates" in err
    assert not (tmp_path / "e.npz").exists()


def test_estimate_says_when_the_models_timing_is_not_the_recordings(recording, tmp_path, capsys):
    rec = Recording.load(recording)
    slow = tmp_path / "slow.toml"
    timing = dataclasses.replace(rec.timing, exposure_steps=rec.timing.exposure_steps * 2)
    slow.write_text(dumps_toml(config_to_dict(plant=list(rec.plants), timing=timing, camera=rec.camera)))
    code, out, err = run(["estimate", str(recording), "--out", str(tmp_path / "e.npz"), "--figure", "",
                          "--model", str(slow)], capsys)
    assert code == 0, err
    assert "warning" in err and "[timing]" in err and "the recording's timing is used" in err
    plain = tmp_path / "plain.toml"  # no [timing]: nothing to say
    plain.write_text(dumps_toml(config_to_dict(plant=list(rec.plants), camera=rec.camera)))
    code, out, err = run(["estimate", str(recording), "--out", str(tmp_path / "f.npz"), "--figure", "",
                          "--model", str(plain)], capsys)
    assert code == 0 and "[timing]" not in err, err


def test_the_help_lists_identify(capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    text = capsys.readouterr().out
    assert "blur-env identify run.npz --out model.toml" in text and "--model model.toml" in text
    assert "(the recording, --config, --model, --policy)" in " ".join(text.split())  # the inputs outputs may not be
    assert "identify" in cli.subparsers(cli.build_parser())
    with pytest.raises(SystemExit):
        cli.main(["identify", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for option in ("--process-noise", "--kernel", "--force", "disturbance", "auto"):
        assert option in text, option


def test_a_camera_the_model_file_cannot_hold_exits_2_before_the_fit(recording, tmp_path, capsys, no_identify):
    """An array of stray light has no TOML: before, the whole fit ran, then a traceback."""
    rec = Recording.load(recording)
    stray = np.zeros(rec.camera.shape)
    stray[0, 10:20] = 5.0
    cam = dataclasses.replace(rec.camera, stray_light=stray)
    path = tmp_path / "stray.npz"
    dataclasses.replace(rec, camera=cam).save(path)
    code, _, err = run(["identify", str(path), "--out", str(tmp_path / "m.toml")], capsys)
    assert code == 2 and "cannot be written as a model config" in err and "Traceback" not in err
    assert not (tmp_path / "m.toml").exists()


def test_a_plant_the_parametrization_cannot_take_exits_2_before_the_fit(recording, tmp_path, capsys, no_identify):
    rec = Recording.load(recording)
    first = Plant(A=[[-20.0]], B=[[20.0]], C=[[1.0]])
    path = tmp_path / "first.npz"
    J, N = rec.n_frames, rec.timing.frame_steps
    Recording(frames=rec.frames, inputs=rec.inputs, timing=rec.timing, camera=rec.camera, plants=(first,),
              states=np.zeros((J * N + 1, 1))).save(path)
    code, _, err = run(["identify", str(path), "--out", str(tmp_path / "m.toml")], capsys)
    assert code == 2 and "second-order" in err and "order 1" in err
    assert not (tmp_path / "m.toml").exists()


@pytest.mark.parametrize("error, message", [
    (OSError(13, "Permission denied"), "Permission denied"),
    (ValueError("no TOML for this kernel"), "cannot be written as a config: no TOML for this kernel"),
])
def test_the_json_comes_after_the_write(recording, tmp_path, capsys, monkeypatch, error, message):
    """A write that fails after the fit: exit 1 with the reason, no traceback, and no JSON on
    stdout for a file that was never written (before, the JSON came first; a ValueError from
    the config writer was uncaught)."""
    from estimators.sysid.result import Identification

    def fail(self, path):
        raise error

    monkeypatch.setattr(Identification, "to_toml", fail)
    model = tmp_path / "m.toml"
    code, out, err = run(["identify", str(recording), "--out", str(model), "--json", "--frames", "3"], capsys)
    assert code == 1 and out == "" and message in err and not model.exists(), (code, out, err)


def test_the_options_kernel_and_process_noise(recording, tmp_path, capsys):
    model = tmp_path / "m.toml"
    code, out, err = run(["identify", str(recording), "--out", str(model), "--frames", "4", "--kernel", "none",
                          "--process-noise", "1e-2", "--json"], capsys)
    assert code == 0, err
    data = json.loads(out)
    assert data["names"] == ["axis0.natural_frequency", "axis0.damping", "axis0.gain"]
    assert data["process_noise"] == pytest.approx(1e-2) and data["problems"] == [] and 0.9 < data["chi2_dof"] < 1.1
    assert "process noise 0.01 times the IBE's Q" in model.read_text()
    with pytest.raises(SystemExit) as exc:
        cli.main(["identify", str(recording), "--out", str(model), "--process-noise", "-1"])
    assert exc.value.code == 2 and "--process-noise" in capsys.readouterr().err


def _blank(recording, tmp_path) -> str:
    """The recording with frames of noise only (no spot): a fit with problems."""
    rec = Recording.load(recording)
    cam = rec.camera
    rng = np.random.default_rng(0)
    frames = np.round(cam.baseline + cam.read_noise * rng.normal(size=rec.frames.shape))
    path = tmp_path / "blank.npz"
    dataclasses.replace(rec, frames=frames).save(path)
    return str(path)


def test_a_poor_fit_writes_nothing_unless_forced(recording, tmp_path, capsys):
    blank = _blank(recording, tmp_path)
    model = tmp_path / "m.toml"
    code, out, err = run(["identify", blank, "--out", str(model)], capsys)
    assert code == 1 and "the fit is poor" in err and "--force" in err and not model.exists(), err
    assert "blur-env identify: warning: identify:" in err  # each problem, one line
    code, out, err = run(["identify", blank, "--out", str(model), "--force"], capsys)
    assert code == 0 and out.splitlines()[-1] == f"wrote {model}"
    assert "# WARNING:" in model.read_text()


@pytest.fixture(scope="module")
def lag_recording(tmp_path_factory):
    """A recording of the paper's mirror behind a 50 /s actuator lag whose model is off (the
    mirror 5 % stiffer, the lag 7 % faster)."""
    from estimators.experiments.episode import paper_setup
    from estimators.experiments.logs import record

    def plant(w, z, p):
        return Plant(A=[[0.0, -w * w, 2.25 * w * w / 900.0], [1.0, -2 * z * w, 0.0], [0.0, 0.0, -p]],
                     B=[[0.0], [0.0], [p]], C=[[0.0, 900.0, 0.0]])

    rec = record(paper_setup(plant=plant(20.0, 0.015, 50.0), frames=6), 4)
    path = tmp_path_factory.mktemp("lag") / "lag.npz"
    dataclasses.replace(rec, plants=(plant(21.0, 0.015, 53.5),)).save(path)
    return path


def test_identify_a_canonical_plant_and_a_lag_and_estimate_on_them(recording, lag_recording, tmp_path, capsys):
    """--plant canonical (the coefficients, the derived figures) on the second-order recording,
    --lag and --plant canonical on the lag recording; each model reloads in estimate --model."""
    for rec, options, names in (
        (recording, ["--plant", "canonical"], ["axis0.a0", "axis0.a1", "axis0.b0", "axis0.b1"]),
        (lag_recording, ["--lag"], ["axis0.natural_frequency", "axis0.damping", "axis0.gain", "axis0.lag_rate"]),
        (lag_recording, ["--plant", "canonical"], [f"axis0.{c}{k}" for c in "ab" for k in range(3)]),
    ):
        model = tmp_path / f"{rec.stem}{''.join(options)}.toml"
        code, out, err = run(["identify", str(rec), "--out", str(model), "--json", *options], capsys)
        assert code == 0, err
        data = json.loads(out)
        assert data["names"][: len(names)] == names, options
        derived = set(data["derived"])
        if "--lag" in options:
            assert data["parametrization"] == "lag" and derived == set()
            assert abs(data["params"]["axis0.lag_rate"] - 50.0) < 3 * data["std"]["axis0.lag_rate"]
        else:
            assert data["parametrization"] == "canonical" and "derived from them:" in err
            assert {"axis0.natural_frequency", "axis0.damping", "axis0.gain"} <= derived
            assert abs(data["derived"]["axis0.natural_frequency"] - 20.0) < 3 * data["derived_std"][
                "axis0.natural_frequency"]
        kwargs = load_config(model)
        assert kwargs["plant"][0].n == Recording.load(rec).plants[0].n
        est = tmp_path / f"{model.stem}.npz"
        code, out, err = run(["estimate", str(rec), "--out", str(est), "--figure", "", "--model", str(model)], capsys)
        assert code == 0 and "with the model of" in out, err


@pytest.mark.parametrize("argv, message", [
    (["--plant", "cubic"], "--plant"),
    (["--plant", "canonical", "--lag"], "--lag"),
])
def test_bad_plant_options_exit_2_before_the_work(argv, message, recording, tmp_path, capsys, no_identify,
                                                  monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        cli.main(["identify", str(recording), "--out", "m.toml", *argv])
    assert exc.value.code == 2 and message in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


def test_a_lag_on_a_second_order_recording_exits_2_before_the_fit(recording, lag_recording, tmp_path, capsys,
                                                                  no_identify):
    code, _, err = run(["identify", str(recording), "--out", str(tmp_path / "m.toml"), "--lag"], capsys)
    assert code == 2 and "mirror behind a first-order lag" in err and "order 2" in err
    code, _, err = run(["identify", str(lag_recording), "--out", str(tmp_path / "m.toml")], capsys)
    assert code == 2 and "second-order plants, got order 3" in err and "lag=True" in err
    assert not (tmp_path / "m.toml").exists()
    with pytest.raises(SystemExit):
        cli.main(["identify", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for option in ("--plant", "canonical", "--lag", "p/(s+p)"):
        assert option in text, option
