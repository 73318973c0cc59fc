"""``blur-env train``: a stable-baselines3 agent on an estimator's fast-rate state.

The agent sees ``FastStateObservation(env, MomentEKF.from_env(env, order=2))`` by default
(the estimator's fast-rate state; with a disturbance model for the scenario, its
disturbance estimate too; ``estimator="ibe"`` or ``"mbe1"`` for the others), acts every
``control_steps`` fast steps (default 10: 1200 decisions per 12 s episode), on
``n_envs`` copies (default 16) with ``VecNormalize`` (observations and rewards): for ``n_envs > 1`` one
batch (:func:`make_training_vec_env`, the batched env and wrapper through
:class:`blur_env.sb3.SB3VecEnvAdapter`), for one env SB3's ``DummyVecEnv``.
``gamma = 0.99`` at 10 ms per decision looks 1 s ahead, three of the mirror's 0.31 s
oscillations. PPO's settings are :func:`algo_settings`: above all a small initial
action spread, without which the default budget learns nothing. A ``{"plant",
"disturbance"}`` observation is flattened for SB3's plain MLP policy. The run directory
holds ``model.zip``, ``vecnormalize.pkl`` (the normalization statistics), ``config.json``
(what :class:`TrainedPolicy` needs to rebuild the observation) and TensorBoard logs under
``tb/``.

``defaults=True`` trains SB3's algorithm with SB3's default hyperparameters on the scenario's
registered state id (:data:`STATE_IDS`, ``estimators.wrappers.registration``) instead.
:func:`train_seeds` (``blur-env train --seeds K``) trains K seeds and scores each kept agent
beside no control and the tuned camera loop on held-out seeds (:data:`HELD_OUT_SEED` on), with
the mean, the interquartile mean and stratified-bootstrap intervals across training seeds
(:mod:`~estimators.experiments.aggregate`) and a learning curve (:func:`learning_curve_figure`);
:func:`evaluate_runs` does the scoring alone, for any run directories, those
:func:`import_zoo_run` makes of RL Zoo runs (examples/zoo/*.yml) too.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence

import gymnasium as gym
import numpy as np

import blur_env
from blur_env.errors import InvalidValueError
from blur_env.files import atomic_write_text

from .agents import (
    ALGOS,
    DEFAULT_CONTROL_STEPS,
    DEFAULT_ESTIMATOR,
    DEFAULT_GAMMA,
    DEFAULT_N_ENVS,
    SCENARIO_TASKS,
    STATE_IDS,
    TRAIN_ESTIMATORS,
    ZOO_ALGOS,
    TrainedPolicy,
    action_fraction,
    estimator_observation,
    make_estimator,
    make_training_env,
    make_training_vec_env,
    state_id,
    state_observation,
)
from .aggregate import DEFAULT_REPS
from .runner import check_names
from .scenarios import SCENARIOS

__all__ = ["ALGOS", "BASELINES", "DEFAULT_ESTIMATOR", "DEFAULT_N_ENVS", "HELD_OUT_SEED", "SCENARIO_TASKS",
           "STATE_IDS", "ZOO_ALGOS", "TrainedPolicy", "action_fraction", "algo_settings", "estimator_observation",
           "evaluate_runs", "import_zoo_run", "learning_curve_figure", "make_estimator", "make_training_env",
           "make_training_vec_env", "state_id", "state_observation", "train", "train_seeds", "train_table"]


def algo_settings(algo: str, n_envs: int, steps: int) -> dict:
    """The SB3 hyperparameters ``train`` uses (beside ``gamma`` and the seed): for PPO,
    rollouts of 1024 agent steps over the envs, a constant learning rate of 1e-3 (one
    falling linearly to zero spoiled the default budget; that longer runs drift away from
    what they found is met by keeping the best evaluated agent, :func:`train`), and an initial
    action spread of ``exp(-2) = 0.14`` of full scale (SB3's 1.0 shakes the mirror harder
    than the disturbance does and buries the signal); for SAC, a buffer of the whole run."""
    if algo == "ppo":
        return {"n_steps": max(64, 1024 // n_envs), "batch_size": 256, "learning_rate": 1e-3,
                "policy_kwargs": {"log_std_init": -2.0}}
    return {"buffer_size": min(steps, 200_000), "learning_starts": min(1000, steps // 2)}


DEFAULT_STEPS = 40_000  # agent steps: about 20 s on 2 cores (docs/control.md gives the measured time)
DEFAULT_EVAL_EVERY = 10_000  # agent steps between evaluations of the agent being trained


def train(algo: str = "ppo", steps: int = DEFAULT_STEPS, out: str = "train", *, scenario: str = "vibration",
          estimator: str = DEFAULT_ESTIMATOR, n_envs: int | None = None, control_steps: int = DEFAULT_CONTROL_STEPS,
          seed: int = 0, progress: bool = False, max_frames: int = 30,
          eval_every: int | None = DEFAULT_EVAL_EVERY, defaults: bool = False, curve: bool = False) -> dict:
    """Train and save an agent (module docstring).

    With ``eval_every`` (agent steps; None or 0: off) the run directory keeps the agent
    that did best in evaluations every ``eval_every`` steps and at the end (the mean return
    of :data:`~estimators.experiments.keep_best.EVAL_EPISODES` episodes on seeds from
    :data:`~estimators.experiments.keep_best.EVAL_SEED`, apart from the benchmark's),
    not simply the last one; ``config.json`` records them (``evaluations``, ``kept_step``).
    With ``curve`` each evaluation's agent is also scored as ``blur-env control`` scores it
    (RMS px from frame 3, :func:`~estimators.experiments.keep_best.pointing_errors`):
    ``config["curve"]``.

    With ``defaults`` the agent is SB3's algorithm with SB3's default hyperparameters,
    ``PPO("MlpPolicy", env, seed=seed)``, on the scenario's registered state id
    (:data:`STATE_IDS`: the task's env behind the moment EKF, a flat observation of order
    one) on ``n_envs`` envs (default 1, SB3's ``make_vec_env``'s), without normalization (an
    identity ``VecNormalize`` is saved, so every run directory has the same files);
    ``estimator`` and ``control_steps`` are then the id's (``ekf``, 10).

    Returns:
        The run's configuration and ``seconds`` and ``fps`` (agent steps per second), the
        evaluations' time left out (``eval_seconds``).

    Raises:
        ValueError: an unknown algorithm, scenario or estimator; ``defaults`` on a scenario
            without a registered state id.
        ImportError: stable-baselines3 is missing (``pip install 'blur-env[rl]'``).
    """
    (algo,) = check_names([algo], ALGOS, "algo", "algorithm")
    (scenario,) = check_names([scenario], SCENARIOS, "scenario", "scenario")
    (estimator,) = check_names([estimator], TRAIN_ESTIMATORS, "estimator")
    if defaults:
        env_id = state_id(scenario)
        estimator, control_steps = "ekf", DEFAULT_CONTROL_STEPS
    n_envs = (1 if defaults else DEFAULT_N_ENVS) if n_envs is None else int(n_envs)
    import torch
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from .keep_best import KeepBest

    torch.set_num_threads(1)  # a tiny network: more threads only contend with the envs
    def make():
        if defaults:
            return gym.make(env_id, max_frames=max_frames)
        return make_training_env(scenario, estimator, control_steps, max_frames)

    if defaults:  # SB3's defaults: its vec env, no normalization (an identity VecNormalize, saved)
        venv = VecNormalize(make_vec_env(make, n_envs=n_envs, seed=seed), norm_obs=False, norm_reward=False)
    elif n_envs > 1:  # the batched env and wrapper, through the SB3 adapter
        from stable_baselines3.common.vec_env import VecMonitor

        from blur_env.sb3 import SB3VecEnvAdapter

        batch = SB3VecEnvAdapter(make_training_vec_env(scenario, estimator, n_envs, control_steps, max_frames))
        batch.seed(seed)
        batch.action_space.seed(seed)
        venv = VecNormalize(VecMonitor(batch), gamma=DEFAULT_GAMMA)
    else:
        venv = VecNormalize(make_vec_env(make, n_envs=n_envs, seed=seed), gamma=DEFAULT_GAMMA)
    policy = "MlpPolicy"
    os.makedirs(out, exist_ok=True)
    common = {"gamma": DEFAULT_GAMMA, "seed": seed, "verbose": 0, "tensorboard_log": os.path.join(out, "tb")}
    cls = PPO if algo == "ppo" else SAC
    if defaults:
        model = cls(policy, venv, seed=seed, verbose=0, tensorboard_log=os.path.join(out, "tb"))
    else:
        model = cls(policy, venv, **algo_settings(algo, n_envs, steps), **common)
    config = {
        "blur_env_version": blur_env.__version__, "algo": algo, "steps": int(steps), "scenario": scenario,
        "estimator": estimator, "n_envs": int(n_envs), "control_steps": int(control_steps), "seed": int(seed),
        "gamma": float(model.gamma), "max_frames": int(max_frames), "policy": policy,
        "hyperparameters": "sb3_defaults" if defaults else "tuned", "env_id": env_id if defaults else None,
        # a state id's full-scale action is this share of the task's (TrainedPolicy scales by it)
        "action_fraction": action_fraction(scenario) if defaults else [1.0],
    }
    watch = (config, {"max_frames": int(max_frames)}) if curve else None
    keep = KeepBest(out, int(eval_every), make, watch) if eval_every else None
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, progress_bar=progress, callback=keep)
    seconds = time.perf_counter() - t0 - (keep.seconds if keep is not None else 0.0)
    if keep is None:
        model.save(os.path.join(out, "model.zip"))
        venv.save(os.path.join(out, "vecnormalize.pkl"))
    # PPO ends on a whole rollout: the agent steps taken (num_timesteps) may pass ``steps``
    config.update(steps_taken=int(model.num_timesteps), seconds=round(seconds, 2),
                  fps=round(model.num_timesteps / seconds, 1))
    if keep is not None:
        config.update(eval_every=int(eval_every), evaluations=keep.history, kept_step=keep.best_step,
                      eval_seconds=round(keep.seconds, 2))
        if curve:
            config["curve"] = keep.curve_points
    atomic_write_text(os.path.join(out, "config.json"), json.dumps(config, indent=2) + "\n")
    venv.close()
    return config


#: Held-out evaluation seeds start here: apart from the benchmark's (0, 1, ...), the evaluations'
#: during training (keep_best.EVAL_SEED = 1000, ...) and the training envs' first resets (the
#: training seed .. + n_envs - 1).
HELD_OUT_SEED = 2000
DEFAULT_EVAL_SEEDS = 10
BASELINES = ("zero", "frame_rate")  # evaluated on the same seeds as the agents (closed_loop.make_policy)


def _seed_list(seeds: int | Sequence[int], start: int, field: str) -> list[int]:
    """``seeds`` as a list: a count ``K`` is ``start .. start + K - 1``; at least one, all >= 0."""
    out = list(range(start, start + int(seeds))) if np.isscalar(seeds) else [int(s) for s in seeds]
    if not out or min(out) < 0 or len(set(out)) != len(out):
        raise InvalidValueError(f"{field} must be at least one distinct seed, all >= 0, got {seeds!r}", field)
    return out


def train_seeds(algo: str = "ppo", steps: int = DEFAULT_STEPS, out: str = "train", *,
                seeds: int | Sequence[int] = 3, eval_seeds: int | Sequence[int] = DEFAULT_EVAL_SEEDS,
                scenario: str = "vibration", estimator: str = DEFAULT_ESTIMATOR, n_envs: int | None = None,
                control_steps: int = DEFAULT_CONTROL_STEPS, max_frames: int = 30,
                eval_every: int = DEFAULT_EVAL_EVERY, defaults: bool = False, n_jobs: int | None = 1,
                progress: bool = False, reps: int = DEFAULT_REPS, bootstrap_seed: int = 0) -> dict:
    """``K`` training seeds, each agent scored on held-out seeds beside the baselines.

    Each training seed ``s`` is one :func:`train` run in ``out/seed-s`` (its learning curve
    recorded: ``curve=True``). Its kept agent then runs one closed-loop episode per held-out
    seed (:data:`HELD_OUT_SEED` on) through :func:`~estimators.experiments.closed_loop.run_loop`,
    the benchmark's code, as do the baselines (:data:`BASELINES`: no control and the tuned
    camera loop) on the same seeds. The score is the RMS pointing error in px from frame 3 (the
    whole episode where one ended before). Across training seeds
    (:mod:`~estimators.experiments.aggregate`): the mean and the interquartile mean of the
    ``(runs, held-out seeds)`` scores with stratified-bootstrap 95 % intervals, and against each
    baseline the paired differences' mean with its interval; the agents beat a baseline when
    that interval lies below zero and no episode left the sensor. The learning curve is each
    run's evaluations during training (agent steps against RMS px on the evaluation seeds
    ``keep_best.eval_seeds()``), its mean and interval over runs at each step, and the baselines
    on those seeds.

    Args:
        algo: as :func:`train`.
        steps: as :func:`train`.
        scenario: as :func:`train`.
        estimator: as :func:`train`.
        n_envs: as :func:`train`.
        control_steps: as :func:`train`.
        max_frames: as :func:`train`.
        eval_every: as :func:`train` (>= 1: the curve's points).
        defaults: as :func:`train`.
        out: the directory of the runs (``out/seed-s``).
        seeds: the training seeds, or their count ``K`` (seeds 0 .. K-1).
        eval_seeds: the held-out seeds, or their count (from :data:`HELD_OUT_SEED`).
        n_jobs: workers for the evaluation episodes (joblib; None: every core).
        progress: progress bars.
        reps: bootstrap replicates.
        bootstrap_seed: the seed of the bootstrap's ``numpy.random.Generator``.

    Returns:
        ``{"config", "runs": [{"seed", "dir", "kept_step", "seconds", "fps", "held_out":
        {"rms_px", "left_sensor"}}], "baselines": {name: {"held_out", "curve_seeds"}},
        "aggregate": aggregate.summarize(...), "against": {name: aggregate.compare_to_baseline(...)},
        "left_sensor", "beats_baselines", "learning_curve": {"steps", "mean", "ci", "per_run",
        "left_sensor", "baselines"}}``.

    Raises:
        ValueError: as :func:`train`; bad seeds (:class:`~blur_env.errors.InvalidValueError`
            naming ``seeds`` or ``eval_seeds``: none, negative, repeated, or a held-out seed
            among the training evaluations' seeds); ``eval_every`` below 1.
    """
    from .keep_best import eval_seeds as curve_seeds

    train_list = _seed_list(seeds, 0, "seeds")
    held_out = _seed_list(eval_seeds, HELD_OUT_SEED, "eval_seeds")
    if set(held_out) & set(curve_seeds()):
        raise InvalidValueError(f"eval_seeds must be apart from the training evaluations' seeds {curve_seeds()}, "
                                f"got {held_out}", "eval_seeds")
    if int(eval_every) < 1:
        raise InvalidValueError(f"eval_every must be >= 1 (the learning curve's points), got {eval_every!r}",
                                "eval_every")
    if int(max_frames) < 2:  # the tuned camera loop's design needs two frames
        raise InvalidValueError(f"max_frames must be >= 2 (the frame_rate baseline's design), got {max_frames!r}",
                                "max_frames")
    (scenario,) = check_names([scenario], SCENARIOS, "scenario", "scenario")
    t0 = time.perf_counter()
    runs = []
    for s in train_list:
        run_dir = os.path.join(out, f"seed-{s}")
        runs.append(train(algo, steps, run_dir, scenario=scenario, estimator=estimator, n_envs=n_envs,
                          control_steps=control_steps, seed=s, progress=progress, max_frames=max_frames,
                          eval_every=eval_every, defaults=defaults, curve=True))
    dirs = [os.path.join(out, f"seed-{s}") for s in train_list]
    result = evaluate_runs(dirs, scenario, eval_seeds=held_out, max_frames=max_frames,
                           curves=[r["curve"] for r in runs], n_jobs=n_jobs, progress=progress, reps=reps,
                           bootstrap_seed=bootstrap_seed)
    first = runs[0]
    result["config"] = {
        "blur_env_version": blur_env.__version__, "algo": algo, "steps": int(steps), "scenario": scenario,
        "estimator": first["estimator"], "n_envs": first["n_envs"], "control_steps": first["control_steps"],
        "max_frames": int(max_frames), "eval_every": int(eval_every), "hyperparameters": first["hyperparameters"],
        "env_id": first["env_id"], "training_seeds": train_list, **result["config"],
        "seconds": round(time.perf_counter() - t0, 1),
    }
    for run, cfg in zip(result["runs"], runs):
        run.update(seed=cfg["seed"], kept_step=cfg.get("kept_step"), seconds=cfg["seconds"], fps=cfg["fps"],
                   eval_seconds=cfg.get("eval_seconds"))
    return result


def evaluate_runs(run_dirs: Sequence[str], scenario: str, *, eval_seeds: int | Sequence[int] = DEFAULT_EVAL_SEEDS,
                  max_frames: int = 30, curves: list | None = None, n_jobs: int | None = 1, progress: bool = False,
                  reps: int = DEFAULT_REPS, bootstrap_seed: int = 0) -> dict:
    """Agents saved in ``run_dirs`` (``blur-env train``'s directories, or :func:`import_zoo_run`'s)
    scored on held-out seeds beside :data:`BASELINES`, with the statistics across runs
    (:func:`train_seeds` says which).

    Args:
        run_dirs: one directory per training run.
        scenario: the disturbance they are scored on.
        eval_seeds: the held-out seeds, or their count (from :data:`HELD_OUT_SEED`).
        max_frames: frames per episode.
        curves: each run's ``config["curve"]`` (``train(..., curve=True)``), for the learning
            curve; None: none.
        n_jobs: as :func:`train_seeds`.
        progress: as :func:`train_seeds`.
        reps: as :func:`train_seeds`.
        bootstrap_seed: as :func:`train_seeds`.

    Returns:
        ``{"config": {"held_out_seeds", "curve_seeds", "baselines", "score", "reps",
        "bootstrap_seed"}, "runs": [{"dir", "held_out": {"rms_px", "left_sensor"}}],
        "baselines", "aggregate", "against", "left_sensor", "beats_baselines"}`` and with
        ``curves`` ``"learning_curve"``.

    Raises:
        ValueError: no run, an unknown scenario, bad seeds.
    """
    from .aggregate import compare_to_baseline, summarize
    from .closed_loop import STEADY_FROM_FRAME, run_loop
    from .keep_best import eval_seeds as curve_seeds
    from .keep_best import steady_rms
    from .parallel import run_tasks

    if not run_dirs:
        raise InvalidValueError("run_dirs must name at least one run directory, got none", "run_dirs")
    (scenario,) = check_names([scenario], SCENARIOS, "scenario", "scenario")
    held_out = _seed_list(eval_seeds, HELD_OUT_SEED, "eval_seeds")
    env_kwargs = {"max_frames": int(max_frames)}
    extra = curve_seeds() if curves is not None else []
    tasks = [("policy", scenario, e, env_kwargs, d) for d in run_dirs for e in held_out]
    tasks += [(b, scenario, e, env_kwargs, None) for b in BASELINES for e in (*held_out, *extra)]
    episodes = iter(run_tasks(run_loop, tasks, n_jobs, progress=progress, desc="held-out"))

    def scored(count: int) -> dict:
        eps = [next(episodes) for _ in range(count)]
        return {"rms_px": [steady_rms(r) for r in eps], "left_sensor": [bool(r["left_sensor"]) for r in eps]}

    runs = [{"dir": d, "held_out": scored(len(held_out))} for d in run_dirs]
    baselines = {b: {"held_out": scored(len(held_out)), **({"curve_seeds": scored(len(extra))} if extra else {})}
                 for b in BASELINES}
    rng = np.random.default_rng(bootstrap_seed)
    scores = np.array([r["held_out"]["rms_px"] for r in runs])
    left = int(sum(sum(r["held_out"]["left_sensor"]) for r in runs))
    against = {b: compare_to_baseline(scores, v["held_out"]["rms_px"], rng, reps=reps) for b, v in baselines.items()}
    steady = int(max_frames) > STEADY_FROM_FRAME
    result = {
        "config": {"held_out_seeds": held_out, "curve_seeds": extra, "baselines": list(BASELINES),
                   "score": f"RMS px {'from frame 3' if steady else 'over the episode'}", "reps": int(reps),
                   "bootstrap_seed": int(bootstrap_seed)},
        "runs": runs,
        "baselines": baselines,
        "aggregate": summarize(scores, rng, reps),
        "against": against,
        "left_sensor": left,
        "beats_baselines": bool(left == 0 and all(a["better"] for a in against.values())),
    }
    if curves is not None:
        result["learning_curve"] = _learning_curve(curves, baselines, rng, reps)
    return result



def import_zoo_run(zoo_dir: str, out: str, *, best: bool = True) -> dict:
    """An RL Zoo run on a registered state id as a ``blur-env train`` directory, so that
    :class:`TrainedPolicy` (``blur-env control --policy``, :func:`evaluate_runs`) scores it.

    ``zoo_dir`` is the Zoo's experiment folder, ``LOG/ALGO/ENV_ID_N`` (``python -m
    rl_zoo3.train -f LOG ...``): its agent (``best_model.zip``, which the Zoo's evaluations
    keep, where ``best`` and it exists; else the final ``ENV_ID.zip``) and its normalization
    statistics (``ENV_ID/vecnormalize.pkl`` where the file set ``normalize``; else none,
    saved as an identity ``VecNormalize``) are copied into ``out`` with a ``config.json``.

    Returns:
        The written configuration (``algo``, ``env_id``, ``scenario``, ``source``, ``model``).

    Raises:
        ValueError: ``zoo_dir`` is not a Zoo run of a state id with one of :data:`ZOO_ALGOS`,
            or holds no agent.
    """
    import shutil

    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    folder = os.path.normpath(zoo_dir)
    algo = os.path.basename(os.path.dirname(folder))
    env_id = os.path.basename(folder).rsplit("_", 1)[0]
    scenarios = {sid: sc for sc, sid in STATE_IDS.items()}
    if algo not in ZOO_ALGOS or env_id not in scenarios:
        raise ValueError(f"zoo_dir: {zoo_dir!r} is not an RL Zoo run LOG/ALGO/ENV_ID_N of {', '.join(ZOO_ALGOS)} on "
                         f"{', '.join(scenarios)}")
    candidates = (["best_model.zip"] if best else []) + [f"{env_id}.zip"]
    model = next((os.path.join(folder, c) for c in candidates if os.path.isfile(os.path.join(folder, c))), None)
    if model is None:
        raise ValueError(f"zoo_dir: {zoo_dir!r} holds no agent ({' or '.join(candidates)})")
    os.makedirs(out, exist_ok=True)
    shutil.copyfile(model, os.path.join(out, "model.zip"))
    stats = os.path.join(folder, env_id, "vecnormalize.pkl")
    if os.path.isfile(stats):
        shutil.copyfile(stats, os.path.join(out, "vecnormalize.pkl"))
    else:
        dummy = DummyVecEnv([lambda: gym.make(env_id, max_frames=1)])
        VecNormalize(dummy, norm_obs=False, norm_reward=False).save(os.path.join(out, "vecnormalize.pkl"))
    config = {"blur_env_version": blur_env.__version__, "algo": algo, "scenario": scenarios[env_id],
              "estimator": "ekf", "control_steps": DEFAULT_CONTROL_STEPS, "env_id": env_id,
              "hyperparameters": "rl_zoo", "source": os.path.abspath(folder), "model": os.path.basename(model),
              "action_fraction": action_fraction(scenarios[env_id])}
    atomic_write_text(os.path.join(out, "config.json"), json.dumps(config, indent=2) + "\n")
    return config


def _learning_curve(curves: list[list], baselines: dict, rng: np.random.Generator, reps: int) -> dict:
    """The runs' evaluations during training at the agent steps they share: per step the mean
    over runs and episodes with its stratified-bootstrap interval (the episodes' seeds the
    strata), each run's mean, and the episodes that left the sensor."""
    from .aggregate import summarize

    shared = sorted(set.intersection(*({p[0] for p in c} for c in curves)))
    at = [{p[0]: p for p in c} for c in curves]
    out: dict = {"steps": shared, "mean": [], "ci": [], "per_run": [], "left_sensor": []}
    for step in shared:
        s = summarize(np.array([a[step][1] for a in at]), rng, reps)
        out["mean"].append(s["mean"])
        out["ci"].append(s["mean_ci"])
        out["per_run"].append(s["per_run"])
        out["left_sensor"].append(int(sum(sum(a[step][2]) for a in at)))
    out["baselines"] = {b: float(np.mean(v["curve_seeds"]["rms_px"])) for b, v in baselines.items()}
    return out


def train_table(result: dict) -> str:
    """The printed summary of :func:`train_seeds`: each run's mean on the held-out seeds, the
    aggregate with its intervals, and the baselines."""
    cfg, agg = result["config"], result["aggregate"]
    lines = [f"{cfg['algo']} ({cfg['hyperparameters']}) on {cfg['scenario']}, {cfg['steps']} agent steps, "
             f"{len(cfg['training_seeds'])} training seeds; {cfg['score']} on held-out seeds "
             f"{cfg['held_out_seeds'][0]}..{cfg['held_out_seeds'][-1]} ({len(cfg['held_out_seeds'])})"]
    for r in result["runs"]:
        lines.append(f"  seed {r['seed']:<4d} {np.mean(r['held_out']['rms_px']):8.2f} px  "
                     f"(kept step {r['kept_step']}, left {sum(r['held_out']['left_sensor'])})")
    ci = f"{int(round(100 * agg['confidence']))} % CI"
    lines.append(f"  mean     {agg['mean']:8.2f} px  {ci} [{agg['mean_ci'][0]:.2f}, {agg['mean_ci'][1]:.2f}]")
    lines.append(f"  IQM      {agg['iqm']:8.2f} px  {ci} [{agg['iqm_ci'][0]:.2f}, {agg['iqm_ci'][1]:.2f}]")
    for b, a in result["against"].items():
        d = a["difference"]
        lines.append(f"  {b:<12s} {a['baseline_mean']:8.2f} px; agent - {b}: {d['mean']:+.2f} px "
                     f"[{d['mean_ci'][0]:+.2f}, {d['mean_ci'][1]:+.2f}], better on {100 * a['fraction_better']:.0f} % "
                     f"of episodes: {'beats' if a['better'] else 'does not beat'} it")
    lines.append(f"  left the sensor: {result['left_sensor']}; beats every baseline: {result['beats_baselines']}")
    return "\n".join(lines)


def learning_curve_figure(result: dict, path: str) -> str:
    """The learning curve and the held-out scores of :func:`train_seeds` (matplotlib).

    Left: RMS px from frame 3 on the evaluation seeds during training against agent steps, the
    mean over training seeds with its 95 % band and each run thin, the baselines on the same
    seeds as horizontal lines. Right: each training seed's mean on the held-out seeds, the mean
    and IQM over all with their intervals, the baselines on the held-out seeds.

    Returns:
        ``path``.
    """
    from .figures import _figure, _save

    cfg, curve, agg = result["config"], result["learning_curve"], result["aggregate"]
    fig = _figure((11.0, 4.2))
    left, right = fig.subplots(1, 2, width_ratios=[1.6, 1.0])
    steps = np.array(curve["steps"], float)
    lo, hi = np.array(curve["ci"]).T if curve["ci"] else (np.array([]), np.array([]))
    left.fill_between(steps, lo, hi, color="C0", alpha=0.25, lw=0, label="95 % CI over training seeds")
    for i, run in enumerate(np.array(curve["per_run"]).T):
        left.plot(steps, run, color="C0", lw=0.7, alpha=0.5, label="each training seed" if i == 0 else None)
    left.plot(steps, curve["mean"], color="C0", lw=2, marker="o", ms=4, label=f"{cfg['algo'].upper()}, mean")
    styles = {"zero": ("black", "--", "no control"), "frame_rate": ("C3", ":", "tuned frame-rate loop")}
    for b, value in curve["baselines"].items():
        color, ls, name = styles.get(b, ("gray", "-.", b))
        left.axhline(value, color=color, ls=ls, lw=1.4, label=name)
    left.set(xlabel="agent steps", ylabel="RMS pointing error from frame 3 (px)",
             title=f"learning curve: evaluation seeds {cfg['curve_seeds'][0]}..{cfg['curve_seeds'][-1]}")
    left.set_ylim(bottom=0)
    left.legend(fontsize=8, loc="upper right")
    per_run = agg["per_run"]
    x = np.arange(len(per_run))
    right.plot(x, per_run, "o", color="C0", label="a training seed's mean")
    for j, key in enumerate(("mean", "iqm")):
        v, (a, b) = agg[key], agg[f"{key}_ci"]
        right.errorbar([len(per_run) + j], [v], yerr=[[v - a], [b - v]], fmt="s", color="C1", capsize=4,
                       label="mean / IQM, 95 % CI" if j == 0 else None)
    for b, a in result["against"].items():
        color, ls, name = styles.get(b, ("gray", "-.", b))
        right.axhline(a["baseline_mean"], color=color, ls=ls, lw=1.4, label=name)
    right.set_xticks([*x, len(per_run), len(per_run) + 1],
                     [*(f"seed {r['seed']}" for r in result["runs"]), "mean", "IQM"], fontsize=8)
    right.set(ylabel="RMS pointing error from frame 3 (px)",
              title=f"held-out seeds {cfg['held_out_seeds'][0]}..{cfg['held_out_seeds'][-1]}")
    right.set_ylim(bottom=0)
    right.legend(fontsize=8, loc="lower right")
    fig.suptitle(f"{cfg['algo'].upper()} ({'SB3 defaults' if cfg['hyperparameters'] == 'sb3_defaults' else 'tuned'}) "
                 f"on {cfg['scenario']}, {cfg['steps']} agent steps, {len(cfg['training_seeds'])} training seeds")
    return _save(fig, path)
