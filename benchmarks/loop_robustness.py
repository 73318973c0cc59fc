"""Closed loops on scenes nobody registered: does any loop make the pointing worse, or leave?

A table over scenes x seeds x loops of ``TipTiltMirror-v0`` episodes (30 frames): the RMS
pointing error from frame 3 on (px), its ratio to no control on the same seed, the episodes
whose spot left the sensor and, for a supervised loop
(:class:`~estimators.control.supervisor.Supervisor`), how many frames it spent below its
top mode, its switches and the steps a step's check opened it at (``step_openings``, in the
JSON). The estimators are always built from the NOMINAL model (the paper's mirror, camera
and the scene's disturbance model); the world can differ from it.

Scenes (``--scenes``, default all):

- ``none``, ``vibration``, ``drift``, ``band_limited``: ``blur-env control``'s registered ones;
- ``tone+0.5%`` ... ``tone-3%``: the vibration task's tones 0.5, 2, 3 % off the model's, either sign;
- ``tone_drift5%``: the 5 Hz tone drifting linearly by 5 % over the episode (12 Hz exact);
- ``rate3``, ``rate30``, ``rate300``: the exact vibration task with the model's documented
  ``DisturbanceModel(rate=...)`` option (the disturbance states wander);
- ``band1Hz``, ``band5Hz``: band-limited noise (std 10 input units) at a 1 and 5 Hz cut-off,
  the model the loops get the one ``blur-env control`` gives them
  (:func:`~estimators.experiments.scenarios.implied_model`: the band's state at 1 Hz; none
  at 5 Hz, beyond the frames' Nyquist rate); ``band1Hz_unmodelled``: the 1 Hz band with no
  model at all;
- ``stiff2%``, ``flux+10%``, ``wide10%``: the vibration task in a world off the model (the
  mirror 2 % stiffer, the spot 10 % brighter, the spot 10 % wider);
- ``stray``: the vibration task under stray light the model lacks (a ramp of 0 to 400
  counts and a blob of 3000 counts, sigma 40 px, 500 px from the rest position);
- ``sat23Hz``: a 23 Hz tone at 90 % of the actuator's full scale (the model knows the tone);
- ``tone+1%``, ``tone-1%``: the vibration task's tones 1 % off;
- ``stray_moving``: a stray blob (1500 counts, sigma 40 px) in a glow (150 counts, sigma
  400 px) that sweep across the sensor at 40 px a frame, through the streak's place;
- ``bright+50%``: the spot 1.5 times brighter; ``soft5%``: the mirror 5 % softer;
- ``step``: the vibration task plus a step of 60 input units (about 135 px at rest) at 4 s.

Harder scenes for the supervisor (``estimators.control.supervisor``) and the camera loop's
streak measurement, all on the vibration task:

- ``stray_moving10``, ``stray_moving120``: ``stray_moving``'s blob and glow at 10 px a frame
  (from 150 px left of the rest position: over the streak from frame 15 on) and at 120 px a
  frame (from 700 px left: across the streak around frame 6, off the sensor by frame 13);
- ``stray_switch``: a blob of 2000 counts (sigma 30 px) 150 px right of the rest position,
  on for 6 frames of every 12 from frame 8;
- ``stray_brighten``: a blob (sigma 40 px) 250 px left of the rest position in a glow,
  brightening from dark to 3000 counts over the episode;
- ``stray_on_streak``: a static blob of 600 counts (sigma 25 px) at the rest position,
  under the streak of a loop that holds the spot there;
- ``step-90@2s``: a step of -90 input units (about 200 px) at 2 s;
- ``bias_ramp``: an input bias growing linearly from 0 to 80 units (about 180 px) over the
  episode.

Usage::

    python benchmarks/loop_robustness.py --seeds 6 [--loops ibe_lqr_d,zero] [--scenes ...]
        [--supervisor on|off] [--jobs 2] [--json out.json]

``--supervisor off`` runs the loops without the default supervisor (the loops as they were
before it); ``on`` (the default) as ``blur-env control`` builds them.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import importlib
import json
import os
import sys
from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from blur_env import BandLimited, Vibration
from blur_env.kernel import StrayLight
from blur_env.stray import Changing, Linear, Ramp, Switching
from estimators.control.supervisor import Supervisor
from estimators.core.disturbance_model import DisturbanceModel
from estimators.experiments.closed_loop import STEADY_FROM_FRAME, make_policy, run_episode
from estimators.experiments.parallel import run_tasks
from estimators.experiments.scenarios import MODELS, SCENARIOS, implied_model

LOOPS = ("zero", "frame_rate", "ibe_lqr", "ibe_lqr_d", "ekf_lqr_d", "mbe1_lqr", "ekf_classical", "oracle_lqr")
VIB = SCENARIOS["vibration"]
VIB_MODEL = MODELS["vibration"]


@dataclass(frozen=True)
class DriftingTone(Vibration):
    """:class:`~blur_env.Vibration` whose first tone's frequency moves linearly by ``drift``
    (a fraction) over ``span`` seconds: ``f_0(t) = f_0 (1 + drift t / span)``, its phase the
    integral ``2 pi f_0 (t + drift t^2 / (2 span))``."""

    drift: float = 0.05
    span: float = 12.0

    def sample_many(self, states: list, rngs, steps: int):
        w, new = super().sample_many(states, rngs, steps)
        f0, a0 = self.frequencies[0], self.amplitudes[0]
        for n, s in enumerate(states):
            t = ((s["k"] + np.arange(steps)) * s["tf"])[:, None]  # (steps, 1)
            fixed = 2 * np.pi * f0 * t + s["phases"][0][None, :]  # (steps, axes)
            moving = fixed + 2 * np.pi * f0 * self.drift * t**2 / (2 * self.span)
            w[n] += a0 * (np.sin(moving) - np.sin(fixed))
        return w, new


@dataclass(frozen=True)
class SteppedVibration(Vibration):
    """:class:`~blur_env.Vibration` plus a step of ``step`` input units from ``at`` seconds on
    and a ramp of ``slope`` input units a second from the start."""

    step: float = 60.0
    at: float = 4.0
    slope: float = 0.0

    def sample_many(self, states: list, rngs, steps: int):
        w, new = super().sample_many(states, rngs, steps)
        for n, s in enumerate(states):
            t = (s["k"] + np.arange(steps)) * s["tf"]
            w[n] += (np.where(t >= self.at, self.step, 0.0) + self.slope * t)[:, None]
        return w, new


def _tones(factor: float) -> Vibration:
    return Vibration(frequencies=tuple(f * factor for f in VIB.frequencies), amplitudes=VIB.amplitudes)


def scenes() -> dict:
    """Scene name -> (world env kwargs, disturbance model the estimators get)."""
    nominal = gym.make("TipTiltMirror-v0").unwrapped
    cam, plant = nominal.camera, nominal.plants[0]
    out = {name: ({"disturbance": SCENARIOS[name]}, MODELS[name]) for name in SCENARIOS}
    for pct in (0.5, 1.0, 2.0, 3.0):
        for sign, tag in ((1, "+"), (-1, "-")):
            out[f"tone{tag}{pct:g}%"] = ({"disturbance": _tones(1 + sign * pct / 100)}, VIB_MODEL)
    out["tone_drift5%"] = ({"disturbance": DriftingTone(frequencies=VIB.frequencies, amplitudes=VIB.amplitudes)},
                           VIB_MODEL)
    for rate in (3.0, 30.0, 300.0):
        out[f"rate{rate:g}"] = ({"disturbance": VIB}, DisturbanceModel(frequencies=VIB_MODEL.frequencies, rate=rate))
    for cutoff in (1.0, 5.0):
        band = BandLimited(std=10.0, cutoff=cutoff)
        out[f"band{cutoff:g}Hz"] = ({"disturbance": band}, implied_model(band))
    out["band1Hz_unmodelled"] = ({"disturbance": BandLimited(std=10.0, cutoff=1.0)}, None)
    A = np.array(plant.A, float)
    A[0, 1] *= 1.02  # the spring term: omega^2 2 % larger
    out["stiff2%"] = ({"disturbance": VIB, "plant": dataclasses.replace(plant, A=A)}, VIB_MODEL)
    k = cam.kernel
    out["flux+10%"] = ({"disturbance": VIB, "camera": dataclasses.replace(
        cam, kernel=dataclasses.replace(k, peak=k.peak * 1.1))}, VIB_MODEL)
    out["wide10%"] = ({"disturbance": VIB, "camera": dataclasses.replace(
        cam, kernel=dataclasses.replace(k, sigma=np.asarray(k.sigma, float) * 1.1))}, VIB_MODEL)
    H, W = cam.shape
    x = np.arange(W, dtype=float)[None, :].repeat(H, axis=0)
    c = float(np.asarray(k.center, float)[0])
    light = Ramp(low=0.0, high=400.0).image(cam.shape) + 3000.0 * np.exp(-0.5 * ((x - c - 500.0) / 40.0) ** 2)
    out["stray"] = ({"disturbance": VIB, "camera": dataclasses.replace(cam, stray_light=np.asarray(light, float))},
                    VIB_MODEL)
    scale = float(np.asarray(nominal.action_scale, float)[0])
    out["sat23Hz"] = ({"disturbance": Vibration(frequencies=(23.0,), amplitudes=(0.9 * scale,))},
                      DisturbanceModel(frequencies=(23.0,)))
    moving = Changing(light=(StrayLight(peak=1500.0, center=(c - 600.0, 0.0), sigma=40.0),
                             StrayLight(peak=150.0, center=(c - 600.0, 0.0), sigma=400.0)), velocity=(40.0, 0.0))
    out["stray_moving"] = ({"disturbance": VIB, "camera": dataclasses.replace(cam, stray_light=moving)}, VIB_MODEL)
    out["bright+50%"] = ({"disturbance": VIB, "camera": dataclasses.replace(
        cam, kernel=dataclasses.replace(k, peak=k.peak * 1.5))}, VIB_MODEL)
    A = np.array(plant.A, float)
    A[0, 1] *= 0.95
    out["soft5%"] = ({"disturbance": VIB, "plant": dataclasses.replace(plant, A=A)}, VIB_MODEL)
    out["step"] = ({"disturbance": SteppedVibration(frequencies=VIB.frequencies, amplitudes=VIB.amplitudes)},
                   VIB_MODEL)
    out.update(_hard_scenes(cam, c))
    return out


def _hard_scenes(cam, c: float) -> dict:
    """The supervisor's harder scenes (module docstring), on the camera ``cam`` whose spot
    rests at column ``c``."""
    def blob_in_glow(at: float, peak: float = 1500.0) -> tuple:
        return (StrayLight(peak=peak, center=(at, 0.0), sigma=40.0), StrayLight(peak=150.0, center=(at, 0.0),
                                                                                   sigma=400.0))

    def stray(light) -> dict:
        return {"disturbance": VIB, "camera": dataclasses.replace(cam, stray_light=light)}

    out = {
        "stray_moving10": (stray(Changing(light=blob_in_glow(c - 150.0), velocity=(10.0, 0.0))), VIB_MODEL),
        "stray_moving120": (stray(Changing(light=blob_in_glow(c - 700.0), velocity=(120.0, 0.0))), VIB_MODEL),
        "stray_switch": (stray(Changing(light=StrayLight(peak=2000.0, center=(c + 150.0, 0.0), sigma=30.0),
                                        profile=Switching(period=12.0, on=6.0, phase=8.0))), VIB_MODEL),
        "stray_brighten": (stray(Changing(light=blob_in_glow(c - 250.0, 3000.0), profile=Linear(duration=30.0))),
                           VIB_MODEL),
        "stray_on_streak": (stray(StrayLight(peak=600.0, center=(c, 0.0), sigma=25.0)), VIB_MODEL),
    }
    out["step-90@2s"] = ({"disturbance": SteppedVibration(frequencies=VIB.frequencies, amplitudes=VIB.amplitudes,
                                                          step=-90.0, at=2.0)}, VIB_MODEL)
    out["bias_ramp"] = ({"disturbance": SteppedVibration(frequencies=VIB.frequencies, amplitudes=VIB.amplitudes,
                                                         step=0.0, slope=80.0 / 12.0)}, VIB_MODEL)
    return out


@functools.lru_cache(maxsize=4)
def _designed(loop: str, scene: str):
    """The loop designed on the scene's nominal env, once per worker (the camera loop's
    design takes seconds; every episode gets a fresh copy of it)."""
    world_kwargs, model = scenes()[scene]
    nominal = gym.make("TipTiltMirror-v0", disturbance=world_kwargs["disturbance"])
    return make_policy(loop, nominal, model)


def episode(loop: str, scene: str, seed: int, supervised: bool) -> dict:
    """One episode: the loop built on the nominal env, run in the scene's world."""
    world_kwargs, _ = scenes()[scene]
    world = gym.make("TipTiltMirror-v0", **world_kwargs)
    policy = copy.deepcopy(_designed(loop, scene))
    if not supervised and isinstance(policy, Supervisor):
        policy = policy.policy
    ep = run_episode(policy, world, seed)
    e, start = ep["errors"], ep["start"]
    out = {"rms": float(np.sqrt(e[start:].mean())) if len(e) > start else float(np.sqrt(e.mean())),
           "left": ep["left_sensor"]}
    if isinstance(policy, Supervisor):
        summary = policy.summary()
        out["below_top"] = int(sum(v for m, v in summary["frames"].items() if m != policy.ladder[0]))
        out["switches"] = [[int(f), m, r] for f, m, r in summary["switches"]]
        out["step_openings"] = [[int(f), int(k), r] for f, k, r in summary["step_openings"]]
    print(f"{scene} {loop} seed {seed}: {out['rms']:.2f} px, left {out['left']}, below top {out.get('below_top', '-')}",
          file=sys.stderr, flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=6)
    parser.add_argument("--loops", default=",".join(LOOPS))
    parser.add_argument("--scenes", default=None)
    parser.add_argument("--supervisor", choices=("on", "off"), default="on")
    parser.add_argument("--jobs", type=int, default=1)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    known = scenes()
    loops = [s for s in args.loops.split(",") if s]
    chosen = list(known) if args.scenes is None else [s for s in args.scenes.split(",") if s]
    bad = [s for s in loops if s not in LOOPS] + [s for s in chosen if s not in known]
    if bad or args.seeds < 1 or args.jobs < 1:
        parser.error(f"unknown loop/scene {bad} (loops: {', '.join(LOOPS)}; scenes: {', '.join(known)}), "
                     f"or --seeds/--jobs below 1")
    if "zero" not in loops:
        loops = ["zero", *loops]
    supervised = args.supervisor == "on"
    tasks = [(lp, sc, s, supervised) for sc in chosen for lp in loops for s in range(args.seeds)]
    run = episode
    if __name__ == "__main__" and args.jobs > 1:
        # the workers import this file as a module (a function of __main__ does not travel)
        here = os.path.dirname(os.path.abspath(__file__))
        os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (here, os.environ.get("PYTHONPATH")) if p)
        sys.path.insert(0, here)
        run = importlib.import_module("loop_robustness").episode
    results = run_tasks(run, tasks, args.jobs)
    table: dict = {}
    for (lp, sc, _seed, _), r in zip(tasks, results):
        table.setdefault(sc, {}).setdefault(lp, []).append(r)
    print(f"loop robustness, supervisor {args.supervisor}, {args.seeds} seeds: RMS px from frame {STEADY_FROM_FRAME}"
          f" (mean), ratio to zero per seed (max), episodes left, frames below the top mode (supervised)")
    print(f"{'scene':14s}{'loop':15s}{'rms px':>9s}{'ratio':>8s}{'max':>7s}{'left':>6s}{'below':>7s}")
    for sc, rows in table.items():
        zero = np.array([r["rms"] for r in rows["zero"]])
        for lp, runs in rows.items():
            rms = np.array([r["rms"] for r in runs])
            ratio = rms / zero
            below = sum(r.get("below_top", 0) for r in runs) if any("below_top" in r for r in runs) else None
            print(f"{sc:14s}{lp:15s}{rms.mean():9.2f}{ratio.mean():8.2f}{ratio.max():7.2f}"
                  f"{sum(r['left'] for r in runs):6d}{'-' if below is None else below:>7}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"supervisor": args.supervisor, "seeds": args.seeds, "table": table}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
