"""The compact-blob table: the default IBE on compact static stray light, before and after the
static map (:mod:`estimators.ibe.static_light`), against the light known to the model.

Each scene is a static compact blob (or several) on the streak's path, unknown to the
estimator (``IBE.from_env`` leaves the env's stray light out of its model). Three IBEs see the
same frames of each seed:

- ``known``: the IBE told the light as the camera's stray light (``stray_light_known=True``);
- ``before``: the default IBE without the static map (the code before it);
- ``after``: the default IBE.

The error is the RMS output error (px) of the fast-rate estimate (``FastStateObservation``)
over every fast step from frame ``--from-frame`` (6) on, all seeds pooled; the ratios are to
``known``. The target is ``after <= 1.5 known``.

Run from the repository root::

    python tests/estimators/ibe/compact_blob_table.py --seeds 6            # the acceptance scenes
    python tests/estimators/ibe/compact_blob_table.py --seeds 6 --extra    # and the harder ones
    python tests/estimators/ibe/compact_blob_table.py --seeds 6 --first-seed 6   # seeds 6-11

Exit status 2 on a bad argument (named), 0 otherwise (the table is a measurement, not a test:
``test_compact_blobs.py`` asserts).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from dataclasses import dataclass

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import blur_env  # noqa: E402, F401  (registers the env)
from blur_env import Camera, GaussianKernel, Plant, StrayLight  # noqa: E402
from estimators import IBE, FastStateObservation  # noqa: E402

PEAK = 1000.0  # about the default streak's peak, counts per frame
SIGMA = 15.0  # the default kernel's sigma (px)
CENTRE = 850.0  # on the path: the spot rests at 800 and swings about +-100 px
FRAMES = 12
FROM_FRAME = 6

PLANTS = {
    "paper FSM": Plant.fsm(),
    # natural frequency x3 (60 rad/s), the same damping ratio
    "stiff FSM": Plant(A=[[0.0, -3600.0], [1.0, -1.8]], B=[[1.0], [0.0]], C=[[0.0, 900.0]]),
}
CAMERAS = {
    "default": {},
    "read noise": {"gain": None, "read_noise": 10.0},  # read noise only, 1 % of the peak
}


class NoStaticIBE(IBE):
    """The IBE before the static map: its residuals never teach one (``before``)."""

    def _new_static(self):
        return None


def blob(width: float, peak: float = 1.0 / 3.0, centre: float = CENTRE) -> StrayLight:
    """A blob ``width`` kernel sigmas wide (its sigma), ``peak`` of the streak's."""
    return StrayLight(peak=peak * PEAK, center=(centre, 0.0), sigma=width * SIGMA)


#: the acceptance scenes: 2 and 3 kernel widths, a third of the streak's peak, on the path
ACCEPTANCE = {f"blob {w:g} sigma": blob(w) for w in (2.0, 3.0)}
#: harder ones (the brief's range): narrower, wider, fainter, brighter, several
EXTRA = {
    "blob 1.5 sigma": blob(1.5),
    "blob 4 sigma": blob(4.0),
    "blob 2 sigma, 0.1 peak": blob(2.0, 0.1),
    "blob 2 sigma, 0.5 peak": blob(2.0, 0.5),
    "three blobs": (blob(2.0, 0.3, 760.0), blob(3.0, 0.2, 880.0), blob(1.5, 0.4, 950.0)),
}


@dataclass(frozen=True)
class Scene:
    plant: str
    camera: str
    light: object
    axes: int = 1
    shape: tuple[int, int] = (1, 1600)


def excitation(k: int, axes: int) -> np.ndarray:
    """The robustness benchmark's gentle two-tone action at fast step k (each axis)."""
    t = k * 1e-3
    a = 0.06 * np.sin(2 * np.pi * 1.1 * t) + 0.04 * np.sin(2 * np.pi * 7.0 * t)
    return np.full(axes, a, np.float32) if axes > 1 else np.array([a], np.float32)


def camera(scene: Scene) -> Camera:
    kw = dict(CAMERAS[scene.camera])
    if scene.axes == 2:
        H, W = scene.shape
        kw["kernel"] = GaussianKernel(2.5, 30000.0, (W / 2, H / 2))
    return Camera(shape=scene.shape, stray_light=scene.light, **kw)


def episode(scene: Scene, seed: int, which: str) -> np.ndarray:
    """Squared output errors (px^2, every axis) of one cold-started episode from FROM_FRAME on."""
    p = PLANTS[scene.plant]
    env = gym.make("TipTiltMirror-v0", plant=p, camera=camera(scene), axes=scene.axes, max_frames=FRAMES + 2)
    if which == "known":
        est = IBE.from_env(env, stray_light_known=True)
    else:
        est = (IBE if which == "after" else NoStaticIBE).from_env(env)
    wrapper = FastStateObservation(env, est)
    C = np.asarray(p.C, dtype=float).ravel()
    n = len(C)
    wrapper.reset(seed=seed)
    sq: list[float] = []
    got = k = 0
    while True:
        obs, _, terminated, truncated, info = wrapper.step(excitation(k, scene.axes))
        k += 1
        if info["frame_ready"]:
            got += 1
            if got > FRAMES:
                break
        if got >= FROM_FRAME:
            d = np.asarray(obs, dtype=float) - np.asarray(info["state"], dtype=float)
            sq += [float(C @ d[i * n : (i + 1) * n]) ** 2 for i in range(scene.axes)]
        if terminated or truncated:
            break
    env.close()
    return np.array(sq)


def pooled(scene: Scene, seeds: range, which: str) -> float:
    """RMS output error (px) from FROM_FRAME on, all seeds pooled."""
    return float(np.sqrt(np.mean(np.concatenate([episode(scene, s, which) for s in seeds]))))


def scenes(extra: bool) -> dict[str, Scene]:
    out = {}
    lights = {**ACCEPTANCE, **(EXTRA if extra else {})}
    for plant in PLANTS:
        for cam in CAMERAS:
            for name, light in lights.items():
                out[f"{plant}, {cam} camera, {name}"] = Scene(plant, cam, light)
    if extra:  # a 2-D sensor (96 x 96, kernel sigma 2.5 px), a blob 2 kernel sigmas wide on the path
        light = StrayLight(peak=PEAK / 3, center=(55.0, 48.0), sigma=5.0)
        for cam in CAMERAS:
            out[f"paper FSM, {cam} camera, 2-D 96x96, blob 2 sigma"] = Scene("paper FSM", cam, light, 2, (96, 96))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=6, help="seeds 0..N-1 (default 6)")
    parser.add_argument("--first-seed", type=int, default=0, help="the first seed (default 0; e.g. 6: held out)")
    parser.add_argument("--extra", action="store_true", help="also the harder scenes")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be at least 1, got {args.seeds}")
    if args.first_seed < 0:
        parser.error(f"--first-seed must be at least 0, got {args.first_seed}")
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    print(f"RMS output error (px) from frame {FROM_FRAME} on, seeds {seeds.start}-{seeds.stop - 1} pooled; "
          "ratios to the light known")
    print("| scene | known | before | after | before/known | after/known |")
    print("|---|---|---|---|---|---|")
    t0 = time.perf_counter()
    for name, scene in scenes(args.extra).items():
        known, before, after = (pooled(scene, seeds, w) for w in ("known", "before", "after"))
        print(f"| {name} | {known:.4f} | {before:.4f} | {after:.4f} | {before / known:.2f} | {after / known:.2f} |",
              flush=True)
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
