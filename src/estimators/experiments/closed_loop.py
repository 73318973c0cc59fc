"""``blur-env control``: closed-loop pointing per controller and disturbance scenario.

The scenarios (``none``, ``vibration``, ``drift``, ``band_limited``) and their disturbance
models are :mod:`~estimators.experiments.scenarios`'s.

| controller   | what                                                                               |
|--------------|------------------------------------------------------------------------------------|
| `zero`       | no control                                                                         |
| `oracle_lqr` | the fast-rate LQR on the true state: a bound for linear state feedback (not for the |
|              | `_d` loops, which cancel the disturbance through the input)                        |
| `ibe_lqr`    | the LQR on ``FastStateObservation(env, IBE.from_env(env))``                        |
| `ekf_lqr`    | the LQR on the moment EKF's (MBE2's) fast-rate state                               |
| `mbe1_lqr`   | the LQR on MBE1's                                                                  |
| `ibe_lqr_d`  | the LQR on the IBE given the scenario's disturbance model (``MODELS``), which      |
|              | cancels the estimated disturbance; where the model has tones, their frequencies    |
|              | are fitted too (``TRACKED_FREQUENCY_STD`` over a window of ``TRACKING_HORIZON``)    |
| `ekf_lqr_d`  | the same on the moment EKF                                                         |
| `frame_rate` | the tuned camera loop (``FrameRatePolicy``: an integrator with lead and notches at |
|              | the scenario's tones' aliases, 45 degree / 6 dB margins) on the frame centroid     |
| `integrator` | the plain camera loop: an integrator of gain 0.2 per frame on the centroid         |
| `ekf_classical` | the same classical design at the fast rate on the moment EKF's estimated output |
|              | (``FastClassicalPolicy``; the EKF given the scenario's disturbance model)          |

Each (scenario, controller, seed) is one episode of ``TipTiltMirror-v0`` (30 frames, the
seed's initial ringing): its RMS pointing error ``sqrt(mean ||y - y_ref||^2)`` in px over
the whole episode and from frame 3 on, its RMS normalized action (the effort), and whether
the spot left the sensor. The plain estimators predict the mirror undisturbed between
frames; the ``_d`` ones know the disturbance's structure (the tones' frequencies, a bias,
a band), not its amplitudes or phases, and estimate it with the state.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Sequence

import gymnasium as gym
import numpy as np

import blur_env
from blur_env.errors import InvalidValueError

from ..control import FastClassicalPolicy, FrameRatePolicy, IntegratorPolicy, LQRPolicy, OracleLQR, ZeroPolicy
from ..control.supervisor import Supervisor
from ..core.disturbance_model import MAX_PHASE_CYCLES, DisturbanceModel
from ..ibe.estimator import IBE
from ..moments.ekf import MomentEKF
from ..moments.mbe import MBE1
from .episode import setup_dict
from .parallel import run_tasks
from .runner import check_names
from .scenarios import MODELS, SCENARIOS

# SCENARIOS and MODELS are estimators.experiments.scenarios' (this module only reads them)
__all__ = ["CONTROLLERS", "control_benchmark", "control_table", "make_policy", "run_loop", "tracking_ibe"]

CONTROLLERS = ("zero", "oracle_lqr", "ibe_lqr", "ekf_lqr", "mbe1_lqr", "frame_rate", "ibe_lqr_d", "ekf_lqr_d",
               "integrator", "ekf_classical")
STEADY_FROM_FRAME = 3
#: ``ibe_lqr_d``'s prior on its tones' frequencies (a fraction of each, one sigma) where the
#: scenario's model leaves them exact: no mount's vibration is known to 0.1 %, and a loop on a
#: tone 0.25 % off its model's frequency was worse than no control. The frequencies are fitted
#: over a window of :data:`TRACKING_HORIZON` frames (one frame does not hold a tone's phase);
#: measured on the scenarios' exact tones and on tones 2-3 % off (docs/control.md, "Tones off
#: the model").
TRACKED_FREQUENCY_STD = 0.03
#: the IBE's window (frames) when it fits the tones' frequencies
TRACKING_HORIZON = 3


def make_policy(name: str, env: gym.Env, model: DisturbanceModel | None = None, policy_dir: str | None = None):
    """The controller ``name`` (a key of :data:`CONTROLLERS`, or ``"policy"``: the agent saved
    in ``policy_dir`` by ``blur-env train``) for ``env``; the ``_d`` ones' estimators get the
    disturbance ``model``."""
    if name == "policy":
        from .agents import TrainedPolicy

        return TrainedPolicy(env, policy_dir)
    if name == "zero":
        return ZeroPolicy(env)
    if name == "oracle_lqr":
        return OracleLQR(env)
    if name == "frame_rate":
        return FrameRatePolicy(env, model)
    if name == "integrator":
        return IntegratorPolicy(env)
    if name == "ekf_classical":
        # the estimator loops run under the supervisor (estimators.control.supervisor): it
        # backs a loop off when its frames say it makes the pointing worse
        return Supervisor(FastClassicalPolicy(env, MomentEKF.from_env(env, order=2, disturbance=model), name=name),
                          env)
    estimators = {
        "ibe_lqr": lambda: IBE.from_env(env),
        "ekf_lqr": lambda: MomentEKF.from_env(env, order=2),
        "mbe1_lqr": lambda: MBE1.from_env(env),
        "ibe_lqr_d": lambda: tracking_ibe(env, model),
        "ekf_lqr_d": lambda: MomentEKF.from_env(env, order=2, disturbance=model),
    }
    if name in estimators:
        return Supervisor(LQRPolicy(env, estimators[name](), name=name), env)
    raise InvalidValueError(f"controllers: unknown controller {name!r}; known: {', '.join(CONTROLLERS)}", "controllers")


def tracking_ibe(env: gym.Env, model: DisturbanceModel | None) -> IBE:
    """``ibe_lqr_d``'s IBE: given ``model``, and where it has tones whose frequencies it takes
    as exact (``frequency_std`` None), with a prior of :data:`TRACKED_FREQUENCY_STD` on them,
    fitted over a window of :data:`TRACKING_HORIZON` frames."""
    if model is None or not model.frequencies or model.frequency_std is not None:
        return IBE.from_env(env, disturbance=model)
    # within what the frames resolve: a one-sigma phase step of at most MAX_PHASE_CYCLES per
    # frame period (3 % holds tones up to 41.7 Hz at 400 ms frames; a faster one narrows it)
    timing = env.unwrapped.timing
    period = timing.tf * timing.frame_steps
    std = min(TRACKED_FREQUENCY_STD, MAX_PHASE_CYCLES / (max(model.frequencies) * period))
    tracked = dataclasses.replace(model, frequency_std=std)
    return IBE.from_env(env, disturbance=tracked, horizon=TRACKING_HORIZON)


def run_episode(policy, env: gym.Env, seed: int) -> dict:
    """One episode of ``policy`` on ``env`` (reset with ``seed``), through ``policy.wrap``.

    Returns:
        ``errors`` (the squared pointing error per fast step, px^2, summed over the axes),
        ``actions`` (steps, axes: the normalized actions), ``left_sensor`` (the episode ended
        on the spot leaving) and ``start`` (the first fast step of frame 3, where the steady
        figures start).
    """
    loop = policy.wrap(env)
    policy.reset()
    obs, info = loop.reset(seed=seed)
    base = env.unwrapped
    ref = np.asarray(base.reference, float)
    errors, actions = [], []
    terminated = truncated = False
    while not (terminated or truncated):
        action, _ = policy.predict(obs)
        obs, _, terminated, truncated, info = loop.step(action)
        errors.append(float(np.sum((np.asarray(info["output"], float) - ref) ** 2)))
        actions.append(np.asarray(action, float))
    loop.close()
    return {"errors": np.asarray(errors), "actions": np.asarray(actions).reshape(len(actions), -1),
            "left_sensor": bool(terminated), "start": base.timing.frame_start(STEADY_FROM_FRAME)}


def run_loop(controller: str, scenario: str, seed: int, env_kwargs: dict, policy_dir: str | None = None) -> dict:
    """One closed-loop episode.

    Returns:
        ``rms_px`` (whole episode), ``rms_px_steady`` (from frame 3 on; None if the episode
        ended before), ``effort`` (RMS normalized action), ``left_sensor`` and ``steps``.
    """
    env = gym.make("TipTiltMirror-v0", **{**env_kwargs, "disturbance": SCENARIOS[scenario]})
    ep = run_episode(make_policy(controller, env, MODELS[scenario], policy_dir), env, seed)
    e, start = ep["errors"], ep["start"]
    effort = [float(np.sum(a ** 2)) for a in ep["actions"]]
    return {
        "rms_px": float(np.sqrt(e.mean())),
        "rms_px_steady": float(np.sqrt(e[start:].mean())) if len(e) > start else None,
        "effort": float(np.sqrt(np.mean(effort))),
        "left_sensor": ep["left_sensor"],
        "steps": len(e),
    }


def control_benchmark(
    scenarios: Iterable[str] = tuple(SCENARIOS),
    controllers: Iterable[str] = CONTROLLERS,
    seeds: int | Sequence[int] = 3,
    env_kwargs: dict | None = None,
    *,
    n_jobs: int | None = None,
    scheduler: str | None = None,
    progress: bool = False,
    policy: str | None = None,
) -> dict:
    """Every (scenario, controller, seed) episode; the means over seeds. ``policy``: a
    ``blur-env train`` directory, evaluated as the controller ``"policy"`` beside the others.

    Returns:
        ``{"config": {...}, "scenarios": {scenario: {controller: {"rms_px", "rms_px_std",
        "rms_px_steady", "rms_px_steady_std", "effort", "left_sensor" (episodes that left),
        "seeds", and per seed, in the order of ``config["seeds"]``: "rms_px_seeds",
        "rms_px_steady_seeds" (None: the episode ended before frame 3),
        "left_sensor_seeds"}}}}`` (the per-seed values are for the figure).

    Raises:
        ValueError: an unknown scenario or controller, no seed or a negative one.
    """
    scenarios = check_names(scenarios, SCENARIOS, "scenarios", "scenario")
    controllers = check_names(controllers, CONTROLLERS, "controllers", "controller")
    if policy is not None:
        if not os.path.isfile(os.path.join(policy if os.path.isdir(policy) else os.path.dirname(policy),
                                           "config.json")):
            raise InvalidValueError(
                f"policy: {policy!r} is not a blur-env train directory (no config.json beside model.zip)", "policy")
        controllers = [*controllers, "policy"]
    seed_list = list(range(int(seeds))) if np.isscalar(seeds) else [int(s) for s in seeds]
    if not seed_list or min(seed_list) < 0:
        raise InvalidValueError(f"seeds: need at least one seed, all >= 0, got {seeds!r}", "seeds")
    env_kwargs = {} if env_kwargs is None else dict(env_kwargs)
    tasks = [(c, sc, s, env_kwargs, policy) for sc in scenarios for c in controllers for s in seed_list]
    results = run_tasks(run_loop, tasks, n_jobs, scheduler, progress, desc="control")
    table: dict = {}
    it = iter(results)
    for sc in scenarios:
        table[sc] = {}
        for c in controllers:
            runs = [next(it) for _ in seed_list]
            rms = np.array([r["rms_px"] for r in runs])
            table[sc][c] = {
                "rms_px": float(rms.mean()),
                "rms_px_std": float(rms.std()),
                "rms_px_steady": _mean_or_none([r["rms_px_steady"] for r in runs]),
                "rms_px_steady_std": _std_or_none([r["rms_px_steady"] for r in runs]),
                "effort": float(np.mean([r["effort"] for r in runs])),
                "left_sensor": int(sum(r["left_sensor"] for r in runs)),
                "seeds": len(runs),
                "rms_px_seeds": rms.tolist(),
                "rms_px_steady_seeds": [r["rms_px_steady"] for r in runs],
                "left_sensor_seeds": [bool(r["left_sensor"]) for r in runs],
            }
    config = {
        "blur_env_version": blur_env.__version__,
        "setup": setup_dict(env_kwargs),
        "seeds": seed_list,
        "scenarios": {sc: repr(SCENARIOS[sc]) for sc in scenarios},
        "controllers": list(controllers),
        "disturbance_models": {sc: repr(MODELS[sc]) for sc in scenarios},
        "steady_state_from_frame": STEADY_FROM_FRAME,
    }
    return {"config": config, "scenarios": table}


def _finite(values: list[float | None]) -> np.ndarray:
    v = np.array([np.nan if x is None else x for x in values], dtype=float)
    return v[np.isfinite(v)]


def _mean_or_none(values: list[float | None]) -> float | None:
    """The mean of the finite values; None (JSON null) when no episode reached frame 3."""
    v = _finite(values)
    return float(v.mean()) if len(v) else None


def _std_or_none(values: list[float | None]) -> float | None:
    """The standard deviation of the finite values; None when no episode reached frame 3."""
    v = _finite(values)
    return float(v.std()) if len(v) else None


def control_table(result: dict) -> str:
    """The printed table: RMS pointing error (whole episode, from frame 3) and effort."""
    lines = [f"closed loop: RMS pointing error (px) and RMS normalized action, mean over "
             f"{len(result['config']['seeds'])} seeds; 'left': episodes whose spot left the sensor"]
    lines.append(f"{'scenario':14s}{'controller':12s}{'rms px':>10s}{'+- std':>9s}{'from f3':>10s}"
                 f"{'effort':>9s}{'left':>6s}")
    for sc, rows in result["scenarios"].items():
        for c, r in rows.items():
            steady = "-" if r["rms_px_steady"] is None else f"{r['rms_px_steady']:.2f}"
            lines.append(f"{sc:14s}{c:12s}{r['rms_px']:>10.2f}{r['rms_px_std']:>9.2f}{steady:>10s}"
                         f"{r['effort']:>9.3f}{r['left_sensor']:>6d}")
    for sc, rows in result["scenarios"].items():
        # a disturbance that carries the uncontrolled spot off the sensor does not fit this
        # world (a registered scenario on a smaller sensor): say so, or every loop looks broken
        zero = rows.get("zero")
        if zero is not None and zero["left_sensor"]:
            lines.append(f"warning: with no control the spot left the sensor in {sc!r} on {zero['left_sensor']} of "
                         f"{zero['seeds']} seeds: this scenario's disturbance does not fit this world's sensor")
    return "\n".join(lines)
