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
``--controllers zero,ibe_lqr_d,ekf_lqr_d,ibe_lqr_d@0.03`` (``NAME@F``: the loop on the
scene's model with ``frequency_std=F``), ``--frequency-std F`` (every model's prior;
default: the model's default), ``--json PATH`` (the per-seed results). Columns: the mean RMS,
the mean and the worst ratio to no control over the seeds, the worst seed, the episodes that
left the sensor.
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
from estimators.experiments.closed_loop import make_policy, run_episode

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
    "5Hz-2%": _scene(F0, _off(F0, (-0.02, 0.0))),
    "5Hz+3%": _scene(F0, _off(F0, (0.03, 0.0))),
    "5Hz-3%": _scene(F0, _off(F0, (-0.03, 0.0))),
    "12Hz+2%": _scene(F0, _off(F0, (0.0, 0.02))),
    "12Hz-2%": _scene(F0, _off(F0, (0.0, -0.02))),
    "12Hz+3%": _scene(F0, _off(F0, (0.0, 0.03))),
    "12Hz-3%": _scene(F0, _off(F0, (0.0, -0.03))),
    "both+3%": _scene(F0, _off(F0, (0.03, 0.03))),
    "both-2.5%": _scene(F0, _off(F0, (-0.025, -0.025))),
    "5+3%_12-3%": _scene(F0, _off(F0, (0.03, -0.03))),
    "7_19Hz_exact": _scene((7.0, 19.0), (7.0, 19.0)),
    "7_19Hz+2.5%": _scene((7.0, 19.0), _off((7.0, 19.0), (0.025, 0.025))),
    "3_31Hz-2.5%": _scene((3.0, 31.0), _off((3.0, 31.0), (-0.025, -0.025))),
    "0.5x_both+2%": _scene(F0, _off(F0, (0.02, 0.02)), amps=(13.0, 58.5)),
    "1.5x_both-3%": _scene(F0, _off(F0, (-0.03, -0.03)), amps=(39.0, 175.5)),
    # one tone sweeping 5 % of its frequency over the episode (from the model's frequency)
    "5Hz-sweep+5%": _scene(F0, F0, sweeps=(0.05 * 5.0 / EPISODE_S, 0.0)),
    "12Hz-sweep-5%": _scene(F0, F0, sweeps=(0.0, -0.05 * 12.0 / EPISODE_S)),
}
#: the loops (``make_policy`` names); ``NAME@F`` is the loop on the scene's model with
#: ``frequency_std=F`` (e.g. ``ibe_lqr_d@0.03``: the opt-in frequency tracking)
CONTROLLERS = ("zero", "ibe_lqr_d", "ekf_lqr_d")


def _controller(spec: str) -> tuple[str, dict]:
    """``NAME`` or ``NAME@F``: the ``make_policy`` name and the model's overrides."""
    name, _, std = spec.partition("@")
    if name not in ("zero", "ibe_lqr_d", "ekf_lqr_d"):
        raise ValueError(f"unknown controller {spec!r}")
    return name, ({} if not std else {"frequency_std": float(std)})


def episode(controller: str, world, model: DisturbanceModel, seed: int) -> dict:
    """One closed-loop episode (as ``blur-env control``'s ``run_loop``) on ``world``."""
    env = gym.make("TipTiltMirror-v0", disturbance=world)
    policy = make_policy(controller, env, model)
    ep = run_episode(policy, env, seed)
    e, start = ep["errors"], ep["start"]
    steady = float(np.sqrt(e[start:].mean())) if len(e) > start else float("inf")
    return {"rms_px_steady": steady, "left_sensor": ep["left_sensor"]}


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
    bad = [s for s in scenes if s not in SCENES]
    for c in controllers:
        try:
            _controller(c)
        except ValueError:
            bad.append(c)
    if args.seeds < 1 or bad:
        ap.error(f"unknown scene/controller {bad} or --seeds < 1")
    if "zero" not in controllers:
        controllers = ["zero", *controllers]
    out = {}
    t0 = time.time()
    print(f"{'scene':15s}{'controller':17s}{'mean px':>9s}{'mean x0':>9s}{'worst x0':>10s}{'seed':>5s}{'left':>6s}",
          flush=True)
    for name in scenes:
        world, f = SCENES[name]
        base = {} if args.frequency_std is None else {"frequency_std": args.frequency_std}
        res = {}
        for c in controllers:
            ctrl, kw = _controller(c)
            model = DisturbanceModel(frequencies=f, **{**base, **kw})
            res[c] = [episode(ctrl, world, model, s) for s in range(args.seeds)]
        zero = np.array([r["rms_px_steady"] for r in res["zero"]])
        out[name] = res
        for c in controllers:
            rms = np.array([r["rms_px_steady"] for r in res[c]])
            ratio = rms / zero
            left = sum(r["left_sensor"] for r in res[c])
            print(f"{name:15s}{c:17s}{rms.mean():9.2f}{ratio.mean():9.3f}{ratio.max():10.3f}{int(np.argmax(ratio)):5d}"
                  f"{left:6d}", flush=True)
        if args.json:  # after each scene: a long run stopped early keeps what it measured
            with open(args.json, "w") as fh:
                json.dump(out, fh, indent=1)
    print(f"({args.seeds} seeds, {time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
