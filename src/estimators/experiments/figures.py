"""The figures of ``compare``, ``sweep`` and ``estimate`` (matplotlib, the ``[plot]`` extra).

Every figure is drawn off-screen (Agg) and written atomically as PNG
(:func:`blur_env.files.atomic_write_bytes`): an interrupted run leaves no half-written file.
"""

from __future__ import annotations

import io
import os

import numpy as np

from blur_env.files import atomic_write_bytes

__all__ = ["compare_figures", "control_figure", "estimate_figure", "have_matplotlib", "sweep_figure"]

COLORS = {"mbe1": "tab:orange", "mbe2": "tab:green", "ibe_prior": "tab:purple", "ibe_post": "tab:blue",
          "ibe_plain": "tab:gray", "ibe": "tab:blue", "ibe_frame": "tab:cyan", "true": "black"}


def have_matplotlib() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: str) -> str:
    buf = io.BytesIO()
    fmt = os.path.splitext(path)[1].lstrip(".").lower() or "png"
    fig.savefig(buf, format=fmt, dpi=100)
    _pyplot().close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return path


def _outputs(traj: np.ndarray, lifted) -> np.ndarray:
    """y = C x over a fast-rate trajectory (D u is left out: the paper's mirror has D = 0)."""
    return traj @ lifted.C.T


def compare_figures(comparison, out_dir: str) -> list[str]:
    """Fig. 9 (output, first seed), Fig. 10 (cost per frame) and Fig. 11 (normalized errors).

    Returns:
        The paths written.
    """
    from .comparison import COMPARED, LABELS

    plt = _pyplot()
    results, ep, runs = comparison.results, comparison.episodes[0], comparison.runs[0]
    names = list(results["estimators"])
    lifted = _lifted_of(ep)
    N, Ne = ep.inputs.shape[1], lifted.timing.exposure_steps
    tf = lifted.timing.tf
    periods = min(15, ep.n_frames)
    t = np.arange(periods * N) * tf
    y_true = _outputs(ep.states[: periods * N], lifted)[:, 0]
    paths = []

    fig, (top, zoom) = plt.subplots(2, 1, figsize=(10, 7))
    for ax, (a, b) in ((top, (0, periods * N)), (zoom, (N, 2 * N))):
        ax.plot(t[a:b], y_true[a:b], color="black", lw=1.5, label="true")
        for name in names:
            if name == "ibe_post" and ax is top:
                continue  # as in the paper: indistinguishable from the truth at this scale
            run, kind = COMPARED[name]
            y = _outputs(runs[run][kind]["trajectory"][: periods * N], lifted)[:, 0]
            ax.plot(t[a:b], y[a:b], color=COLORS[name], lw=1.0, label=LABELS[name])
        for j in range(a // N, (b + N - 1) // N):
            ax.axvspan(j * N * tf, (j * N + Ne) * tf, color="gold", alpha=0.15, lw=0)
        ax.set_ylabel("output y (px)")
    top.set_title(f"Fig. 9: true and estimated output, seed {ep.seed}, the first {periods} frame periods "
                  "(exposures shaded)")
    zoom.set_title("the second frame period (j = 1): the first correction")
    zoom.set_xlabel("time from Ta (s)")
    top.legend(ncol=3, fontsize=8)
    fig.tight_layout()
    paths.append(_save(fig, os.path.join(out_dir, "fig9_output.png")))

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for name in names:
        cost = results["estimators"][name]["per_frame"]["cost"]
        ax.semilogy(np.arange(len(cost)), cost, "o-", ms=3, color=COLORS[name], label=LABELS[name])
    ax.set_xlabel("frame j")
    ax.set_ylabel(r"$J(j) = \|Y_j - \hat C(x(j,0))\|^2$ (counts$^2$)")
    ax.set_title("Fig. 10: cost per frame (mean over seeds)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(_save(fig, os.path.join(out_dir, "fig10_cost.png")))

    states = [k for k in results["estimators"][names[0]]["per_frame"] if k != "cost"]
    fig, axes = plt.subplots(1, len(states), figsize=(5 * len(states), 4.5), squeeze=False)
    for ax, s in zip(axes[0], states):
        for name in names:
            e = results["estimators"][name]["per_frame"][s]
            ax.semilogy(np.arange(len(e)), e, "o-", ms=3, color=COLORS[name], label=LABELS[name])
        ax.set_xlabel("frame j")
        ax.set_ylabel(f"${s[0]}_{s[1:]}(j)$ (eq. 33)")
    axes[0][0].set_title("Fig. 11: normalized state errors (mean over seeds)", loc="left")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    paths.append(_save(fig, os.path.join(out_dir, "fig11_errors.png")))
    return paths


def _lifted_of(episode):
    import gymnasium as gym

    from ..lifting import lift

    env = gym.make("TipTiltMirror-v0", **episode.env_kwargs)
    base = env.unwrapped
    lifted = lift(list(base.plants), base.timing, base.axes)
    env.close()
    return lifted


def sweep_figure(result, out_dir: str) -> str:
    """Mean steady-state errors with their standard deviations against the swept value
    (Fig. 14, 17); for the noise sweep, each estimator's RMS error against the bound."""
    plt = _pyplot()
    rows = result.rows
    names = list(dict.fromkeys(r["estimator"] for r in rows))
    values = list(dict.fromkeys(str(r["value"]) for r in rows))
    x = np.arange(len(values))
    noise = "rmse1" in rows[0]
    states = [k[:-5] for k in rows[0] if k.endswith("_mean")]
    keys = [f"rmse{i + 1}" for i in range(len(states))] if noise else [f"{s}_mean" for s in states]
    fig, axes = plt.subplots(1, len(keys), figsize=(5.5 * len(keys), 4.5), squeeze=False)
    for ax, key in zip(axes[0], keys):
        for i, name in enumerate(names):
            rs = [r for r in rows if r["estimator"] == name]
            m = np.array([r[key] for r in rs])
            err = None if noise else np.array([r[key.replace("_mean", "_std")] for r in rs])
            ax.errorbar(x + 0.06 * (i - len(names) / 2), m, yerr=err, fmt="o-", ms=3, capsize=2,
                        color=COLORS.get(name), label=name)
        if noise:
            k = key[4:]
            bound = [r[f"crlb{k}"] for r in rows if r["estimator"] == names[0]]
            ax.plot(x, bound, "k--", label="Cramer-Rao (one frame)")
            ax.set_ylabel(f"RMS error of state {k} at x(j, 0)")
        else:
            ax.set_ylabel(f"steady-state ${key[0]}_{key[1]}$ (eq. 33)")
        ax.set_yscale("log")
        ax.set_xticks(x, values)
        ax.set_xlabel(result.config["value"])
    axes[0][0].set_title(f"blur-env sweep {result.name} ({rows[0]['seeds']} seeds)", loc="left")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, os.path.join(out_dir, f"sweep_{result.name}.png"))


def estimate_figure(path: str, recording, estimate: dict) -> str:
    """A recording's fast-rate output estimate per axis, and below it the output's error
    against the truth (when the recording has it) inside the estimate's 2-sigma band."""
    plt = _pyplot()
    from ..lifting import lift

    lifted = lift(list(recording.plants), recording.timing, recording.axes)
    traj, cov = estimate["trajectory"], estimate["trajectory_cov"]
    t = np.arange(len(traj)) * recording.timing.tf
    truth = recording.states
    fig, axes = plt.subplots(2 * recording.axes, 1, figsize=(10, 5 * recording.axes), squeeze=False, sharex=True)
    for a in range(recording.axes):
        top, low = axes[2 * a, 0], axes[2 * a + 1, 0]
        c = lifted.C[a]
        y = traj @ c
        if truth is not None:
            top.plot(t, truth[: len(traj)] @ c, color="black", lw=1.2, label="true")
        top.plot(t, y, color="tab:blue", lw=0.9, label=estimate["estimator"])
        top.set_ylabel(f"output y{a} (px)")
        if cov is not None:
            s = np.sqrt(np.maximum(np.einsum("i,kij,j->k", c, cov, c), 0))
            low.fill_between(t, -2 * s, 2 * s, color="tab:blue", alpha=0.25, lw=0, label="2 sigma of the estimate")
        if truth is not None:
            low.plot(t, y - truth[: len(traj)] @ c, color="tab:red", lw=0.8, label="estimate - true")
        low.axhline(0.0, color="black", lw=0.5)
        low.set_ylabel(f"y{a} error (px)")
        low.legend(fontsize=8)
    axes[-1, 0].set_xlabel("time from the first frame period (s)")
    axes[0, 0].set_title(f"blur-env estimate: {estimate['estimator']} on {os.path.basename(estimate['source'])}")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def control_figure(result: dict, out_dir: str) -> str:
    """RMS pointing error per controller, one group of bars per scenario (log scale)."""
    plt = _pyplot()
    scenarios = list(result["scenarios"])
    controllers = list(next(iter(result["scenarios"].values())))
    fig, ax = plt.subplots(figsize=(10, 4.5))
    width = 0.8 / len(controllers)
    x = np.arange(len(scenarios))
    for i, c in enumerate(controllers):
        m = [result["scenarios"][sc][c]["rms_px"] for sc in scenarios]
        s = [result["scenarios"][sc][c]["rms_px_std"] for sc in scenarios]
        ax.bar(x + (i - (len(controllers) - 1) / 2) * width, m, width, yerr=s, capsize=2, label=c)
    ax.set_yscale("log")
    ax.set_xticks(x, scenarios)
    ax.set_ylabel("RMS pointing error (px)")
    ax.set_title(f"blur-env control: {len(result['config']['seeds'])} seeds per bar")
    ax.legend(fontsize=8, ncol=3)
    fig.tight_layout()
    return _save(fig, os.path.join(out_dir, "control.png"))
