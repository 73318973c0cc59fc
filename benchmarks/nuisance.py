"""The IBE's free kernel nuisance (brightness and width) on worlds whose spot is not the model's.

The world's camera has the model camera's kernel scaled by a flux factor (x0.9, x1.1) or a
width factor (x0.9, x1.1) (``kernel.scaled``: the Gaussian's sigma times the factor, its
peak times the flux factor); the estimators get the nominal camera. Geometries: the default
row sensor (1 x 1600, one axis) and a 2-D sensor (64 x 64, two axes, sigma 2.5 x 2.0 px,
100 fast steps a frame, 40 exposed); plants: the paper's FSM (20 rad/s) and a stiff one
(60 rad/s). Each run: a cold start (``reset()``, no state given), random inputs, ``--frames``
frames from the camera's noise model (shot, read, 12-bit ADC); every estimator sees the same
frames. The error of a frame is the RMS of its exposure path (the estimated x(j, 0)'s exposed
outputs against the true ones, px), from frame 3 on; a table row is the median over seeds of
the runs' RMS.

Columns: the default IBE (free nuisance) on the mis-scaled world, its ratio to its own error
on the exact world (``/exact``) and to the error the IBE without the nuisance has on the
exact world (``/exact off``: the kernel exact, today's IBE), to the error of the default IBE
told the world's kernel on the same frames (``/told``: what not knowing the kernel costs,
the frames' own information set aside), the IBE without the nuisance on
the mis-scaled world (``off``), MomentEKF(order=2) (``MBE2``) and the default IBE's ratio to
it (below 1: the IBE ahead). Then the update times (median of the tracked frames, frame 3
on) with the nuisance on and off (today's default IBE, the same code bit for bit) on the same
frames of the exact world and of a 10 % wider one, the two updates of each frame run back to
back (the machine's load falls on both alike), and their ratio.

``--clock cpu`` times the updates by the thread's CPU time (``time.thread_time``; BLAS on
one thread): on a shared machine with more runnable processes than cores an update waits for
a core for whole time slices, which wall time (``--clock wall``, the default) counts.

    python benchmarks/nuisance.py [--seeds 4] [--frames 20] [--quick] [--speed] [--profile] [--clock cpu]
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import time
from dataclasses import dataclass, replace

import numpy as np

from blur_env import Camera, GaussianKernel, Plant, Timing
from estimators import IBE, MomentEKF
from estimators.ibe.problem import scaled_kernel

PLANTS = {
    "paper": Plant.fsm(),
    "stiff": Plant(A=[[0.0, -3600.0], [1.0, -1.8]], B=[[1.0], [0.0]], C=[[0.0, 900.0]]),
}
#: The world's kernel against the model's: (flux factor, width factor).
WORLDS = {"exact": (1.0, 1.0), "flux x0.9": (0.9, 1.0), "flux x1.1": (1.1, 1.0),
          "width x0.9": (1.0, 0.9), "width x1.1": (1.0, 1.1)}


@dataclass(frozen=True)
class Geometry:
    """A sensor, its axes, timing and the inputs' scale (the streak stays on the sensor)."""

    name: str
    camera: Camera
    axes: int
    timing: Timing
    u_std: dict


GEOMETRIES = (
    Geometry("row 1-axis", Camera(), 1, Timing(), {"paper": 20.0, "stiff": 60.0}),
    Geometry("2-D 2-axis", Camera(shape=(64, 64), kernel=GaussianKernel((2.5, 2.0), 20000.0, (32.0, 32.0))), 2,
             Timing(frame_steps=100, exposure_steps=40), {"paper": 3.0, "stiff": 10.0}),
)


def frames(geo: Geometry, plant: Plant, world: Camera, seed: int, n: int, lifted):
    """``n`` frames of the world's camera along a random-input run from x = 0."""
    rng = np.random.default_rng(seed)
    x = np.zeros(lifted.nx)
    out = []
    for _ in range(n):
        us = rng.normal(0.0, geo.u_std[_plant_name(plant)], (geo.timing.frame_steps, geo.axes))
        y = lifted.exposure_outputs(x, us)
        out.append((world.capture(y, geo.timing.tf, rng), us, y))
        x = lifted.next_start(x, us)
    return out


def _plant_name(plant: Plant) -> str:
    return next(k for k, p in PLANTS.items() if p is plant)


def run(est, data) -> tuple[float, list[float]]:
    """RMS exposure-path error (px) from frame 3 on, and the update times of frames 3 on."""
    est.reset()
    L = est.lifted
    sq, secs = [], []
    for j, (Y, us, y) in enumerate(data):
        t0 = time.perf_counter()
        x = est.update(Y, us)
        dt = time.perf_counter() - t0
        if j >= 3:
            sq.append(np.mean((L.exposure_outputs(x, us) - y) ** 2))
            secs.append(dt)
    return float(np.sqrt(np.mean(sq))), secs


def estimators(geo: Geometry, plant: Plant, camera: Camera | None = None) -> dict:
    """The default IBE, the IBE without the nuisance and MBE2 on ``camera`` (the geometry's)."""
    kw = dict(plant=[plant] * geo.axes, timing=geo.timing, camera=camera or geo.camera, axes=geo.axes)
    return {"ibe": IBE(**kw), "off": IBE(**kw, nuisance=None), "mbe2": MomentEKF(order=2, **kw)}


def table(seeds: range, n: int) -> list[str]:
    head = (f"{'geometry':11s} {'plant':6s} {'world':11s} {'IBE':>8s} {'/exact':>7s} {'/exact off':>10s} "
            f"{'/told':>7s} {'off':>8s} {'MBE2':>8s} {'IBE/MBE2':>9s}")
    lines = [head]
    print(head, flush=True)
    for geo in GEOMETRIES:
        for pname, plant in PLANTS.items():
            ests = estimators(geo, plant)
            err = {w: {k: [] for k in (*ests, "told")} for w in WORLDS}
            for w, (f, s) in WORLDS.items():
                world = replace(geo.camera, kernel=scaled_kernel(geo.camera.kernel, f, s))
                told = estimators(geo, plant, world)["ibe"]  # the default IBE told the world's kernel
                for seed in seeds:
                    data = frames(geo, plant, world, seed, n, ests["ibe"].lifted)
                    for k, est in (*ests.items(), ("told", told)):
                        err[w][k].append(run(est, data)[0])
            med = {w: {k: float(np.median(v)) for k, v in d.items()} for w, d in err.items()}
            exact, exact_off = med["exact"]["ibe"], med["exact"]["off"]
            for w in WORLDS:
                m = med[w]
                line = (f"{geo.name:11s} {pname:6s} {w:11s} {m['ibe']:8.4f} {m['ibe'] / exact:7.2f} "
                        f"{m['ibe'] / exact_off:10.2f} {m['ibe'] / m['told']:7.2f} {m['off']:8.4f} {m['mbe2']:8.4f} "
                        f"{m['ibe'] / m['mbe2']:9.3f}")
                lines.append(line)
                print(line, flush=True)
    for geo in GEOMETRIES:
        for plant in PLANTS.values():
            for width in (1.0, 1.1):
                line = speed(geo, plant, seeds, n, width)
                lines.append(line)
                print(line, flush=True)
    return lines


def speed(geo: Geometry, plant: Plant, seeds: range, n: int, width: float = 1.1, clock=time.perf_counter) -> str:
    """Median update times (frame 3 on) of the IBE with the nuisance on and off on the same
    frames of a world ``width`` times wider than the model, each frame's two updates back to
    back."""
    ests = estimators(geo, plant)
    on, off = ests["ibe"], ests["off"]
    world = replace(geo.camera, kernel=scaled_kernel(geo.camera.kernel, 1.0, width))
    t_on, t_off = [], []
    for seed in seeds:
        data = frames(geo, plant, world, seed, n, on.lifted)
        on.reset()
        off.reset()
        for j, (Y, us, _) in enumerate(data):
            t0 = clock()
            on.update(Y, us)
            t1 = clock()
            off.update(Y, us)
            t2 = clock()
            if j >= 3:
                t_on.append(t1 - t0)
                t_off.append(t2 - t1)
    a, b = float(np.median(t_on)), float(np.median(t_off))
    return (f"{geo.name:11s} {_plant_name(plant):6s} world width x{width:.1f} update ms: nuisance on "
            f"{a * 1e3:7.2f}  off {b * 1e3:7.2f}  ratio {a / b:5.2f}  ({len(t_on)} updates each)")


def profile(n: int) -> None:
    """cProfile of the tracked updates on the row, nuisance on and off (same frames)."""
    geo, plant = GEOMETRIES[0], PLANTS["paper"]
    world = replace(geo.camera, kernel=scaled_kernel(geo.camera.kernel, 1.0, 1.1))
    ests = estimators(geo, plant)
    data = frames(geo, plant, world, 0, n, ests["ibe"].lifted)
    for k in ("off", "ibe"):
        est = ests[k]
        est.reset()
        for Y, us, _ in data[:3]:
            est.update(Y, us)
        prof = cProfile.Profile()
        prof.enable()
        for Y, us, _ in data[3:]:
            est.update(Y, us)
        prof.disable()
        print(f"--- profile: {'nuisance on' if k == 'ibe' else 'nuisance off'}, {n - 3} tracked updates")
        pstats.Stats(prof).sort_stats("tottime").print_stats(12)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--quick", action="store_true", help="2 seeds, 12 frames")
    ap.add_argument("--profile", action="store_true", help="profile the row's tracked updates instead")
    ap.add_argument("--speed", action="store_true", help="the update times alone")
    ap.add_argument("--clock", choices=("wall", "cpu"), default="wall", help="the update times' clock")
    args = ap.parse_args()
    clock = time.thread_time if args.clock == "cpu" else time.perf_counter
    if args.seeds < 1 or args.frames < 5:
        ap.error(f"--seeds must be >= 1 and --frames >= 5, got {args.seeds} and {args.frames}")
    if args.profile:
        profile(max(args.frames, 30))
        return
    seeds, n = range(2 if args.quick else args.seeds), 12 if args.quick else args.frames
    if args.speed:
        for geo in GEOMETRIES:
            for plant in PLANTS.values():
                for width in (1.0, 1.1):
                    print(speed(geo, plant, seeds, n, width, clock), flush=True)
        return
    table(seeds, n)


if __name__ == "__main__":
    main()
