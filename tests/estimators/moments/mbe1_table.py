"""MBE1 on hard scenes: its output-path error from frame 10 on, over scenes and seeds.

Run: ``python tests/estimators/moments/mbe1_table.py --seeds 10`` (not collected by pytest:
its name does not start with ``test_``). Each scene is the paper's setup
(:func:`estimators.experiments.episode.paper_setup`: the paper's start and excitation,
30 frames) with a plant, camera, timing or disturbance of its own; MBE1 is built with its
defaults on the world's model (the world's vibration left out, as for every estimator) and
started from the episode's guess, as ``blur-env compare`` runs it.

The error of frame j is the largest ``|y_true(j, k) - y_est(j, k)|`` over the period's
fast steps k < N (and the axes), ``y = C x`` the spot's displacement in pixels and
``x_est(j, k)`` the a posteriori x(j, 0) propagated with the period's inputs. A column
gives, over the seeds, the worst and the median of that error's maximum over frames
10 .. J-1; a refused scene prints MBE1's message instead.

Scenes (1 axis unless said; "read 1 %": a Camera with gain=None, bits=None and a read
noise of 1 % of the median peak of the noise-free frames' streaks):

- ``paper``: Plant.fsm and the default camera (the paper's MBE1: poles 0.5, unchanged).
- ``lag50 read 1%``: the mirror behind a 50 /s actuator lag (issue 24's third-order plant);
  ``lag10``, ``lag200``, ``lag1000``: other lags; ``lag50 2 axes``: a 128 x 128 sensor.
- ``stiff 12.5 Hz z=0.05``, ``stiff 16 Hz z=0.02``: stiffer mirrors whose frame-rate modes
  decay faster than 0.5 per frame.
- ``dim alias row``: a 5 Hz mirror (two periods per frame period), damping 0.01, kernel peak
  3000 counts/s, Ne = 12: the frame-rate moment barely sees its modes.
- ``dim paper row``: Plant.fsm, kernel peak 3000 counts/s, Ne = 12.
- ``tone, band-limited model``: a 7 Hz vibration in the world (amplitude 20 input units),
  MBE1 with a band-limited disturbance model (cutoff 7 Hz, std 20); ``tone, tone model``: MBE1 told
  the tone itself; ``tone 5 Hz, tone model``: the same at 5 Hz, two periods per frame period,
  which the frame-rate moment cannot tell from the mirror at rest (refused).
- ``undamped alias``: an undamped mirror at 2.5 Hz (one period per frame period): no stable
  first-moment observer exists (refused).
"""

from __future__ import annotations

import argparse
import sys
import warnings

import numpy as np

from blur_env import Camera, GaussianKernel, Plant, Timing, Vibration
from estimators import DisturbanceModel
from estimators.experiments.episode import estimator_model, paper_setup, simulate
from estimators.experiments.metrics import period_trajectories
from estimators.moments.mbe import MBE1

FIRST = 10  # frames 0 .. FIRST-1 are the transient


def mirror(omega: float, zeta: float) -> Plant:
    """A mirror of natural frequency ``omega`` (rad/s) and damping ``zeta``, the paper's
    state scaling (x[1] the angle, y = 900 (omega/20)^2 x[1]: the same DC gain)."""
    return Plant(A=[[0.0, -omega**2], [1.0, -2.0 * zeta * omega]], B=[[1.0], [0.0]],
                 C=[[0.0, 900.0 * omega**2 / 400.0]])


def lag_plant(lag: float) -> Plant:
    """Plant.fsm behind a first-order actuator lag ``lag`` (1/s): x = [rate, angle, actuator]."""
    return Plant(A=[[0.0, -400.0, 1.0], [1.0, -0.6, 0.0], [0.0, 0.0, -lag]], B=[[0.0], [0.0], [lag]],
                 C=[[0.0, 900.0, 0.0]])


def read_camera(kwargs: dict, fraction: float = 0.01) -> Camera:
    """A read-noise-only camera whose read noise is ``fraction`` of the median streak peak
    of the scene's noise-free frames (seed 0)."""
    base = kwargs["camera"]
    quiet = Camera(shape=base.shape, kernel=base.kernel, gain=None, bits=None, read_noise=0.0)
    ep = simulate({**kwargs, "camera": quiet}, 0)
    peak = float(np.median([(f - quiet.background).max() for f in ep.frames]))
    return Camera(shape=base.shape, kernel=base.kernel, gain=None, bits=None, read_noise=fraction * peak)


def scenes() -> dict[str, tuple[dict, dict]]:
    """name -> (the world's env kwargs, MBE1's extra keywords)."""
    two = dict(axes=2, camera=Camera(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64, 64))))
    out: dict[str, tuple[dict, dict]] = {"paper": (paper_setup(), {})}
    for lag in (50.0, 10.0, 200.0, 1000.0):
        kw = paper_setup(plant=lag_plant(lag))
        out[f"lag{lag:g} read 1%"] = ({**kw, "camera": read_camera(kw)}, {})
    kw = paper_setup(plant=lag_plant(50.0), **two)
    out["lag50 2 axes read 1%"] = ({**kw, "camera": read_camera(kw)}, {})
    out["stiff 12.5 Hz z=0.05"] = (paper_setup(plant=mirror(78.5, 0.05)), {})
    out["stiff 16 Hz z=0.02"] = (paper_setup(plant=mirror(100.0, 0.02)), {})
    dim = dict(timing=Timing(start_step=1000, exposure_steps=12), camera=Camera(kernel=GaussianKernel(peak=3000.0)))
    out["dim alias row"] = (paper_setup(plant=mirror(10 * np.pi, 0.01), **dim), {})
    out["dim paper row"] = (paper_setup(**dim), {})
    tone = paper_setup(disturbance=Vibration(frequencies=(7.0,), amplitudes=(20.0,)))
    out["tone, band-limited model"] = (tone, {"disturbance": DisturbanceModel(cutoff=7.0, std=20.0)})
    out["tone, tone model"] = (tone, {"disturbance": DisturbanceModel(frequencies=(7.0,))})
    tone5 = paper_setup(disturbance=Vibration(frequencies=(5.0,), amplitudes=(20.0,)))
    out["tone 5 Hz, tone model"] = (tone5, {"disturbance": DisturbanceModel(frequencies=(5.0,))})
    out["undamped alias"] = (paper_setup(plant=mirror(5 * np.pi, 0.0)), {})
    return out


def path_errors(est: MBE1, episode) -> np.ndarray:
    """(J,) the largest output-path error of each frame period (pixels, over steps and axes).

    With a disturbance model the guess is the episode's with its states at zero, and the
    path is the mirror's (its states of the propagated augmented estimate)."""
    guess = np.zeros(est.nx)
    guess[est.plant_index] = episode.guess
    res = est.run(episode.frames, episode.inputs, x0=guess)
    traj = period_trajectories(est.lifted, res.x_post, episode.inputs)[:, est.plant_index]
    n = est.plant_order
    err = [np.abs((episode.states[:-1, a * n:(a + 1) * n] - traj[:, a * n:(a + 1) * n]) @ est._plain_plants[a].C[0])
           for a in range(est.axes)]
    return np.max(err, axis=0).reshape(episode.n_frames, -1).max(axis=1)


def row(name: str, world: dict, extra: dict, seeds: int) -> str:
    model = estimator_model(world)
    try:
        est = MBE1(**model, **extra)
    except ValueError as exc:
        return f"| {name} | refused | {str(exc)[:110]}... | | |"
    worst = []
    for seed in range(seeds):
        e = path_errors(est, simulate(world, seed))
        worst.append(e[FIRST:].max() if len(e) > FIRST else np.nan)
    worst = np.array(worst)
    design = getattr(est, "design", "poles")
    return (f"| {name} | {design} | {np.nanmax(worst):.3g} | {np.nanmedian(worst):.3g} | "
            f"{np.count_nonzero(worst <= 10.0)}/{seeds} |")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="episodes per scene (default 10)")
    parser.add_argument("--scene", action="append", help="only these scenes (repeatable)")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be at least 1, got {args.seeds}")
    table = scenes()
    names = args.scene or list(table)
    unknown = [n for n in names if n not in table]
    if unknown:
        parser.error(f"--scene: unknown {unknown}; known: {', '.join(table)}")
    print(f"MBE1 output-path error from frame {FIRST} on (px, largest over each period), {args.seeds} seeds")
    print("| scene | gain | worst seed | median seed | seeds <= 10 px |")
    print("|---|---|---|---|---|")
    warnings.simplefilter("ignore", RuntimeWarning)  # a diverging baseline overflows
    for name in names:
        world, extra = table[name]
        print(row(name, world, extra, args.seeds), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
