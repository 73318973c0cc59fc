"""Diffraction frames: the IBE with a PSF calibrated from still frames, Gaussian or sampled.

    python benchmarks/diffraction.py [--seeds 3] [--frames 30] [--pupils circular,obstructed,aberrated]
                                     [--figure diffraction.png] [--json diffraction.json]

The world is the paper's setup (``paper_setup``: its mirror, timing, excitation and start,
the default 1 x 1600 row camera with read noise 5 counts, shot noise at 4 e-/count, a
background of 100 counts and a 12-bit ADC) with the spot a pupil's diffraction pattern,
pixel-integrated: ``Camera(kernel=pupil_kernel(pupil, pixels_per_lambda_d=4), mode="integrated")``
(:mod:`blur_env.optics`, HCIPy's Fraunhofer propagation; the env renders the sampled PSF at
every fast step of the exposure). The pupils (:data:`PUPILS`): a clear circular one, one
obstructed 30 % with 4 spiders, and the circular one aberrated by 0.3 rad rms each of
defocus, astigmatism and coma along the row (Strehl about 0.76). The same light passes every
pupil: the circular one's peak is the default Gaussian's, 30000 counts/s.

The lab's calibration, per seed: 8 still frames of the spot (:func:`blur_env.optics.still_frames`,
the camera's noise), at rest for the Gaussian fit (:func:`estimators.calibrate_kernel`) and at
known offsets ``j / 8`` px, ``j < 8``, for the sampled PSF (:func:`estimators.calibrate_psf`,
super-resolved, the camera's noise model). The default IBE (self-calibrating, cold start,
:func:`estimators.experiments.logs.estimate`) then runs on the episode's frames with the
camera's kernel replaced by each calibration (``gauss``, ``psf``) and by the true PSF
(``true``: what the calibration could at best reach).

The reference (``world``): the same trajectory (the diffraction episode's states and inputs)
in a Gaussian world the IBE models exactly: ``GaussianKernel`` of the pupil's flux and of the
width of the least-squares Gaussian through the noise-free, point-sampled PSF
(``calibrate_kernel`` of ``camera.expected`` at rest, isotropic), its frames
``camera.capture(lifted.exposure_outputs(x, u))`` with the seed's Generator, and the IBE given
that camera. Scored over the fast steps of frames 3 .. J - 1 (the steady state): the RMS
output error in pixels pooled over the seeds, its ratio to the world's, and the share of fast
steps whose output error lies within 2 standard deviations of the IBE's own covariance
(``A^k P_post(j) A^kT`` propagated over the period), and the lost frames (a steady frame whose
RMS output error passes :data:`LOST_PX`). A seed on which the reference itself loses a frame
(the exactly modelled IBE following a wrong streak after a failed cold start) has no
reference: it is shown, and left out of the pooled rows. The issue's acceptance for ``psf``:
pooled ratio at most 1.5 and at least 85 % inside.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from blur_env import Camera, GaussianKernel  # noqa: E402
from blur_env.optics import pupil_kernel, still_frames  # noqa: E402
from estimators import calibrate_kernel, calibrate_psf  # noqa: E402
from estimators.core.lifting import lift  # noqa: E402
from estimators.experiments.episode import estimator_model, paper_setup, simulate  # noqa: E402
from estimators.experiments.figures import diffraction_figure  # noqa: E402
from estimators.experiments.logs import estimate  # noqa: E402
from estimators.experiments.metrics import STEADY_FROM  # noqa: E402
from estimators.recording.archive import Recording  # noqa: E402

#: The pupils: name -> keywords of ``pupil_kernel``.
PUPILS = {
    "circular": {},
    "obstructed": {"pupil": "obstructed", "obstruction": 0.3, "spiders": 4, "spider_width": 0.02},
    "aberrated": {"zernike": {4: 0.3, 6: 0.3, 8: 0.3}},  # defocus, astigmatism, coma along x (rms rad)
}
PIXELS_PER_LAMBDA_D = 4.0  # camera pixels per resolution element: a core about 4 px wide
PEAK = 30000.0  # the circular pupil's peak, counts/s (the default GaussianKernel's)
CALIBRATION_FRAMES = 8
KERNELS = ("world", "true", "gauss", "psf")  # the reference, then the IBE's kernels on the diffraction frames
RATIO_LIMIT, INSIDE_LIMIT = 1.5, 0.85  # the acceptance for "psf"
#: A steady frame whose RMS output error passes this (px, half the PSF core's width) is a
#: lost one: the IBE followed a wrong streak there (typically a failed cold start).
LOST_PX = 2.0


def pupil_camera(pupil: str) -> Camera:
    """The paper's row camera, pixel-integrating, with the pupil's PSF (the same light through
    every pupil: the circular pupil's peak is :data:`PEAK`)."""
    unit = pupil_kernel(pixels_per_lambda_d=PIXELS_PER_LAMBDA_D, flux=1.0)  # the circular pupil, unit light
    kernel = pupil_kernel(**PUPILS[pupil], pixels_per_lambda_d=PIXELS_PER_LAMBDA_D, flux=PEAK / unit.peak)
    return Camera(kernel=kernel, mode="integrated")


def gaussian_twin(camera: Camera, exposure: float) -> GaussianKernel:
    """The Gaussian world's kernel: the PSF's flux, and the width of the least-squares Gaussian
    through its noise-free, point-sampled frame at rest (isotropic)."""
    still = dataclasses.replace(camera, mode="point").expected(np.zeros((1, 1)), exposure)
    sigma = float(calibrate_kernel(still, exposure, camera.background).std[0])
    return GaussianKernel(sigma=sigma, peak=camera.kernel.flux / (2 * np.pi * sigma**2), center=camera.kernel.center)


def calibrations(camera: Camera, exposure: float, rng: np.random.Generator) -> dict:
    """The lab's kernels from :data:`CALIBRATION_FRAMES` still frames each: the Gaussian fit at
    rest and the sampled PSF at known offsets ``j / 8`` px (``gauss``, ``psf``)."""
    rest = still_frames(camera, np.zeros((CALIBRATION_FRAMES, 1)), exposure, rng)
    offsets = (np.arange(CALIBRATION_FRAMES) / CALIBRATION_FRAMES)[:, None]
    stepped = still_frames(camera, offsets, exposure, rng)
    return {
        "gauss": calibrate_kernel(rest, exposure, camera.background),
        "psf": calibrate_psf(stepped, exposure, camera.background, offsets=offsets, camera=camera).kernel,
    }


def score(camera: Camera, frames: np.ndarray, episode, model: dict) -> dict:
    """The default IBE on ``frames`` with ``camera``: the squared output errors and the fast
    steps inside the 2-sigma band, over the steady frames (per axis, summed)."""
    rec = Recording(frames=frames, inputs=episode.inputs, timing=model["timing"], camera=camera,
                    plants=tuple(model["plant"]), states=episode.states)
    t0 = time.perf_counter()
    out = estimate(rec, "ibe")
    seconds = (time.perf_counter() - t0) / rec.n_frames
    lifted = lift(model["plant"], model["timing"], model["axes"])
    J, N = rec.n_frames, rec.inputs.shape[1]
    steady = slice(STEADY_FROM * N, J * N)
    err = (episode.states[:J * N] - out["trajectory"][:J * N])[steady] @ lifted.C.T  # (steps, axes) px
    var = np.einsum("ai,kij,aj->ka", lifted.C, out["trajectory_cov"][:J * N][steady], lifted.C)
    inside = np.abs(err) <= 2.0 * np.sqrt(np.where(np.isfinite(var), var, 0.0))
    per_frame = np.sqrt(np.mean(err.reshape(J - STEADY_FROM, N, -1) ** 2, axis=(1, 2)))
    return {"sq": float(np.sum(err**2)), "inside": int(np.sum(inside)), "count": int(err.size),
            "seconds": seconds, "lost": int(np.sum(per_frame > LOST_PX))}


def scene(pupil: str, seed: int, frames: int = 30) -> dict:
    """One pupil and seed: ``{kernel: score}`` for :data:`KERNELS` (see the module docstring)."""
    camera = pupil_camera(pupil)
    world = paper_setup(frames=frames, camera=camera)
    model = estimator_model(world)
    exposure = model["timing"].exposure_steps * model["timing"].tf
    episode = simulate(world, seed)
    kernels = calibrations(camera, exposure, np.random.default_rng([seed, 1]))
    twin = dataclasses.replace(camera, kernel=gaussian_twin(camera, exposure))
    lifted = lift(model["plant"], model["timing"], model["axes"])
    N = episode.inputs.shape[1]
    starts = episode.states[::N][:episode.n_frames]
    gaussian_frames = twin.capture(lifted.exposure_outputs(starts, episode.inputs), model["timing"].tf,
                                   np.random.default_rng([seed, 2]))
    out = {"world": score(twin, gaussian_frames, episode, model), "true": score(camera, episode.frames, episode, model)}
    for name, kernel in kernels.items():
        out[name] = score(dataclasses.replace(camera, kernel=kernel), episode.frames, episode, model)
    return out


def summarize(results: dict) -> dict:
    """Per pupil and seed, per kernel: ``rms`` (px), ``ratio`` to the world's, ``inside``
    (fraction), ``lost`` (frames); and ``pooled`` over the seeds whose reference (``world``)
    lost no frame (a seed where the exactly modelled IBE itself loses the spot has no
    reference: it is listed in ``unreferenced``, and left out of the pooled figures)."""

    def pooled(parts: list[dict]) -> dict:
        count = sum(p["count"] for p in parts)
        if not count:
            return {"rms": float("nan"), "inside": float("nan"), "lost": 0, "ms_per_update": float("nan")}
        return {"rms": float(np.sqrt(sum(p["sq"] for p in parts) / count)),
                "inside": sum(p["inside"] for p in parts) / count, "lost": sum(p["lost"] for p in parts),
                "ms_per_update": 1e3 * float(np.mean([p["seconds"] for p in parts]))}

    def with_ratios(rows: dict) -> dict:
        for k in KERNELS:
            rows[k]["ratio"] = rows[k]["rms"] / rows["world"]["rms"]
        return rows

    out = {}
    for pupil, per_seed in results.items():
        seeds = {seed: with_ratios({k: pooled([s[k]]) for k in KERNELS}) for seed, s in per_seed.items()}
        referenced = [seed for seed, s in per_seed.items() if s["world"]["lost"] == 0]
        rows = with_ratios({k: pooled([per_seed[seed][k] for seed in referenced]) for k in KERNELS})
        out[pupil] = {"pooled": rows, "seeds": seeds,
                      "unreferenced": [seed for seed in per_seed if seed not in referenced]}
    return out


def table(summary: dict) -> str:
    """The printed table: per pupil and seed (and pooled), per kernel the RMS output error,
    its ratio to the Gaussian world's, the share of fast steps inside the 2-sigma band and
    the lost frames."""
    head = f"{'pupil':11s} {'seed':>6s} {'world px':>9s}{'lost':>5s}" + "".join(
        f"{k + ' px':>10s}{'ratio':>7s}{'in 2s':>7s}{'lost':>5s}" for k in KERNELS[1:])
    lines = [head]
    for pupil, s in summary.items():
        for seed, rows in [*s["seeds"].items(), ("pooled", s["pooled"])]:
            line = f"{pupil:11s} {seed!s:>6s} {rows['world']['rms']:>9.4f}{rows['world']['lost']:>5d}"
            line += "".join(f"{rows[k]['rms']:>10.4f}{rows[k]['ratio']:>7.2f}{100 * rows[k]['inside']:>6.0f}%"
                            f"{rows[k]['lost']:>5d}" for k in KERNELS[1:])
            lines.append(line)
        if s["unreferenced"]:
            lines.append(f"{'':11s} (pooled without seed(s) {', '.join(map(str, s['unreferenced']))}: the "
                         f"Gaussian world's IBE lost the spot there)")
    return "\n".join(lines)


def acceptance(summary: dict) -> list[str]:
    """The pupils whose pooled ``psf`` row misses the issue's acceptance, with the figures."""
    return [f"{p}: ratio {s['pooled']['psf']['ratio']:.2f}, inside {100 * s['pooled']['psf']['inside']:.0f} %"
            for p, s in summary.items()
            if not (s["pooled"]["psf"]["ratio"] <= RATIO_LIMIT and s["pooled"]["psf"]["inside"] >= INSIDE_LIMIT)]


def pupil_arguments(doc: str, frames: int, what: str) -> argparse.ArgumentParser:
    """The pupil benchmarks' shared options: ``--seeds``, ``--frames`` (default ``frames``
    per ``what``), ``--pupils`` and ``--json``."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="seeds per pupil (default 3)")
    parser.add_argument("--frames", type=int, default=frames, help=f"frames per {what} (default {frames})")
    parser.add_argument("--pupils", default=",".join(PUPILS), help=f"comma-separated, of {','.join(PUPILS)}")
    parser.add_argument("--json", default=None, help="write the per-seed figures here")
    return parser


def parse_pupils(parser: argparse.ArgumentParser, text: str) -> list[str]:
    """``--pupils``' names, each one of :data:`PUPILS` (else the parser's error, exit 2)."""
    pupils = [p.strip() for p in text.split(",") if p.strip()]
    unknown = [p for p in pupils if p not in PUPILS]
    if unknown or not pupils:
        parser.error(f"--pupils: unknown {unknown}; known: {', '.join(PUPILS)}")
    return pupils


def main(argv: list[str] | None = None) -> int:
    parser = pupil_arguments(__doc__, 30, "episode")
    parser.add_argument("--figure", default=None, help="write the figure here (.png, .pdf, .svg)")
    args = parser.parse_args(argv)
    pupils = parse_pupils(parser, args.pupils)
    if args.seeds < 1 or args.frames < STEADY_FROM + 1:
        parser.error(f"--seeds must be >= 1 and --frames >= {STEADY_FROM + 1}")
    t0 = time.perf_counter()
    results = {p: {s: scene(p, s, args.frames) for s in range(args.seeds)} for p in pupils}
    summary = summarize(results)
    print(f"diffraction frames, {args.seeds} seeds x {args.frames} frames, steady state = frames {STEADY_FROM} .. "
          f"{args.frames - 1}; RMS output error (px) of the default IBE, its ratio to the Gaussian world's "
          f"and the fast steps inside its 2-sigma band ({time.perf_counter() - t0:.0f} s)")
    print(table(summary))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(summary, f, indent=1)
    if args.figure:
        print("wrote", diffraction_figure(summary, args.figure))
    missed = acceptance(summary)
    print("acceptance (psf: ratio <= 1.5, >= 85 % inside):", "met" if not missed else "MISSED by " + "; ".join(missed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
