"""System identification from blur: the error against the number of frames, next to the Fisher bound.

    python benchmarks/identification.py [--seeds 8] [--frames 3,5,10,20] [--figure ident.png]

The world is the paper's setup (``blur-env record``: the env's gentle excitation, the
mirror ringing from its start); the nominal model is the issue's (natural frequency +5 %,
damping +20 %, flux +10 %, width +5 %). For each number of frames J, ``identify`` runs from
the nominal model on every seed; the table gives per parameter the RMS error over the seeds
and the mean reported standard deviation (the Fisher bound, states marginalized), their
ratio (1: the estimator is efficient and its reported std honest) and the largest |z| =
|error| / std. With ``--figure`` the same as a log-log plot (matplotlib).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from blur_env import GaussianKernel, Plant  # noqa: E402
from estimators import identify  # noqa: E402
from estimators.experiments.episode import paper_setup  # noqa: E402
from estimators.experiments.logs import record  # noqa: E402

OFFSETS = {"natural_frequency": 1.05, "damping": 1.2, "flux": 1.1, "width": 1.05}
TRUTH = {"axis0.natural_frequency": 20.0, "axis0.damping": 0.015, "axis0.gain": 2.25,
         "kernel.brightness": 1 / 1.1, "kernel.width": 1 / 1.05}


def nominal_recording(seed: int, frames: int):
    """The paper's world recorded, with the issue's nominal model in place of the truth's."""
    rec = record(paper_setup(frames=frames), seed)
    k = rec.camera.kernel
    kernel = GaussianKernel(sigma=k.std[0] * OFFSETS["width"], peak=k.peak * OFFSETS["flux"], center=k.center)
    w, z = 20.0 * OFFSETS["natural_frequency"], 0.015 * OFFSETS["damping"]
    plant = Plant(A=[[0.0, -w * w], [1.0, -2 * z * w]], B=[[2.25 * w * w / 900.0], [0.0]], C=[[0.0, 900.0]])
    return dataclasses.replace(rec, plants=(plant,), camera=dataclasses.replace(rec.camera, kernel=kernel))


def study(frames: list[int], seeds: int) -> dict:
    """``{J: {name: (rms error, mean std, max |z|)}}`` over ``seeds`` seeds."""
    recs = [nominal_recording(s, max(frames)) for s in range(seeds)]
    out = {}
    for J in frames:
        errors, stds = [], []
        for rec in recs:
            ident = identify(rec, frames=J)
            errors.append([ident.params[n] - TRUTH[n] for n in TRUTH])
            stds.append([ident.std[n] for n in TRUTH])
        e, s = np.array(errors), np.array(stds)
        out[J] = {n: (float(np.sqrt(np.mean(e[:, i] ** 2))), float(np.mean(s[:, i])),
                      float(np.max(np.abs(e[:, i] / s[:, i])))) for i, n in enumerate(TRUTH)}
    return out


def table(result: dict, seeds: int) -> str:
    lines = [f"| parameter (truth) | J | RMS error over {seeds} seeds | mean Fisher std | ratio | max abs z |",
             "|---|---:|---:|---:|---:|---:|"]
    for name, truth in TRUTH.items():
        for J, row in result.items():
            e, s, z = row[name]
            lines.append(f"| {name} ({truth:.6g}) | {J} | {e:.3g} | {s:.3g} | {e / s:.2f} | {z:.2f} |")
    return "\n".join(lines)


def figure(result: dict, path: str) -> None:
    """The relative error and the relative Fisher std against J, one panel per parameter."""
    import matplotlib
    import matplotlib.ticker

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(TRUTH), figsize=(3.2 * len(TRUTH), 3.0), constrained_layout=True)
    J = np.array(sorted(result))
    for ax, (name, truth) in zip(axes, TRUTH.items()):
        e = np.array([result[j][name][0] for j in J]) / abs(truth)
        s = np.array([result[j][name][1] for j in J]) / abs(truth)
        ax.loglog(J, e, "o-", label="RMS error")
        ax.loglog(J, s, "k--", label="Fisher std")
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("frames J")
        ax.set_xticks(J, [str(j) for j in J])
        ax.xaxis.set_minor_locator(matplotlib.ticker.NullLocator())
    axes[0].set_ylabel("relative to the truth")
    axes[0].legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=8)
    parser.add_argument("--frames", default="3,5,10,20")
    parser.add_argument("--figure", default=None)
    args = parser.parse_args(argv)
    frames = [int(v) for v in args.frames.split(",")]
    result = study(frames, args.seeds)
    print(table(result, args.seeds))
    if args.figure:
        figure(result, args.figure)
        print(f"wrote {args.figure}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
