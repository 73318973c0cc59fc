"""Tones off the disturbance model's frequencies: the disturbance-aware loops against no control.

Each scene is a world disturbance (tones a few percent off the model's frequencies, either
sign, one tone or both; other tone pairs; amplitudes 0.5-1.5x the registered task's; a tone
sweeping 5 % over the episode) and the :class:`~estimators.DisturbanceModel` the estimators
are given (the nominal frequencies, default ``frequency_std``). Each (scene, controller, seed)
is one episode of ``TipTiltMirror-v0`` (30 frames), its RMS pointing error from frame 3 in px;
the table gives per scene and controller the mean, the worst ratio to no control over the
seeds and the episodes that left the sensor.

Run (a few minutes per seed; ``nice`` on a shared machine)::

    OPENBLAS_NUM_THREADS=1 nice -n 5 python tests/estimators/control/off_tone_table.py --seeds 12

Options: ``--seeds K`` (seeds 0..K-1), ``--scenes a,b`` (a subset by name),
``--controllers zero,ibe_lqr_d,ekf_lqr_d``, ``--frequency-std F`` (the models' prior; default:
the model's default), ``--json PATH`` (the per-seed results).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import gymnasium as gym
import numpy as np

from blur_env.disturbance import SweptVibration, Vibration
from estimators.core.disturbance_model import DisturbanceModel
from estimators.experiments.closed_loop import STEADY_FROM_FRAME, make_policy

#: The registered vibration task's tones (TipTiltMirrorVibration-v0).
F0, A0 = (5.0, 12.0), (26.0, 117.0)
EPISODE_S = 12.0  # 30 frames of 400 ms


def _scene(model_f, world_f, amps=A0, sweeps=None) -> tuple:
    world = Vibration(tuple(world_f), tuple(amps)) if sweeps is None else SweptVibration(
        tuple(world_f), tuple(amps), tuple(sweeps))
    return world, tuple(model_f)


def _off(f, rel):
    return tuple(fi * (1.0 + r) for fi, r in zip(f, rel))


#: name -> (world disturbance, the model's frequencies)
SCENES = {
    "exact": _scene(F0, F0),
    "5Hz+2%": _scene(F0, _off(F0, (0.02, 0.0))),
    "5Hz-3%": _scene(F0, _off(F0, (-0.03, 0.0))),
    "12Hz+3%": _scene(F0, _off(F0, (0.0, 0.03))),
    "12Hz-2%": _scene(F0, _off(F0, (0.0, -0.02))),
    "both+3%": _scene(F0, _off(F0, (0.03, 0.03))),
    "both-2.5%": _scene(F0, _off(F0, (-0.025, -0.025))),
    "5+3%_12-3%": _scene(F0, _off(F0, (0.03, -0.03))),
    "7_19Hz+2.5%": _scene((7.0, 19.0), _off((7.0, 19.0), (0.025, 0.025))),
    "3_31Hz-2.5%": _scene((3.0, 31.0), _off((3.0, 31.0), (-0.025, -0.025))),
    "0.5x_both+2%": _scene(F0, _off(F0, (0.02, 0.02)), amps=(13.0, 58.5)),
    "1.5x_both-3%": _scene(F0, _off(F0, (-0.03, -0.03)), amps=(39.0, 175.5)),
    # one tone sweeping 5 % of its frequency over the episode (from the model's frequency)
    "5Hz-sweep+5%": _scene(F0, F0, sweeps=(0.05 * 5.0 / EPISODE_S, 0.0)),
    "12Hz-sweep-5%": _scene(F0, F0, sweeps=(0.0, -0.05 * 12.0 / EPISODE_S)),
}
CONTROLLERS = ("zero", "ibe_lqr_d", "ekf_lqr_d")


def episode(controller: str, world, model: DisturbanceModel, seed: int) -> dict:
    """One closed-loop episode (as ``blur-env control``'s ``run_loop``) on ``world``."""
    env = gym.make("TipTiltMirror-v0", disturbance=world)
    policy = make_policy(controller, env, model)
    loop = policy.wrap(env)
    policy.reset()
    obs, _ = loop.reset(seed=seed)
    base = env.unwrapped
    ref = np.asarray(base.reference, float)
    errors = []
    terminated = truncated = False
    while not (terminated or truncated):
        action, _ = policy.predict(obs)
        obs, _, terminated, truncated, info = loop.step(action)
        errors.append(float(np.sum((np.asarray(info["output"], float) - ref) ** 2)))
    loop.close()
    e = np.asarray(errors)
    start = base.timing.frame_start(STEADY_FROM_FRAME)
    steady = float(np.sqrt(e[start:].mean())) if len(e) > start else float("inf")
    return {"rms_px_steady": steady, "left_sensor": bool(terminated)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=12)
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--frequency-std", type=float, default=None)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    scenes = args.scenes.split(",")
    controllers = args.controllers.split(",")
    bad = [s for s in scenes if s not in SCENES] + [c for c in controllers if c not in CONTROLLERS]
    if args.seeds < 1 or bad:
        ap.error(f"unknown scene/controller {bad} or --seeds < 1")
    if "zero" not in controllers:
        controllers = ["zero", *controllers]
    out = {}
    t0 = time.time()
    print(f"{'scene':15s}{'controller':11s}{'mean px':>9s}{'worst x0':>10s}{'mean x0':>9s}{'left':>6s}", flush=True)
    for name in scenes:
        world, f = SCENES[name]
        kw = {} if args.frequency_std is None else {"frequency_std": args.frequency_std}
        model = DisturbanceModel(frequencies=f, **kw)
        res = {c: [episode(c, world, model, s) for s in range(args.seeds)] for c in controllers}
        zero = np.array([r["rms_px_steady"] for r in res["zero"]])
        out[name] = res
        for c in controllers:
            rms = np.array([r["rms_px_steady"] for r in res[c]])
            ratio = rms / zero
            left = sum(r["left_sensor"] for r in res[c])
            print(f"{name:15s}{c:11s}{rms.mean():9.2f}{ratio.max():10.3f}{ratio.mean():9.3f}{left:6d}", flush=True)
    print(f"({args.seeds} seeds, {time.time() - t0:.0f} s)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
