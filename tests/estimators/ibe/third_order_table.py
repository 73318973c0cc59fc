"""The IBE on third-order plants (a mirror behind a first-order actuator lag): a table.

Not collected by pytest (no ``test_`` prefix); run it as a script::

    python tests/estimators/ibe/third_order_table.py --seeds 10 [--scenes lag50-read,lag100-default]
    python tests/estimators/ibe/third_order_table.py --seeds 10 --set held-out --skip-online

Per scene (a plant and a camera; the estimators' default models):

- cold start: ``--seeds`` seeds, the truth's ``x(0, 0)`` drawn from ``N(0, P0)`` (the
  estimator's ``default_P0``), inputs ``N(0, (20 s)^2)`` per fast step (``s`` the scene's
  input scale), the default IBE started cold (``reset()``). Columns: the largest frame-0
  and frame-1 output errors ``|C (x_hat(j, 0) - x(j, 0))|`` over the seeds (pixels), the
  largest frame-1 RMS error of the exposed path (pixels), the largest frame-1 Cramer-Rao
  standard deviation of the output (both frames, the same noise: what no unbiased
  estimator beats), the largest ratio of a seed's frame-1 error to its own bound, the
  seeds whose frame-1 error is above both 1 px and 3 of its bound's standard deviations
  (``bad``), and the seeds whose estimate puts the spot off the sensor on frame 0 or 1
  although the frame shows it;
- online: ``--seeds`` seeds x 30 frames, the IBE and MomentEKF (order 2) warm-started at
  one prior ``x(0, 0) ~ N(0, 0.01 P0)`` (both told it), RMS per state from frame 3, the
  truth without process noise and with the filters' ``Q``: the largest ratio
  IBE / MomentEKF over the states (each state's ratio is printed too).

``--set held-out``: plants the estimator was not tuned on (:func:`held_out_scenes`): mirrors
whose natural frequency is 1-5x the paper's (stiffness 1-25x), damping ratios 0.005-0.1,
lags 20-200 /s, on a row and a 2-D sensor, the env's default camera and one with read
noise only at 1 % of the peak. The frame-1 column ``f1/CRB`` is the largest ratio of the
frame-1 output error to the seed's own Cramer-Rao standard deviation.

Nothing here is asserted: tests/estimators/ibe/test_third_order.py holds the checks.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass

import numpy as np

from blur_env import Camera, GaussianKernel, Plant, Timing
from estimators import IBE, MomentEKF, cramer_rao_bound

#: The frame period's inputs per fast step, N(0, (INPUT_STD * scale)^2).
INPUT_STD = 20.0
ONLINE_FRAMES = 30
ONLINE_FROM = 3


def lag_plant(rate: float, stiffness: float = 400.0, damping: float = 0.6) -> Plant:
    """The mirror ``[[0, -k], [1, -d]]`` behind a first-order actuator lag at ``rate`` /s:
    ``x = [scaled rate, angle, actuator a]``, ``da/dt = -rate a + rate u``, ``y = 900 angle``."""
    return Plant(A=[[0.0, -stiffness, 1.0], [1.0, -damping, 0.0], [0.0, 0.0, -rate]],
                 B=[[0.0], [0.0], [rate]], C=[[0.0, 900.0, 0.0]])


def read_noise_camera(**kwargs) -> Camera:
    """A camera with read noise only, at 1 % of a still spot's peak over the default exposure."""
    cam, t = Camera(gain=None, bits=None, **kwargs), Timing()
    return Camera(gain=None, bits=None, read_noise=0.01 * cam.kernel.peak * t.tf * t.exposure_steps, **kwargs)


@dataclass(frozen=True)
class Scene:
    plant: Plant
    camera: Camera
    axes: int = 1
    input_scale: float = 1.0


def scenes() -> dict[str, Scene]:
    """The table's scenes: lag rates 20-200 /s, a stiff mirror, a 2-D sensor, two cameras."""
    square = dict(shape=(128, 128), kernel=GaussianKernel((3.0, 3.0), 30000.0, (64.0, 64.0)))
    return {
        "lag50-read": Scene(lag_plant(50.0), read_noise_camera()),
        "lag50-default": Scene(lag_plant(50.0), Camera()),
        "lag100-default": Scene(lag_plant(100.0), Camera()),
        "lag20-read": Scene(lag_plant(20.0), read_noise_camera()),
        "lag200-read": Scene(lag_plant(200.0), read_noise_camera()),
        "stiff-lag50-read": Scene(lag_plant(50.0, 3600.0, 1.8), read_noise_camera()),
        "2d-lag50-read": Scene(lag_plant(50.0), read_noise_camera(**square), axes=2, input_scale=0.08),
    }


def mirror_lag_plant(rate: float, frequency: float, damping_ratio: float) -> Plant:
    """:func:`lag_plant` with the paper's mirror (natural frequency 20 rad/s) ``frequency``
    times as fast (stiffness ``400 frequency^2``) and the damping ratio ``damping_ratio``."""
    omega = 20.0 * frequency
    return lag_plant(rate, omega**2, 2.0 * damping_ratio * omega)


def held_out_scenes() -> dict[str, Scene]:
    """Plants the start-up was not tuned on (module docstring): ``f<frequency>-lag<rate>-z<ratio>-<camera>``,
    and ``2d-`` on a 128 x 128 sensor."""
    square = dict(shape=(128, 128), kernel=GaussianKernel((3.0, 3.0), 30000.0, (64.0, 64.0)))
    cams = {"read": read_noise_camera(), "default": Camera()}
    grid = [(1, 20, 0.1, "read"), (2, 20, 0.005, "read"), (3, 200, 0.1, "read"), (4, 50, 0.05, "read"),
            (5, 100, 0.005, "read"), (5, 20, 0.1, "default"), (2, 200, 0.05, "default"), (3, 50, 0.015, "default"),
            (4, 100, 0.1, "default"), (1, 200, 0.005, "default")]
    out = {f"f{f}-lag{r}-z{z}-{cam}": Scene(mirror_lag_plant(r, f, z), cams[cam]) for f, r, z, cam in grid}
    for f, r, z in ((3, 50, 0.015), (2, 100, 0.05), (5, 20, 0.005)):
        out[f"2d-f{f}-lag{r}-z{z}-read"] = Scene(mirror_lag_plant(r, f, z), read_noise_camera(**square), axes=2,
                                                  input_scale=0.08)
    return out


def _inputs(rng, est, scale: float) -> np.ndarray:
    return rng.normal(0.0, INPUT_STD * scale, (est.timing.frame_steps, est.axes))


def cold_start(scene: Scene, seeds: int) -> dict:
    """Frame-0 and frame-1 errors of the default IBE started cold (module docstring)."""
    est = IBE(plant=scene.plant, camera=scene.camera, axes=scene.axes)
    L, cam = est.lifted, scene.camera
    C = np.kron(np.eye(scene.axes), np.asarray(scene.plant.C, float))
    chol = np.linalg.cholesky(est.default_P0())
    out0, out1, path1, bound1, off, ratio1 = [], [], [], [], [], []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        x = chol @ rng.normal(size=est.nx)
        est.reset()
        us_all, lost = [], False
        for j in range(2):
            us = _inputs(rng, est, scene.input_scale)
            us_all.append(us)
            y = L.exposure_outputs(x, us)
            frame = cam.capture(y, est.timing.tf, rng)
            xe = est.update(frame, us)
            err = np.max(np.abs(C @ (xe - x)))
            lost |= bool(est._path_on_sensor(y) and not est._path_on_sensor(L.exposure_outputs(xe, us)))
            if j == 0:
                x0, out0 = x, out0 + [err]
            else:
                out1.append(err)
                path1.append(float(np.sqrt(np.mean((L.exposure_outputs(xe, us) - y) ** 2))))
            x = L.next_start(x, us)
        noise = cam.read_noise if cam.gain is None else None
        B = cramer_rao_bound(L, cam, x0, np.stack(us_all), noise_std=noise)
        G = C @ L.As  # frame 1's output from x(0, 0)
        bound1.append(float(np.sqrt(np.max(np.diag(G @ B @ G.T)))))
        ratio1.append(out1[-1] / bound1[-1])
        off.append(lost)
    return {"frame0": max(out0), "frame1": max(out1), "path1": max(path1), "crb1": max(bound1),
            "off": int(sum(off)), "frame1_all": out1, "ratio1": max(ratio1),
            "over": int(sum(e > max(1.0, 3.0 * b) for e, b in zip(out1, bound1)))}


def online(scene: Scene, seeds: int, process_noise: bool) -> np.ndarray:
    """Per-state RMS ratio IBE / MomentEKF from frame 3 (module docstring)."""
    rms = {}
    for cls in (IBE, MomentEKF):
        errors = []
        for seed in range(seeds):
            est = cls(plant=scene.plant, camera=scene.camera, axes=scene.axes)
            L = est.lifted
            P0 = 0.01 * est.default_P0()
            guess = np.linalg.cholesky(P0) @ np.random.default_rng(100 + seed).normal(size=est.nx)
            est.reset(x0=guess, P0=P0)  # the common prior: the truth starts at 0, its error N(0, P0)
            x = np.zeros(est.nx)
            rng = np.random.default_rng(seed)
            chol = np.linalg.cholesky(est.Q) if process_noise else None
            for j in range(ONLINE_FRAMES):
                us = _inputs(rng, est, scene.input_scale)
                frame = scene.camera.capture(L.exposure_outputs(x, us), est.timing.tf, rng)
                e = est.update(frame, us) - x
                if j >= ONLINE_FROM:
                    errors.append(e)
                x = L.next_start(x, us)
                if chol is not None:
                    x = x + chol @ rng.normal(size=est.nx)
        rms[cls.__name__] = np.sqrt(np.mean(np.square(errors), axis=0))
    return rms["IBE"] / rms["MomentEKF"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--scenes", default=None, help="comma-separated scene names (default: all)")
    parser.add_argument("--skip-online", action="store_true")
    parser.add_argument("--set", choices=("main", "held-out"), default="main", dest="which",
                        help="the table's scenes (main) or the plants it was not tuned on (held-out)")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be >= 1, got {args.seeds}")
    table = scenes() if args.which == "main" else held_out_scenes()
    names = list(table) if args.scenes is None else args.scenes.split(",")
    unknown = [n for n in names if n not in table]
    if unknown:
        parser.error(f"unknown scenes {unknown}; known: {list(table)}")
    print(f"{'scene':26s} {'f0 out':>9s} {'f1 out':>8s} {'f1 path':>8s} {'f1 CRB':>7s} {'f1/CRB':>7s} {'bad':>4s} "
          f"{'off':>4s} {'online/MBE2 (no Q)':>30s} {'online/MBE2 (Q)':>30s} {'s':>5s}")
    for name in names:
        t0 = time.perf_counter()
        cold = cold_start(table[name], args.seeds)
        cols = [f"{name:26s} {cold['frame0']:9.3g} {cold['frame1']:8.3g} {cold['path1']:8.3g} "
                f"{cold['crb1']:7.3g} {cold['ratio1']:7.3g} {cold['over']:4d} {cold['off']:4d}"]
        if not args.skip_online:
            for pn in (False, True):
                r = online(table[name], args.seeds, pn)
                cols.append(f"{r.max():6.3g} [{' '.join(f'{v:.3g}' for v in r)}]".rjust(30))
        print(" ".join(cols) + f" {time.perf_counter() - t0:5.0f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
