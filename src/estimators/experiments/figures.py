"""The figures of ``compare``, ``sweep``, ``control``, ``estimate`` and the diffraction benchmark
(matplotlib, the ``[plot]`` extra).

Each figure is built as a :class:`matplotlib.figure.Figure` by a ``_build_*`` function (no
pyplot state, so the tests can read its lines), drawn off-screen (Agg) and written
atomically (:func:`blur_env.files.atomic_write_bytes`): an interrupted run leaves no
half-written file.

What keeps a reader from misreading them:

- no curve hides another: the truth is a thin black line drawn on top of the estimates,
  which are wider, translucent and each have their own colour, dashes and marker; where
  estimates coincide at the scale of the signal, a panel of their errors tells them apart;
- the states are named (:func:`.metrics.state_names`: on the paper's mirror e1 is the
  rate's error, e2 the output's), and the spread over seeds is drawn (median and min-max);
- a figure plots the numbers its table prints: the sweep's mean +- std, the noise sweep's
  efficiency (the error in units of each frame's own Cramer-Rao bound, 1 = the bound), the
  control benchmark's steady state and whole episode, each labelled as such;
- swept values sit at their numeric positions (log or symlog where they span decades);
  named cases (the ``blob``) are markers on a side panel, never joined to the numbers;
- an episode that left the sensor is marked (a red cross, and a legend entry).
"""

from __future__ import annotations

import io
import os
import textwrap
import warnings

import numpy as np

from blur_env.files import atomic_write_bytes

__all__ = [
    "compare_figures", "control_figure", "diffraction_figure", "estimate_figure", "have_matplotlib", "sweep_figure",
]

# one style per estimator: colour, dashes and marker, so that curves stay apart in print too
STYLES = {
    "mbe1": {"color": "tab:orange", "ls": "-", "marker": "o"},
    "mbe2": {"color": "tab:green", "ls": "--", "marker": "s"},
    "ibe_prior": {"color": "tab:purple", "ls": "-.", "marker": "^"},
    "ibe_post": {"color": "tab:blue", "ls": (0, (1, 1.5)), "marker": "v"},
    "ibe_plain": {"color": "tab:red", "ls": (0, (5, 1.5, 1, 1.5, 1, 1.5)), "marker": "D"},
    "ibe": {"color": "tab:blue", "ls": (0, (1, 1.5)), "marker": "v"},
    "ibe_frame": {"color": "tab:cyan", "ls": (0, (4, 1.5)), "marker": "P"},
    "ibe_fixed": {"color": "tab:purple", "ls": "-.", "marker": "^"},
    "ibe_id": {"color": "tab:brown", "ls": (0, (3, 1, 1, 1)), "marker": "*"},
}
TRUE = {"color": "black", "lw": 0.9, "zorder": 5}  # the truth: thin, dark, on top
LEFT = {"color": "red", "marker": "X", "ls": "none", "ms": 8, "mec": "white", "mew": 0.6, "zorder": 6}


def _style(name: str, i: int = 0) -> dict:
    return STYLES.get(name, {"color": f"C{i}", "ls": "-", "marker": "o"})


def have_matplotlib() -> bool:
    """Whether matplotlib (the ``[plot]`` extra) can be imported: without it no figure is drawn."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def _figure(figsize: tuple[float, float]):
    """A new off-screen figure (constrained layout), outside pyplot's global state."""
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, layout="constrained")


def _save(fig, path: str) -> str:
    buf = io.BytesIO()
    fmt = os.path.splitext(path)[1].lstrip(".").lower() or "png"
    fig.savefig(buf, format=fmt, dpi=100)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _outputs(traj: np.ndarray, lifted) -> np.ndarray:
    """y = C x over a fast-rate trajectory (D u is left out: the paper's mirror has D = 0)."""
    return traj @ lifted.C.T


def _shade_exposures(ax, first: int, stop: int, N: int, Ne: int, tf: float, skipped=None) -> None:
    """Shade the exposures of frames ``first .. stop - 1``; frames in ``skipped`` hatched grey."""
    for j in range(first, stop):
        missed = skipped is not None and j < len(skipped) and bool(skipped[j])
        ax.axvspan(j * N * tf, (j * N + Ne) * tf, lw=0, zorder=0,
                   **({"color": "0.8", "alpha": 0.5, "hatch": "//"} if missed else {"color": "gold", "alpha": 0.18}))


def _exposure_handles(skipped=None) -> list:
    from matplotlib.patches import Patch

    handles = [Patch(color="gold", alpha=0.3, label="exposure of a frame")]
    if skipped is not None and np.any(skipped):
        handles.append(Patch(color="0.8", hatch="//", label="a frame without an update"))
    return handles


# compare ----------------------------------------------------------------------------------
def compare_figures(comparison, out_dir: str) -> list[str]:
    """Fig. 9 (output, first seed), Fig. 10 (cost per frame) and Fig. 11 (normalized errors).

    Args:
        comparison: :func:`.comparison.compare`'s result.
        out_dir: an existing directory.

    Returns:
        The paths written: ``fig9_output.png``, ``fig10_cost.png``, ``fig11_errors.png``.
    """
    figures = (("fig9_output.png", _build_fig9(comparison)), ("fig10_cost.png", _build_fig10(comparison.results)),
               ("fig11_errors.png", _build_fig11(comparison.results)))
    return [_save(fig, os.path.join(out_dir, name)) for name, fig in figures]


def _lifted_of(episode):
    import gymnasium as gym

    from ..core.lifting import lift

    env = gym.make("TipTiltMirror-v0", **episode.env_kwargs)
    base = env.unwrapped
    lifted = lift(list(base.plants), base.timing, base.axes)
    env.close()
    return lifted


def _build_fig9(comparison):
    """Fig. 9 (the first seed): the true output and every estimate's over the first 15 frame
    periods; each estimate's RMS output error per period on a log scale (where the estimates
    that lie on the truth at the scale of the signal come apart); a zoom on the second period
    (the first correction)."""
    from .comparison import COMPARED, LABELS

    ep, runs = comparison.episodes[0], comparison.runs[0]
    lifted = _lifted_of(ep)
    N, Ne, tf = ep.inputs.shape[1], lifted.timing.exposure_steps, lifted.timing.tf
    periods = min(15, ep.n_frames)
    t = np.arange(periods * N) * tf
    y_true = _outputs(ep.states[: periods * N], lifted)[:, 0]
    estimates = {}
    for name in comparison.results["estimators"]:
        run, kind = COMPARED[name]
        estimates[name] = _outputs(runs[run][kind]["trajectory"][: periods * N], lifted)[:, 0]
    fig = _figure((10, 11))
    top, err, zoom = fig.subplots(3, 1)
    zoomed = (N, 2 * N) if periods > 1 else (0, N)
    for ax, (a, b) in ((top, (0, periods * N)), (zoom, zoomed)):
        for name, y in estimates.items():
            ax.plot(t[a:b], y[a:b], color=_style(name)["color"], ls=_style(name)["ls"], lw=2.4, alpha=0.7,
                    label=LABELS[name])
        ax.plot(t[a:b], y_true[a:b], label="true (thin, on top)", **TRUE)
        _shade_exposures(ax, a // N, -(-b // N), N, Ne, tf)
        ax.set_ylabel("output y (px)" + (", axis 0" if ep.states.shape[1] > lifted.n else ""))
        ax.set_xlabel("time from Ta, the start of frame 0's exposure (s)")
    mid = (np.arange(periods) + 0.5) * N * tf
    for name, y in estimates.items():
        d = (y - y_true).reshape(periods, N)
        rms = np.sqrt(np.mean(d**2, axis=1))
        err.semilogy(mid, np.where(rms > 0, rms, np.nan), ms=5, lw=1.2, label=LABELS[name], **_style(name))
    _shade_exposures(err, 0, periods, N, Ne, tf)
    err.set_xlim(top.get_xlim())
    err.set_ylabel("RMS output error over\nthe frame period (px)")
    err.set_xlabel("time from Ta (s); one point per frame period")
    top.set_title(f"Fig. 9: true and estimated output, seed {ep.seed}, the first {periods} frame periods")
    err.set_title("the estimates' output errors, each period (log): the estimates on the truth above differ here")
    zoom.set_title(f"frame period j = {zoomed[0] // N}" + (": the first correction" if periods > 1 else ""))
    fig.legend(handles=top.get_legend_handles_labels()[0] + _exposure_handles(), ncol=7, fontsize=8,
               loc="outside lower center")
    return fig


def _dodged(ax, i: int, count: int, step: float = 4.0):
    """The data transform shifted sideways by ``step`` points per estimator: markers of equal
    values stay side by side, while the data (and the tests' view of it) keep their x."""
    from matplotlib.transforms import offset_copy

    return offset_copy(ax.transData, fig=ax.get_figure(), x=step * (i - (count - 1) / 2), units="points")


def _seed_band(ax, values, style: dict, label: str, transform=None, band: bool = True):
    """Median over seeds (a line) and min .. max (a band, unless not ``band``) of per-seed
    per-frame ``values`` (seeds, J; None: no value). Returns the median's line."""
    v = np.array(values, dtype=float)
    j = np.arange(v.shape[1])
    with warnings.catch_warnings():  # a frame without any value: NaN, a gap in the line
        warnings.simplefilter("ignore", RuntimeWarning)
        med, lo, hi = np.nanmedian(v, axis=0), np.nanmin(v, axis=0), np.nanmax(v, axis=0)
    if band:
        ax.fill_between(j, lo, hi, color=style["color"], alpha=0.15, lw=0)
    (line,) = ax.plot(j, med, ms=4, lw=1.3, label=label, **style, **({"transform": transform} if transform else {}))
    return line


def _per_frame_panel(ax, results: dict, key: str, band: bool = True) -> None:
    est = results["estimators"]
    for i, (name, entry) in enumerate(est.items()):
        line = _seed_band(ax, entry["per_seed"][key], _style(name), entry["label"], _dodged(ax, i, len(est)), band)
        _include(ax, *line.get_data(), None)  # the dodged lines are left out of the data limits
    ax.set_yscale("log")
    first, last = results["config"]["steady_state_frames"]
    ax.axvspan(first - 0.5, last + 0.5, color="0.93", zorder=0, lw=0)
    ax.set_xlabel("frame j")


def _per_frame_legend(fig, ax, results: dict, ncol: int) -> None:
    """The estimators, the band and the steady-state frames, outside the panels."""
    from matplotlib.patches import Patch

    first, last = results["config"]["steady_state_frames"]
    handles = ax.get_legend_handles_labels()[0] + [
        Patch(color="0.6", alpha=0.35, label=f"band: min .. max over {len(results['config']['seeds'])} seeds"),
        Patch(color="0.9", label=f"steady state, frames {first} .. {last} (the table's mean)"),
    ]
    fig.legend(handles=handles, fontsize=8, ncol=ncol, loc="outside lower center")


def _build_fig10(results: dict):
    """Fig. 10: each estimator's cost per frame, median over seeds with the min-max band; below,
    a linear zoom on the lowest costs, where the estimators at the noise floor coincide on the
    log scale."""
    fig = _figure((9, 8.5))
    ax, zoom = fig.subplots(2, 1, height_ratios=[3, 2], sharex=True)
    for a in (ax, zoom):
        _per_frame_panel(a, results, "cost", band=a is ax)
        a.set_ylabel(r"$J(j) = \|Y_j - \hat C(x(j,0))\|^2$ (counts$^2$)")
    ax.set_xlabel("")
    zoom.set_yscale("linear")
    lo = _lowest_median(results, "cost")
    if np.isfinite(lo) and lo > 0:
        zoom.set_ylim(0.97 * lo, 1.25 * lo)
    zoom.set_title("zoom on the lowest costs (linear, medians only): the estimators at the noise floor",
                   fontsize=10)
    _per_frame_legend(fig, ax, results, 4)
    ax.set_title(f"Fig. 10: cost per frame (line: median over {len(results['config']['seeds'])} seeds)")
    return fig


def _lowest_median(results: dict, key: str) -> float:
    """The lowest of the estimators' medians over seeds of ``key`` in the steady-state frames."""
    first = results["config"]["steady_state_frames"][0]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        medians = [np.nanmedian(np.array(e["per_seed"][key], dtype=float)[:, first:], axis=0)
                   for e in results["estimators"].values()]
        return float(np.nanmin(np.concatenate(medians))) if medians else np.nan


def _build_fig11(results: dict):
    """Fig. 11: eq. 33's normalized error of each state per frame, one panel per state,
    named (the rate, the output's state), median over seeds with the min-max band."""
    est = results["estimators"]
    states = [k for k in next(iter(est.values()))["per_frame"] if k != "cost"]
    names = results["config"].get("states") or [f"x{i + 1}" for i in range(len(states))]
    fig = _figure((6.5 * len(states), 5.2))
    axes = np.atleast_1d(fig.subplots(1, len(states), sharey=True))
    for i, (ax, s) in enumerate(zip(axes, states)):
        _per_frame_panel(ax, results, s)
        ax.set_title(f"$e_{i + 1}$: the error of {names[i]}", fontsize=10)
        ax.set_ylabel(f"$e_{i + 1}(j)$ (eq. 33; 1: the initial guess's error)")
    _per_frame_legend(fig, axes[0], results, 7 if len(states) > 1 else 4)
    fig.suptitle(f"Fig. 11: normalized state errors (line: median over {len(results['config']['seeds'])} seeds)")
    return fig


# sweep ------------------------------------------------------------------------------------
def sweep_figure(result, out_dir: str) -> str:
    """The sweep's figure, ``out_dir/sweep_NAME.png``: steady-state e1, e2 (mean +- std over
    seeds, Fig. 14, 17) against the swept value; for the noise sweep each estimator's RMS
    error and its efficiency against the one-frame Cramer-Rao bound (the table's ``eff``);
    for the mismatch sweep each estimator's RMS error of every state per world (log axis);
    for the stray-motion sweep each estimator's error ratio to its clean scene per family
    (:func:`_build_stray_motion_figure`).

    Returns:
        The path written.
    """
    build = (_build_mismatch_figure if "worlds" in result.config
             else _build_stray_motion_figure if "families" in result.config else _build_sweep_figure)
    return _save(build(result), os.path.join(out_dir, f"sweep_{result.name}.png"))


def _split_values(values: list) -> tuple[list, list]:
    """The swept values as (value, position) pairs for the numeric ones, and the named cases."""
    numeric, cases = [], []
    for v in values:
        try:
            x = float(v)
        except (TypeError, ValueError):
            x = np.nan
        if np.isfinite(x) and not isinstance(v, bool):
            numeric.append((v, x))
        else:
            cases.append(v)
    return numeric, cases


def _set_xscale(ax, xs: list[float]) -> str:
    """Log for positive values spanning a decade or more, symlog with 0 among them, else
    linear; returns a note on the scale for the axis label ("" for linear)."""
    positive = [x for x in xs if x > 0]
    if len(positive) < 2 or max(positive) / min(positive) < 10 or min(xs) < 0:
        return ""
    if min(xs) > 0:
        ax.set_xscale("log")
        ax.set_xlim(min(xs) / 1.3, max(xs) * 1.3)
        return " (log axis)"
    ax.set_xscale("symlog", linthresh=min(positive), linscale=0.6)  # linear up to the smallest value
    ax.set_xlim(-0.25 * min(positive), max(xs) * 1.3)
    return f" (linear from 0 to {min(positive):g}, log above)"


def _sweep_panel(fig, ax, side, rows: list[dict], key: str, err_key: str | None, split) -> str:
    """One panel: per estimator, ``key`` (with ``err_key`` as error bars) at the numeric
    values, joined by a line on ``ax``; the named cases as markers on ``side``. Returns the
    x scale's note."""
    from matplotlib.transforms import offset_copy

    from .runner import ESTIMATORS

    numeric, cases = split
    names = list(dict.fromkeys(r["estimator"] for r in rows))
    for i, name in enumerate(names):
        by_value = {str(r["value"]): r for r in rows if r["estimator"] == name}
        label = f"{ESTIMATORS[name].label} ({name})" if name in ESTIMATORS else name
        dx = 4.0 * (i - (len(names) - 1) / 2)  # points: estimators side by side, values unmoved
        parts = [(ax, [x for _, x in numeric], [str(v) for v, _ in numeric], _style(name, i)),
                 (side, list(range(len(cases))), [str(c) for c in cases], {**_style(name, i), "ls": "none"})]
        for target, xs, keys, style in parts:
            if target is None or not xs:
                continue
            ys = [by_value[k][key] for k in keys]
            err = [by_value[k][err_key] for k in keys] if err_key else None
            target.errorbar(xs, ys, yerr=err, ms=5, lw=1.3, capsize=2, label=label if target is ax else None,
                            transform=offset_copy(target.transData, fig=fig, x=dx, units="points"), **style)
            _include(target, xs, ys, err)
    note = ""
    if numeric:
        xs = [x for _, x in numeric]
        note = _set_xscale(ax, xs)
        ax.set_xticks(xs, [str(v) for v, _ in numeric], rotation=45 if len(xs) > 6 else 0)
        ax.minorticks_off()
    ax.set_yscale("log")
    if side is not None:
        side.set_xticks(range(len(cases)), [str(c) for c in cases])
        side.set_xlim(-0.7, len(cases) - 0.3)
        side.tick_params(labelleft=False)
    return note


def _include(ax, xs: list, ys: list, err: list | None) -> None:
    """Autoscale to the points and their error bars: matplotlib leaves out of its data limits
    what is drawn with an offset transform (the side-by-side shift of the estimators)."""
    y, e = np.asarray(ys, float), np.zeros(len(ys)) if err is None else np.asarray(err, float)
    lo = np.where(y - e > 0, y - e, y)  # a bar through zero: its lower end is off a log axis
    pts = np.column_stack([np.r_[xs, xs], np.r_[lo, y + e]])
    ax.update_datalim(pts[np.all(np.isfinite(pts), axis=1) & (pts[:, 1] > 0)])
    ax.autoscale_view()


def _sweep_layout(fig, nrows: int, ncols: int, cases: list):
    """Axes (main, side) per panel; the side axes (named cases) only when there are cases."""
    gs = fig.add_gridspec(nrows, ncols * (2 if cases else 1), width_ratios=[5, 1] * ncols if cases else None)
    grid = []
    for r in range(nrows):
        row = []
        for c in range(ncols):
            ax = fig.add_subplot(gs[r, c * 2 if cases else c])
            row.append((ax, fig.add_subplot(gs[r, c * 2 + 1], sharey=ax) if cases else None))
        grid.append(row)
    return grid


EFFICIENCY = r"$\sqrt{\mathrm{mean}_j\, err(j)^2 / CRB(j)}$"


NEAR_THE_BOUND = 3.0  # the noise sweep's last row: the estimators within this many times the bound


def _sweep_panels(result) -> list[list[tuple[str, str | None, str]]]:
    """Per row of panels: (key, error key, y label), one per state. The noise sweep's last
    row repeats the efficiency on a linear axis for the estimators near the bound, which the
    log axis (up to MBE1's hundreds) squeezes onto the line at 1."""
    rows, states = result.rows, [k[:-5] for k in result.rows[0] if k.endswith("_mean")]
    if "rmse1" not in rows[0]:
        return [[(f"{s}_mean", f"{s}_std", f"steady-state ${s[0]}_{s[1:]}$ (eq. 33)") for s in states]]
    return [
        [(f"rmse{k + 1}", None, f"RMS error of x{k + 1}(j, 0) (state units)") for k in range(len(states))],
        [(f"efficiency{k + 1}", None, f"efficiency of x{k + 1}: " + EFFICIENCY) for k in range(len(states))],
        [(f"efficiency{k + 1}", "near", f"efficiency of x{k + 1}, linear:\nthe estimators within "
          f"{NEAR_THE_BOUND:g}x the bound") for k in range(len(states))],
    ]


def _near(rows: list[dict], key: str) -> list[dict]:
    """The rows of the estimators whose ``key`` stays below NEAR_THE_BOUND at every value."""
    worst: dict = {}
    for r in rows:
        worst[r["estimator"]] = max(worst.get(r["estimator"], 0.0), r[key])
    return [r for r in rows if worst[r["estimator"]] < NEAR_THE_BOUND]


def _build_sweep_figure(result):
    """The sweep's figure (see :func:`sweep_figure`) as a Figure."""
    from .sweeps import SWEEPS

    rows = result.rows
    split = _split_values(list(dict.fromkeys(r["value"] for r in rows)))
    panels = _sweep_panels(result)
    names = result.config.get("states") or [f"x{i + 1}" for i in range(len(panels[0]))]
    fig = _figure((6.5 * len(panels[0]), (4.8 if len(panels) < 3 else 3.9) * len(panels) + 0.6))
    grid = _sweep_layout(fig, len(panels), len(panels[0]), split[1])
    for r, (panel_row, axes_row) in enumerate(zip(panels, grid)):
        for k, ((key, err_key, ylabel), (ax, side)) in enumerate(zip(panel_row, axes_row)):
            near = err_key == "near"
            note = _sweep_panel(fig, ax, side, _near(rows, key) if near else rows, key, None if near else err_key,
                                split)
            if near:
                ax.set_yscale("linear")
            ax.set_ylabel(ylabel)
            ax.set_xlabel(result.config["value"] + note)
            if r == 0:
                ax.set_title(f"state {k + 1}: {names[k]}", fontsize=10, loc="left")
            if key.startswith("efficiency"):
                ax.axhline(1.0, color="black", ls="--", lw=1.0, label="1: the one-frame Cramer-Rao bound")
            if side is not None:
                notes = dict(SWEEPS[result.name].cases) if result.name in SWEEPS else {}
                side.set_xlabel("\n".join(textwrap.fill(f"{c}: {notes[c]}" if c in notes else str(c), 24)
                                          for c in split[1]), fontsize=7)
                side.set_title("a named case,\nnot on the axis", fontsize=8)
    handles, labels = [], []
    for ax in fig.axes:  # the estimators (and the bound's line): one legend, outside the panels
        for h, label in zip(*ax.get_legend_handles_labels()):
            if label not in labels:
                handles.append(h)
                labels.append(label)
    fig.legend(handles, labels, fontsize=8, ncol=min(len(labels), 6), loc="outside lower center")
    seeds = rows[0]["seeds"]
    what = ("RMS errors over the steady frames of every seed (the table's rmse);\nbelow: the table's eff, "
            "each frame's error in units of that frame's own one-frame Cramer-Rao bound"
            if len(panels) > 1 else "mean over seeds, bars +- 1 std (the table's)")
    fig.suptitle(f"blur-env sweep {result.name}, {seeds} seeds: {what}", fontsize=10)
    return fig


#: The mismatch sweep's estimators as its legend names them (the others: the runner's labels).
MISMATCH_LABELS = {
    "ibe": "IBE, self-calibrating (ibe)", "ibe_fixed": "IBE, kernel held: nuisance=None (ibe_fixed)",
    "ibe_id": "IBE on the model identified from the first frames (ibe_id)",
}


def _estimator_label(name: str) -> str:
    from .runner import ESTIMATORS

    if name in MISMATCH_LABELS:
        return MISMATCH_LABELS[name]
    return f"{ESTIMATORS[name].label} ({name})" if name in ESTIMATORS else name


def _world_groups(worlds: list[str]) -> list[float]:
    """Where a new kind of world begins (exact | natural frequency | damping | flux | width):
    the positions between them, for separators."""
    kinds = [w.rstrip("+-%0123456789") for w in worlds]
    return [i - 0.5 for i in range(1, len(kinds)) if kinds[i] != kinds[i - 1]]


def _build_mismatch_figure(result):
    """The mismatch sweep's figure: per state a panel of each estimator's RMS error of
    x_i(j, 0) over the scored frames (pooled over seeds, the table's ``rmse_i``) per world,
    on a log axis; the estimators side by side at each world, a dotted line at the default
    IBE's error in the exact world."""
    from matplotlib.transforms import offset_copy

    rows, config = result.rows, result.config
    worlds = list(dict.fromkeys(str(r["value"]) for r in rows))
    names = list(dict.fromkeys(r["estimator"] for r in rows))
    states = config.get("states") or []
    keys = sorted({k for r in rows for k in r if k.startswith("rmse")}, key=lambda k: int(k[4:]))
    width = max(8.0, 0.8 * len(worlds) + 2.5)
    chars = int(width * 12)  # the text's width at fontsize 8 to 10
    fig = _figure((width, 3.6 * len(keys) + 1.8))
    axes = fig.subplots(len(keys), 1, squeeze=False)[:, 0]
    for k, (key, ax) in enumerate(zip(keys, axes)):
        for i, name in enumerate(names):
            by_world = {str(r["value"]): r[key] for r in rows if r["estimator"] == name}
            xs = [x for x, w in enumerate(worlds) if w in by_world]
            ys = [by_world[worlds[x]] for x in xs]
            dx = 8.0 * (i - (len(names) - 1) / 2)  # points: the estimators side by side at each world
            style = {**_style(name, i), "ls": "none"}
            ax.plot(xs, ys, ms=9 if style["marker"] == "*" else 6.5, mec="black", mew=0.5, alpha=0.9,
                    label=_estimator_label(name) if k == 0 else None,
                    transform=offset_copy(ax.transData, fig=fig, x=dx, units="points"), **style)
            _include(ax, xs, ys, None)
        ref = next((r[key] for r in rows if r["estimator"] == "ibe" and str(r["value"]) == "exact"), None)
        if ref is not None:
            ax.axhline(ref, color="tab:blue", ls=":", lw=1.0, zorder=0,
                       label="the default IBE in the exact world" if k == 0 else None)
        for x in _world_groups(worlds):
            ax.axvline(x, color="0.8", lw=0.8, zorder=0)
        ax.set_yscale("log")
        ax.set_xlim(-0.6, len(worlds) - 0.4)
        ax.set_xticks(range(len(worlds)), worlds, rotation=30 if len(worlds) > 6 else 0)
        ax.grid(axis="y", which="major", color="0.9", lw=0.6)
        state = states[k] if k < len(states) else key[4:]
        ax.set_ylabel(f"RMS error of x{key[4:]}(j, 0)\n(state units, log axis)")
        ax.set_title(f"state {key[4:]}: {state}", fontsize=10, loc="left")
    first, last = config["steady_state_frames"]
    axes[-1].set_xlabel(textwrap.fill(
        "the world: omega the mirror's natural frequency, zeta its damping ratio, flux the spot's (same shape), "
        "width the PSF's (same flux); every estimator gets the exact world's model", chars), fontsize=9)
    fig.legend(fontsize=8, ncol=2 if width < 11 else 3, loc="outside lower center")
    ident = config.get("identify_frames")
    note = f"; ibe_id identifies its model on frames 0 .. {ident - 1}" if ident else ""
    fig.suptitle(textwrap.fill(f"blur-env sweep {result.name}, {rows[0]['seeds']} seeds: RMS error over frames "
                               f"{first} .. {last} of every seed (pooled){note}", chars), fontsize=10)
    return fig


def _build_stray_motion_figure(result):
    """The stray-motion sweep's figure: a row per state, a column per family (drift speed,
    frames between switches, ramp time); in each panel every estimator's ``clean_ratio_i``
    (its RMS error of x_i(j, 0) over the scored frames, pooled over the seeds, over its own
    in the clean scene of the same seeds) against the family's parameter, log y, with lines
    at 1 (the clean error) and at the target ratio (``config["target_ratio"]``, 2x)."""
    from .runner import ESTIMATORS

    rows, config = result.rows, result.config
    families = [f for f in config["families"] if any(r.get("family") == f for r in rows)]
    names = list(dict.fromkeys(r["estimator"] for r in rows))
    states = config.get("states") or []
    keys = sorted({k for r in rows for k in r if k.startswith("clean_ratio")}, key=lambda k: int(k[11:]))
    target = float(config.get("target_ratio", 2.0))
    fig = _figure((5.2 * max(1, len(families)), 3.9 * len(keys) + 1.6))
    axes = fig.subplots(len(keys), max(1, len(families)), squeeze=False)
    first, last = config["steady_state_frames"]
    for k, key in enumerate(keys):
        for c, family in enumerate(families):
            ax = axes[k, c]
            xs = sorted({r["parameter"] for r in rows if r.get("family") == family})
            for i, name in enumerate(names):
                by = {r["parameter"]: r[key] for r in rows if r.get("family") == family and r["estimator"] == name}
                ys = [by.get(x, np.nan) for x in xs]
                style = _style(name, i)
                label = f"{ESTIMATORS[name].label} ({name})" if name in ESTIMATORS else _estimator_label(name)
                ax.plot(xs, ys, ms=5.5, lw=1.4, alpha=0.9, label=label, **style)
            ax.axhline(target, color="black", ls="--", lw=1.0, zorder=0,
                       label=f"{target:g}x: the target (the clean error times {target:g})")
            ax.axhline(1.0, color="0.55", ls=":", lw=1.0, zorder=0, label="1: the clean error")
            note = _set_xscale(ax, xs) if xs else ""
            if xs:
                ax.set_xticks(xs, [f"{x:g}" for x in xs])
                ax.minorticks_off()
            ax.set_yscale("log")
            ax.grid(axis="y", which="major", color="0.9", lw=0.6)
            light, what = config["families"][family]["light"], config["families"][family]["parameter"]
            ax.set_xlabel(f"{family}: {what}{note}", fontsize=9)
            if c == 0:
                ax.set_ylabel(f"RMS error of x{key[11:]}(j, 0), frames {first} .. {last},\n"
                              "over the clean scene's (log axis)", fontsize=9)
            state = states[int(key[11:]) - 1] if int(key[11:]) <= len(states) else f"x{key[11:]}"
            title = ([textwrap.fill(light, 60)] if k == 0 else []) + [textwrap.fill(f"state {key[11:]}: {state}", 60)]
            ax.set_title("\n".join(title), fontsize=8.5, loc="left")
    handles, labels = [], []
    for ax in fig.axes:  # the estimators and the two lines: one legend, outside the panels
        for h, label in zip(*ax.get_legend_handles_labels()):
            if label not in labels:
                handles.append(h)
                labels.append(label)
    fig.legend(handles, labels, fontsize=8, ncol=min(len(labels), 3), loc="outside lower center")
    fig.suptitle(textwrap.fill(
        f"blur-env sweep {result.name}, {rows[0]['seeds']} seeds: each estimator's RMS error over frames {first} .. "
        f"{last} (pooled over the seeds) in units of its own error in the clean scene (the same seeds, no stray "
        "light); the estimators are told nothing of the light", 150), fontsize=10)
    return fig


# diffraction ------------------------------------------------------------------------------
#: The diffraction benchmark's kernels: label and style (the reference first).
DIFFRACTION_KERNELS = {
    "world": ("Gaussian world, modelled exactly (the reference)", {"color": "black", "marker": "D"}),
    "true": ("diffraction frames, the true PSF", {"color": "0.55", "marker": "o"}),
    "gauss": ("diffraction frames, calibrate_kernel (Gaussian)", {"color": "tab:orange", "marker": "s"}),
    "psf": ("diffraction frames, calibrate_psf (sampled PSF)", {"color": "tab:blue", "marker": "v"}),
}


def diffraction_figure(summary: dict, path: str, ratio_limit: float = 1.5, inside_limit: float = 0.85) -> str:
    """``benchmarks/diffraction.py``'s figure: per pupil, the default IBE's RMS output error
    (log axis) and the share of fast steps inside its 2-sigma band, with the Gaussian world's
    (the reference) beside the calibrated Gaussian's and the calibrated sampled PSF's.

    Args:
        summary: ``{pupil: {"pooled": {kernel: {"rms", "inside", "ratio"}}, "seeds": {seed:
            same}, "unreferenced": [seeds left out of the pooled figures]}}`` for the kernels
            of :data:`DIFFRACTION_KERNELS`.
        path: the file (.png, .pdf, .svg).
        ratio_limit: the acceptance's line on the error: the sampled PSF's at most this many
            times the Gaussian world's.
        inside_limit: the acceptance's line on the band: at least this share of the fast
            steps inside it.

    Returns:
        The path written.
    """
    return _save(_build_diffraction_figure(summary, ratio_limit, inside_limit), path)


def _build_diffraction_figure(summary: dict, ratio_limit: float, inside_limit: float):
    """The diffraction figure (see :func:`diffraction_figure`) as a Figure: pooled values as
    large markers, each seed's as small ones beside them."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    pupils = list(summary)
    kernels = [k for k in DIFFRACTION_KERNELS if all(k in summary[p]["pooled"] for p in pupils)]
    fig = _figure((max(7.5, 2.4 * len(pupils) + 2.5), 7.6))
    err_ax, in_ax = fig.subplots(2, 1, sharex=True)
    step = 0.8 / len(kernels)
    for i, k in enumerate(kernels):
        label, style = DIFFRACTION_KERNELS[k]
        dx = (i - (len(kernels) - 1) / 2) * step
        for x, p in enumerate(pupils):
            seeds = summary[p]["seeds"].values()
            pooled = summary[p]["pooled"][k]
            for ax, key, scale in ((err_ax, "rms", 1.0), (in_ax, "inside", 100.0)):
                ys = [scale * s[k][key] for s in seeds]
                ax.plot(np.full(len(ys), x + dx + 0.06), ys, ls="none", ms=3.5, alpha=0.6, mew=0,
                        color=style["color"], marker=style["marker"])
                ax.plot([x + dx], [scale * pooled[key]], ls="none", ms=8, mec="black", mew=0.6,
                        label=label if (x == 0 and ax is err_ax) else None, **style)
        if k != "world":  # the ratio to the reference, written beside the pooled marker
            for x, p in enumerate(pupils):
                ratio = summary[p]["pooled"][k]["ratio"]
                err_ax.annotate(f"{ratio:.2f}x", (x + dx, summary[p]["pooled"][k]["rms"]), xytext=(0, 9),
                                textcoords="offset points", fontsize=8, color=style["color"], ha="center")
    for x, p in enumerate(pupils):
        world = summary[p]["pooled"]["world"]["rms"]
        err_ax.hlines(ratio_limit * world, x - 0.45, x + 0.45, color="tab:blue", ls="--", lw=0.9,
                      label=f"{ratio_limit:g}x the Gaussian world's error" if x == 0 else None)
    in_ax.axhline(100 * inside_limit, color="tab:blue", ls=":", lw=1.0,
                  label=f"{100 * inside_limit:g} % of the fast steps inside")
    err_ax.set_yscale("log")
    err_ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
    err_ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    err_ax.yaxis.set_minor_formatter(NullFormatter())
    err_ax.set_ylabel("RMS output error (px, log axis)\nover the steady frames")
    in_ax.set_ylabel("fast steps inside the\nIBE's 2-sigma band (%)")
    in_ax.set_ylim(0, 102)
    ticks = []
    for p in pupils:  # a seed left out of the pooled figures says so under its pupil
        left_out = ", ".join(map(str, summary[p].get("unreferenced", [])))
        ticks.append(p + (f"\n(pooled without seed {left_out}:\nthe reference lost the spot)" if left_out else ""))
    in_ax.set_xticks(range(len(pupils)), ticks)
    in_ax.set_xlim(-0.6, len(pupils) - 0.4)
    for ax in (err_ax, in_ax):
        ax.grid(axis="y", color="0.9", lw=0.6)
        for x in range(1, len(pupils)):
            ax.axvline(x - 0.5, color="0.8", lw=0.8)
    fig.legend(fontsize=8, ncol=2, loc="outside lower center")
    n = len(next(iter(summary.values()))["seeds"])
    fig.suptitle(textwrap.fill(f"The default IBE on diffraction frames, {n} seed{'s' if n > 1 else ''} "
                               "(large: pooled over the seeds; "
                               "small: each seed): the PSF calibrated from 8 still frames as a Gaussian or sampled, "
                               "against the same trajectory in a Gaussian world it models exactly", 110), fontsize=10)
    return fig


# estimate ---------------------------------------------------------------------------------
def estimate_figure(path: str, recording, estimate: dict) -> str:
    """A recording's fast-rate output estimate per axis, the truth over it when the recording
    has one, and below it the output's error inside the estimate's 2-sigma band.

    Returns:
        ``path``, written (its suffix picks the format).
    """
    return _save(_build_estimate_figure(recording, estimate), path)


def _build_estimate_figure(recording, estimate: dict):
    from ..core.lifting import lift

    lifted = lift(list(recording.plants), recording.timing, recording.axes)
    timing = recording.timing
    traj, cov = estimate["trajectory"], estimate["trajectory_cov"]
    t = np.arange(len(traj)) * timing.tf
    truth = recording.states
    frames = recording.n_frames
    skipped = estimate.get("skipped")
    fig = _figure((11.5, 5.5 * recording.axes))
    axes = fig.subplots(2 * recording.axes, 1, squeeze=False, sharex=True)
    for a in range(recording.axes):
        top, low = axes[2 * a, 0], axes[2 * a + 1, 0]
        c = lifted.C[a]
        y = traj @ c
        top.plot(t, y, color="tab:blue", lw=2.6, alpha=0.6, label=f"{estimate['estimator']} estimate")
        if truth is not None:
            top.plot(t, truth[: len(traj)] @ c, label="true (thin, on top)", **TRUE)
        top.set_ylabel(f"output y{a} (px)")
        sizes = []
        if cov is not None:
            s = np.sqrt(np.maximum(np.einsum("i,kij,j->k", c, cov, c), 0))
            low.fill_between(t, -2 * s, 2 * s, color="tab:blue", alpha=0.25, lw=0, label="+- 2 sigma of the estimate")
            sizes.append(2 * s)
        if truth is not None:
            d = y - truth[: len(traj)] @ c
            low.plot(t, d, color="tab:red", lw=0.9, zorder=4, label="estimate - true")
            sizes.append(np.abs(d))
        else:
            low.text(0.5, 0.9, "the recording has no truth: no error to draw", transform=low.transAxes,
                     ha="center", fontsize=8)
        low.axhline(0.0, color="black", lw=0.5)
        low.set_ylabel(f"y{a} error (px)" + _error_scale(low, sizes))
        for ax in (top, low):
            _shade_exposures(ax, 0, frames, timing.frame_steps, timing.exposure_steps, timing.tf, skipped)
        outside = {"fontsize": 8, "loc": "upper left", "bbox_to_anchor": (1.01, 1.0)}  # off the curves
        if low.get_legend_handles_labels()[0]:
            low.legend(**outside)
        top.legend(handles=top.get_legend_handles_labels()[0] + _exposure_handles(skipped), **outside)
    axes[-1, 0].set_xlabel("time from the start of frame 0's exposure (s)")
    axes[0, 0].set_title(f"blur-env estimate: {estimate['estimator']} on {os.path.basename(estimate['source'])}")
    return fig


def _error_scale(ax, sizes: list) -> str:
    """Symlog when a start-up transient dwarfs the rest (its peak over 20 times the median
    size), so that the converged error stays visible; returns a note for the axis label."""
    v = np.concatenate([np.ravel(x) for x in sizes]) if sizes else np.zeros(0)
    v = v[np.isfinite(v)]
    if not len(v) or np.median(v) <= 0 or v.max() < 20 * np.median(v):
        return ""
    linthresh = float(10 ** np.ceil(np.log10(2 * np.median(v))))  # a power of ten: ticks that do not collide
    ax.set_yscale("symlog", linthresh=linthresh)
    return f"\nsymlog: linear within +-{linthresh:g}"


# control ----------------------------------------------------------------------------------
def control_figure(result: dict, out_dir: str) -> str:
    """The control benchmark's figure, ``out_dir/control.png``: per scenario and controller
    the RMS pointing error from frame 3 on (the steady state) and over the whole episode,
    each seed a dot, an episode that left the sensor a red cross.

    Returns:
        The path written.
    """
    return _save(_build_control_figure(result), os.path.join(out_dir, "control.png"))


FLOOR_PX = 1e-3  # the control figure's floor: an error below a thousandth of a pixel is drawn there


def _floored(v) -> float:
    """``v`` for a log axis: None stays NaN (no bar), anything below :data:`FLOOR_PX` the floor."""
    return np.nan if v is None else max(float(v), FLOOR_PX)


def _control_seeds(ax, x: float, width: float, r: dict, key: str, labels: set) -> None:
    """Each seed of one bar: a dot, or a red cross for an episode that left the sensor (at the
    top of the panel when it has no value there: it ended before frame 3)."""
    values, left = r.get(f"{key}_seeds"), r.get("left_sensor_seeds")
    if values is None:
        return
    left = left or [False] * len(values)
    xs = x + width * np.linspace(-0.3, 0.3, len(values)) if len(values) > 1 else np.array([x])
    for xi, v, gone in zip(xs, values, left):
        if v is None:
            if gone:
                label = "left the sensor before frame 3 (no value)"
                ax.plot([xi], [0.96], transform=ax.get_xaxis_transform(),
                        label=None if label in labels else label, **{**LEFT, "mfc": "none", "mec": "red"})
                labels.add(label)
            continue
        label = "an episode that left the sensor" if gone else "one seed"
        style = LEFT if gone else {"color": "black", "marker": ".", "ls": "none", "ms": 4, "zorder": 5}
        ax.plot([xi], [_floored(v)], label=None if label in labels else label, **style)
        labels.add(label)


def _control_panel(ax, result: dict, key: str, labels: set) -> None:
    scenarios = list(result["scenarios"])
    controllers = list(next(iter(result["scenarios"].values())))
    width = 0.8 / len(controllers)
    for i, c in enumerate(controllers):
        for s, sc in enumerate(scenarios):
            r = result["scenarios"][sc][c]
            x = s + (i - (len(controllers) - 1) / 2) * width
            ax.bar([x], [_floored(r[key])], width, color=f"C{i}", alpha=0.85, label=None if s else c)
            _control_seeds(ax, x, width, r, key, labels)
            if r.get("left_sensor"):
                ax.annotate(f"{r['left_sensor']} left", (x, 1.0), xycoords=("data", "axes fraction"),
                            ha="center", va="bottom", fontsize=7, color="red")
    ax.set_yscale("log")
    ax.set_ylim(bottom=FLOOR_PX / 2)
    ax.axhline(FLOOR_PX, color="0.5", lw=0.6, ls=":")
    ax.set_xticks(range(len(scenarios)), scenarios)


def _build_control_figure(result: dict):
    seeds = len(result["config"]["seeds"])
    first = result["config"].get("steady_state_from_frame", 3)
    fig = _figure((11, 8.5))
    steady, whole = fig.subplots(2, 1, sharex=True)
    labels: set = set()
    for ax, key, what in ((steady, "rms_px_steady", f"from frame {first} on\n(the table's 'from f{first}')"),
                          (whole, "rms_px", "over the whole episode\n(the table's 'rms px')")):
        _control_panel(ax, result, key, labels)
        ax.set_ylabel(f"RMS pointing error (px)\n{what}")
    steady.set_title(f"steady state: from frame {first} on, after the start-up", fontsize=10, loc="left")
    whole.set_title("whole episode, the start-up included", fontsize=10, loc="left")
    handles, names = [], []
    for ax in (steady, whole):
        for h, n in zip(*ax.get_legend_handles_labels()):
            if n not in names:
                handles.append(h)
                names.append(n)
    order = sorted(range(len(names)), key=lambda k: names[k] in labels)  # the controllers first
    fig.legend([handles[k] for k in order], [names[k] for k in order], loc="outside lower center", ncol=6,
               fontsize=8)
    fig.suptitle(f"blur-env control: RMS pointing error, bars: mean over {seeds} seeds, dots: each seed "
                 f"(below {FLOOR_PX:g} px: on the dotted floor)")
    return fig
