"""Render time of a sampled PSF against the Gaussian (run on demand): ``python benchmarks/kernels.py``.

Medians over repeats, every ratio measured in the same run, on two scenes:

- the default row scene: a 1 x 1600 sensor, sigma 15 px, N = 10 exposed steps;
- a 2-D scene: 64 x 64, sigma 2.5 px, N = 10 steps, both axes moving;

for four kernels: the GaussianKernel, ``SampledKernel.from_gaussian`` of it (rank 1) and
an Airy pattern of the same core width (``(2 J1(r) / r)^2``, first zero at 1.22 lambda/D
with ``sigma ~ 0.42 lambda/D``): out to 4 lambda/D at the default rtol (rank 6), and out
to 6 lambda/D at rtol 1e-4 (rank 10), diffraction-like tables. Two calls: the image alone, and the image with
tangents as the IBE renders it (a window of K = 3 frames, ``d pos / d theta`` for the
stacked state, nx = 2 per axis, ``tol=1e-9``), each with and without ``kernel_jacobian``.

``--ibe`` adds the IBE's warm online update (its defaults) on frames of the experiments'
episode (``estimators.experiments.episode``: the paper's row setup, and its 2-D one on
128 x 128, sigma 3) with each camera kernel, sampling in ``--mode``: the kernels' IBEs
updated in turn on each frame index, over ``--passes`` passes of the episode, medians over
the warm updates (after each pass's first frame).

``--clock cpu`` (the default) times each call by its thread's CPU time
(``time.thread_time``): on a shared machine with more runnable processes than cores a call
waits for a core for whole time slices, which wall time (``--clock wall``) counts and CPU
time does not (BLAS runs in the calling thread: ``--threads 1``).

``--profile`` prints the cProfile of the sampled kernels' image-plus-tangents calls.
``--threads N`` sets the BLAS threads before numpy loads (1 by default: the 2-D scene's
products are small, and a loaded machine's extra threads only add noise).
"""

from __future__ import annotations

import argparse
import os
import sys

if __name__ == "__main__":
    _n = "1"
    for _i, _a in enumerate(sys.argv):
        if _a.startswith("--threads="):
            _n = _a.split("=", 1)[1]
        elif _a == "--threads" and _i + 1 < len(sys.argv):
            _n = sys.argv[_i + 1]
    for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_var, _n)

import cProfile  # noqa: E402
import pstats  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402

import numpy as np  # noqa: E402
from scipy.special import j1  # noqa: E402

from blur_env import GaussianKernel, SampledKernel, render  # noqa: E402

STEPS = 10  # exposed steps per frame
FRAMES = 3  # frames of the IBE's window in the tangent call
#: The clock of every timing (``--clock``): the thread's CPU time or the wall's.
CLOCKS: dict[str, Callable[[], float]] = {"cpu": time.thread_time, "wall": time.perf_counter}


def airy_kernel(like: GaussianKernel, oversampling: int, radius: float = 4.0, rtol: float = 1e-3) -> SampledKernel:
    """An Airy pattern with the core width of ``like`` (sigma = 0.42 lambda/D), out to ``radius`` lambda/D."""
    sigma = float(like.std[0])
    lam_d = sigma / 0.42  # pixels per lambda/D
    half = int(np.ceil(radius * lam_d * oversampling))
    y, x = (np.mgrid[-half : half + 1, -half : half + 1]) / oversampling
    r = np.hypot(x, y) * (np.pi / lam_d)
    with np.errstate(invalid="ignore", divide="ignore"):
        a = np.where(r > 0, 2.0 * j1(r) / np.where(r > 0, r, 1.0), 1.0)
    return SampledKernel(a * a, oversampling, like.flux, tuple(like.center.tolist()), origin=(half, half), rtol=rtol)


def scene(axes: int, seed: int = 0):
    """(kernels, shape, positions (K, Ne, 2), tangents (K, Ne, 2, nx))."""
    rng = np.random.default_rng(seed)
    if axes == 1:
        g, shape = GaussianKernel(15.0, 30000.0, (800.0, 0.0)), (1, 1600)
        over = 2
    else:
        g, shape = GaussianKernel(2.5, 30000.0, (32.0, 32.0)), (64, 64)
        over = 4
    kernels = {
        "gaussian": g,
        "from_gaussian": SampledKernel.from_gaussian(g),
        "airy": airy_kernel(g, over),  # 4 lambda/D, rtol 1e-3: rank 6
        "airy-wide": airy_kernel(g, over, radius=6.0, rtol=1e-4),  # 6 lambda/D, rtol 1e-4: rank 10
    }
    nx = 2 * axes
    pos = np.broadcast_to(g.center, (FRAMES, STEPS, 2)).copy()
    pos[..., :axes] += np.cumsum(rng.normal(0.0, 0.3 * float(g.std[0]), (FRAMES, STEPS, axes)), axis=1)
    T = np.zeros((FRAMES, STEPS, 2, nx))
    for a in range(axes):  # position a depends on its axis' two states (position and rate)
        T[:, :, a, 2 * a] = 1.0
        T[:, :, a, 2 * a + 1] = np.arange(STEPS) * 1e-3
    return kernels, shape, pos, T


def median_times(fns: dict, repeats: int, clock: Callable[[], float] = time.thread_time) -> dict:
    """Median seconds of each function, the calls interleaved round-robin (a loaded machine
    slows them all alike, so their ratios hold)."""
    for fn in fns.values():
        fn()
    ts = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t = clock()
            fn()
            ts[name].append(clock() - t)
    return {name: float(np.median(v)) for name, v in ts.items()}


def calls(kernel, shape, pos, T, mode="point"):
    kw = {"tol": 1e-9, "mode": mode}
    return {
        "image": lambda: render(pos[0], kernel, shape, 1e-3, **kw),
        "image+tangents": lambda: render(pos, kernel, shape, 1e-3, tangents=T, **kw),
        "image+tangents+K": lambda: render(pos, kernel, shape, 1e-3, tangents=T, kernel_jacobian=True, **kw),
    }


def ibe_updates(frames: int = 8, mode: str = "point", passes: int = 3,
                clock: Callable[[], float] = time.thread_time) -> None:
    """Median warm IBE update time per kernel (the world rendered with that kernel, the IBE
    modelling it), the camera sampling in ``mode``; the kernels' estimators updated in turn on
    each frame index (a load spike falls on all of them), ``passes`` times over the episode."""
    import dataclasses

    from estimators import IBE
    from estimators.experiments.episode import estimator_model, paper_setup, simulate

    print(f"IBE updates, mode {mode}: {passes} passes of {frames} frames, the kernels in turn on each frame")
    print(f"{'scene':<10} {'kernel':<14} {'rank':>4} {'IBE update (ms)':>16} {'/ gaussian':>10}")
    for axes, name in ((1, "row"), (2, "128x128")):
        base = paper_setup(axes=axes, frames=frames)
        g = base["camera"].kernel
        over = 2 if float(g.std[0]) > 5 else 4
        kernels = {"gaussian": g, "from_gaussian": SampledKernel.from_gaussian(g), "airy": airy_kernel(g, over),
                   "airy-wide": airy_kernel(g, over, radius=6.0, rtol=1e-4)}
        runs = {}
        for kname, kern in kernels.items():
            kw = dict(base, camera=dataclasses.replace(base["camera"], kernel=kern, mode=mode))
            runs[kname] = (simulate(kw, seed=1), IBE(**estimator_model(kw)))
        ts = {kname: [] for kname in kernels}
        for _ in range(passes):
            for ep, est in runs.values():
                est.reset(x0=ep.guess)
            for j in range(frames):
                for kname, (ep, est) in runs.items():
                    t = clock()
                    est.update(ep.frames[j], ep.inputs[j])
                    if j:  # warm: after the first frame
                        ts[kname].append(clock() - t)
        ref = float(np.median(ts["gaussian"]))
        for kname, kern in kernels.items():
            t = float(np.median(ts[kname]))
            print(f"{name:<10} {kname:<14} {getattr(kern, 'rank', '-')!s:>4} {t * 1e3:16.2f} {t / ref:10.2f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--threads", default="1")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--mode", choices=("point", "integrated"), default="point")
    ap.add_argument("--ibe", action="store_true")
    ap.add_argument("--passes", type=int, default=3, help="passes of the IBE's episode (--ibe)")
    ap.add_argument("--clock", choices=tuple(CLOCKS), default="cpu")
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.passes < 1:
        ap.error(f"--repeats and --passes must be >= 1, got {args.repeats} and {args.passes}")
    clock = CLOCKS[args.clock]
    print(f"median of {args.repeats} calls ({args.clock} time); Ne = {STEPS}; tangent calls on a window of "
          f"K = {FRAMES} frames; mode {args.mode}")
    print(f"{'scene':<10} {'kernel':<14} {'rank':>4} {'call':<18} {'time (us)':>10} {'/ gaussian':>10}")
    for axes, name in ((1, "row"), (2, "64x64")):
        kernels, shape, pos, T = scene(axes)
        for cname in calls(kernels["gaussian"], shape, pos, T, args.mode):
            fns = {kname: calls(kern, shape, pos, T, args.mode)[cname] for kname, kern in kernels.items()}
            times = median_times(fns, args.repeats, clock)
            for kname, t in times.items():
                rank = getattr(kernels[kname], "rank", "-")
                print(f"{name:<10} {kname:<14} {rank!s:>4} {cname:<18} {t * 1e6:10.1f} {t / times['gaussian']:10.2f}")
        if args.profile:
            for kname in ("from_gaussian", "airy-wide"):
                fn = calls(kernels[kname], shape, pos, T, args.mode)["image+tangents"]
                prof = cProfile.Profile()
                prof.enable()
                for _ in range(args.repeats):
                    fn()
                prof.disable()
                print(f"--- profile: {name} {kname} image+tangents x {args.repeats}")
                pstats.Stats(prof).sort_stats("tottime").print_stats(8)
    if args.ibe:
        ibe_updates(mode=args.mode, passes=args.passes, clock=clock)
    return 0


if __name__ == "__main__":
    sys.exit(main())
