"""A fingerprint of the project's behaviour: sha256 of frames, rewards, estimates,
covariances and control results over a fixed set of scenes.

A refactoring that must not change behaviour runs this before and after and compares:

    python benchmarks/fingerprint.py > before.json
    ... (the change)
    python benchmarks/fingerprint.py | diff before.json -

Every value is hashed bit for bit (float64 bytes), so the same machine and the same
NumPy/SciPy give the same digest; another BLAS may differ in the last bit.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys

# one BLAS thread: a threaded BLAS sums in another order from run to run and machine load
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

from blur_env import Camera, GaussianKernel, Timing, Vibration
from blur_env.stray import ramp
from estimators import IBE, MBE1, DisturbanceModel, FastStateObservation, MomentEKF
from estimators.experiments.episode import paper_setup, simulate


def _import(name: str, *modules: str):
    """``name`` from the first of ``modules`` that has it (the layout may move)."""
    import importlib

    for m in modules:
        try:
            return getattr(importlib.import_module(m), name)
        except (ImportError, AttributeError):
            continue
    raise ImportError(f"{name} not in any of {modules}")


VectorFastStateObservation = _import(
    "VectorFastStateObservation", "estimators.wrappers.single", "estimators.wrappers.vector"
)
update_many = _import("update_many", "estimators.core.batch", "estimators.core.batch", "estimators")


def digest(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        if isinstance(a, dict):
            for k in sorted(a):
                h.update(k.encode())
                h.update(digest(a[k]).encode())
            continue
        if a is None:
            h.update(b"None")
            continue
        a = np.ascontiguousarray(np.asarray(a, dtype=float))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _episode(name: str, seed: int):
    """The scene's seeded episode (the experiments' own simulation): frames, inputs, states."""
    ep = simulate(_scene_kwargs(name), seed)
    return ep.frames, ep.inputs, ep.states


SCENES = {
    "paper-1axis": dict(axes=1),
    "2axes-vibration-stray": dict(
        axes=2,
        disturbance=Vibration(frequencies=(5.0, 12.0), amplitudes=(4.0, 9.0)),
        camera=Camera(shape=(96, 96), kernel=GaussianKernel((2.5, 3.0), 30000.0, (48, 48)),
                      stray_light=ramp((96, 96), 0.0, 40.0)),
    ),
    "fast-camera": dict(axes=1, timing=Timing(tf=1e-3, frame_steps=40, exposure_steps=30)),
}


def _scene_kwargs(name: str) -> dict:
    return paper_setup(**{"frames": 12, **SCENES[name]})


def simulator(out: dict) -> None:
    for name in SCENES:
        env = gym.make("TipTiltMirror-v0", **_scene_kwargs(name))
        obs, info = env.reset(seed=3)
        rng = np.random.default_rng(3)
        parts = [obs["image"], info["state"]]
        done = False
        while not done:
            obs, r, te, tr, info = env.step(rng.uniform(-0.3, 0.3, size=env.action_space.shape).astype(np.float32))
            parts += [obs["image"], obs["new_frame"], r, info["state"], info["output"]]
            done = te or tr
        out[f"env/{name}"] = digest(*parts)
        Y, U, X = _episode(name, 3)
        out[f"episode/{name}"] = digest(Y, U, X)
    vec = gym.make_vec("TipTiltMirror-v0", num_envs=4, vectorization_mode="vector_entry_point", max_frames=6)
    obs, info = vec.reset(seed=5)
    rng = np.random.default_rng(5)
    parts = [obs, info["state"]]
    for _ in range(6 * 400 + 3):
        obs, r, te, tr, info = vec.step(rng.uniform(-0.3, 0.3, size=vec.action_space.shape).astype(np.float32))
        parts += [obs, r, te, tr, info["state"]]
    out["vector/paper"] = digest(*parts)


def _estimators(env: gym.Env) -> dict:
    return {
        "mbe1": MBE1.from_env(env),
        "ekf2": MomentEKF.from_env(env, order=2),
        "ibe": IBE.from_env(env),
        # the IBE with its kernel held as modelled: the IBE before the self-calibration, bit for bit
        "ibe_fixed": IBE.from_env(env, nuisance=None),
    }


def estimators_runs(out: dict) -> None:
    for name in SCENES:
        env = gym.make("TipTiltMirror-v0", **_scene_kwargs(name))
        Y, U, X = _episode(name, 3)
        for ename, est in _estimators(env).items():
            res = est.run(Y, U)
            out[f"run/{name}/{ename}"] = digest(res.x_prior, res.P_prior, res.x_post, res.P_post, res.trajectory)
    # a disturbance model on the vibration scene
    env = gym.make("TipTiltMirror-v0", **_scene_kwargs("2axes-vibration-stray"))
    Y, U, X = _episode("2axes-vibration-stray", 4)
    model = DisturbanceModel(frequencies=(5.0, 12.0))
    for ename, est in {"ibe_d": IBE.from_env(env, disturbance=model),
                       "ekf_d": MomentEKF.from_env(env, order=2, disturbance=model)}.items():
        res = est.run(Y, U)
        out[f"run/vibration/{ename}"] = digest(res.x_prior, res.P_prior, res.x_post, res.P_post, res.trajectory)


def batched(out: dict) -> None:
    env = gym.make("TipTiltMirror-v0", **_scene_kwargs("paper-1axis"))
    runs = [_episode("paper-1axis", s) for s in range(3)]
    for ename in ("mbe1", "ekf2", "ibe"):
        ests = [_estimators(env)[ename] for _ in runs]
        for e in ests:
            e.reset()
        xs = []
        for j in range(6):
            xs += update_many(ests, [r[0][j] for r in runs], [r[1][j] for r in runs])
        out[f"update_many/{ename}"] = digest(*xs)


def wrappers(out: dict) -> None:
    for ename in ("mbe1", "ekf2", "ibe"):
        env = gym.make("TipTiltMirror-v0", max_frames=6)
        w = FastStateObservation(env, _estimators(env)[ename])
        obs, info = w.reset(seed=2)
        rng = np.random.default_rng(2)
        parts = [obs]
        done = False
        while not done:
            obs, r, te, tr, info = w.step(rng.uniform(-0.3, 0.3, size=w.action_space.shape).astype(np.float32))
            parts += [obs, r]
            done = te or tr
        out[f"wrapper/{ename}"] = digest(*parts)
    for ename in ("ekf2", "ibe"):
        vec = gym.make_vec("TipTiltMirror-v0", num_envs=3, vectorization_mode="vector_entry_point", max_frames=4)
        base = vec.unwrapped if hasattr(vec.unwrapped, "env") else vec
        w = VectorFastStateObservation(vec, _estimators(base.env)[ename])
        obs, info = w.reset(seed=7)
        rng = np.random.default_rng(7)
        parts = [obs]
        for _ in range(4 * base.env.timing.frame_steps + 5):
            obs, r, te, tr, info = w.step(rng.uniform(-0.3, 0.3, size=w.action_space.shape).astype(np.float32))
            parts += [obs, r, te, tr]
        out[f"vector_wrapper/{ename}"] = digest(*parts)


def control(out: dict) -> None:
    from estimators.experiments.closed_loop import run_loop

    for ctrl, scen in (("ibe_lqr", "none"), ("ekf_lqr_d", "vibration"), ("mbe1_lqr", "drift"),
                       ("frame_rate", "band_limited"), ("ibe_lqr_d", "vibration")):
        r = run_loop(ctrl, scen, 1, {"max_frames": 6})
        out[f"control/{ctrl}/{scen}"] = digest([r["rms_px"], r["effort"], r["steps"], float(r["left_sensor"])])


def main() -> int:
    out: dict = {}
    simulator(out)
    estimators_runs(out)
    batched(out)
    wrappers(out)
    control(out)
    json.dump(out, sys.stdout, indent=1, sort_keys=True)
    print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
