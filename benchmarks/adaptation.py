"""Online adaptation on a long run whose plant and kernel drift: RMS error per block of frames.

    python benchmarks/adaptation.py [--seeds 4] [--frames 300] [--block 50] [--drift 0.05]

The world is the paper's mirror and row camera under the documented excitation
(``blur_env.cli.excitation`` at the env's action scale, the paper's start state), simulated
frame by frame on the lifted model of that frame's true plant (the estimators' own model of
a frame): over the run the natural frequency rises linearly by ``--drift`` (5 %), the spot's
brightness by 10 % and its width by 5 % (``kernel.scaled``). Every estimator starts from the
nominal model, the truth at frame 0. The table gives, per block of frames, the RMS output
error (px) of the a posteriori fast-rate trajectory over every fast step, the median over
the seeds, for

- ``IBE``: the default IBE on the nominal model (its nuisance tracks the kernel);
- ``Adaptive``: :class:`estimators.Adaptive` with its defaults (the plant and the kernel
  re-identified, a drift rate of both tracked), and ``Adaptive (no rate)``, a plain random
  walk of the parameters (``rate_std=0, kernel_rate_std=0``), and ``Adaptive (plant
  alone)``, the kernel left to the IBE's nuisance (``kernel=None``);
- ``oracle``: the IBE on the true plant and kernel of every frame (its state carried from
  frame to frame by :meth:`estimators.IBE.take_over`, the nuisance off, the
  background's knots held where the nominal kernel puts them);
- ``MBE2``: the moment EKF on the nominal model.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from blur_env import Plant, Timing  # noqa: E402
from blur_env.cli import excitation  # noqa: E402
from blur_env.plant import discretize  # noqa: E402
from estimators import IBE, AdaptationSettings, Adaptive, MomentEKF  # noqa: E402
from estimators.core.lifting import fast_trajectory, lift  # noqa: E402
from estimators.experiments.episode import paper_setup, simulate  # noqa: E402

OMEGA, ZETA, GAIN = 20.0, 0.015, 2.25


def mirror(omega: float = OMEGA, zeta: float = ZETA, gain: float = GAIN) -> Plant:
    """The paper's mirror (``Plant.fsm()`` at the defaults) of any resonance."""
    return Plant(A=[[0.0, -omega * omega], [1.0, -2.0 * zeta * omega]], B=[[gain * omega * omega / 900.0], [0.0]],
                 C=[[0.0, 900.0]])


def drifting_world(seed: int, frames: int, drift: float, flux: float = 0.1, width: float = 0.05) -> dict:
    """The frames, inputs and fast-rate truth of a run whose frequency, brightness and width
    rise linearly by ``drift``, ``flux`` and ``width`` (relative) from frame 0 to the last."""
    setup = paper_setup(frames=frames)
    timing, camera = Timing(), setup["camera"]
    N, tf = timing.frame_steps, timing.tf
    scale = gym.make("TipTiltMirror-v0", **setup).unwrapped.action_scale
    U = (excitation(np.arange(frames * N), tf, 1) * scale).astype(float).reshape(frames, N, 1)
    x = simulate(paper_setup(frames=1), seed).states[0].astype(float)
    rng = np.random.default_rng(seed)
    Y, X, plants, kernels = [], [], [], []
    for j in range(frames):  # frames, not steps: each frame's lifted model at once
        t = j / max(frames - 1, 1)
        plant = mirror(OMEGA * (1.0 + drift * t))
        lifted = lift([discretize(plant, tf)], timing, 1)
        kernel = camera.kernel.scaled(1.0 + flux * t, 1.0 + width * t)
        Y.append(dataclasses.replace(camera, kernel=kernel).capture(lifted.exposure_outputs(x, U[j]), tf, rng))
        X.append(fast_trajectory(lifted, x, U[j])[:-1])
        plants.append(plant)
        kernels.append(kernel)
        x = lifted.next_start(x, U[j])
    return {"frames": np.array(Y), "inputs": U, "states": np.concatenate(X), "plants": plants,
            "kernels": kernels, "timing": timing, "camera": camera}


def oracle_trajectory(world: dict) -> np.ndarray:
    """The IBE on every frame's true plant and kernel, its state carried across the swaps."""
    timing, camera = world["timing"], world["camera"]
    spacing = 4.0 * float(np.max(camera.kernel.std))  # the IBE's default, held as the kernel drifts
    est, rows = None, []
    for Y, us, plant, kernel in zip(world["frames"], world["inputs"], world["plants"], world["kernels"]):
        new = IBE(plant=plant, timing=timing, camera=dataclasses.replace(camera, kernel=kernel), nuisance=None,
                  background_spacing=spacing)
        if est is not None:
            new.take_over(est)
        est = new
        x = est.update(Y, us)
        rows.append(fast_trajectory(est.lifted, x, us)[:-1])
    return np.concatenate(rows)


def block_errors(trajectory: np.ndarray, world: dict, block: int) -> np.ndarray:
    """RMS output error (px) of a fast-rate trajectory per block of ``block`` frames."""
    N = world["timing"].frame_steps
    J = len(world["frames"])
    d = (world["states"][: J * N] - trajectory[: J * N]) @ mirror().C[0]
    e = d.reshape(J // block, block * N)
    return np.sqrt(np.mean(e**2, axis=1))


def estimators(world: dict) -> dict:
    """The estimators of the table, each a function of the world giving its trajectory."""
    model = {"plant": mirror(), "timing": world["timing"], "camera": world["camera"]}

    def run(est):
        return est.run(world["frames"], world["inputs"]).trajectory

    return {
        "IBE": lambda: run(IBE(**model)),
        "Adaptive": lambda: run(Adaptive(**model)),
        "Adaptive (no rate)": lambda: run(Adaptive(**model, adaptation=AdaptationSettings(rate_std=0.0,
                                                                                         kernel_rate_std=0.0))),
        "Adaptive (plant alone)": lambda: run(Adaptive(**model, adaptation=AdaptationSettings(kernel=None))),
        "oracle": lambda: oracle_trajectory(world),
        "MBE2": lambda: run(MomentEKF(**model, order=2)),
    }


def study(seeds: int, frames: int, block: int, drift: float) -> tuple[dict, dict]:
    """``({name: (seeds, blocks) errors}, {name: seconds per run})``."""
    errors: dict = {}
    seconds: dict = {}
    for seed in range(seeds):
        world = drifting_world(seed, frames, drift)
        for name, trajectory in estimators(world).items():
            t0 = time.perf_counter()
            traj = trajectory()
            seconds.setdefault(name, []).append(time.perf_counter() - t0)
            errors.setdefault(name, []).append(block_errors(traj, world, block))
    return {k: np.array(v) for k, v in errors.items()}, {k: float(np.median(v)) for k, v in seconds.items()}


def table(errors: dict, seconds: dict, block: int, seeds: int) -> str:
    blocks = next(iter(errors.values())).shape[1]
    head = " | ".join(f"frames {b * block}-{(b + 1) * block - 1}" for b in range(blocks))
    lines = [f"| estimator (median over {seeds} seeds, RMS px) | {head} | s per run |",
             "|---|" + "---:|" * (blocks + 1)]
    for name, e in errors.items():
        cells = " | ".join(f"{v:.3g}" for v in np.median(e, axis=0))
        lines.append(f"| {name} | {cells} | {seconds[name]:.1f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--block", type=int, default=50)
    parser.add_argument("--drift", type=float, default=0.05)
    args = parser.parse_args(argv)
    if args.frames % args.block:
        parser.error(f"--frames ({args.frames}) must be a multiple of --block ({args.block})")
    errors, seconds = study(args.seeds, args.frames, args.block, args.drift)
    print(table(errors, seconds, args.block, args.seeds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
