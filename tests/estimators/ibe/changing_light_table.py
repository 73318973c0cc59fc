"""Before/after table of the IBE on stray light that changes while the camera runs.

Each scene is a cold-started default IBE on arrays (``IBE(camera=Camera())``: the default
camera, its model without the light) along a known trajectory: the env's random x(0) for
the seed, the benchmark's gentle two-tone excitation, frames drawn by the default camera
with the scene's light, ``Camera(stray_light=Changing(...)).capture(..., frame=j)``. The
error is the output error over every fast step of a frame's period from the a posteriori
x(j, 0), pooled RMS over the seeds from frame ``FROM_FRAME`` on; the ratio is to the clean
scene's of the same seeds. "before": ``background_test=None`` (the background a constant
with its random walk, the IBE before issue 24); "after": the default.

    python tests/estimators/ibe/changing_light_table.py --seeds 6
"""

from __future__ import annotations

import argparse
import functools
import sys

import gymnasium as gym
import numpy as np

import blur_env  # noqa: F401  (registers the env)
from blur_env import Camera, Changing, StrayLight
from blur_env.stray import Linear, Switching
from estimators import IBE
from estimators.core.lifting import fast_trajectory

PEAK = 1000.0  # about the default streak's peak, counts per frame
THIRD = PEAK / 3
FRAMES = 16
FROM_FRAME = 6

#: the scenes: name -> the world's light (None: clean); the first three are the issue's
SCENES: dict[str, Changing | None] = {
    "clean": None,
    "drift 50 px/frame, sigma 150": Changing(StrayLight(peak=THIRD, center=(400.0, 0.0), sigma=150.0),
                                             velocity=(50.0, 0.0)),
    "edge brightening over 12 frames": Changing(StrayLight(peak=THIRD, center=(0.0, 0.0), sigma=350.0),
                                                profile=Linear(duration=12.0)),
    "far switching every 3 frames": Changing(StrayLight(peak=0.2 * PEAK, center=(0.0, 0.0), sigma=90.0),
                                             profile=Switching(period=6.0)),
    # held-out-like variants
    "drift 10 px/frame, sigma 300": Changing(StrayLight(peak=THIRD, center=(400.0, 0.0), sigma=300.0),
                                             velocity=(10.0, 0.0)),
    "drift 100 px/frame, sigma 50": Changing(StrayLight(peak=THIRD, center=(200.0, 0.0), sigma=50.0),
                                             velocity=(100.0, 0.0)),
    "edge brightening over 24 frames": Changing(StrayLight(peak=THIRD, center=(0.0, 0.0), sigma=850.0),
                                                profile=Linear(duration=24.0)),
    "edge dimming over 6 frames": Changing(StrayLight(peak=THIRD, center=(0.0, 0.0), sigma=350.0),
                                           profile=Linear(duration=6.0, low=1.0, high=0.0)),
    "near switching every 3 frames": Changing(StrayLight(peak=THIRD, center=(600.0, 0.0), sigma=150.0),
                                              profile=Switching(period=6.0)),
}


def excitation(k: np.ndarray) -> np.ndarray:
    """The benchmark's gentle two-tone action at fast steps k."""
    t = np.asarray(k) * 1e-3
    return 0.06 * np.sin(2 * np.pi * 1.1 * t) + 0.04 * np.sin(2 * np.pi * 7.0 * t)


@functools.cache
def _draw_state():
    env = gym.make("TipTiltMirror-v0")
    return env.unwrapped.draw_state


def scene_run(scene: str, seed: int, background_test="default", frames: int = FRAMES):
    """``(sq, diagnostics)``: the squared output errors (frames, N) and each update's diagnostics."""
    world = Camera(stray_light=SCENES[scene])
    kwargs = {} if background_test == "default" else {"background_test": background_test}
    est = IBE(camera=Camera(), **kwargs)
    rng = np.random.default_rng(seed)
    x = _draw_state()(rng)
    L, T = est.lifted, est.timing
    N = T.frame_steps
    C = np.asarray(est.plants[0].C, dtype=float).ravel()
    sq, diags = [], []
    for j in range(frames):
        us = excitation(np.arange(j * N, (j + 1) * N))[:, None]
        Y = world.capture(L.exposure_outputs(x, us), T.tf, rng, frame=j, first_step=j * N)
        xp = est.update(Y, us)
        truth, estimate = fast_trajectory(L, x, us)[:-1], fast_trajectory(L, xp, us)[:-1]
        sq.append(((truth - estimate) @ C) ** 2)
        diags.append(est.diagnostics)
        x = L.next_start(x, us)
    return np.array(sq), diags


def pooled_rms(scene: str, seeds, background_test="default") -> tuple[float, int]:
    """The pooled RMS output error (px) from FROM_FRAME on, and the frames the test fired on."""
    runs = [scene_run(scene, s, background_test) for s in seeds]
    sq = np.concatenate([r[0][FROM_FRAME:].ravel() for r in runs])
    fires = sum(bool(d.extra.get("background_changed")) for r in runs for d in r[1])
    return float(np.sqrt(sq.mean())), fires


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=6, help="seeds per scene (default 6)")
    args = p.parse_args(argv)
    if args.seeds < 1:
        p.error(f"--seeds must be >= 1, got {args.seeds}")
    seeds = range(args.seeds)
    clean = {t: pooled_rms("clean", seeds, t)[0] for t in (None, "default")}
    print("| scene | before (px) | x clean | after (px) | x clean | frames fired |")
    print("|---|---|---|---|---|---|")
    for scene in SCENES:
        before, _ = pooled_rms(scene, seeds, None)
        after, fires = pooled_rms(scene, seeds)
        print(f"| {scene} | {before:.4f} | {before / clean[None]:.2f} | {after:.4f} | {after / clean['default']:.2f} "
              f"| {fires} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
