"""``blur-env record --excitation identification``: a recording under the documented input for
identification (within the actuator's limits, the spot on the sensor), which ``blur-env
identify`` identifies; bad values exit 2 before any work."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import blur_env  # noqa: F401  (registers the env)
from blur_env.plant import discretize
from estimators import cli
from estimators.core.lifting import fast_trajectory, lift
from estimators.experiments.episode import paper_setup
from estimators.recording.archive import Recording
from estimators.sysid import identification_excitation

FRAMES = 8


def run(argv, capsys):
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """``blur-env record --excitation identification --frames 8 --seed 2``'s recording."""
    path = tmp_path_factory.mktemp("rec") / "ident.npz"
    code = cli.main(["record", "--excitation", "identification", "--frames", str(FRAMES), "--seed", "2",
                     "--out", str(path)])
    assert code == 0
    return Recording.load(path)


def test_the_recordings_inputs_are_the_excitation_within_the_limits(recorded):
    rec = recorded
    env = gym.make("TipTiltMirror-v0", **paper_setup(frames=FRAMES)).unwrapped
    scale = float(env.action_scale[0])
    u = identification_excitation(list(env.plants), scale, timing=env.timing, camera=env.camera, frames=FRAMES)
    s0, N = env.timing.start_step, env.timing.frame_steps
    want = (u / scale).astype(np.float32).astype(float) * scale  # the env's float32 actions, times its scale
    np.testing.assert_allclose(rec.inputs.reshape(-1, 1), want[s0:s0 + FRAMES * N], rtol=1e-12, atol=0.0)
    assert np.max(np.abs(rec.inputs)) <= scale * (1 + 1e-6)  # the actuator's limit
    # the largest input within both limits: here the room's, the nominal path from rest
    # peaking at half the room to the edge (the default fraction)
    lifted = lift([discretize(p, env.timing.tf) for p in env.plants], env.timing, 1)
    path = fast_trajectory(lifted, np.zeros(lifted.nx), u)[1:] @ lifted.C.T
    room = env.camera.room(1)[0]
    assert np.max(np.abs(path)) == pytest.approx(0.5 * room, rel=1e-9)
    assert rec.metadata["excitation"] == "identification"
    # the spot on the sensor: every frame delivered, its true path inside the room
    assert rec.n_frames == FRAMES and not rec.metadata["terminated"]
    y = rec.states @ rec.plants[0].C[0]
    assert np.max(np.abs(y)) < env.camera.room(1)[0]


def test_the_metadata_names_the_excitation_and_its_options(recorded, tmp_path, capsys):
    assert recorded.metadata["excitation_options"] == {"lines": 12, "fraction": 0.5}  # the defaults
    path = tmp_path / "given.npz"
    code, out, err = run(["record", "--excitation", "identification", "--frames", "3", "--lines", "5",
                          "--fraction", "0.3", "--out", str(path)], capsys)
    assert code == 0, err
    meta = Recording.load(path).metadata
    assert meta["excitation"] == "identification"
    assert meta["excitation_options"] == {"lines": 5, "fraction": 0.3}


def test_a_binding_actuator_limit_is_held_to_it(tmp_path, capsys):
    """The paper's world with ``action_scale`` at which the actuator's limit binds: the
    quotient ``u / action_scale`` is 1 + 2e-16 at its peak, clipped to the env's box."""
    config = tmp_path / "small_scale.toml"
    text = (Path(__file__).parents[2] / "examples" / "configs" / "paper.toml").read_text()
    assert "[env]" in text and "action_scale" not in text
    config.write_text(text.replace("[env]", "[env]\naction_scale = 3.5128205128205128", 1))
    path = tmp_path / "rec.npz"
    code, out, err = run(["record", "--config", str(config), "--excitation", "identification", "--frames", "13",
                          "--out", str(path)], capsys)
    assert code == 0, err
    rec = Recording.load(path)
    scale = 3.5128205128205128
    assert np.max(np.abs(rec.inputs)) <= scale
    assert np.max(np.abs(rec.inputs)) == pytest.approx(scale, rel=1e-6)  # the limit binds


def test_record_takes_actions_and_their_name_both_or_neither():
    from blur_env.errors import InvalidValueError
    from estimators.experiments.logs import record

    actions = np.zeros((1000 + 400, 1))
    with pytest.raises(InvalidValueError, match="record: actions given without excitation") as info:
        record(paper_setup(frames=1), 0, actions=actions)
    assert info.value.field == "record: excitation"
    with pytest.raises(InvalidValueError, match="record: excitation given without actions") as info:
        record(paper_setup(frames=1), 0, excitation="identification")
    assert info.value.field == "record: actions"
    with pytest.raises(InvalidValueError, match="record: excitation_options"):
        record(paper_setup(frames=1), 0, excitation_options={"lines": 3})
    rec = record(paper_setup(frames=1), 0, actions=actions, excitation="zero")
    assert rec.metadata["excitation"] == "zero" and "excitation_options" not in rec.metadata
    assert not np.any(rec.inputs)


def test_simulate_names_actions_that_are_not_numbers():
    from blur_env.errors import InvalidInputError
    from estimators.experiments.episode import simulate

    with pytest.raises(InvalidInputError, match="simulate: actions must hold real numbers") as info:
        simulate(paper_setup(frames=1), 0, actions="sines")
    assert info.value.field == "simulate: actions"


def test_identify_on_it(recorded, tmp_path, capsys):
    path = tmp_path / "ident.npz"
    recorded.save(path)
    model = tmp_path / "model.toml"
    code, out, err = run(["identify", str(path), "--out", str(model)], capsys)
    assert code == 0, err
    assert out.splitlines()[-1] == f"wrote {model}" and "axis0.natural_frequency" in out


def test_the_default_is_the_envs_excitation(tmp_path, capsys):
    path = tmp_path / "env.npz"
    code, out, err = run(["record", "--frames", "2", "--out", str(path)], capsys)
    assert code == 0, err
    assert "(env excitation)" in out
    rec = Recording.load(path)
    assert "excitation" not in rec.metadata  # as every recording before the option
    env = gym.make("TipTiltMirror-v0", **paper_setup(frames=2)).unwrapped
    from blur_env.cli import excitation

    s0, N = env.timing.start_step, env.timing.frame_steps
    want = excitation(np.arange(s0 + 2 * N), env.timing.tf, 1).astype(float) * env.action_scale[0]
    np.testing.assert_allclose(rec.inputs.reshape(-1, 1), want[s0:], rtol=1e-12)


@pytest.mark.parametrize("argv, words", [
    (["--excitation", "identification", "--fraction", "0"], "--fraction must be in (0, 1]"),
    (["--excitation", "identification", "--fraction", "1.5"], "--fraction must be in (0, 1]"),
    (["--excitation", "identification", "--fraction", "nan"], "--fraction must be in (0, 1]"),
    (["--excitation", "identification", "--lines", "0"], "--lines"),
    (["--excitation", "identification", "--lines", "900", "--frames", "1"], "--lines: identification_excitation"),
    (["--lines", "5"], "--lines shapes the identification input: give --excitation identification"),
    (["--fraction", "0.3"], "--fraction shapes the identification input"),
    (["--excitation", "chirp"], "invalid choice: 'chirp'"),
])
def test_bad_values_exit_2_before_any_work(argv, words, tmp_path, capsys, monkeypatch):
    import estimators.experiments.logs as logs

    def ran(*args, **kwargs):
        raise AssertionError("the recording started")

    monkeypatch.setattr(logs, "record", ran)
    out = tmp_path / "rec.npz"
    with pytest.raises(SystemExit) as info:
        cli.main(["record", "--out", str(out), *argv])
    assert info.value.code == 2
    assert words in capsys.readouterr().err
    assert not out.exists()


def test_the_help_documents_it(capsys):
    with pytest.raises(SystemExit):
        cli.main(["record", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "--excitation {env,identification}" in text and "within the actuator's limits" in text
    assert "--lines" in text and "--fraction" in text
