"""Saving and loading estimators and controllers (:mod:`estimators.core.persist`).

The feature's test: run k frames, save, load (here and in a fresh process), run the rest,
and every ``x_post``/``P_post``/action/observation equals the uninterrupted run's bit for
bit. Then the format: a foreign, corrupt or future file refused naming the field, a
non-regular path refused, what cannot be saved refused naming its attribute path, and the
encoder's round trip of nested values for all inputs (hypothesis).
"""

from __future__ import annotations

import collections
import dataclasses
import io
import json
import math
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import blur_env  # noqa: F401  (registers the env)
import estimators
from blur_env import Camera, Changing, GaussianKernel, StrayLight, Vibration
from blur_env.errors import InvalidInputError
from blur_env.files import NotRegularFileError
from estimators import IBE, MBE1, AdaptationSettings, Adaptive, DisturbanceModel, MomentEKF
from estimators.control import (
    FastClassicalPolicy,
    FrameRatePolicy,
    IntegratorPolicy,
    LQRPolicy,
    OracleLQR,
    Policy,
    ZeroPolicy,
)
from estimators.core import persist
from estimators.core.base import Estimator
from estimators.experiments.scenarios import SCENARIOS

TWO_AXES = Camera(shape=(64, 64), kernel=GaussianKernel((2.5, 3.0), 30000.0, (32, 32)))
#: light that drifts across the row while the camera runs: the IBE's background, its
#: innovation test, the carried light and the static map all hold state mid-run
DRIFTING = Changing(StrayLight(peak=333.0, center=(400.0, 0.0), sigma=150.0), velocity=(50.0, 0.0))
TONES = DisturbanceModel(frequencies=(5.0, 12.0))
FRAMES, SAVE_AT = 9, 4


def same(a, b, what: str) -> None:
    """``a`` and ``b`` equal bit for bit (NaN included), recursively through dicts and lists."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), what
        for k in a:
            same(a[k], b[k], f"{what}[{k!r}]")
        return
    if isinstance(a, (list, tuple)) and not (a and isinstance(a[0], (int, float))):
        assert type(a) is type(b) and len(a) == len(b), what
        for i, (x, y) in enumerate(zip(a, b)):
            same(x, y, f"{what}[{i}]")
        return
    if a is None or isinstance(a, (str, bool)):
        assert a == b, f"{what}: {a!r} != {b!r}"
        return
    x, y = np.asarray(a), np.asarray(b)
    assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), f"{what}: {x} != {y}"


# estimators on arrays -----------------------------------------------------------------------------
def _scene(axes: int, light) -> tuple[Camera, Camera]:
    """The world's camera (its light) and the estimators' (without it)."""
    model = TWO_AXES if axes == 2 else Camera()
    return (model if light is None else dataclasses.replace(model, stray_light=light)), model


def frames_of(axes: int, light, seed: int = 2, frames: int = FRAMES) -> list[tuple[np.ndarray, np.ndarray]]:
    """``frames`` frames of a mirror ringing from a random start under a gentle two-tone input."""
    world, model = _scene(axes, light)
    ref = MBE1(camera=model, axes=axes)
    L, T, N = ref.lifted, ref.timing, ref.timing.frame_steps
    rng = np.random.default_rng(seed)
    x = np.zeros(ref.nx)
    x[:: ref.nx // axes] = rng.normal(0.0, 0.3, axes) * np.sqrt(np.diag(ref.default_P0()))[:: ref.nx // axes]
    out = []
    for j in range(frames):
        t = np.arange(j * N, (j + 1) * N) * T.tf
        us = np.stack([0.06 * np.sin(2 * np.pi * (1.1 + a) * t) + 0.04 * np.sin(2 * np.pi * 7.0 * t)
                       for a in range(axes)], axis=1)
        out.append((world.capture(L.exposure_outputs(x, us), T.tf, rng, frame=j, first_step=j * N), us))
        x = L.next_start(x, us)
    return out


def snapshot(est: Estimator) -> dict:
    """What an update leaves: the states and covariances, the trajectory, the diagnostics."""
    d = est.diagnostics.as_dict()
    d.pop("seconds")  # wall time
    return {"x_prior": est.x_prior, "P_prior": est.P_prior, "x_post": est.x_post, "P_post": est.P_post,
            "x_next": est.x_next, "P_next": est.P_next, "frame": est.frame,
            "trajectory": None if est.x_post is None else est.trajectory(),
            "diagnostics": {k: v for k, v in d.items() if not isinstance(v, (dict, list))}}


ESTIMATORS = {
    "mbe1": lambda cam, axes: MBE1(camera=cam, axes=axes),
    "ekf": lambda cam, axes: MomentEKF(camera=cam, axes=axes),
    "ekf_d": lambda cam, axes: MomentEKF(camera=cam, axes=axes, disturbance=TONES),
    "ibe": lambda cam, axes: IBE(camera=cam, axes=axes),
    "ibe_d": lambda cam, axes: IBE(camera=cam, axes=axes, disturbance=TONES),
    "adaptive": lambda cam, axes: Adaptive(camera=cam, axes=axes, adaptation=AdaptationSettings(every=2, window=3)),
}
CASES = [  # (estimator, axes, light)
    ("mbe1", 1, None), ("ekf", 1, None), ("ekf_d", 1, None), ("ibe", 1, None), ("ibe_d", 1, None),
    ("ibe", 1, DRIFTING), ("adaptive", 1, None), ("mbe1", 2, None), ("ekf_d", 2, None), ("ibe_d", 2, None),
]


def _split(name: str, axes: int, light):
    data = frames_of(axes, light)
    _, model = _scene(axes, light)
    whole, part = ESTIMATORS[name](model, axes), ESTIMATORS[name](model, axes)
    return data, whole, part


#: the cases of 4 s and more on a loaded 2-core machine (pytest -m "not slow" leaves them out)
SLOW = {"ibe_d-1ax", "ibe_d-2ax", "adaptive-1ax", "ibe_lqr-1ax-vibration", "ibe_lqr_d-1ax-vibration",
        "ibe_lqr_d-2ax-vibration", "frame_rate-1ax-vibration", "frame_rate-2ax-drift", "ekf_classical-1ax-vibration",
        "ibe_lqr_d23-1ax-saturating", "supervised_ibe_lqr_d-1ax-vibration"}


def _cases(cases: list[tuple], name) -> list:
    return [pytest.param(*c, id=name(*c), marks=[pytest.mark.slow] if name(*c) in SLOW else []) for c in cases]


@pytest.mark.parametrize("name, axes, light", _cases(CASES, lambda n, a, s: f"{n}-{a}ax{'-light' if s else ''}"))
def test_an_estimator_saved_mid_run_goes_on_bit_for_bit(name, axes, light, tmp_path):
    data, whole, part = _split(name, axes, light)
    expected = []
    for Y, us in data:
        whole.update(Y, us)
        expected.append(snapshot(whole))
    for Y, us in data[:SAVE_AT]:
        part.update(Y, us)
    path = tmp_path / "est.npz"
    part.save(path)
    loaded = type(part).load(path)
    assert type(loaded) is type(part) and loaded is not part
    same(snapshot(loaded), expected[SAVE_AT - 1], "at the save")
    for j, (Y, us) in enumerate(data[SAVE_AT:], SAVE_AT):
        loaded.update(Y, us)
        same(snapshot(loaded), expected[j], f"frame {j}")
    if light is not None:  # the light's state was live across the save
        assert any(e["diagnostics"].get("background_changed") for e in expected[:SAVE_AT])


def test_an_estimator_loads_before_its_first_frame_and_after_a_reset(tmp_path):
    data = frames_of(1, None)
    est = IBE(camera=Camera())
    est.reset(x0=np.zeros(est.nx))
    fresh = estimators.load(_saved(est, tmp_path))
    for Y, us in data[:3]:
        same(est.update(Y, us), fresh.update(Y, us), "x_post")


def test_an_ibe_whose_camera_knows_its_stray_light_keeps_its_background_across_a_load(tmp_path):
    # the default background ("auto") is the spline on every camera, the one that knows some stray
    # light included: what the settings report is what is built, so the loaded IBE is the same one
    cam = Camera(stray_light=StrayLight(peak=200.0, center=(300.0, 0.0), sigma=150.0))
    est = IBE(camera=cam)
    assert est.background == "spline" and est.nb > 0
    est.reset(x0=np.zeros(est.nx))
    fresh = estimators.load(_saved(est, tmp_path))
    assert fresh.background == "spline" and fresh.nb == est.nb
    assert IBE(camera=cam, background=None).nb == 0


def _saved(obj, tmp_path, name="state.npz") -> Path:
    path = tmp_path / name
    estimators.save(obj, path)
    return path


# loops through the env ------------------------------------------------------------------------
#: a 23 Hz tone at the actuator's full scale: the anti-windup's state is live at the save
FULL_SCALE = float(np.min(gym.make("TipTiltMirror-v0").unwrapped.action_scale))
SATURATING = Vibration(frequencies=(23.0,), amplitudes=(FULL_SCALE,))


def _env_kwargs(axes: int, scenario: str) -> dict:
    disturbance = SATURATING if scenario == "saturating" else SCENARIOS[scenario]
    kwargs = {"axes": axes, "max_frames": 8, "disturbance": disturbance}
    if axes == 2:
        kwargs["camera"] = TWO_AXES
    return kwargs


LOOPS = {
    "zero": lambda env: ZeroPolicy(env),
    "integrator": lambda env: IntegratorPolicy(env),
    "frame_rate": lambda env: FrameRatePolicy(env),
    "oracle": lambda env: OracleLQR(env),
    "oracle_clipped": lambda env: OracleLQR(env, saturation=None),
    "mbe_lqr": lambda env: LQRPolicy(env, MBE1.from_env(env)),
    "ekf_lqr_d": lambda env: LQRPolicy(env, MomentEKF.from_env(env, disturbance=TONES)),
    "ibe_lqr": lambda env: LQRPolicy(env, IBE.from_env(env)),
    "ibe_lqr_d": lambda env: LQRPolicy(env, IBE.from_env(env, disturbance=TONES)),
    "ibe_lqr_d23": lambda env: LQRPolicy(env, IBE.from_env(env, disturbance=DisturbanceModel(frequencies=(23.0,)))),
    "ekf_classical": lambda env: FastClassicalPolicy(env, MomentEKF.from_env(env)),
    "supervised_ibe_lqr_d": lambda env: _supervised(env),
}


def _supervised(env):
    """The disturbance-aware IBE loop under its supervisor (its mode ladder and frame tap hold state)."""
    supervisor = pytest.importorskip("estimators.control.supervisor")
    return supervisor.Supervisor(LQRPolicy(env, IBE.from_env(env, disturbance=TONES)), env)
LOOP_CASES = [(name, 1, "vibration") for name in LOOPS if name != "ibe_lqr_d23"] + [
    ("oracle", 1, "saturating"), ("ibe_lqr_d23", 1, "saturating"),
    ("ibe_lqr_d", 2, "vibration"), ("oracle", 2, "vibration"), ("frame_rate", 2, "drift"),
]


def run_loop(name: str, axes: int, scenario: str, seed: int, steps: int, until: int | None = None):
    """The loop ``name`` for ``steps`` env steps (``until``: stop there and hand back the live
    policy, wrapped env and actions so far). Returns the trace: actions, observations, rewards,
    estimates."""
    env = gym.make("TipTiltMirror-v0", **_env_kwargs(axes, scenario))
    policy = LOOPS[name](env)
    wrapped = policy.wrap(env)
    obs, _ = wrapped.reset(seed=seed)
    policy.reset()
    trace = []
    for i in range(steps):
        if i == until:  # the pending observation is part of the loop's state
            return (policy, wrapped, obs), [t["action"] for t in trace]
        action, _ = policy.predict(obs)
        obs, reward, *_ = wrapped.step(action)
        trace.append(_step_trace(policy, action, obs, reward))
    return trace


def _step_trace(policy, action, obs, reward) -> dict:
    est = getattr(policy, "estimator", None)
    out = {"action": action, "obs": obs, "reward": reward}
    if est is not None:
        out.update(x_post=est.x_post, P_post=est.P_post, frame=est.frame)
    return out


def go_on(path, name: str, axes: int, scenario: str, seed: int, actions, steps: int) -> list[dict]:
    """Load a saved ``(policy, wrapped env)`` onto a new env replayed through ``actions``
    (the world, which is not saved, at the same step) and run it to ``steps``."""
    env = gym.make("TipTiltMirror-v0", **_env_kwargs(axes, scenario))
    env.reset(seed=seed)
    for a in actions:
        env.step(a)
    policy, wrapped, obs = estimators.load(path, env=env)
    assert isinstance(policy, Policy)
    trace = []
    for _ in range(len(actions), steps):
        action, _ = policy.predict(obs)
        obs, reward, *_ = wrapped.step(action)
        trace.append(_step_trace(policy, action, obs, reward))
    return trace


def _loop_split(name, axes, scenario, tmp_path, seed=3):
    N = 400
    steps, k = 6 * N, 3 * N + 7  # saved mid-period, after three frames
    if scenario == "saturating":  # later in the period, where the anti-windup is recovering a clip
        k = 3 * N + 110
    expected = run_loop(name, axes, scenario, seed, steps)
    loop, actions = run_loop(name, axes, scenario, seed, steps, until=k)
    path = _saved(loop, tmp_path, f"{name}.npz")
    return expected, path, actions, steps, k


@pytest.mark.parametrize("name, axes, scenario", _cases(LOOP_CASES, lambda n, a, s: f"{n}-{a}ax-{s}"))
def test_a_loop_saved_mid_episode_goes_on_bit_for_bit(name, axes, scenario, tmp_path):
    expected, path, actions, steps, k = _loop_split(name, axes, scenario, tmp_path)
    if scenario == "saturating":  # the anti-windup was recovering from the limit when saved
        policy = estimators.load(path, env=gym.make("TipTiltMirror-v0"))[0]
        assert policy.saturation == "antiwindup" and np.any(policy.xi) and np.any(policy.level)
    got = go_on(path, name, axes, scenario, 3, actions, steps)
    same(got, expected[k:], name)


FRESH = [("ibe_lqr_d", 1, "vibration"), ("frame_rate", 1, "vibration"), ("ekf_lqr_d", 1, "vibration")]
FRESH_ESTIMATORS = [("ibe", 1, DRIFTING), ("adaptive", 1, None)]


@pytest.mark.slow
def test_loaded_in_a_fresh_process_everything_goes_on_bit_for_bit(tmp_path):
    """The loops and estimators saved here, loaded in a new Python process (no cache or class
    state shared with the one that saved them), go on exactly as the uninterrupted runs."""
    jobs, expected = [], {}
    for name, axes, scenario in FRESH:
        exp, path, actions, steps, k = _loop_split(name, axes, scenario, tmp_path)
        expected[name] = exp[k:]
        jobs.append({"kind": "loop", "name": name, "axes": axes, "scenario": scenario, "path": str(path),
                     "actions": np.asarray(actions).tolist(), "steps": steps})
    for name, axes, light in FRESH_ESTIMATORS:
        data, whole, part = _split(name, axes, light)
        for Y, us in data[:SAVE_AT]:
            part.update(Y, us)
        expected[f"est-{name}"] = []
        for Y, us in data:
            whole.update(Y, us)
            expected[f"est-{name}"].append(snapshot(whole)["x_post"])
        jobs.append({"kind": "estimator", "name": name, "path": str(_saved(part, tmp_path, f"e-{name}.npz")),
                     "axes": axes, "light": light is not None})
    (tmp_path / "jobs.json").write_text(json.dumps(jobs))
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import test_persist as t; "
            "t._child(sys.argv[2], sys.argv[3])")
    out = tmp_path / "out.npz"
    done = subprocess.run([sys.executable, "-c", code, str(Path(__file__).parent), str(tmp_path / "jobs.json"),
                           str(out)], capture_output=True, text=True, timeout=600,
                          env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    with np.load(out) as got:
        for name, exp in expected.items():
            if name.startswith("est-"):
                same(list(got[name]), [np.asarray(x) for x in exp[SAVE_AT:]], name)
            else:
                for key, value in _stack(exp).items():
                    same(got[f"{name}-{key}"], value, f"{name} {key}")


def _stack(trace: list[dict]) -> dict[str, np.ndarray]:
    """A loop's trace as one array per key (an observation dict's parts flattened, in order)."""
    def flat(v):
        if isinstance(v, dict):
            return np.concatenate([np.ravel(np.asarray(x, float)) for x in v.values()])
        return np.asarray(v)
    return {key: np.array([flat(t[key]) for t in trace]) for key in trace[0]}


def _child(jobs_path: str, out: str) -> None:  # pragma: no cover - run in the child process
    results = {}
    for job in json.loads(Path(jobs_path).read_text()):
        if job["kind"] == "loop":
            trace = go_on(job["path"], job["name"], job["axes"], job["scenario"], 3,
                          [np.asarray(a, np.float32) for a in job["actions"]], job["steps"])
            results.update({f"{job['name']}-{key}": v for key, v in _stack(trace).items()})
        else:
            est = estimators.load(job["path"], expect=Estimator)
            data = frames_of(job["axes"], DRIFTING if job["light"] else None)
            xs = []
            for Y, us in data[SAVE_AT:]:
                est.update(Y, us)
                xs.append(est.x_post)
            results[f"est-{job['name']}"] = np.array(xs)
    np.savez(out, **results)


def test_a_policy_and_its_wrapper_share_their_estimator_after_loading(tmp_path):
    env = gym.make("TipTiltMirror-v0", max_frames=3)
    policy = LQRPolicy(env, MBE1.from_env(env))
    wrapped = policy.wrap(env)
    wrapped.reset(seed=0)
    loaded_policy, loaded_wrapper = estimators.load(_saved((policy, wrapped), tmp_path), env=env)
    assert loaded_policy.estimator is loaded_wrapper.estimator
    # the wrapper's estimate is a view of its track's row, and stays one
    assert np.shares_memory(loaded_wrapper._x, loaded_wrapper._track.x)
    assert loaded_wrapper.env is env and loaded_wrapper.unwrapped is env.unwrapped
    assert type(LQRPolicy.load(_saved(policy, tmp_path, "p.npz"))) is LQRPolicy


def test_estimators_and_controllers_check_the_class_they_load(tmp_path):
    """``Estimator`` and ``Policy`` share one ``save``/``load`` (``persist.Persistent``): each
    class's ``load`` takes its own kind, a subclass's ``load`` only that subclass, and refuses
    the other's file naming the field ``class``."""
    env = gym.make("TipTiltMirror-v0", max_frames=3)
    est_file, policy_file = _saved(MBE1.from_env(env), tmp_path, "e.npz"), _saved(ZeroPolicy(env), tmp_path, "p.npz")
    assert type(Estimator.load(est_file)) is MBE1 and type(MBE1.load(est_file)) is MBE1
    assert type(Policy.load(policy_file)) is ZeroPolicy and type(persist.Persistent.load(policy_file)) is ZeroPolicy
    for cls, path, held in ((Policy, est_file, "MBE1"), (Estimator, policy_file, "ZeroPolicy"),
                            (MomentEKF, est_file, "MBE1"), (LQRPolicy, policy_file, "ZeroPolicy")):
        with pytest.raises(persist.StateFileError) as err:
            cls.load(path)
        assert err.value.field == "class" and held in str(err.value) and cls.__qualname__ in str(err.value)


# the format -----------------------------------------------------------------------------------
def _zip(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)
    return buf.getvalue()


def _members(data: bytes) -> dict[str, bytes]:
    with zipfile.ZipFile(io.BytesIO(data)) as z:
        return {n: z.read(n) for n in z.namelist()}


def _with_header(data: bytes, change) -> bytes:
    members = _members(data)
    header = json.loads(members["header.json"])
    change(header)
    members["header.json"] = json.dumps(header).encode()
    return _zip(members)


@pytest.fixture(scope="module")
def saved_ekf() -> bytes:
    est = MomentEKF(camera=Camera())
    for Y, us in frames_of(1, None, frames=2):
        est.update(Y, us)
    return persist.dumps(est)


def test_the_file_is_an_npz_with_a_json_header(saved_ekf, tmp_path):
    path = tmp_path / "ekf.npz"
    path.write_bytes(saved_ekf)
    with np.load(path, allow_pickle=False) as npz:
        header = json.loads(npz["header.json"])
        arrays = [npz[f"a{i}"] for i in range(header["arrays"])]
    assert header["format"] == "blur-env-state" and header["version"] == persist.VERSION
    assert header["class"] == "estimators.moments.ekf:MomentEKF" and header["blur_env"] == blur_env.__version__
    root = header["root"]
    assert root["type"] == "object" and root["class"] == header["class"]
    plain = {k: v["array"] for k, v in root["state"].items() if isinstance(v, dict) and v["type"] == "ndarray"}
    assert "P_post" in plain and root["state"]["frame"] == 1
    loaded = persist.decode(header, arrays)
    for name, index in plain.items():
        same(getattr(loaded, name), arrays[index], name)
    # one object, one file: byte for byte
    assert persist.dumps(persist.loads(saved_ekf)) == saved_ekf


@pytest.mark.parametrize("change, field", [
    (lambda h: h.update(format="something-else"), "format"),
    (lambda h: h.update(version=persist.VERSION + 1), "version"),
    (lambda h: h.update(version="1"), "version"),
    (lambda h: h.update(arrays=h["arrays"] + 1), "arrays"),
    (lambda h: h.pop("root"), "root"),
    (lambda h: h["root"].update({"class": "os:system"}), "root.class"),
    (lambda h: h["root"].update({"class": "builtins:eval"}), "root.class"),
    (lambda h: h["root"].update({"class": "estimators.core.persist:save"}), "root.class"),
    (lambda h: h["root"].update({"class": "estimators.core.base:Camera"}), "root.class"),  # imported, not defined
    (lambda h: h["root"].update({"class": "estimators.control.lqr:gym.Env"}), "root.class"),
    (lambda h: h["root"].update({"class": "estimators.nowhere:Thing"}), "root.class"),
    (lambda h: h["root"]["state"].update(x_post={"type": "pickle", "data": "..."}), "root.x_post.type"),
    (lambda h: h["root"]["state"].update(x_post={"type": "ndarray", "id": 10**6, "array": 999}),
     "root.x_post.array"),
    (lambda h: h["root"]["state"].update(frame={"type": "ref", "id": 10**6}), "root.frame.id"),
    (lambda h: h["root"]["state"]["camera"]["state"].pop("shape"), "root.camera.shape"),
    (lambda h: h["root"]["state"].update(x_post=[1, 2]), "root.x_post"),
    (lambda h: h["root"]["state"].update(__class__={"type": "class", "path": "estimators.ibe.estimator:IBE"}),
     "root.__class__"),
    (lambda h: h["root"].update({"class": "estimators.__main__:Main"}), "root.class"),
    (lambda h: h["root"]["state"].update(x_post={"type": "class", "path": "builtins:open"}), "root.x_post.path"),
])
def test_a_bad_or_foreign_header_is_refused_naming_the_field(saved_ekf, change, field):
    with pytest.raises(persist.StateFileError) as err:
        persist.loads(_with_header(saved_ekf, change))
    assert err.value.field == field, str(err.value)
    assert field.split(".")[-1] in str(err.value)


def test_a_foreign_or_corrupt_file_is_refused_naming_what(saved_ekf, tmp_path):
    buf = io.BytesIO()
    np.savez(buf, x=np.zeros(3))
    cases = {
        "file": b"not a zip at all",
        "header.json": buf.getvalue(),  # an npz of someone else's: no header
    }
    for field, data in cases.items():
        with pytest.raises(persist.StateFileError) as err:
            persist.loads(data)
        assert err.value.field == field
    members = _members(saved_ekf)
    with pytest.raises(persist.StateFileError, match="header.json") as err:
        persist.loads(_zip({**members, "header.json": b"{not json"}))
    assert err.value.field == "header.json"
    with pytest.raises(persist.StateFileError) as err:
        persist.loads(_zip({**members, "evil.py": b"import os"}))
    assert err.value.field == "evil.py"
    with pytest.raises(persist.StateFileError) as err:
        persist.loads(saved_ekf[: len(saved_ekf) // 2])  # truncated
    assert err.value.field == "file"
    # an array member that would need pickle: refused, never unpickled
    pickled = io.BytesIO()
    np.save(pickled, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(persist.StateFileError, match="a0.npy") as err:
        persist.loads(_zip({**members, "a0.npy": pickled.getvalue()}))
    assert err.value.field == "a0.npy"
    with pytest.raises(persist.StateFileError) as err:
        persist.loads(saved_ekf, max_bytes=100)
    assert err.value.field == "file"
    with pytest.raises(persist.StateFileError) as err:
        persist.loads(saved_ekf, expect=IBE)
    assert err.value.field == "class" and "MomentEKF" in str(err.value)


def test_another_blur_env_version_warns(saved_ekf):
    data = _with_header(saved_ekf, lambda h: h.update(blur_env="0.0.1"))
    with pytest.warns(persist.StateVersionWarning, match="0.0.1"):
        persist.loads(data)


def test_a_wrapper_needs_its_env_and_the_same_kind(tmp_path):
    env = gym.make("TipTiltMirror-v0", max_frames=3)
    wrapped = LQRPolicy(env, MBE1.from_env(env)).wrap(env)
    path = _saved(wrapped, tmp_path)
    with pytest.raises(persist.StateFileError, match="env=") as err:
        estimators.load(path)
    assert err.value.field == "root.env"
    with pytest.raises(persist.StateFileError) as err:
        estimators.load(path, env=gym.make("CartPole-v1"))
    assert err.value.field == "root.env.class"


def test_a_path_that_is_not_a_regular_file_is_refused(saved_ekf, tmp_path):
    est = persist.loads(saved_ekf)
    folder = tmp_path / "folder"
    folder.mkdir()
    with pytest.raises(IsADirectoryError):
        est.save(folder)
    with pytest.raises(NotRegularFileError):
        MomentEKF.load(folder)
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with pytest.raises(FileExistsError):  # never opened: opening a FIFO would block
        est.save(fifo)
    with pytest.raises(NotRegularFileError):
        estimators.load(fifo)
    assert folder.is_dir() and fifo.is_fifo()
    link = tmp_path / "null"
    link.symlink_to("/dev/null")
    with pytest.raises(FileExistsError):
        est.save(link)
    assert link.is_symlink() and os.readlink(link) == "/dev/null"


def test_what_cannot_be_saved_is_refused_naming_its_path_and_the_old_file_stays(saved_ekf, tmp_path):
    path = tmp_path / "est.npz"
    path.write_bytes(saved_ekf)
    est = persist.loads(saved_ekf)
    est.callback = lambda: None
    with pytest.raises(InvalidInputError) as err:
        est.save(path)
    assert err.value.field == "MomentEKF.callback" and "lambda" in str(err.value)
    est.callback = {"log": [io.StringIO()]}
    with pytest.raises(InvalidInputError) as err:
        est.save(path)
    assert err.value.field == "MomentEKF.callback['log'][0]" and "StringIO" in str(err.value)
    with pytest.raises(InvalidInputError, match="an env is not saved") as err:
        estimators.save(gym.make("TipTiltMirror-v0"), path)
    assert err.value.field == "root"
    assert path.read_bytes() == saved_ekf  # untouched
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".tmp")]


def test_a_generator_goes_on_drawing_the_same_numbers():
    rng = np.random.default_rng(12)
    rng.normal(size=5)
    legacy = np.random.RandomState(4)
    value = {"rng": rng, "legacy": legacy, "again": rng}
    back = persist.loads(persist.dumps(value))
    assert back["rng"] is back["again"]
    same(back["rng"].normal(size=7), rng.normal(size=7), "normal")
    same(back["legacy"].rand(3), legacy.rand(3), "rand")
    same(back["rng"].spawn(1)[0].random(2), rng.spawn(1)[0].random(2), "spawned")


# the encoder for all nested values --------------------------------------------------------------
_floats = st.floats(allow_nan=True, allow_infinity=True)
_leaves = st.none() | st.booleans() | st.integers() | _floats | st.text(max_size=8) | st.binary(max_size=8) \
    | st.complex_numbers(allow_nan=True) | hnp.arrays(
        st.sampled_from([np.float64, np.float32, np.int64, np.uint8, np.bool_, np.complex128, "<U3", "M8[s]"]),
        hnp.array_shapes(min_dims=0, max_dims=3, max_side=4)) \
    | st.builds(lambda x: np.float32(x), st.floats(width=32)) | st.builds(np.int16, st.integers(-2**15, 2**15 - 1))
_keys = st.none() | st.booleans() | st.integers() | st.text(max_size=6) | st.tuples(st.integers(), st.text(max_size=3))
_values = st.recursive(_leaves, lambda inner: st.lists(inner, max_size=4) | st.tuples(inner, inner)
                       | st.dictionaries(_keys, inner, max_size=4) | st.frozensets(st.integers(), max_size=4)
                       | st.builds(lambda xs: collections.deque(xs, maxlen=6), st.lists(inner, max_size=4)),
                       max_leaves=12)


def equal(a, b) -> bool:
    """Equal in type and bits, recursively (NaN equal to itself, -0.0 not to 0.0)."""
    if type(a) is not type(b):
        return False
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes() and (
            a.flags.writeable == b.flags.writeable)
    if isinstance(a, (float, np.floating)):
        return np.asarray(a).tobytes() == np.asarray(b).tobytes()
    if isinstance(a, complex):
        return equal(a.real, b.real) and equal(a.imag, b.imag)
    if isinstance(a, dict):
        return list(a) == list(b) and all(equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) or type(a).__name__ == "deque":
        return len(a) == len(b) and all(equal(x, y) for x, y in zip(a, b)) and getattr(a, "maxlen", 0) == getattr(
            b, "maxlen", 0)
    return a == b


@settings(max_examples=150, deadline=None)
@given(_values)
def test_nested_values_round_trip_exactly(value):
    back = persist.loads(persist.dumps(value))
    assert equal(back, value), (value, back)


@settings(max_examples=60, deadline=None)
@given(hnp.arrays(np.float64, hnp.array_shapes(min_dims=1, max_dims=3, min_side=1, max_side=5),
                  elements=st.floats(-1e9, 1e9)), st.data())
def test_views_keep_their_aliasing(base, data):
    """Views of one array (slices, transposes, reversed steps) stay views of one array."""
    order = data.draw(st.sampled_from(["C", "F"]))
    base = np.array(base, order=order)
    index = tuple(data.draw(st.sampled_from([slice(None), slice(None, None, -1), slice(1, None, 2), 0]))
                  for _ in range(base.ndim))
    view = base[index]
    if not isinstance(view, np.ndarray) or view.ndim == 0 or not view.size:
        view = base.T
    back = persist.loads(persist.dumps({"base": base, "view": view, "t": base.T}))
    assert equal(back["view"], view) and equal(back["base"], base) and equal(back["t"], base.T)
    if view.size:
        back["view"][...] = -7.0  # writes through, as to the original's base
        view = view.copy()
        assert (back["base"] == -7.0).sum() >= 1
        assert np.shares_memory(back["view"], back["base"]) and np.shares_memory(back["t"], back["base"])


def test_shared_and_cyclic_references_stay_one_object():
    inner = [1.5, math.inf]
    cycle: dict = {"inner": inner, "again": inner}
    cycle["self"] = cycle
    ro = np.arange(3.0)
    ro.flags.writeable = False
    back = persist.loads(persist.dumps((cycle, ro, slice(1, None, 2), range(3, 9, 2))))
    assert back[0]["self"] is back[0] and back[0]["inner"] is back[0]["again"]
    assert not back[1].flags.writeable and back[2] == slice(1, None, 2) and back[3] == range(3, 9, 2)


def test_references_enums_and_named_tuples_round_trip():
    from estimators.core.base import CorrectRequest
    from estimators.core.lifting import lift
    from estimators.ibe.tracking import ContestKind

    est = MBE1(camera=Camera())
    request = CorrectRequest(est, np.ones((1, 3)), np.zeros((2, 1)))
    value = {"types": [float, int, type(None), np.float32, np.int8], "lift": lift, "update": est.update,
             "kind": list(ContestKind), "request": request}
    back = persist.loads(persist.dumps(value))
    assert back["types"] == value["types"] and back["lift"] is lift and back["kind"] == list(ContestKind)
    assert back["update"].__self__ is back["request"].est and back["update"].__func__ is MBE1.update
    same(back["request"].Y, request.Y, "Y")


@pytest.mark.slow
def test_python_controls_systems_keep_every_coefficient(tmp_path):
    """A tuned camera loop's designs: transfer functions and state-space systems."""
    env = gym.make("TipTiltMirror-v0")
    policy = FrameRatePolicy(env)
    loaded = FrameRatePolicy.load(_saved(policy, tmp_path))
    import control

    for a, b in zip(policy.designs, loaded.designs):
        same([np.asarray(x) for x in control.tfdata(a.controller)[:2]],
             [np.asarray(x) for x in control.tfdata(b.controller)[:2]], "controller")
        same(list(control.ssdata(a.plant)), list(control.ssdata(b.plant)), "plant")
        assert a.controller.dt == b.controller.dt and a.plant.name == b.plant.name
        assert a.margins == b.margins
    for a, b in zip(policy.controllers, loaded.controllers):
        same(list(control.ssdata(a)), list(control.ssdata(b)), "controllers")
    # what the loaded design computes (a frequency response) is the saved one's
    same(loaded.designs[0].loop(np.exp(0.3j)), policy.designs[0].loop(np.exp(0.3j)), "loop")


def test_a_legacy_random_state_keeps_its_cached_gaussian():
    legacy = np.random.RandomState(4)
    legacy.standard_normal()  # one of a pair: the other is cached
    back = persist.loads(persist.dumps(legacy))
    same(back.standard_normal(5), legacy.standard_normal(5), "standard_normal")


def test_a_header_naming_another_class_than_its_object_is_refused(saved_ekf):
    data = _with_header(saved_ekf, lambda h: h.update({"class": "estimators.ibe.estimator:IBE"}))
    with pytest.raises(persist.StateFileError) as err:
        persist.loads(data)
    assert err.value.field == "class" and "MomentEKF" in str(err.value)
    data = _with_header(saved_ekf, lambda h: h["root"].update(type="wrapper"))
    with pytest.raises(persist.StateFileError) as err:
        persist.loads(data)
    assert err.value.field == "root.type"


@pytest.mark.parametrize("kind", [MBE1, pytest.param(IBE, marks=pytest.mark.slow)], ids=["mbe1", "ibe"])
def test_the_vector_wrapper_saved_mid_episode_goes_on_bit_for_bit(kind):
    """A batch of three envs' estimators and their shared bookkeeping, saved mid-period."""
    from blur_env.vector import TipTiltMirrorVectorEnv

    def world():
        return TipTiltMirrorVectorEnv(num_envs=3, max_frames=6, autoreset_mode="SameStep")

    vec = world()
    wrapped = estimators.VectorFastStateObservation(vec, lambda: kind.from_env(vec.env))
    rng = np.random.default_rng(0)
    actions = [rng.uniform(-0.3, 0.3, (3, 1)).astype(np.float32) for _ in range(1800)]
    obs, _ = wrapped.reset(seed=5)
    k = 1111
    for a in actions[:k]:
        obs, *_ = wrapped.step(a)
    data = persist.dumps((wrapped, obs))
    replay = world()
    replay.reset(seed=5)
    for a in actions[:k]:
        replay.step(a)
    loaded, obs2 = persist.loads(data, env=replay)
    assert loaded.env is replay
    same(obs2, obs, "obs at the save")
    for i, a in enumerate(actions[k:], k):
        step, step2 = wrapped.step(a), loaded.step(a)
        same(list(step[:4]), list(step2[:4]), f"step {i}")
        for j, (e1, e2) in enumerate(zip(wrapped._tracks, loaded._tracks)):
            same(e1.estimator.x_post, e2.estimator.x_post, f"step {i} env {j} x_post")
