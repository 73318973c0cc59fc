"""A sampled PSF from the streaks: ``identify(kernel="sampled")`` on diffraction frames.

    python benchmarks/identify_psf.py [--seeds 3] [--frames 20] [--pupils circular,obstructed,aberrated]
                                      [--json identify_psf.json]

The world is :mod:`benchmarks.diffraction`'s: the paper's setup (its mirror, timing, gentle
excitation and start; the default 1 x 1600 row camera, read noise 5 counts, shot noise at
4 e-/count, background 100 counts, 12-bit ADC) with the spot a pupil's diffraction pattern
(HCIPy, pixel-integrated), ``blur-env record``'s episode of ``--frames`` frames. The lab's
nominal camera is a Gaussian: :func:`estimators.calibrate_kernel` on 8 still frames at rest
(the camera's noise). On that nominal recording: :func:`estimators.identify` with
``kernel="scale"`` (today's: the Gaussian's brightness and width) and with
``kernel="sampled"`` (the table from the streaks). The default IBE (self-calibrating) then
runs on the episode's frames with each model: the true one (the recording's plant and the
true sampled PSF, ``true``), the nominal Gaussian (``gauss``), the scale fit's (``scale``)
and the sampled fit's (``sampled``). Scored as the identification tests score: the RMS
output error (px) of the a posteriori fast-rate trajectory over frames 3 .. J - 1, per seed
and pooled over the seeds (the RMS of theirs; the last column the seconds of
``identify(kernel="sampled")``, the median over the seeds when pooled; then the rounds it kept,
pooled: the seeds whose second round was kept). The acceptance,
pooled per pupil: ``sampled`` at most 1.5x ``true`` and below ``gauss``.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
import warnings

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from diffraction import parse_pupils, pupil_arguments, pupil_camera  # noqa: E402

from blur_env.optics import still_frames  # noqa: E402
from estimators import IBE, calibrate_kernel, identify  # noqa: E402
from estimators.experiments.episode import paper_setup  # noqa: E402
from estimators.experiments.logs import record  # noqa: E402
from estimators.recording.archive import Recording  # noqa: E402
from estimators.sysid import IdentificationWarning  # noqa: E402

MODELS = ("true", "gauss", "scale", "sampled")
RATIO_LIMIT = 1.5


def scenario(pupil: str, seed: int, frames: int) -> tuple[Recording, Recording]:
    """``(truth, nominal)``: the diffraction episode with the true model, and with the lab's
    Gaussian from 8 still frames at rest."""
    camera = pupil_camera(pupil)
    rec = record(paper_setup(frames=frames, camera=camera), seed)
    te = rec.timing.exposure_steps * rec.timing.tf
    rest = still_frames(camera, np.zeros((8, 1)), te, np.random.default_rng([seed, 1]))
    gauss = calibrate_kernel(rest, te, camera.background)
    return rec, dataclasses.replace(rec, camera=dataclasses.replace(rec.camera, kernel=gauss))


def output_error(truth: Recording, model: dict) -> float:
    """RMS output error (px) of the default IBE on ``model`` over frames 3 .. J - 1 of ``truth``."""
    res = IBE(**model).run(truth.frames, truth.inputs)
    J, N = truth.n_frames, truth.timing.frame_steps
    n = truth.plants[0].n
    d = truth.states[: J * N] - res.trajectory[: J * N]
    y = np.stack([d[:, a * n:(a + 1) * n] @ truth.plants[a].C[0] for a in range(truth.axes)], axis=-1)
    return float(np.sqrt(np.mean(y.reshape(J, N, -1)[3:] ** 2)))


def run(pupil: str, seed: int, frames: int) -> dict:
    truth, nominal = scenario(pupil, seed, frames)
    out = {"errors": {"true": output_error(truth, truth.model_kwargs()),
                      "gauss": output_error(truth, nominal.model_kwargs())}}
    for kernel in ("scale", "sampled"):
        t0 = time.perf_counter()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", IdentificationWarning)
            ident = identify(nominal, kernel=kernel)
        out[f"{kernel}_seconds"] = time.perf_counter() - t0
        out[f"{kernel}_problems"] = [str(w.message) for w in caught if issubclass(w.category, IdentificationWarning)]
        out["errors"][kernel] = output_error(truth, ident.model_kwargs())
        if kernel == "sampled":
            p = ident.psf
            out["psf"] = {"shape": list(p.table.shape), "oversampling": p.oversampling, "chi2": p.chi2,
                          "flux": p.flux, "flux_std": p.flux_std, "true_flux": float(truth.camera.kernel.flux),
                          "fit_chi2_dof": ident.chi2_dof, "iterations": ident.iterations,
                          "rounds_kept": ident.rounds_kept}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = pupil_arguments(__doc__, 20, "recording")
    args = parser.parse_args(argv)
    pupils = parse_pupils(parser, args.pupils)
    if args.seeds < 1 or args.frames < 5:
        parser.error("--seeds must be >= 1 and --frames >= 5")
    print(f"identify(kernel='sampled') on diffraction frames, {args.frames} frames, the nominal kernel a Gaussian "
          "from 8 still frames; RMS output error (px) of the default IBE, frames 3 ..")
    print(f"{'pupil':11s}{'seed':>7s}" + "".join(f"{m:>9s}" for m in MODELS)
          + f"{'samp/true':>10s}{'samp/gauss':>11s}{'id s':>7s}{'rounds':>8s}")
    results, missed = {}, []

    def line(pupil: str, seed: str, e: dict, seconds: float, rounds: str) -> str:
        return (f"{pupil:11s}{seed:>7s}" + "".join(f"{e[m]:>9.4f}" for m in MODELS)
                + f"{e['sampled'] / e['true']:>10.2f}{e['sampled'] / e['gauss']:>11.2f}{seconds:>7.0f}{rounds:>8s}")

    for pupil in pupils:
        rows = []
        for seed in range(args.seeds):
            r = run(pupil, seed, args.frames)
            results[f"{pupil}/{seed}"] = r
            rows.append(r)
            print(line(pupil, str(seed), r["errors"], r["sampled_seconds"], str(r["psf"]["rounds_kept"])), flush=True)
        # pooled over the seeds: the RMS of the seeds' RMS errors (each over the same steps)
        pooled = {m: float(np.sqrt(np.mean([r["errors"][m] ** 2 for r in rows]))) for m in MODELS}
        results[f"{pupil}/pooled"] = pooled
        second = sum(r["psf"]["rounds_kept"] == 2 for r in rows)  # seeds whose second round was kept
        print(line(pupil, "pooled", pooled, float(np.median([r["sampled_seconds"] for r in rows])),
                   f"{second}/{len(rows)}"), flush=True)
        if not (pooled["sampled"] <= RATIO_LIMIT * pooled["true"] and pooled["sampled"] < pooled["gauss"]):
            missed.append(pupil)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=1)
    verdict = "met" if not missed else "MISSED on " + ", ".join(missed)
    print("acceptance, pooled per pupil (sampled <= 1.5 x true and below gauss):", verdict)
    return 0


if __name__ == "__main__":
    sys.exit(main())
