"""The step model (blur_env.step_model): frozen named data shared by the single and the
batched env, and its decisions, the same for a number as for a batch of them."""

from __future__ import annotations

import copy
import dataclasses
import math
import pickle

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import blur_env
from blur_env import Camera, GaussianKernel, InvalidInputError, Timing, TipTiltMirrorEnv
from blur_env.step_model import StepModel
from blur_env.vector import TipTiltMirrorVectorEnv

VIBRATION = blur_env.TASKS["TipTiltMirrorVibration-v0"]["disturbance"]
SQUARE = Camera(shape=(48, 48), kernel=GaussianKernel(3.0, 30000.0, (24.0, 24.0)))
SMALL = Timing(frame_steps=40, exposure_steps=10, start_step=5, readout_steps=50)
TWO_AXES = {"axes": 2, "camera": SQUARE, "timing": SMALL, "reference": (1.0, -2.0), "action_penalty": 0.5}
FIELDS = ("A", "B", "Bw", "C", "D", "start_step", "frame_steps", "exposure_steps", "readout_steps",
          "control_steps", "action_scale", "action_penalty", "reference", "reward_scale", "cost_scale", "output_low",
          "output_high", "exit_penalty", "truncation_step")


def _model(**kw) -> StepModel:
    return TipTiltMirrorEnv(**kw).step_model


def test_the_model_is_frozen_and_its_fields_are_named():
    m = _model(**TWO_AXES)
    assert isinstance(m, StepModel)
    assert tuple(f.name for f in dataclasses.fields(m) if f.init) == FIELDS
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.action_penalty = 2.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        m.M = np.zeros_like(m.M)
    for name in ("A", "B", "Bw", "C", "D", "M"):  # the arrays too: read-only
        with pytest.raises(ValueError, match="read-only"):
            getattr(m, name)[0, ...] = 1.0
    assert isinstance(m.action_scale, tuple) and isinstance(m.reference, tuple)
    assert (m.axes, m.nx, m.nz, m.first_close) == (2, 4, 8, SMALL.start_step + SMALL.exposure_steps - 1)


def test_the_model_holds_the_envs_constants():
    env = TipTiltMirrorEnv(control_steps=10, max_frames=3, **TWO_AXES)
    m, t, st_ = env.step_model, env.timing, env.stacked
    np.testing.assert_array_equal(m.M[: m.nx, : m.nx], st_.A)
    np.testing.assert_array_equal(m.M[m.nz :, : m.nx], st_.C)
    np.testing.assert_array_equal(m.M[m.nz :, m.nx : m.nx + 2], np.diag(st_.D))
    np.testing.assert_array_equal(m.M[m.nx : m.nz], 0.0)  # room for u(k+1), w(k+1)
    assert (m.start_step, m.frame_steps, m.exposure_steps, m.readout_steps) == (5, 40, 10, 50)
    assert m.control_steps == env.control_steps == 10
    assert m.truncation_step == t.frame_start(3)
    assert m.reward_weight == 1.0 / env.reward_scale**2 and m.reference == (1.0, -2.0)
    assert m.exit_penalty == env.exit_penalty == 0.0  # "auto": leaving forfeits the rest, nothing more
    lo, hi = env.camera.output_bounds(2)
    assert m.output_low == tuple(lo) and m.output_high == tuple(hi)
    assert m.action_scale == tuple(env.action_scale)
    endless = _model(max_frames=None)
    assert endless.truncation_step == math.inf
    with pytest.raises(AttributeError):  # the env's step constants read the model's
        env.action_penalty = 1.0


def test_the_single_and_the_batched_env_share_one_model():
    vec = TipTiltMirrorVectorEnv(num_envs=3, control_steps=4, **TWO_AXES)
    assert vec.step_model is vec.env.step_model
    made = gym.make_vec("TipTiltMirror-v0", num_envs=2, vectorization_mode="vector_entry_point",
                        control_steps=4, **TWO_AXES)
    single = gym.make("TipTiltMirror-v0", control_steps=4, **TWO_AXES).unwrapped
    assert made.step_model == single.step_model == vec.step_model  # equal arguments, equal models
    assert hash(made.step_model) == hash(vec.step_model)
    assert made.step_model is not vec.step_model
    assert _model(**TWO_AXES) != vec.step_model  # control_steps differs
    assert _model(action_penalty=0.1) != _model() and _model(reference=1.0) != _model()
    assert _model() != "a model" and len({_model(), _model(), _model(control_steps=2)}) == 2


def test_a_model_rebuilt_from_its_fields_is_equal_and_checked():
    m = _model(**TWO_AXES)
    again = StepModel(**{name: getattr(m, name) for name in FIELDS})
    assert again == m and hash(again) == hash(m)
    np.testing.assert_array_equal(again.M, m.M)
    for copied in (pickle.loads(pickle.dumps(m)), copy.deepcopy(m)):
        assert copied == m and not copied.M.flags.writeable and not copied.A.flags.writeable
        np.testing.assert_array_equal(copied.M, m.M)
    other = dataclasses.replace(m, action_penalty=0.0)
    assert other != m and other.action_penalty == 0.0 and other.inputs([0.5, 0.5], [0.0, 0.0]) == 0.0


@pytest.mark.parametrize("change, error, match", [
    ({"A": np.zeros((2, 3))}, ValueError, r"StepModel\.A must be a square matrix \(nx, nx\), nx >= 1, got shape"),
    ({"A": np.zeros((3, 3))}, ValueError, r"StepModel\.B must have shape \(3, 1\) \(nx from StepModel\.A"),
    ({"D": np.zeros(3)}, ValueError, r"StepModel\.B must have shape \(2, 3\)"),
    ({"D": 0.0}, ValueError, r"StepModel\.D must have shape \(axes,\), axes >= 1, got shape \(\)"),
    ({"C": [["x", 0.0]]}, InvalidInputError, r"StepModel\.C must hold real numbers"),
    ({"B": [[np.nan], [0.0]]}, ValueError, r"StepModel\.B must be finite"),
    ({"frame_steps": 2.5}, InvalidInputError, r"StepModel\.frame_steps must be an integer"),
    ({"exposure_steps": 400}, ValueError, r"StepModel\.exposure_steps must be <= 399"),
    ({"control_steps": 0}, ValueError, r"StepModel\.control_steps must be >= 1"),
    ({"truncation_step": 1.5}, InvalidInputError, r"StepModel\.truncation_step must be an integer"),
    ({"action_scale": (1.0, 2.0)}, ValueError, r"StepModel\.action_scale must hold 1 value"),
    ({"reference": "0"}, InvalidInputError, r"StepModel\.reference must hold 1 real"),
    ({"reference": (math.inf,)}, ValueError, r"StepModel\.reference\[0\] must be finite"),
    ({"reward_scale": 0.0}, ValueError, r"StepModel\.reward_scale must be > 0"),
    ({"reward_scale": 1e-200}, ValueError, r"StepModel\.reward_scale must give a finite"),
    ({"reward_scale": 1e200}, ValueError, r"StepModel\.reward_scale must give a finite"),
    ({"action_penalty": -1.0}, ValueError, r"StepModel\.action_penalty must be >= 0"),
    ({"cost_scale": 0.5}, ValueError, r"StepModel\.cost_scale must be >= 1"),
    ({"cost_scale": 1e101}, ValueError, r"StepModel\.cost_scale must be <= 1e\+100"),
    ({"cost_scale": math.nan}, ValueError, r"StepModel\.cost_scale must be finite"),
    ({"cost_scale": "1"}, InvalidInputError, r"StepModel\.cost_scale must be a real number"),
    ({"exit_penalty": -1.0}, ValueError, r"StepModel\.exit_penalty must be >= 0"),
    ({"exit_penalty": 100.5}, ValueError, r"StepModel\.exit_penalty must be <= 100"),
    ({"output_low": (2000.0,)}, ValueError, r"StepModel\.output_low must not exceed"),
])
def test_bad_fields_are_refused_naming_them(change, error, match):
    m = _model()
    with pytest.raises(error, match=match) as info:
        StepModel(**{**{name: getattr(m, name) for name in FIELDS}, **change})
    assert info.value.field.startswith("StepModel.")


# --- the decisions: a number is a batch of one ------------------------------------------------

MODELS = {
    "row sensor": _model(action_penalty=0.25, reference=3.0),
    "two axes, long read-out": _model(max_frames=None, **TWO_AXES),
}
steps = st.lists(st.integers(0, 5000), min_size=1, max_size=12)


@settings(max_examples=60, deadline=None)
@given(name=st.sampled_from(list(MODELS)), ks=steps, frames=st.lists(st.integers(-1, 100), min_size=12, max_size=12))
def test_the_frame_cycle_decisions_agree_for_numbers_and_batches(name, ks, frames):
    m = MODELS[name]
    k, f = np.array(ks), np.array(frames[: len(ks)])
    i, exposed = m.exposure(k)
    age, exposing = m.phase(k, f)
    for n, (kn, fn) in enumerate(zip(ks, frames)):
        assert m.exposure(kn) == (i[n], exposed[n])
        assert m.phase(kn, fn) == (age[n], exposing[n])
        assert m.truncates(kn) == m.truncates(k)[n] and m.exit_cost(kn) == m.exit_cost(k)[n]
        assert m.next_close(kn) == m.next_close(k)[n] and m.delivery_step(kn) == m.delivery_step(k)[n]
        if exposed[n]:
            assert m.closes(i[n]) == m.closes(i)[n] and m.frame_of(kn) == m.frame_of(k)[n]


@settings(max_examples=60, deadline=None)
@given(name=st.sampled_from(list(MODELS)), k=st.integers(0, 3000))
def test_the_frame_cycle_follows_the_timing(name, k):
    m = MODELS[name]
    t = Timing(tf=1e-3, frame_steps=m.frame_steps, exposure_steps=m.exposure_steps, start_step=m.start_step,
               readout_steps=m.readout_steps)
    j, slot = t.locate(k)
    i, exposed = m.exposure(k)
    assert exposed == (j >= 0 and slot < t.exposure_steps) and (not exposed or i == slot)
    closing = [c for c in range(k, k + m.frame_steps + 1) if m.exposure(c)[1] and m.closes(m.exposure(c)[0])]
    assert m.next_close(k) == closing[0]  # the first step at or after k that closes an exposure
    if exposed and m.closes(i):
        assert m.frame_of(k) == j and m.delivery_step(k) == t.delivery_step(j)
    age, exposing = m.phase(k, j if j >= 0 else -1)
    assert exposing == exposed
    assert age == (k if j < 0 else k - 1 - (t.frame_start(j) + t.exposure_steps - 1))
    assert m.exit_cost(k) == m.exit_penalty  # once, whatever the steps left
    assert m.truncates(k) == (k >= m.truncation_step)


reals = st.floats(-3000.0, 3000.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(name=st.sampled_from(list(MODELS)), rows=st.lists(st.tuples(reals, reals, st.floats(-2.0, 2.0)),
                                                        min_size=1, max_size=10))
def test_the_reward_and_input_decisions_agree_for_numbers_and_batches(name, rows):
    m = MODELS[name]
    Y = np.array([r[: m.axes] for r in rows])  # (B, axes)
    A = np.array([[r[2]] * m.axes for r in rows])
    U = np.empty_like(A)
    costs = m.inputs(A.T, U.T)
    reward, inside = m.score(Y.T, costs)
    for b in range(len(rows)):
        u = [0.0] * m.axes
        c = m.inputs(A[b].tolist(), u)
        assert u == U[b].tolist() and c == (costs[b] if np.ndim(costs) else costs)  # bit for bit
        clipped = np.clip(A[b], -1.0, 1.0)
        np.testing.assert_array_equal(u, clipped * np.array(m.action_scale))
        assert c == pytest.approx(m.action_penalty * float(np.sum(clipped**2)), rel=1e-15)
        cb, ib = m.score(Y[b].tolist(), c)
        assert (cb, ib) == (reward[b], inside[b])
        err2 = float(np.sum((Y[b] - np.array(m.reference)) ** 2))
        cost = err2 * m.reward_weight + c
        assert cb == pytest.approx(0.5 / (1.0 + cost) + 0.5 / (1.0 + cost / m.cost_scale), rel=1e-12)
        assert 0.0 < cb <= 1.0
        assert ib == bool(np.all((np.array(m.output_low) <= Y[b]) & (Y[b] <= np.array(m.output_high))))


def test_a_nan_output_leaves_the_sensor():
    m = MODELS["two axes, long read-out"]
    assert m.score([0.0, 0.0], 0.0)[1] and not m.score([0.0, math.nan], 0.0)[1]
    assert m.score(np.array([[0.0, 0.0], [math.nan, 0.0]]), 0.0)[1].tolist() == [False, True]


# --- one step implementation: the single env is the batch of one ------------------------------

SETUPS = {
    "row sensor": {"max_frames": 1},
    "held actions, vibration, penalty": {"control_steps": 7, "disturbance": VIBRATION, "max_frames": 3,
                                         "action_penalty": 0.3},
    "two axes, long read-out": {**TWO_AXES, "max_frames": 4},
}


@pytest.mark.parametrize("name", list(SETUPS))
def test_the_single_env_steps_as_the_batch_of_one(name):
    """Random actions (some beyond [-1, 1], clipped), restarts where an episode ends: every
    decision (flags, frames, frame age, exposing, the input) the same, the state, output and
    reward to the rounding of one matrix product against another."""
    kwargs = SETUPS[name]
    single, batch = TipTiltMirrorEnv(**kwargs), TipTiltMirrorVectorEnv(num_envs=1, **kwargs)
    o, info = single.reset(seed=7)
    ob, ib = batch.reset(seed=7)
    np.testing.assert_array_equal(info["state"], ib["state"][0])
    rng = np.random.default_rng(2)
    ends = frames = 0
    for _ in range(600):
        a = rng.uniform(-1.4, 1.4, single.axes).astype(np.float32)
        o, r, te, tr, info = single.step(a)
        ob, rb, teb, trb, ib = batch.step(a[None])
        assert (te, tr) == (teb[0], trb[0])
        assert (info["step"], info["frame_index"], info["frame_ready"]) == (
            ib["step"][0], ib["frame_index"][0], ib["frame_ready"][0])
        assert (o["new_frame"], o["exposing"], o["frame_age"][0]) == (
            ob["new_frame"][0], ob["exposing"][0], ob["frame_age"][0, 0])
        np.testing.assert_array_equal(info["input"], ib["input"][0])
        np.testing.assert_array_equal(o["image"], ob["image"][0])
        assert r == pytest.approx(rb[0], rel=1e-9, abs=1e-9)
        np.testing.assert_allclose(info["state"], ib["state"][0], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(info["output"], ib["output"][0], rtol=1e-9, atol=1e-9)
        frames += int(o["new_frame"])
        if te or tr:
            ends += 1
            single.reset()
            batch.reset()  # the streams go on, env by env
    assert frames > 0 and ends > 0
