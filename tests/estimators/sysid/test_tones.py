"""``estimators.sysid.tones``: the disturbance's tones from a recording's frames, and ``blur-env tones``.

The default run holds the parts (the frames' moments against the truth's path, the tone
columns, the false-alarm law, the errors, the command line) and one narrow-band search; the
slow tests search the whole band on the registered vibration task, tones that alias onto DC,
a close pair, recordings without vibration, and close the loop on the identified model.
"""

from __future__ import annotations

import dataclasses
import json
import math

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import blur_env  # noqa: F401  (registers the envs)
from blur_env import Vibration
from blur_env.errors import InvalidInputError, InvalidValueError
from estimators import cli, sysid
from estimators.core.disturbance_model import DisturbanceModel
from estimators.experiments.logs import record
from estimators.recording.archive import Recording
from estimators.sysid import ToneIdentification, identify_tones
from estimators.sysid import tones as T

VIBRATION = Vibration(frequencies=(5.0, 12.0), amplitudes=(26.0, 117.0))  # TipTiltMirrorVibration-v0's


def _record(disturbance, frames: int, seed: int) -> Recording:
    kwargs = {"max_frames": frames}
    if disturbance is not None:
        kwargs["disturbance"] = disturbance
    return record(kwargs, seed=seed)


@pytest.fixture(scope="module")
def twelve():
    """20 frames of one 12 Hz tone (the registered task's, 20 px), far above the frames' Nyquist rate."""
    return _record(Vibration(frequencies=(12.0,), amplitudes=(117.0,)), 20, 4)


def _exposed_outputs(rec: Recording) -> np.ndarray:
    """The truth's outputs y(k) at the exposed steps, (J, Ne)."""
    y = rec.states @ np.asarray(rec.plants[0].C, float)[0]
    N, Ne = rec.timing.frame_steps, rec.timing.exposure_steps
    return y[: rec.n_frames * N].reshape(rec.n_frames, N)[:, :Ne]


def test_frame_moments_are_the_exposed_paths_moments(twelve):
    """m1 - eta0 is the path's mean over the exposure, V - kappa2 its variance, M3 its third
    central moment, all to their propagated noise (z-scores of unit size)."""
    moments, std, valid = T.frame_moments(twelve)
    assert valid.all() and moments.shape == std.shape == (20, 1, 3)
    y = _exposed_outputs(twelve)
    d = y - y.mean(1, keepdims=True)
    kernel = twelve.camera.kernel
    truth = np.stack([kernel.center[0] + y.mean(1), kernel.sigma**2 + (d**2).mean(1), (d**3).mean(1)], -1)
    z = (moments[:, 0] - truth) / std[:, 0]
    assert np.all(np.sqrt(np.mean(z**2, axis=0)) < 2.0) and np.abs(z).max() < 5


def test_a_frame_without_the_spot_or_with_a_missing_pixel_in_its_window_is_left_out(twelve):
    frames = twelve.frames.copy()
    frames[2] = twelve.camera.background  # no spot at all
    moments, *_ = T.frame_moments(twelve)
    frames[5, 0, int(round(moments[5, 0, 0]))] = np.nan  # a missing pixel under the streak
    rec = dataclasses.replace(twelve, frames=frames)
    _, _, valid = T.frame_moments(rec)
    assert not valid[2, 0] and not valid[5, 0]
    assert valid[[0, 1, 3, 4, 6], 0].all()


@settings(max_examples=20, deadline=None)
@given(st.lists(st.floats(-50.0, 50.0), min_size=7, max_size=7), st.floats(1.0, 45.0))
def test_the_moments_jacobian_is_their_derivative(params, freq):
    """_all_jacobian is the derivative of _all_residuals (a central difference), frequencies included."""
    problem = _problem_of_twelve()
    theta = T._pack(np.array([freq, 12.0]), [np.array(params)])
    jac = T._all_jacobian(problem, theta, 2)
    eye = np.eye(len(theta))
    h = 1e-6 * np.maximum(np.abs(theta), 1.0)
    num = np.stack([(T._all_residuals(problem, theta + h[i] * eye[i], 2)
                     - T._all_residuals(problem, theta - h[i] * eye[i], 2)) / (2 * h[i])
                    for i in range(len(theta))], -1)
    assert np.abs(jac - num).max() <= 1e-5 * np.abs(jac).max()


_PROBLEM: list = []


def _problem_of_twelve():
    """A short recording's problem, built once for the hypothesis examples."""
    if not _PROBLEM:
        _PROBLEM.append(T._problem(_record(Vibration(frequencies=(12.0,), amplitudes=(117.0,)), 4, 4)))
    return _PROBLEM[0]


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0.05, 200.0), min_size=1, max_size=3))
def test_tone_columns_are_cos_and_sin_of_each_frequency(freqs):
    t = (np.arange(6)[:, None] * 400 + np.arange(100)[None]) * 1e-3
    cols = T._tone_columns(np.array(freqs), t)
    arg = 2 * np.pi * np.array(freqs)[None, None] * t[..., None]
    want = np.stack([np.cos(arg), np.sin(arg)], -1).reshape(t.shape + (2 * len(freqs),))
    np.testing.assert_allclose(cols, want, atol=1e-9)


@settings(max_examples=60, deadline=None)
@given(st.floats(1e-9, 0.5), st.floats(1.0, 1e6))
def test_the_power_needed_has_the_false_alarm_asked(p, m):
    assert math.isclose(T._false_alarm(T._power_needed(p, m), m), p, rel_tol=1e-6)


def test_a_twelve_hertz_tone_is_found_within_its_standard_error(twelve):
    res = identify_tones(twelve, fmin=6.0, fmax=16.0)
    assert isinstance(res, ToneIdentification) and res.n_tones == 1
    (f,), (s,) = res.frequencies, res.frequency_std
    assert abs(f - 12.0) < 0.005 * 12.0 and abs(f - 12.0) < 3 * s and s > 0
    assert abs(res.amplitudes[0, 0] - 117.0) < 0.1 * 117.0
    assert res.false_alarm[0] < 1e-3 and 0.5 < res.chi2_dof < 2.0
    assert res.alias_margin[0] > 10  # its aliases +-12 + n 2.5 Hz in the band fit far worse
    assert res.frames_used == 20
    f_grid, power = res.periodogram
    assert power.shape == (2, len(f_grid)) and len(res.threshold) == 2  # the tone's search, then none
    assert power[0].max() > res.threshold[0] and power[1].max() < res.threshold[1]
    model = res.model()
    assert isinstance(model, DisturbanceModel) and model.frequencies == res.frequencies
    if "frequency_std" in {x.name for x in dataclasses.fields(DisturbanceModel)}:
        assert math.isclose(model.frequency_std, s / f)
        assert res.model(frequency_std=0.02).frequency_std == 0.02
    data = json.loads(json.dumps(res.to_dict()))
    assert data["frequencies"] == list(res.frequencies)


def test_no_tone_in_a_recording_without_vibration():
    rec = _record(None, 20, 2)
    res = identify_tones(rec, fmin=6.0, fmax=16.0)
    assert res.n_tones == 0 and res.frequencies == ()
    assert res.periodogram[1].shape[0] == 1 and res.periodogram[1].max() < res.threshold[0]
    model = res.model()
    assert model.frequencies == () and model.bias  # a model needs a state: the bias


def test_bad_arguments_raise_errors_naming_them(twelve):
    with pytest.raises(InvalidInputError):
        identify_tones("run.npz")
    for kwargs, field in (({"max_tones": -1}, "max_tones"), ({"max_tones": 1.5}, "max_tones"),
                          ({"fmin": 0.0}, "fmin"), ({"fmin": 20.0, "fmax": 10.0}, "fmax"),
                          ({"fmax": 600.0}, "fmax"), ({"false_alarm": 1.0}, "false_alarm"),
                          ({"false_alarm": 0.0}, "false_alarm")):
        with pytest.raises((InvalidValueError, InvalidInputError)) as exc:
            identify_tones(twelve, **kwargs)
        assert field in str(exc.value) and field in exc.value.field


def test_too_few_usable_frames_is_an_error(twelve):
    frames = twelve.frames.copy()
    frames[1:] = twelve.camera.background
    with pytest.raises(InvalidValueError, match="too few"):
        identify_tones(dataclasses.replace(twelve, frames=frames), fmin=6.0, fmax=16.0)


# -- blur-env tones ----------------------------------------------------------------------


def run(argv, capsys):
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def twelve_file(twelve, tmp_path_factory):
    path = tmp_path_factory.mktemp("tones") / "run.npz"
    twelve.save(path)
    return path


def test_cli_writes_the_tones_and_their_figure(twelve_file, tmp_path, capsys):
    out, fig = tmp_path / "sub" / "tones.json", tmp_path / "tones.png"
    before = twelve_file.read_bytes()
    code, text, err = run(["tones", str(twelve_file), "--out", str(out), "--figure", str(fig), "--fmin", "6",
                           "--fmax", "16"], capsys)
    assert code == 0, err
    data = json.loads(out.read_text())
    assert len(data["frequencies"]) == 1 and abs(data["frequencies"][0] - 12.0) < 0.06
    assert data["model"]["frequencies"] == data["frequencies"] and data["options"]["fmax"] == 16.0
    assert fig.stat().st_size > 1000 and fig.read_bytes()[:4] == b"\x89PNG"
    assert "1 tone(s)" in text and f"wrote {out}, {fig}" in text
    assert twelve_file.read_bytes() == before


def test_cli_json_goes_to_stdout_and_the_summary_to_stderr(twelve_file, tmp_path, capsys):
    out = tmp_path / "t.json"
    code, text, err = run(["tones", str(twelve_file), "--out", str(out), "--fmin", "6", "--fmax", "16", "--json",
                           "--max-tones", "1"], capsys)
    assert code == 0
    assert json.loads(text) == json.loads(out.read_text())
    assert "wrote" in err


@pytest.mark.parametrize("argv, named", [
    (["--fmin", "0"], "--fmin"), (["--fmax", "inf"], "--fmax"), (["--fmin", "20", "--fmax", "10"], "--fmin"),
    (["--false-alarm", "1.5"], "--false-alarm"), (["--max-tones", "17"], "--max-tones"),
    (["--out", "t.txt"], "--out"), (["--figure", "t.gif"], "--figure"), (["--fmax", "900"], "--fmax"),
])
def test_cli_bad_arguments_exit_2_naming_them(twelve_file, tmp_path, capsys, monkeypatch, argv, named):
    monkeypatch.setattr(sysid, "identify_tones", lambda *a, **k: pytest.fail("ran"))
    monkeypatch.chdir(tmp_path)
    full = ["tones", str(twelve_file), *(["--out", "t.json"] if "--out" not in argv else []), *argv]
    try:
        code = cli.main(full)
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and named in err
    assert not (tmp_path / "t.json").exists()


def test_cli_never_overwrites_its_input(twelve_file, capsys):
    before = twelve_file.read_bytes()
    with pytest.raises(SystemExit) as exc:
        cli.main(["tones", str(twelve_file), "--out", str(twelve_file.with_suffix(".json")), "--figure",
                  str(twelve_file)])
    assert exc.value.code == 2
    assert twelve_file.read_bytes() == before


def test_cli_a_missing_recording_exits_2(tmp_path, capsys):
    code, _, err = run(["tones", str(tmp_path / "none.npz"), "--out", str(tmp_path / "t.json")], capsys)
    assert code == 2 and "none.npz" in err


# -- the whole band (slow) ----------------------------------------------------------------


def _matches(res: ToneIdentification, truth: tuple) -> None:
    """Every true tone found within 0.5 % and 3 standard errors, nothing else."""
    assert res.n_tones == len(truth), res.frequencies
    for f, s, t in zip(res.frequencies, res.frequency_std, sorted(truth)):
        assert abs(f - t) < 0.005 * t and abs(f - t) < 3 * s, (f, s, t)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_the_registered_vibration_task_is_found(seed):
    _matches(identify_tones(_record(VIBRATION, 30, seed)), (5.0, 12.0))


ON_MULTIPLES = pytest.mark.xfail(
    reason="tones exactly on multiples of the frame rate have the same phase in every frame: only the streaks' "
           "shapes tell them apart, and three moments do not always (docs/identify.md, Limits)", strict=False)


@pytest.mark.slow
@pytest.mark.parametrize("freqs, amps", [pytest.param((10.0, 12.5), (60.0, 80.0), marks=ON_MULTIPLES),
                                         ((7.0, 8.0), (30.0, 30.0)), ((31.0,), (300.0,))])
def test_tones_on_the_frame_rate_s_multiples_close_pairs_and_fast_ones(freqs, amps):
    _matches(identify_tones(_record(Vibration(frequencies=freqs, amplitudes=amps), 30, 0)), freqs)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_no_spurious_tone_over_the_whole_band(seed):
    assert identify_tones(_record(None, 30, seed)).n_tones == 0


@pytest.mark.slow
def test_the_identified_model_closes_the_loop():
    """The LQR on the IBE given the identified model: at most 0.1x no control on the recorded
    scene's env (from frame 3, a seed other than the recording's)."""
    from estimators.control import LQRPolicy, ZeroPolicy
    from estimators.ibe.estimator import IBE

    res = identify_tones(_record(VIBRATION, 30, 0))

    def steady_rms(make) -> float:
        env = gym.make("TipTiltMirror-v0", disturbance=VIBRATION)
        policy = make(env)
        loop = policy.wrap(env)
        policy.reset()
        obs, _ = loop.reset(seed=100)
        errors, done = [], False
        while not done:
            action, _ = policy.predict(obs)
            obs, _, terminated, truncated, info = loop.step(action)
            assert not terminated
            errors.append(float(np.sum((np.asarray(info["output"]) - env.unwrapped.reference) ** 2)))
            done = truncated
        loop.close()
        return math.sqrt(np.mean(errors[env.unwrapped.timing.frame_start(3):]))

    zero = steady_rms(ZeroPolicy)
    closed = steady_rms(lambda env: LQRPolicy(env, IBE.from_env(env, disturbance=res.model())))
    assert closed < 0.1 * zero


@pytest.mark.slow
def test_two_axes_share_the_tone_and_have_their_own_amplitudes():
    from blur_env import Timing
    from estimators.experiments.episode import paper_setup

    rec = record(paper_setup(axes=2, frames=20, timing=Timing(),
                             disturbance=Vibration(frequencies=(12.0,), amplitudes=(60.0,))), seed=0)
    res = identify_tones(rec, fmin=6.0, fmax=16.0)
    _matches(res, (12.0,))
    assert res.amplitudes.shape == (1, 2)
    np.testing.assert_allclose(res.amplitudes[0], 60.0, rtol=0.05)
