"""The actuator's limit: loops on tones near full scale against their own unsaturated seeds.

Issue 25 asks for "no saturated limit cycle on a 23 Hz tone (the oracle and the IBE loop
within 2x their unsaturated seeds)". Each scene is ``TipTiltMirror-v0`` with one tone
``Vibration(frequencies=(f,), amplitudes=(r * action_scale,))``: ``r`` of the actuator's full
scale (the input the mirror can push back with). Each (tone, amplitude, loop, seed) episode
gives the RMS pointing error from frame 3 (px) and the share of its actions at the limit.

Its *reference* is the same seed, loop and tone scaled down until (almost) no action from
frame 3 clips (0.5, 0.35, 0.25, ... of full scale, the first at which at most
:data:`REFERENCE_CLIPPING` of them do: the moment EKF's loop clips a few actions at its frame
corrections whatever the tone), as RMS over amplitude:
a loop that handles the limit keeps ``rms / r`` near ``rms_ref / r_ref`` (the linear loop's
share of the tone it leaves); a limit cycle is many times it. The table's ``ratio`` is

    (rms(r) / r) / (rms_ref / r_ref),

its worst and median over the seeds, the worst seed's share of actions at the limit, and the
episodes that left the sensor. The loops (``blur-env control``'s, :func:`make_policy`):
``oracle_lqr`` (the true state), ``ibe_lqr_d`` and ``ekf_lqr_d`` (the estimators given the
tone's frequency, ``DisturbanceModel(frequencies=(f,))``, under the default supervisor).

Run (a shared machine: ``nice``; about 6 s an IBE episode of 12 frames)::

    OPENBLAS_NUM_THREADS=1 nice -n 5 python tests/estimators/control/saturation_table.py \\
        --tones 9,17,23,31,39,47 --amplitudes 0.8,0.9,1.0 --seeds 6 --jobs 2 --json out.json

Options: ``--tones`` (Hz), ``--amplitudes`` (of full scale, in (0, 4]), ``--seeds K`` (seeds
0..K-1), ``--loops``, ``--frames`` (the episode's frames, default 12), ``--jobs``,
``--json PATH`` (every episode), ``--bare`` (the estimator loops without their default
supervisor: what the loop and its anti-windup do, apart from the supervisor's modes).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import gymnasium as gym
import numpy as np

import blur_env  # noqa: F401  (registers the tasks)
from blur_env import Vibration
from estimators.control.supervisor import Supervisor
from estimators.core.disturbance_model import DisturbanceModel
from estimators.experiments.closed_loop import STEADY_FROM_FRAME, make_policy, run_episode
from estimators.experiments.parallel import run_tasks

LOOPS = ("oracle_lqr", "ibe_lqr_d", "ekf_lqr_d")
#: the reference's amplitudes (of full scale), tried in turn until one never clips
REFERENCE_SCALES = (0.5, 0.35, 0.25, 0.18, 0.12, 0.08)
#: the largest share of clipped actions (from frame 3) of an unsaturated reference
REFERENCE_CLIPPING = 0.002
#: the acceptance line: within this factor of the unsaturated reference
WITHIN = 2.0


def full_scale(frames: int) -> float:
    """The actuator's full-scale input (input units) of the task's first axis."""
    env = gym.make("TipTiltMirror-v0", max_frames=frames)
    try:
        return float(np.min(env.unwrapped.action_scale))
    finally:
        env.close()


def episode(loop_name: str, frequency: float, relative: float, seed: int, frames: int, bare: bool = False) -> dict:
    """One episode: a tone of ``relative`` times full scale at ``frequency`` Hz (``bare``: the
    estimator loops without their default supervisor).

    Returns:
        ``rms_px`` (from frame 3), ``limited`` (share of actions at +-1 from frame 3) and
        ``left_sensor``.
    """
    scale = full_scale(frames)
    env = gym.make("TipTiltMirror-v0", max_frames=frames,
                   disturbance=Vibration(frequencies=(frequency,), amplitudes=(relative * scale,)))
    policy = make_policy(loop_name, env, DisturbanceModel(frequencies=(frequency,)))
    if bare and isinstance(policy, Supervisor):
        policy = policy.policy
    ep = run_episode(policy, env, seed)
    start = ep["start"]
    e = ep["errors"][start:] if len(ep["errors"]) > start else np.array([np.inf])
    limited = np.any(np.abs(ep["actions"][start:]) >= 1.0, axis=1)
    return {"rms_px": float(np.sqrt(e.mean())), "limited": float(np.mean(limited)) if limited.size else 1.0,
            "left_sensor": ep["left_sensor"]}


def reference(loop_name: str, frequency: float, seed: int, frames: int, bare: bool = False) -> dict:
    """The same seed and loop on the tone scaled down until at most :data:`REFERENCE_CLIPPING`
    of the actions from frame 3 clip: ``rms_px``, ``limited``, the ``relative`` amplitude it
    took and ``per_amplitude = rms_px / relative``.

    Where even the smallest of :data:`REFERENCE_SCALES` clips more (the loop clips without
    the tone), that smallest, with ``clean`` False (the table marks it).
    """
    for s in REFERENCE_SCALES:
        r = episode(loop_name, frequency, s, seed, frames, bare)
        if r["limited"] <= REFERENCE_CLIPPING and not r["left_sensor"]:
            break
    clean = r["limited"] <= REFERENCE_CLIPPING and not r["left_sensor"]
    return {**r, "relative": s, "per_amplitude": r["rms_px"] / s, "clean": bool(clean)}


def _task(kind: str, loop_name: str, frequency: float, relative: float, seed: int, frames: int, bare: bool) -> dict:
    if kind == "reference":
        return reference(loop_name, frequency, seed, frames, bare)
    return episode(loop_name, frequency, relative, seed, frames, bare)


def table(tones, amplitudes, seeds, loops, frames: int = 12, n_jobs: int = 1, bare: bool = False) -> dict:
    """Every episode and reference; per (loop, tone, amplitude) the ratios over the seeds.

    Returns:
        ``{"rows": [...], "episodes": {...}, "references": {...}}``; each row has ``loop``,
        ``tone_hz``, ``relative``, ``worst_ratio``, ``median_ratio``, ``worst_seed``,
        ``worst_limited``, ``left``, ``mean_px`` and ``clean_references`` (whether every
        seed's reference clipped at most :data:`REFERENCE_CLIPPING` of its actions).
    """
    ref_tasks = [("reference", c, f, 0.0, s, frames, bare) for c in loops for f in tones for s in seeds]
    ep_tasks = [("episode", c, f, r, s, frames, bare) for c in loops for f in tones for r in amplitudes for s in seeds]
    results = run_tasks(_task, ref_tasks + ep_tasks, n_jobs=n_jobs)
    refs = {t[1:3] + (t[4],): r for t, r in zip(ref_tasks, results[:len(ref_tasks)])}
    eps = {t[1:5]: r for t, r in zip(ep_tasks, results[len(ref_tasks):])}
    rows = []
    for c in loops:
        for f in tones:
            for r in amplitudes:
                ratio = np.array([(eps[c, f, r, s]["rms_px"] / r) / refs[c, f, s]["per_amplitude"] for s in seeds])
                worst = int(np.argmax(ratio))
                rows.append({"loop": c, "tone_hz": f, "relative": r, "worst_ratio": float(ratio[worst]),
                             "clean_references": all(refs[c, f, s]["clean"] for s in seeds),
                             "median_ratio": float(np.median(ratio)), "worst_seed": int(seeds[worst]),
                             "worst_limited": eps[c, f, r, seeds[worst]]["limited"],
                             "left": sum(eps[c, f, r, s]["left_sensor"] for s in seeds),
                             "mean_px": float(np.mean([eps[c, f, r, s]["rms_px"] for s in seeds]))})
    return {"rows": rows,
            "episodes": {"|".join(map(str, k)): v for k, v in eps.items()},
            "references": {"|".join(map(str, k)): v for k, v in refs.items()}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tones", default="9,17,23,31,39,47")
    ap.add_argument("--amplitudes", default="0.8,0.9,1.0")
    ap.add_argument("--seeds", type=int, default=6)
    ap.add_argument("--loops", default=",".join(LOOPS))
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--json", default=None)
    ap.add_argument("--bare", action="store_true", help="the estimator loops without their default supervisor")
    args = ap.parse_args(argv)
    try:
        tones = [float(v) for v in args.tones.split(",")]
        amplitudes = [float(v) for v in args.amplitudes.split(",")]
    except ValueError as exc:
        ap.error(f"--tones/--amplitudes: {exc}")
    loops = args.loops.split(",")
    bad = [c for c in loops if c not in LOOPS]
    if bad or args.seeds < 1 or args.frames <= STEADY_FROM_FRAME or args.jobs < 1:
        ap.error(f"unknown loops {bad}, or --seeds < 1, --frames <= {STEADY_FROM_FRAME} or --jobs < 1")
    if not all(0 < f < 500 for f in tones) or not all(0 < r <= 4 for r in amplitudes):
        ap.error("--tones must be in (0, 500) Hz and --amplitudes in (0, 4] of full scale")
    t0 = time.time()
    out = table(tones, amplitudes, list(range(args.seeds)), loops, args.frames, args.jobs, args.bare)
    print(f"{'loop':11s}{'tone Hz':>8s}{'of FS':>7s}{'mean px':>9s}{'worst x':>9s}{'median x':>9s}"
          f"{'seed':>6s}{'at limit':>9s}{'left':>5s}")
    for row in out["rows"]:
        flag = ("  FAIL" if row["worst_ratio"] > WITHIN or row["left"] else "") + (
            "" if row["clean_references"] else "  (a reference clips)")
        print(f"{row['loop']:11s}{row['tone_hz']:8g}{row['relative']:7.2f}{row['mean_px']:9.3f}"
              f"{row['worst_ratio']:9.2f}{row['median_ratio']:9.2f}{row['worst_seed']:6d}"
              f"{row['worst_limited']:9.2f}{row['left']:5d}{flag}")
    print(f"({args.seeds} seeds, {args.frames} frames, {time.time() - t0:.0f} s)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
