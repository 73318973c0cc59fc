"""``blur-env sweep stray-motion``: the scenes build the light they say (read back through the
env's frames), the estimators are told nothing of it, the sweep scores from frame 6 against the
clean scene of the same seeds, end to end through the command, its table and its figure."""

import csv
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blur_env import Camera, Changing
from estimators import cli
from estimators.experiments.episode import estimator_model, paper_setup, simulate
from estimators.experiments.sweeps import (
    MOTION_FAMILIES,
    MOTION_FROM,
    MOTION_TARGET,
    SWEEPS,
    check_sweep,
    motion_case,
    stray_motion_world,
    sweep,
    sweep_table,
)

FRAMES = 12
#: A camera without noise or quantization: a frame is its expected counts, so a world's frame
#: less the clean world's (the same seed, the same spot) is the frame's stray light (to the
#: env's float32 images: 1e-7 relative).
QUIET = Camera(read_noise=0.0, gain=None, bits=None)
BASE = paper_setup(frames=FRAMES, camera=QUIET)


@pytest.fixture(scope="module")
def clean_frames():
    return simulate(BASE, 0).frames[:, 0, :]


def _light(value, clean_frames):
    """(J, W) the stray light of each frame of ``value``'s world, from the env's frames."""
    frames = simulate(stray_motion_world(BASE, value), 0).frames[:, 0, :]
    assert frames.shape == clean_frames.shape
    return frames - clean_frames


def _gaussian(row):
    """(centre, peak, sigma) of a Gaussian profile along x from its log: a parabola."""
    x = np.flatnonzero(row > 1e-3 * row.max())
    x0 = x.mean()  # about the middle: a well-conditioned fit
    a, b, c = np.polyfit(x - x0, np.log(row[x]), 2)
    return x0 - b / (2 * a), float(np.exp(c - b * b / (4 * a))), float(np.sqrt(-1 / (2 * a)))


@pytest.mark.parametrize("value, family, p", [
    ("clean", "clean", None), ("drift:50", "drift", 50.0), (" switch:3 ", "switch", 3.0), ("ramp:2.5", "ramp", 2.5),
    ("drift:0", "drift", 0.0),
])
def test_a_value_is_a_family_and_its_parameter(value, family, p):
    assert motion_case(value) == (family, p)


@pytest.mark.parametrize("value, message", [
    ("wind:3", "unknown stray-motion case 'wind:3'"), ("drift", "unknown stray-motion case 'drift'"),
    ("drift:fast", "must be a number, got 'fast'"), ("drift:-1", "drift speed must be >= 0"),
    ("drift:inf", "must be finite"), ("switch:0", "whole number >= 1"), ("switch:1.5", "whole number >= 1"),
    ("ramp:0", "ramp time must be > 0"), ("ramp:nan", "must be finite"),
])
def test_a_bad_value_is_refused_naming_it(value, message):
    with pytest.raises(ValueError, match="values: ") as exc:
        motion_case(value)
    assert message in str(exc.value)
    with pytest.raises(ValueError, match="values: "):
        sweep("stray-motion", BASE, seeds=1, values=[value], n_jobs=1)


@settings(max_examples=60, deadline=None)
@given(v=st.floats(0.0, 500.0), h=st.integers(1, 50), T=st.floats(0.01, 100.0), frames=st.integers(7, 200),
       j=st.integers(0, 200))
def test_every_value_is_the_light_its_parameter_says_at_every_frame(v, h, T, frames, j):
    """The lights' own images at frame j (the env renders these, checked above through its
    frames): the drift's centre, the switch's on/off, the ramp's gain, for any parameter."""
    world = dict(paper_setup(frames=frames))
    shape = world["camera"].shape
    drift = stray_motion_world(world, f"drift:{v!r}")["camera"].stray_light
    mid = (MOTION_FROM + frames - 1) / 2
    assert motion_case(f"drift:{v!r}") == ("drift", v)
    centre = np.asarray(drift.light.center) + j * np.asarray(drift.velocity)
    np.testing.assert_allclose(centre, [800.0 + v * (j - mid), 0.0], rtol=1e-12, atol=1e-9)
    switch = stray_motion_world(world, f"switch:{h}")["camera"].stray_light
    on = j % (2 * h) < h
    assert switch.image(shape, j)[0, 0] == pytest.approx(1500.0 if on else 0.0)
    ramp = stray_motion_world(world, f"ramp:{T!r}")["camera"].stray_light
    assert ramp.image(shape, j)[0, 0] == pytest.approx(500.0 * min(max((j - MOTION_FROM) / T, 0.0), 1.0))


def test_the_grids_cover_every_family_and_the_clean_reference():
    spec = SWEEPS["stray-motion"]
    for grid in (spec.values, spec.quick):
        assert grid[0] == "clean"
        assert {motion_case(v)[0] for v in grid} == {"clean", *MOTION_FAMILIES}
    assert set(spec.quick) == {"clean", "drift:50", "switch:3", "ramp:12"}


def test_the_drifting_reflection_moves_by_its_speed_each_frame(clean_frames):
    light = _light("drift:25", clean_frames)
    mid = (MOTION_FROM + FRAMES - 1) / 2
    for j, row in enumerate(light):
        centre, peak, sigma = _gaussian(row)
        assert centre == pytest.approx(800.0 + 25.0 * (j - mid), abs=1e-3)  # over the rest centre at mid
        assert peak == pytest.approx(500.0, rel=1e-5) and sigma == pytest.approx(150.0, rel=1e-5)
    still = _light("drift:0", clean_frames)
    np.testing.assert_allclose(still, still[:1].repeat(FRAMES, axis=0), atol=1e-3)  # v = 0: it stands
    assert _gaussian(still[0])[0] == pytest.approx(800.0, abs=1e-3)


def test_the_far_light_is_on_and_off_on_the_right_frames(clean_frames):
    for h in (1, 3):
        light = _light(f"switch:{h}", clean_frames)
        on = np.arange(FRAMES) % (2 * h) < h
        np.testing.assert_allclose(light[~on], 0.0, atol=1e-4)
        np.testing.assert_allclose(light[on, 0], 1500.0, rtol=1e-6)  # its peak at the corner
        assert np.all(light[on, 500:] < 1e-3)  # far from the path (the streak's runs over x ~ 510 .. 1160)


def test_the_edge_light_ramps_to_its_peak_at_the_ramp_time(clean_frames):
    T = 4
    light = _light(f"ramp:{T}", clean_frames)
    gain = np.clip((np.arange(FRAMES) - MOTION_FROM) / T, 0, 1)
    np.testing.assert_allclose(light[:, 0], 500.0 * gain, atol=1e-4)
    assert np.argmax(light[:, 0] >= 500.0 - 1e-4) == MOTION_FROM + T  # the first frame at the peak
    shape = light[-1] / light[-1, 0]  # over the path: sigma 600 from the edge
    np.testing.assert_allclose(shape[800], np.exp(-0.5 * (800 / 600) ** 2), rtol=1e-5)


def test_the_estimators_are_told_nothing_of_the_light():
    for value in ("drift:50", "switch:3", "ramp:12"):
        world = stray_motion_world(BASE, value)
        assert world["camera"].stray_changes and BASE["camera"].stray_light is None  # the base is untouched
        assert estimator_model(world)["camera"].stray_light is None
    assert stray_motion_world(BASE, "clean")["camera"] == QUIET


def test_too_few_frames_and_other_sweeps_estimators_are_refused():
    with pytest.raises(ValueError, match="max_frames: the stray-motion sweep scores frames 6 .. J - 1, which needs at "
                                         "least 7 frames, got 6"):
        check_sweep("stray-motion", paper_setup(frames=6))
    with pytest.raises(ValueError, match="ibe_id runs in the mismatch sweep only, not in stray-motion"):
        check_sweep("stray-motion", BASE, ["ibe", "ibe_id"])
    assert check_sweep("stray-motion", paper_setup(frames=7)) == ["mbe1", "mbe2", "ibe", "ibe_plain"]


@pytest.fixture(scope="module")
def small():
    """Two values of each family (no clean among them: the sweep adds it), one seed, 8 frames."""
    values = ["drift:0", "drift:50", "switch:1", "switch:3", "ramp:2", "ramp:12"]
    return sweep("stray-motion", paper_setup(frames=8), seeds=[1], values=values, n_jobs=1)


def test_the_sweep_scores_from_frame_6_against_its_clean_scene(small):
    from estimators.experiments.runner import evaluate

    rows = small.rows
    assert [r["value"] for r in rows[::4]] == ["clean", "drift:0", "drift:50", "switch:1", "switch:3", "ramp:2",
                                              "ramp:12"]
    assert small.config["steady_state_frames"] == [MOTION_FROM, 7]
    for r in rows:
        assert (r["family"], r.get("parameter")) == motion_case(r["value"])
        clean = next(c for c in rows if c["value"] == "clean" and c["estimator"] == r["estimator"])
        for k in (1, 2):
            assert r[f"clean_ratio{k}"] == pytest.approx(r[f"rmse{k}"] / clean[f"rmse{k}"], rel=1e-12)
    # the same numbers by hand: the episode of the world, the estimator on the model without its light
    world = stray_motion_world(paper_setup(frames=8), "switch:3")
    episode = simulate(world, 1)
    run = evaluate(episode, ["mbe1"], estimator_model(world))["mbe1"]
    truth = episode.states[:: episode.inputs.shape[1]][:8]
    err = run["post"]["starts"][MOTION_FROM:] - truth[MOTION_FROM:]
    row = next(r for r in rows if r["value"] == "switch:3" and r["estimator"] == "mbe1")
    assert row["rmse2"] == pytest.approx(float(np.sqrt(np.mean(err[:, 1] ** 2))), rel=1e-12)
    assert row["e2_mean"] == pytest.approx(float(run["post"]["e"][1, MOTION_FROM:].mean()), rel=1e-12)
    # the light reaches the frames: 1500 counts beside the streak, switched on at frame 6, pull
    # MBE1's first moment (the stray-far sweep's finding, here while it changes)
    assert row["clean_ratio2"] > 5
    assert set(small.config["lights"]) == {r["value"] for r in rows}
    for value, light in small.config["lights"].items():  # config.json says which light, exactly
        table = light["stray_light_changing"]
        world = stray_motion_world(paper_setup(frames=8), value)["camera"].stray_light
        assert (None if table is None else Changing.from_dict(table)) == world
        assert light["description"]
    assert small.config["target_ratio"] == MOTION_TARGET


def test_the_table_prints_the_ratios_to_the_clean_scene(small):
    table = sweep_table(small)
    assert "x2/clean" in table and "steady state = frames 6 .. 7" in table
    assert "rmse_i over the same estimator's in the clean scene" in table
    line = next(t for t in table.splitlines() if t.split()[:2] == ["switch:3", "mbe1"])
    row = next(r for r in small.rows if r["value"] == "switch:3" and r["estimator"] == "mbe1")
    assert f"{row['clean_ratio2']:.3g}" in line


def test_the_figure_draws_each_family_against_its_parameter_with_the_target(small):
    pytest.importorskip("matplotlib")
    from estimators.experiments import figures

    fig = figures._build_stray_motion_figure(small)
    axes = np.array(fig.axes).reshape(2, 3)  # a row per state, a column per family
    for k, row in enumerate(axes, start=1):
        for family, ax in zip(MOTION_FAMILIES, row):
            assert ax.get_yscale() == "log"
            assert ax.get_xlabel().startswith(f"{family}: {MOTION_FAMILIES[family][1]}")
            lines = {line.get_label(): line for line in ax.get_lines()}
            target = [line for label, line in lines.items() if label.startswith("2x: the target")]
            assert len(target) == 1 and set(np.asarray(target[0].get_ydata(), float)) == {MOTION_TARGET}
            for name in ("mbe1", "mbe2", "ibe", "ibe_plain"):
                (line,) = [v for label, v in lines.items() if label.endswith(f"({name})")]
                mine = sorted((r["parameter"], r[f"clean_ratio{k}"]) for r in small.rows
                              if r["family"] == family and r["estimator"] == name)
                assert list(line.get_xdata()) == [p for p, _ in mine]
                np.testing.assert_allclose(np.asarray(line.get_ydata(), float), [v for _, v in mine])
        assert "over the clean scene's" in row[0].get_ylabel()
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "1: the clean error" in legend and any("IBE (ibe)" == t for t in legend)


@pytest.mark.slow
def test_the_quick_sweep_end_to_end_through_the_command(tmp_path, capsys):
    out = tmp_path / "sm"
    code = cli.main(["sweep", "stray-motion", "--quick", "--seeds", "1", "--frames", "8", "--jobs", "1",
                     "--out", str(out), "--no-progress", "--json"])
    captured = capsys.readouterr()
    assert code == 0
    data = json.loads(captured.out)  # --json: the rows on stdout, the table on stderr
    assert "sweep stray-motion" in captured.err and "x2/clean" in captured.err
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "manifest.json", "results.csv",
                                                     "sweep_stray-motion.png"]
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    quick = SWEEPS["stray-motion"].quick
    names = ["mbe1", "mbe2", "ibe", "ibe_plain"]
    assert [(r["value"], r["estimator"]) for r in rows] == [(v, e) for v in quick for e in names]
    assert list(rows[0])[:9] == ["sweep", "estimator", "value", "seeds", "e1_mean", "e1_std", "e2_mean", "e2_std",
                                 "seconds_per_update"]
    assert {"rmse1", "rmse2", "clean_ratio1", "clean_ratio2", "family", "parameter"} <= set(rows[0])
    assert all(float(r["clean_ratio2"]) == 1.0 for r in rows if r["value"] == "clean")
    assert all(float(r["clean_ratio2"]) > 0 and r["seeds"] == "1" for r in rows)
    assert [r["value"] for r in data["rows"]] == [r["value"] for r in rows]
    config = json.loads((out / "config.json").read_text())
    assert config["sweep"] == "stray-motion" and config["quick"] is True
    assert config["steady_state_frames"] == [6, 7] and list(config["families"]) == list(MOTION_FAMILIES)
    assert list(config["lights"]) == list(quick) and "told nothing" in config["model"]
    assert (out / "sweep_stray-motion.png").read_bytes()[:4] == b"\x89PNG"
    assert "sweep_stray-motion.png" in json.dumps(json.loads((out / "manifest.json").read_text()))


@pytest.mark.parametrize("argv, message", [
    (["sweep", "stray-motion", "--frames", "6"], "at least 7 frames, got 6"),
    (["sweep", "stray-motion", "--estimators", "ibe,ibe_id"], "ibe_id runs in the mismatch sweep only"),
    (["sweep", "stray-motion", "--estimators", "kalman"], "--estimators"),
    (["sweep", "stray-motion", "--seeds", "0"], "--seeds"),
    (["sweep", "stray-motion", "--jobs", "0"], "--jobs"),
    (["sweep", "stray-motion", "--scheduler", "http://host:8787"], "--scheduler"),
])
def test_the_command_refuses_bad_arguments_before_it_runs(argv, message, tmp_path, capsys):
    out = tmp_path / "never"
    with pytest.raises(SystemExit) as exc:
        cli.main([*argv, "--out", str(out), "--no-progress"])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
    assert not out.exists()
