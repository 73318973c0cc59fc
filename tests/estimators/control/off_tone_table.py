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
``--controllers zero,ibe_lqr_d,ekf_lqr_d,ibe_lqr_d@0.03,ibe_lqr_d#3`` (``NAME@F``: the loop on
the scene's model with ``frequency_std=F``; ``ibe_lqr_d#K``: its IBE on the scene's model as
it is (exact frequencies) with a window of ``horizon=K`` frames; both may be combined,
``ibe_lqr_d@0.03#3``: with ``K >= 3`` the IBE fits the frequencies over its window,
``IBE._profile_tones``; a bare ``ibe_lqr_d`` is ``make_policy``'s loop, the same as
``ibe_lqr_d#1`` on these scenes), ``--frequency-std F`` (every
model's prior; default: the model's default), ``--per-seed`` (each seed's ratio to no control),
``--json PATH`` (the per-seed results). Columns: the mean RMS, the mean and the worst ratio to
no control over the seeds, the worst seed, the episodes that left the sensor.

Two measurements beside the table (what bounds the loop on tones off its model):

- ``--trace SCENE:SEED[:CONTROLLER]`` prints per frame the RMS pointing error and, per tone,
  the phase error (rad) and the amplitude ratio of the loop's disturbance estimate against the
  world's tone, averaged over the frame period (:func:`trace`);
- ``--information`` prints the Cramer-Rao bound of each tone's phase from K = 1, 2, 3, 5 frames
  of the registered vibration while the loop cancels it up to a leftover fraction
  (:func:`phase_information`): what any estimator could know of the phases from the frames.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import gymnasium as gym
import numpy as np

from blur_env.disturbance import SweptVibration, Vibration
from estimators.control import LQRPolicy
from estimators.control.supervisor import Supervisor
from estimators.core.disturbance_model import DisturbanceModel
from estimators.core.streak import cramer_rao_bound
from estimators.experiments.closed_loop import make_policy, run_episode
from estimators.ibe.estimator import IBE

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
    # tone pairs whose measured direction does not rotate from frame to frame (5 and 10 Hz:
    # 2 and 4 cycles per 400 ms frame), and others of the registered amplitudes
    "5_10Hz+2.5%": _scene((5.0, 10.0), _off((5.0, 10.0), (0.025, 0.025))),
    "5_10Hz-2%_+3%": _scene((5.0, 10.0), _off((5.0, 10.0), (-0.02, 0.03))),
    "8_17Hz-2.5%": _scene((8.0, 17.0), _off((8.0, 17.0), (-0.025, -0.025))),
    "0.8x_5-2.2%_12+2.7%": _scene(F0, _off(F0, (-0.022, 0.027)), amps=(20.8, 93.6)),
    "1.2x_5+2.6%_12-2.3%": _scene(F0, _off(F0, (0.026, -0.023)), amps=(31.2, 140.4)),
}
#: the loops (``make_policy`` names); ``NAME@F`` is the loop on the scene's model with
#: ``frequency_std=F`` (e.g. ``ibe_lqr_d@0.03``: the opt-in frequency tracking)
CONTROLLERS = ("zero", "ibe_lqr_d", "ekf_lqr_d")


def _controller(spec: str) -> tuple[str, dict, int]:
    """``NAME``, ``NAME@F``, ``NAME#K`` or ``NAME@F#K``: the ``make_policy`` name, the model's
    overrides and the IBE's horizon (0: ``make_policy``'s own loop)."""
    spec, _, horizon = spec.partition("#")
    name, _, std = spec.partition("@")
    if name not in ("zero", "ibe_lqr_d", "ekf_lqr_d") or (horizon and (name != "ibe_lqr_d" or not horizon.isdigit()
                                                                         or int(horizon) < 1)):
        raise ValueError(f"unknown controller {spec!r}")
    return name, ({} if not std else {"frequency_std": float(std)}), int(horizon or 0)


def policy_for(controller: str, env, model: DisturbanceModel, horizon: int = 0):
    """``make_policy``'s loop; ``horizon`` >= 1: the ``ibe_lqr_d`` loop (the same supervisor
    and LQR) on an IBE of the scene's model as it is that fits a window of ``horizon`` frames
    (``ibe_lqr_d#1``: one frame, the model's frequencies exact unless ``@F``)."""
    if horizon == 0:
        return make_policy(controller, env, model)
    return Supervisor(LQRPolicy(env, IBE.from_env(env, disturbance=model, horizon=horizon), name=controller), env)


def episode(controller: str, world, model: DisturbanceModel, seed: int, horizon: int = 0) -> dict:
    """One closed-loop episode (as ``blur-env control``'s ``run_loop``) on ``world``."""
    env = gym.make("TipTiltMirror-v0", disturbance=world)
    policy = policy_for(controller, env, model, horizon)
    ep = run_episode(policy, env, seed)
    e, start = ep["errors"], ep["start"]
    steady = float(np.sqrt(e[start:].mean())) if len(e) > start else float("inf")
    return {"rms_px_steady": steady, "left_sensor": ep["left_sensor"]}


def _tone_phasors(world, phases: np.ndarray, t: np.ndarray) -> np.ndarray:
    """The world's tones as the model's (in phase, quadrature) pairs read as complex numbers
    ``I - i Q`` at times ``t`` (steps,): ``a sin(theta) = a cos(theta - pi/2)``, (steps, tones, axes)."""
    f, a = np.asarray(world.frequencies), np.asarray(world.amplitudes)
    sweeps = np.asarray(getattr(world, "sweeps", np.zeros_like(f)))
    theta = 2 * np.pi * (t[:, None] * f + 0.5 * t[:, None] ** 2 * sweeps)[:, :, None] + phases[None] - np.pi / 2
    return a[None, :, None] * np.exp(1j * theta)


def trace(controller: str, world, model: DisturbanceModel, seed: int, horizon: int = 0) -> list[dict]:
    """Per frame period of one episode: the RMS pointing error (px) and, per axis and tone,
    the disturbance estimate's phase error (rad, the estimate's phase less the world's) and
    amplitude ratio, ``angle / abs`` of the frame period's mean of ``estimate / world``
    (the fast-rate estimate the loop cancels, ``FastStateObservation``'s ``disturbance``).
    Reads the world's drawn phases from the env (its disturbance state): a diagnostic.

    Args:
        controller: ``ibe_lqr_d`` or ``ekf_lqr_d`` (a loop with a disturbance estimate).
        world: the world's :class:`~blur_env.disturbance.Vibration` (or swept one).
        model: the loop's disturbance model (its tones in the world's order).
        seed: the episode's seed.
        horizon: the IBE's window (``policy_for``).

    Returns:
        One dict per frame period: ``frame``, ``rms_px``, ``phase_error`` and
        ``amplitude_ratio`` (axes x tones lists; NaN before the estimate's first full period)
        and ``frequencies`` (the estimator's tracked ones, or None).
    """
    env = gym.make("TipTiltMirror-v0", disturbance=world)
    policy = policy_for(controller, env, model, horizon)
    loop = policy.wrap(env)
    policy.reset()
    obs, _ = loop.reset(seed=seed)
    base = env.unwrapped
    phases = np.asarray(base._dist_state["phases"], float)  # (tones, axes), drawn at reset
    tf, N, tones = base.timing.tf, base.timing.frame_steps, len(world.frequencies)
    ref = np.asarray(base.reference, float)
    errors, ratios, rows = [], [], []
    done, k = False, 0
    while not done:
        action, _ = policy.predict(obs)
        obs, _, terminated, truncated, info = loop.step(action)
        done, k = terminated or truncated, k + 1
        errors.append(float(np.sum((np.asarray(info["output"], float) - ref) ** 2)))
        if isinstance(obs, dict) and "disturbance" in obs:
            d = np.asarray(obs["disturbance"], float).reshape(base.axes, -1)
            estimate = (d[:, 0:2 * tones:2] - 1j * d[:, 1:2 * tones:2]).T  # (tones, axes)
            ratios.append(estimate / _tone_phasors(world, phases, np.array([k * tf]))[0])
        if k % N == 0:
            r = np.mean(ratios[-N:], axis=0) if len(ratios) >= N else np.full((tones, base.axes), np.nan)
            rows.append({"frame": k // N, "rms_px": float(np.sqrt(np.mean(errors[-N:]))),
                         "phase_error": np.angle(r).T.tolist(), "amplitude_ratio": np.abs(r).T.tolist(),
                         "frequencies": None if getattr(policy.policy.estimator, "tone_frequencies", None) is None
                         else policy.policy.estimator.tone_frequencies.tolist()})
    loop.close()
    return rows


def phase_information(frames: int, leftover: float, seed: int = 0, frequencies=F0, amplitudes=A0) -> np.ndarray:
    """The Cramer-Rao bound (rad, one sigma) of each tone's phase from ``frames`` frames of
    ``TipTiltMirror-v0`` (its camera, the disturbance-aware IBE's model) while the input
    cancels the tones up to ``leftover`` of them, ``u = -(1 - leftover) w``, the mirror at rest
    at the first frame's start and the tones' phases drawn from ``seed``:
    ``sqrt(tau^T CRB tau) / a^2`` with ``tau = (Q, -I)`` the tone's phase direction
    (:func:`~estimators.core.streak.cramer_rao_bound` of the first frame's start state).

    Returns:
        (tones,) the bound per tone; inf where the frames leave a direction unseen.
    """
    env = gym.make("TipTiltMirror-v0")
    est = IBE.from_env(env, disturbance=DisturbanceModel(frequencies=tuple(frequencies)))
    lf, N, tf = est.lifted, est.timing.frame_steps, est.timing.tf
    f, a = np.asarray(frequencies, float), np.asarray(amplitudes, float)
    phi = np.random.default_rng(seed).uniform(0.0, 2 * np.pi, len(f))
    theta = np.zeros(lf.nx)
    idx = est.disturbance_index
    theta[idx[0::2]], theta[idx[1::2]] = a * np.cos(phi), -a * np.sin(phi)
    t = np.arange(frames * N) * tf
    w = (a[:, None] * np.cos(2 * np.pi * f[:, None] * t + phi[:, None])).sum(axis=0)
    try:
        crb = cramer_rao_bound(lf, est.camera, theta, (-(1.0 - leftover) * w).reshape(frames, N, 1))
    except ValueError:  # a direction the frames do not see at all
        return np.full(len(f), np.inf)
    out = np.empty(len(f))
    for m in range(len(f)):
        tau = np.zeros(lf.nx)
        tau[idx[2 * m]], tau[idx[2 * m + 1]] = theta[idx[2 * m + 1]], -theta[idx[2 * m]]
        var = float(tau @ crb @ tau)
        out[m] = np.sqrt(var) / a[m] ** 2 if var >= 0 else np.inf
    return out


def _print_trace(spec: str, frequency_std) -> None:
    scene, seed, *ctrl = spec.split(":")
    name, kw, horizon = _controller(ctrl[0] if ctrl else "ibe_lqr_d")
    std = kw.get("frequency_std", frequency_std)
    world, f = SCENES[scene]
    model = DisturbanceModel(frequencies=f, **({} if std is None else {"frequency_std": std}))
    for row in trace(name, world, model, int(seed), horizon):
        freqs = "" if row["frequencies"] is None else f"  f {np.round(row['frequencies'], 3).tolist()}"
        print(f"frame {row['frame']:3d}  rms {row['rms_px']:7.1f} px  phase error "
              f"{np.round(row['phase_error'], 2).tolist()}  amplitude {np.round(row['amplitude_ratio'], 2).tolist()}"
              f"{freqs}", flush=True)


def _print_information(seeds: int) -> None:
    print("Cramer-Rao bound of each tone's phase (rad; min-max over the drawn phases) while the loop cancels the "
          "registered tones up to a leftover fraction")
    for leftover in (0.0, 0.1, 0.3, 1.0):
        for frames in (1, 2, 3, 5):
            b = np.array([phase_information(frames, leftover, s) for s in range(seeds)])
            cells = "  ".join(f"{fi:g} Hz {b[:, m].min():9.3g} - {b[:, m].max():9.3g}" for m, fi in enumerate(F0))
            print(f"leftover {leftover:4.2f}  {frames} frames:  {cells}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=12)
    ap.add_argument("--scenes", default=",".join(SCENES))
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--frequency-std", type=float, default=None)
    ap.add_argument("--json", default=None)
    ap.add_argument("--per-seed", action="store_true")
    ap.add_argument("--trace", default=None, metavar="SCENE:SEED[:CONTROLLER]")
    ap.add_argument("--information", action="store_true")
    args = ap.parse_args(argv)
    if args.information:
        _print_information(max(args.seeds, 1))
        return 0
    if args.trace is not None:
        parts = args.trace.split(":")
        try:
            if len(parts) not in (2, 3) or parts[0] not in SCENES or not parts[1].isdigit():
                raise ValueError(args.trace)
            if len(parts) == 3:
                _controller(parts[2])
        except ValueError:
            ap.error(f"--trace must be SCENE:SEED[:CONTROLLER] with a known scene and controller, got {args.trace!r}")
        _print_trace(args.trace, args.frequency_std)
        return 0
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
    print(f"{'scene':21s}{'controller':17s}{'mean px':>9s}{'mean x0':>9s}{'worst x0':>10s}{'seed':>5s}{'left':>6s}",
          flush=True)
    for name in scenes:
        world, f = SCENES[name]
        base = {} if args.frequency_std is None else {"frequency_std": args.frequency_std}
        res = {}
        for c in controllers:
            ctrl, kw, horizon = _controller(c)
            model = DisturbanceModel(frequencies=f, **{**base, **kw})
            res[c] = [episode(ctrl, world, model, s, horizon) for s in range(args.seeds)]
        zero = np.array([r["rms_px_steady"] for r in res["zero"]])
        out[name] = res
        for c in controllers:
            rms = np.array([r["rms_px_steady"] for r in res[c]])
            ratio = rms / zero
            left = sum(r["left_sensor"] for r in res[c])
            print(f"{name:21s}{c:17s}{rms.mean():9.2f}{ratio.mean():9.3f}{ratio.max():10.3f}{int(np.argmax(ratio)):5d}"
                  f"{left:6d}", flush=True)
            if args.per_seed:
                print(f"{'':38s}per seed x0: {' '.join(f'{r:.3f}' for r in ratio)}", flush=True)
        if args.json:  # after each scene: a long run stopped early keeps what it measured
            with open(args.json, "w") as fh:
                json.dump(out, fh, indent=1)
    print(f"({args.seeds} seeds, {time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
