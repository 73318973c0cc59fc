"""The figures: what a reader sees is what the tables say, and no curve hides another.

Each figure is built from a small real run and read back through matplotlib's artists
(lines, bars, scales, labels) rather than by its pixels.
"""

import json

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from matplotlib.collections import PolyCollection  # noqa: E402

from estimators.experiments import figures  # noqa: E402
from estimators.experiments.closed_loop import control_benchmark  # noqa: E402
from estimators.experiments.comparison import COMPARED, LABELS, compare  # noqa: E402
from estimators.experiments.episode import paper_setup  # noqa: E402
from estimators.experiments.logs import estimate, record  # noqa: E402
from estimators.experiments.sweeps import sweep  # noqa: E402

SMALL = paper_setup(frames=6)


@pytest.fixture(scope="module")
def comparison():
    """Three seeds of six frames, every estimate (about 1 s)."""
    return compare(SMALL, seeds=3)


@pytest.fixture(scope="module")
def sweeps():
    """The quick grids of the noise and the overlap sweeps, two seeds of six frames."""
    return {name: sweep(name, SMALL, seeds=2, quick=True, n_jobs=1)
            for name in ("noise", "stray-overlap", "stray-far")}


@pytest.fixture(scope="module")
def control():
    """Drift under MBE1's loop without its supervisor leaves the sensor on these seeds (two
    before frame 3, one after); no control on no disturbance does not. (The supervised loop
    of ``blur-env control`` stays on: the figure needs exits to draw.)"""
    from estimators.control import LQRPolicy
    from estimators.experiments import closed_loop
    from estimators.moments.mbe import MBE1

    plain = closed_loop.make_policy

    def unsupervised(name, env, model=None, policy_dir=None):
        if name == "mbe1_lqr":
            return LQRPolicy(env, MBE1.from_env(env), name=name)
        return plain(name, env, model, policy_dir)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(closed_loop, "make_policy", unsupervised)
        return control_benchmark(["none", "drift"], ["zero", "mbe1_lqr"], seeds=3, env_kwargs={"max_frames": 6},
                                 n_jobs=1)


def _labelled(ax) -> dict:
    """The labelled lines of ``ax`` by label, an error-bar series' data line under its
    container's label (matplotlib labels the container, not the line)."""
    from matplotlib.container import ErrorbarContainer

    out = {line.get_label(): line for line in ax.get_lines() if not line.get_label().startswith("_")}
    for c in ax.containers:
        if isinstance(c, ErrorbarContainer) and not str(c.get_label()).startswith("_"):
            out[c.get_label()] = c.lines[0]
    return out


# Fig. 9 ------------------------------------------------------------------------------------
def test_fig9_draws_every_estimate_and_the_truth_thin_on_top(comparison):
    fig = figures._build_fig9(comparison)
    top, err, zoom = fig.axes[:3]
    for ax in (top, zoom):
        lines = _labelled(ax)
        assert set(lines) == {LABELS[n] for n in COMPARED} | {"true (thin, on top)"}  # ibe_post too
        truth = lines.pop("true (thin, on top)")
        assert all(truth.get_zorder() > line.get_zorder() for line in lines.values())
        assert all(truth.get_linewidth() < line.get_linewidth() for line in lines.values())
        assert all(line.get_alpha() is not None and line.get_alpha() < 1 for line in lines.values())
        styles = {(line.get_color(), str(line.get_linestyle())) for line in lines.values()}
        assert len(styles) == len(lines)  # no two estimates alike
    assert err.get_yscale() == "log"
    assert set(_labelled(err)) == {LABELS[n] for n in COMPARED}
    assert len({line.get_marker() for line in _labelled(err).values()}) == len(COMPARED)


def test_fig9_error_panel_is_each_periods_rms_output_error(comparison):
    fig = figures._build_fig9(comparison)
    err = fig.axes[1]
    ep, runs = comparison.episodes[0], comparison.runs[0]
    lifted = figures._lifted_of(ep)
    N = ep.inputs.shape[1]
    periods = ep.n_frames
    y_true = (ep.states[: periods * N] @ lifted.C.T)[:, 0]
    for name in COMPARED:
        run, kind = COMPARED[name]
        y = (runs[run][kind]["trajectory"][: periods * N] @ lifted.C.T)[:, 0]
        expected = np.sqrt(np.mean((y - y_true).reshape(periods, N) ** 2, axis=1))
        np.testing.assert_allclose(_labelled(err)[LABELS[name]].get_ydata(), expected, rtol=1e-12)


# the per-seed values and Fig. 10, 11 -------------------------------------------------------------
def test_results_carry_each_seeds_per_frame_values_and_name_the_states(comparison):
    r = comparison.results
    json.dumps(r, allow_nan=False)  # strict JSON: a missing cost is null, not NaN
    for entry in r["estimators"].values():
        assert set(entry["per_seed"]) == {"e1", "e2", "cost"}
        for key, per_seed in entry["per_seed"].items():
            v = np.array(per_seed, dtype=float)
            assert v.shape == (3, 6)
            np.testing.assert_allclose(np.nanmean(v, axis=0), entry["per_frame"][key], rtol=1e-12)
    rate, output = r["config"]["states"]
    assert rate.startswith("x1, the rate") and "dx2/dt = x1 - 0.6 x2" in rate
    assert output.startswith("x2, the output's state") and "y = 900 x2 px" in output


def _bands(ax) -> list:
    return [c for c in ax.collections if isinstance(c, PolyCollection) and len(c.get_paths()[0].vertices) > 5]


@pytest.mark.parametrize("build, keys", [("_build_fig10", ["cost"]), ("_build_fig11", ["e1", "e2"])])
def test_fig10_11_draw_the_median_over_seeds_with_the_min_max_band(comparison, build, keys):
    r = comparison.results
    fig = getattr(figures, build)(r)
    for ax, key in zip(fig.axes, keys):
        assert ax.get_yscale() == "log"
        lines = _labelled(ax)
        assert set(lines) == {e["label"] for e in r["estimators"].values()}
        bands = _bands(ax)
        assert len(bands) == len(r["estimators"])
        for entry, band in zip(r["estimators"].values(), bands):
            v = np.array(entry["per_seed"][key], dtype=float)
            np.testing.assert_allclose(lines[entry["label"]].get_ydata(), np.nanmedian(v, axis=0), rtol=1e-12)
            ys = band.get_paths()[0].vertices[:, 1]
            np.testing.assert_allclose([ys.min(), ys.max()], [np.nanmin(v), np.nanmax(v)], rtol=1e-9)
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert any("min .. max over 3 seeds" in t for t in legend) and any("steady state" in t for t in legend)


def test_fig11_says_which_state_is_the_rate_and_which_the_output(comparison):
    fig = figures._build_fig11(comparison.results)
    e1, e2 = fig.axes[:2]
    assert "$e_1$" in e1.get_title() and "the rate" in e1.get_title()
    assert "$e_2$" in e2.get_title() and "the output's state" in e2.get_title()


@pytest.mark.slow
def test_compare_figures_writes_three_pngs(comparison, tmp_path):
    import matplotlib.pyplot as plt

    paths = figures.compare_figures(comparison, str(tmp_path))
    assert [p.rsplit("/", 1)[1] for p in paths] == ["fig9_output.png", "fig10_cost.png", "fig11_errors.png"]
    assert all(open(p, "rb").read(4) == b"\x89PNG" for p in paths)
    assert plt.get_fignums() == []  # nothing left open in pyplot


# sweeps ---------------------------------------------------------------------------------
@pytest.mark.slow
def test_the_noise_sweep_plots_the_tables_efficiency_with_the_bound_at_one(sweeps):
    result = sweeps["noise"]
    fig = figures._build_sweep_figure(result)
    eff = [ax for ax in fig.axes if "efficiency" in ax.get_ylabel()]
    assert len(eff) == 4  # the log row, then the linear row of those near the bound
    for k, ax in enumerate(eff[:2], start=1):
        bound = [line for line in ax.get_lines() if "Cramer-Rao" in line.get_label()]
        assert len(bound) == 1 and np.all(np.asarray(bound[0].get_ydata()) == 1.0)
        assert len(_labelled(ax)) == 1 + len({r["estimator"] for r in result.rows})  # every estimator checked
        for name, line in _labelled(ax).items():
            if line in bound:
                continue
            est = name.split("(")[-1].rstrip(")")
            rows = [r for r in result.rows if r["estimator"] == est]
            np.testing.assert_allclose(np.asarray(line.get_ydata(), float), [r[f"efficiency{k}"] for r in rows])
    for k, ax in enumerate(eff[2:], start=1):  # linear, only the estimators within 3x the bound
        assert ax.get_yscale() == "linear"
        near = {r["estimator"] for r in result.rows} - {
            r["estimator"] for r in result.rows if r[f"efficiency{k}"] >= figures.NEAR_THE_BOUND}
        shown = {name.split("(")[-1].rstrip(")") for name in _labelled(ax) if "Cramer-Rao" not in name}
        assert shown == near and "mbe1" not in shown
    # the old figure's "bound", the root of the mean bound, is not drawn as one anywhere
    crlb = {r["crlb1"] for r in result.rows} | {r["crlb2"] for r in result.rows}
    assert not any(set(np.asarray(line.get_ydata(), float)) & crlb for ax in fig.axes for line in ax.get_lines())


def test_sweep_x_positions_are_the_values_and_a_named_case_stands_apart(sweeps):
    far = figures._build_sweep_figure(sweeps["stray-far"])
    main = far.axes[0]
    assert main.get_xscale() == "symlog"  # 0 .. 1500: a numeric axis, not evenly spaced categories
    assert main.get_xlabel().endswith("(linear from 0 to 50, log above)")
    for line in _labelled(main).values():
        assert list(line.get_xdata()) == [0.0, 50.0, 1500.0]
    overlap = figures._build_sweep_figure(sweeps["stray-overlap"])
    main, side = overlap.axes[:2]
    assert main.get_xscale() == "linear"
    for line in _labelled(main).values():
        assert list(line.get_xdata()) == [0.0, 350.0]  # the blob is not on the numeric line
    blob = [c.lines[0] for c in side.containers]  # each errorbar's data line
    assert len(blob) == 4  # one marker per estimator
    assert all(list(line.get_xdata()) == [0] for line in blob)
    assert all(line.get_linestyle() == "None" and line.get_marker() not in ("", "None") for line in blob)
    assert [t.get_text() for t in side.get_xticklabels()] == ["blob"]
    assert "blob: peak 333" in side.get_xlabel()


@pytest.mark.parametrize("values, scale", [
    ([1, 2, 5, 10, 20], "log"), ([0, 5, 1500], "symlog"), ([0, 100, 850], "linear"), ([2, 3], "linear"),
    ([-10, 10, 1000], "linear"),
])
def test_the_sweep_axis_scale_follows_the_values(values, scale):
    ax = figures._figure((3, 3)).subplots()
    note = figures._set_xscale(ax, [float(v) for v in values])
    assert ax.get_xscale() == scale
    assert (note == "") == (scale == "linear") and ("log" in note) == (scale != "linear")


def test_split_values_keeps_numbers_and_names_apart():
    numeric, cases = figures._split_values([0, 2.5, "7", "blob", float("nan"), True])
    assert numeric == [(0, 0.0), (2.5, 2.5), ("7", 7.0)]
    assert cases[0] == "blob" and np.isnan(cases[1]) and cases[2] is True


def test_sweep_figure_writes_its_png(sweeps, tmp_path):
    path = figures.sweep_figure(sweeps["stray-overlap"], str(tmp_path))
    assert path.endswith("sweep_stray-overlap.png") and open(path, "rb").read(4) == b"\x89PNG"


# control --------------------------------------------------------------------------------
def test_control_results_carry_each_seed(control):
    json.dumps(control, allow_nan=False)
    for rows in control["scenarios"].values():
        for r in rows.values():
            assert len(r["rms_px_seeds"]) == len(r["rms_px_steady_seeds"]) == len(r["left_sensor_seeds"]) == 3
            assert np.mean(r["rms_px_seeds"]) == pytest.approx(r["rms_px"])
            assert sum(r["left_sensor_seeds"]) == r["left_sensor"]
            steady = [v for v in r["rms_px_steady_seeds"] if v is not None]
            assert (r["rms_px_steady"] is None) == (not steady)
            if steady:
                assert np.mean(steady) == pytest.approx(r["rms_px_steady"])
                assert np.std(steady) == pytest.approx(r["rms_px_steady_std"])
    assert control["scenarios"]["drift"]["mbe1_lqr"]["left_sensor"] == 3  # what the next test needs
    assert control["scenarios"]["none"]["zero"]["left_sensor"] == 0


def test_the_control_figure_leads_with_the_steady_state_and_marks_exits(control):
    fig = figures._build_control_figure(control)
    steady, whole = fig.axes[:2]
    assert "from frame 3" in steady.get_ylabel() and "whole episode" in whole.get_ylabel()
    for ax, key in ((steady, "rms_px_steady"), (whole, "rms_px")):
        assert ax.get_yscale() == "log"
        heights = [p.get_height() for p in ax.patches]
        expected = [control["scenarios"][sc][c][key] for c in ("zero", "mbe1_lqr") for sc in ("none", "drift")]
        np.testing.assert_allclose(heights, [max(v, figures.FLOOR_PX) for v in expected])
    # every episode that left is a red cross: with its value, or at the top without one
    crosses = [line for ax in (steady, whole) for line in ax.get_lines() if line.get_marker() == "X"]
    assert len(crosses) == 3 + 3
    in_steady = [line for line in steady.get_lines() if line.get_marker() == "X"]
    gone = control["scenarios"]["drift"]["mbe1_lqr"]["rms_px_steady_seeds"]
    assert sum(line.get_markerfacecolor() == "none" for line in in_steady) == sum(v is None for v in gone)
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "an episode that left the sensor" in legend and "zero" in legend and "mbe1_lqr" in legend
    assert any("before frame 3" in t for t in legend) == any(v is None for v in gone)
    assert any(t.get_text() == "3 left" for t in steady.texts)


# estimate -------------------------------------------------------------------------------
@pytest.mark.parametrize("axes", [1, 2])
def test_the_estimate_figure_draws_the_truth_on_top_and_the_exposures(axes, tmp_path):
    rec = record(paper_setup(axes=axes, frames=3), 1)
    result = estimate(rec, "ibe")
    fig = figures._build_estimate_figure(rec, result)
    for a in range(axes):
        top, low = fig.axes[2 * a], fig.axes[2 * a + 1]
        lines = _labelled(top)
        truth, est = lines["true (thin, on top)"], lines["ibe estimate"]
        assert truth.get_zorder() > est.get_zorder() and truth.get_linewidth() < est.get_linewidth()
        # the error axis turns symlog, and says so on a second line, when a start-up transient dwarfs the rest
        assert top.get_ylabel() == f"output y{a} (px)" and low.get_ylabel().split("\n")[0] == f"y{a} error (px)"
        assert ("symlog" in low.get_ylabel()) == (low.get_yscale() == "symlog")
        spans = [p for p in top.patches if p.get_facecolor()[:3] != (1.0, 1.0, 1.0)]
        assert len(spans) == rec.n_frames  # one shaded exposure per frame, none beyond
        assert "estimate - true" in _labelled(low)
    assert "frame 0's exposure (s)" in fig.axes[-1].get_xlabel()
    path = figures.estimate_figure(str(tmp_path / "e.svg"), rec, {**result, "source": "r.npz"})
    assert open(path, "rb").read(5) in (b"<?xml", b"<svg ")


def test_the_estimate_figure_without_truth_says_so():
    rec = record(paper_setup(frames=2), 0)
    result = estimate(rec, "mbe1")
    import dataclasses

    bare = dataclasses.replace(rec, states=None)
    fig = figures._build_estimate_figure(bare, result)
    assert "true (thin, on top)" not in _labelled(fig.axes[0])
    assert any("no truth" in t.get_text() for t in fig.axes[1].texts)


def test_the_estimate_error_panel_goes_symlog_only_where_a_transient_dwarfs_the_rest():
    ax = figures._figure((3, 3)).subplots()
    assert figures._error_scale(ax, [np.linspace(0.1, 1.0, 50)]) == "" and ax.get_yscale() == "linear"
    transient = np.r_[np.full(10, 100.0), np.full(90, 0.3)]  # a start-up of 100 px, then 0.3 px
    note = figures._error_scale(ax, [transient, np.full(100, 0.2)])
    assert ax.get_yscale() == "symlog" and note.endswith("linear within +-1")
