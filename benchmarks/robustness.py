"""IBE robustness on the default path: stray light the model lacks, over scenes, plants and seeds.

Each run: ``gym.make("TipTiltMirror-v0", plant=..., camera=Camera(stray_light=...))`` with the
default camera (shot noise, background, 12-bit ADC), ``IBE.from_env(env)`` (its model has
no stray light) cold-started through ``FastStateObservation``, a gentle two-tone excitation,
``--frames`` frames. Reported per scene: the median over seeds of the RMS output error (px)
of the fast-rate estimate from frame 3 on and from frame 6 on, its ratio to the clean
scene's (same plant and seeds), and the median wall time of the updates.

    python benchmarks/robustness.py [--seeds 5] [--frames 12] [--quick]
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np

import blur_env  # noqa: F401  (registers the env)
from blur_env import Camera, Plant, StrayLight, ramp, ring
from estimators import IBE, FastStateObservation

PEAK = 1000.0  # about the default streak's peak, counts per frame
SHAPE = (1, 1600)

PLANTS = {
    "paper FSM (20 rad/s)": Plant.fsm(),
    "stiff FSM (60 rad/s)": Plant(A=[[0.0, -3600.0], [1.0, -1.8]], B=[[1.0], [0.0]], C=[[0.0, 900.0]]),
}


def scenes() -> dict[str, object]:
    third = PEAK / 3
    out: dict[str, object] = {"clean": None}
    out["far, 10 % of the peak"] = StrayLight(peak=0.1 * PEAK, center=(0.0, 0.0), sigma=90.0)
    out["far, 20 % of the peak"] = StrayLight(peak=0.2 * PEAK, center=(0.0, 0.0), sigma=90.0)
    for s in (100, 350, 600, 850):
        out[f"from the edge, sigma {s}"] = StrayLight(peak=third, center=(0.0, 0.0), sigma=float(s))
    for s in (100, 200, 300):
        out[f"blob on the path, sigma {s}"] = StrayLight(peak=third, center=(850.0, 0.0), sigma=float(s))
    out["two blobs"] = [StrayLight(peak=third, center=(650.0, 0.0), sigma=120.0),
                        StrayLight(peak=0.5 * third, center=(1000.0, 0.0), sigma=200.0)]
    out["ramp"] = ramp(SHAPE, 0.0, third)
    out["ring"] = ring(SHAPE, (800.0, 0.0), 250.0, 60.0, third)
    return out


def excitation(k: int) -> np.ndarray:
    t = k * 1e-3
    return np.array([0.06 * np.sin(2 * np.pi * 1.1 * t) + 0.04 * np.sin(2 * np.pi * 7.0 * t)], np.float32)


def run(plant, stray, seed: int, frames: int, **ibe_kwargs) -> tuple[np.ndarray, list[float]]:
    """Per-frame RMS output error (px) of the fast-rate estimate, and the update times."""
    env = gym.make("TipTiltMirror-v0", plant=plant, camera=Camera(stray_light=stray), max_frames=frames + 2)
    wrapper = FastStateObservation(env, IBE.from_env(env, **ibe_kwargs))
    C = np.asarray(plant.C, float).ravel()
    wrapper.reset(seed=seed)
    sq: dict[int, list[float]] = {}
    secs: list[float] = []
    got, k = 0, 0
    while got < frames:
        obs, _, term, trunc, info = wrapper.step(excitation(k))
        k += 1
        if info["frame_ready"]:
            got += 1
            secs.append(wrapper.estimator.diagnostics.seconds)
        if got >= 1:
            err = float(C @ (np.asarray(obs, float) - np.asarray(info["state"], float)))
            sq.setdefault(got, []).append(err * err)
        if term or trunc:
            break
    per_frame = np.full(frames + 1, np.nan)
    for j, v in sq.items():
        per_frame[j] = np.sqrt(np.mean(v))
    return per_frame, secs


def rms_from(per_frame: np.ndarray, first: int) -> float:
    v = per_frame[first:]
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v**2))) if v.size else float("nan")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--quick", action="store_true", help="3 seeds, 10 frames")
    ap.add_argument("--plant", default=None, help="substring of one plant name")
    ap.add_argument("--scene", default=None, help="substring of scene names")
    args = ap.parse_args()
    seeds = range(3 if args.quick else args.seeds)
    frames = 10 if args.quick else args.frames
    head = ("plant", "scene", "err f>=3", "x clean", "err f>=6", "x clean", "update ms")
    print(f"{head[0]:22s} {head[1]:28s} {head[2]:>9s} {head[3]:>8s} {head[4]:>9s} {head[5]:>8s} {head[6]:>10s}")
    for pname, plant in PLANTS.items():
        if args.plant and args.plant not in pname:
            continue
        clean3 = clean6 = None
        for sname, stray in scenes().items():
            if args.scene and args.scene not in sname and sname != "clean":
                continue
            e3, e6, times = [], [], []
            t0 = time.perf_counter()
            for seed in seeds:
                per_frame, secs = run(plant, stray, seed, frames)
                e3.append(rms_from(per_frame, 3))
                e6.append(rms_from(per_frame, 6))
                times += secs[1:]
            m3, m6 = float(np.median(e3)), float(np.median(e6))
            if sname == "clean":
                clean3, clean6 = m3, m6
            print(f"{pname:22s} {sname:28s} {m3:9.4f} {m3 / clean3:8.2f} {m6:9.4f} {m6 / clean6:8.2f} "
                  f"{np.median(times) * 1e3:10.2f}   ({time.perf_counter() - t0:.0f} s; "
                  f"worst seed x{max(e6) / clean6:.2f})",
                  flush=True)


if __name__ == "__main__":
    main()
