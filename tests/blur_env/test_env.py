"""The Gymnasium environment TipTiltMirror-v0: API conformance, timing, dynamics, frames, errors."""

from __future__ import annotations

import dataclasses
import re
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from scipy.linalg import block_diag

import blur_env  # noqa: F401  (registers TipTiltMirror-v0)
from blur_env import (
    BandLimited,
    Camera,
    GaussianKernel,
    InvalidInputError,
    Plant,
    Timing,
    Vibration,
    White,
    discretize,
)

SMALL = Timing(frame_steps=10, exposure_steps=4, start_step=3, readout_steps=2)


def make(plant=None, timing=None, camera=None, axes=1, disturbance=None, **kw):
    return gymnasium.make(
        "TipTiltMirror-v0",
        plant=plant,
        timing=timing,
        camera=camera,
        axes=axes,
        disturbance=disturbance,
        **kw,
    )


def noiseless(shape=(1, 1600), kernel=None) -> Camera:
    kernel = GaussianKernel() if kernel is None else kernel
    return Camera(shape=shape, kernel=kernel, read_noise=0.0, gain=None, bits=None, background=0.0)


def camera_2d(size=64, sigma=3.0, **kw) -> Camera:
    return Camera(shape=(size, size), kernel=GaussianKernel(sigma, 30000.0, (size / 2, size / 2)),
                  **kw)


def fsm_with_lag(pole: float = 50.0) -> Plant:
    """The paper's FSM driven through a first-order lag pole / (s + pole): order 3."""
    A = np.array([[0.0, -400.0, 1.0], [1.0, -0.6, 0.0], [0.0, 0.0, -pole]])
    return Plant(A=A, B=[[0.0], [0.0], [pole]], C=[[0.0, 900.0, 0.0]])


def second_order(wn: float, zeta: float, gain: float) -> Plant:
    return Plant(A=[[0.0, -wn * wn], [1.0, -2 * zeta * wn]], B=[[1.0], [0.0]],
                 C=[[0.0, gain * wn * wn]])


def run(env, actions, seed=None, options=None):
    """Reset, then step through ``actions``; returns the reset pair and per-step records."""
    obs0, info0 = env.reset(seed=seed, options=options)
    steps = []
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        steps.append((obs, r, term, trunc, info))
        if term or trunc:
            break
    return (obs0, info0), steps


# --- API conformance -----------------------------------------------------------------------------


def _check_strict(env):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(env.unwrapped)


def test_check_env_default():
    env = make()
    _check_strict(env)
    env.close()


def test_check_env_two_axes_with_disturbance():
    env = make(camera=camera_2d(64), axes=2,
               disturbance=Vibration(frequencies=(5.0, 40.0), amplitudes=(20.0, 5.0)))
    _check_strict(env)
    env.close()


def test_check_env_band_limited_dict_disturbance():
    env = make(camera=camera_2d(64), axes=2,
               disturbance={"kind": "band_limited", "std": 2.0, "cutoff": 10.0})
    _check_strict(env)


def test_check_env_readout_delay():
    env = make(timing=Timing(frame_steps=20, exposure_steps=5, start_step=2, readout_steps=3))
    _check_strict(env)


def test_check_env_rgb_array():
    env = make(timing=SMALL, render_mode="rgb_array")
    _check_strict(env)


def test_check_env_without_adc():
    """Without an ADC the image Box is (nearly) unbounded; gymnasium only warns on infinite ones."""
    env = make(timing=SMALL, camera=noiseless())
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.filterwarnings("ignore", message=".*infinity.*")
        gym_check_env(env.unwrapped)


def test_stable_baselines3_check_env():
    sb3_checker = pytest.importorskip("stable_baselines3.common.env_checker")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sb3_checker.check_env(make().unwrapped)
        sb3_checker.check_env(make(camera=camera_2d(64), axes=2,
                                   disturbance=BandLimited()).unwrapped)


def test_spaces():
    env = make()
    assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (1,), np.float32)
    img_space = env.observation_space["image"]
    assert img_space.shape == (1, 1600) and img_space.dtype == np.float32
    assert img_space.low.min() == 0.0 and img_space.high.max() == 4095.0
    assert env.observation_space["new_frame"] == gymnasium.spaces.Discrete(2)
    env2 = make(camera=noiseless(), axes=1)
    big = np.finfo(np.float32).max  # without an ADC: unbounded (or the whole float32 range)
    assert np.all(env2.observation_space["image"].high >= big)
    assert np.all(env2.observation_space["image"].low <= -big)
    env3 = make(camera=camera_2d(32), axes=2)
    assert env3.action_space.shape == (2,)
    assert env3.observation_space["image"].shape == (32, 32)


# --- timing --------------------------------------------------------------------------------------

TIMINGS = [
    Timing(frame_steps=10, exposure_steps=4, start_step=3, readout_steps=2),
    Timing(frame_steps=10, exposure_steps=4),
    Timing(frame_steps=7, exposure_steps=6, start_step=5),
    Timing(frame_steps=5, exposure_steps=1, start_step=2, readout_steps=9),
    Timing(frame_steps=2, exposure_steps=1),
    Timing(frame_steps=40, exposure_steps=10, start_step=13, readout_steps=30),
]


def _frame_records(env, timing, frames, seed=0, axes=1):
    rng = np.random.default_rng(seed)
    total = timing.delivery_step(frames - 1) + timing.frame_steps + 1
    actions = rng.uniform(-0.3, 0.3, size=(total, axes)).astype(np.float32)
    x0 = np.zeros(axes * env.unwrapped.n)
    return run(env, actions, seed=seed, options={"state": x0})


@pytest.mark.parametrize("timing", TIMINGS, ids=str)
@pytest.mark.parametrize("axes", [1, 2])
def test_frame_arrives_exactly_on_delivery_step(timing, axes):
    camera = noiseless() if axes == 1 else noiseless((40, 40), GaussianKernel(2.0, 3e4, (20, 20)))
    env = make(timing=timing, camera=camera, axes=axes, max_frames=None)
    frames = 4
    _, steps = _frame_records(env, timing, frames, axes=axes)
    deliveries = {timing.delivery_step(j): j for j in range(frames + 2)}
    last_index = -1
    for k, (obs, _, term, trunc, info) in enumerate(steps):
        assert not term and not trunc
        assert info["step"] == k + 1
        if k in deliveries:
            j = deliveries[k]
            assert info["frame_ready"] is True
            assert info["frame_index"] == j
            assert obs["new_frame"] == 1
            assert np.any(obs["image"] != 0)
            last_index = j
        else:
            assert info["frame_ready"] is False
            assert obs["new_frame"] == 0
            assert info["frame_index"] == last_index  # never earlier
            if last_index == -1:
                np.testing.assert_array_equal(obs["image"], 0.0)
    assert last_index >= frames - 1


@pytest.mark.parametrize("timing", TIMINGS, ids=str)
@pytest.mark.parametrize("axes", [1, 2])
def test_noiseless_frame_equals_camera_expected_of_exposed_outputs(timing, axes):
    camera = noiseless() if axes == 1 else noiseless((40, 40), GaussianKernel(2.0, 3e4, (20, 20)))
    env = make(timing=timing, camera=camera, axes=axes, max_frames=None)
    frames = 3
    _, steps = _frame_records(env, timing, frames, seed=1, axes=axes)
    outputs = np.array([info["output"] for *_, info in steps])
    assert outputs.shape == (len(steps), axes)
    for j in range(frames):
        k_deliver = timing.delivery_step(j)
        obs, *_, info = steps[k_deliver]
        assert info["frame_index"] == j
        exposed = [timing.frame_start(j) + i for i in range(timing.exposure_steps)]
        assert all(timing.is_exposed(k) for k in exposed)
        want = camera.expected(outputs[exposed], timing.tf)
        assert obs["image"].dtype == np.float32
        np.testing.assert_allclose(obs["image"], want, rtol=1e-6, atol=1e-6 * want.max())
        # the frame persists until the next one
        if k_deliver + 1 < len(steps) and k_deliver + 1 != timing.delivery_step(j + 1):
            np.testing.assert_array_equal(steps[k_deliver + 1][0]["image"], obs["image"])


def test_frame_path_is_the_exposed_positions():
    camera = noiseless()
    env = make(timing=SMALL, camera=camera, max_frames=None)
    base = env.unwrapped
    env.reset(seed=0, options={"state": [0.05, 0.01]})
    assert base.frame_path is None  # no frame after reset
    rng = np.random.default_rng(0)
    outputs = []
    for k in range(SMALL.delivery_step(2) + 1):
        _, _, _, _, info = env.step(rng.uniform(-1, 1, size=1).astype(np.float32))
        outputs.append(info["output"].copy())
        if info["frame_ready"]:
            j = info["frame_index"]
            exposed = [SMALL.frame_start(j) + i for i in range(SMALL.exposure_steps)]
            np.testing.assert_allclose(
                base.frame_path, camera.positions(np.array(outputs)[exposed]), rtol=1e-12
            )
        elif k < SMALL.delivery_step(0):
            assert base.frame_path is None


# --- dynamics ------------------------------------------------------------------------------------


def _check_dynamics(env, plants, actions, x0):
    base = env.unwrapped
    d = [discretize(p, base.timing.tf) for p in plants]
    Ad = block_diag(*[q.A for q in d])
    Bd = block_diag(*[q.B for q in d])
    C = block_diag(*[q.C for q in d])
    D = np.array([q.D[0, 0] for q in d])
    _, info = env.reset(seed=0, options={"state": x0})
    np.testing.assert_array_equal(info["state"], x0)
    x = np.asarray(x0, dtype=float)
    for a in actions:
        _, _, term, trunc, info = env.step(a)
        u = np.clip(a, -1, 1) * base.action_scale
        np.testing.assert_allclose(info["input"], u, rtol=1e-12, atol=0)
        np.testing.assert_allclose(info["output"], C @ x + D * u, rtol=1e-10, atol=1e-10)
        x = Ad @ x + Bd @ u
        np.testing.assert_allclose(info["state"], x, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(base.state, x, rtol=1e-10, atol=1e-12)
        assert not term


def test_state_follows_discretized_dynamics_fsm():
    rng = np.random.default_rng(0)
    env = make(timing=SMALL)
    actions = rng.uniform(-1, 1, size=(200, 1)).astype(np.float32)
    _check_dynamics(env, [Plant.fsm()], actions, np.array([0.3, -0.05]))


def test_actions_are_clipped():
    env = make(timing=SMALL, max_frames=None)
    base = env.unwrapped
    env.reset(seed=0, options={"state": [0.0, 0.0]})
    _, _, _, _, info = env.step(np.array([5.0]))
    np.testing.assert_allclose(info["input"], base.action_scale)
    _, _, _, _, info = env.step(np.array([-5.0]))
    np.testing.assert_allclose(info["input"], -base.action_scale)


def test_default_action_scale_reaches_three_sigma_from_edge():
    env = make()
    base = env.unwrapped
    dist = 799.5 - 3 * 15.0  # nearest edge from eta0 = 800, less 3 sigma
    assert abs(Plant.fsm().dc_gain()) * base.action_scale[0] == pytest.approx(dist)


def test_scalar_action_accepted_for_one_axis():
    env = make(timing=SMALL)
    env.reset(seed=0)
    env.step(np.float32(0.1))
    env.step(np.array(0.1))
    env.step([0.1])


@pytest.mark.parametrize("axes", [1, 2])
def test_higher_order_plant(axes):
    plant = fsm_with_lag()
    cam = camera_2d(64) if axes == 2 else None
    env = make(plant=plant, timing=SMALL, camera=cam, axes=axes)
    assert env.unwrapped.n == 3
    obs, info = env.reset(seed=0)
    assert info["state"].shape == (3 * axes,)
    rng = np.random.default_rng(1)
    actions = rng.uniform(-0.3, 0.3, size=(150, axes))
    x0 = rng.normal(scale=0.003, size=3 * axes)
    _check_dynamics(env, [plant] * axes, actions, x0)
    _check_strict(env)


def test_two_axes_with_different_plants_of_the_same_order():
    plants = [fsm_with_lag(50.0), fsm_with_lag(200.0)]
    env = make(plant=plants, timing=SMALL, camera=camera_2d(64), axes=2)
    rng = np.random.default_rng(2)
    _check_dynamics(env, plants, rng.uniform(-0.3, 0.3, size=(150, 2)),
                    rng.normal(scale=0.01, size=6))
    plants2 = [Plant.fsm(), second_order(35.0, 0.05, 2.0)]
    env2 = make(plant=plants2, timing=SMALL, camera=camera_2d(64), axes=2)
    _check_dynamics(env2, plants2, rng.uniform(-0.3, 0.3, size=(150, 2)), np.zeros(4))
    # the axes really differ
    s = env2.unwrapped.action_scale
    assert s[0] != pytest.approx(s[1])


def test_feedthrough_plant():
    plant = Plant(A=[[-30.0]], B=[[30.0]], C=[[100.0]], D=[[50.0]])
    env = make(plant=plant, timing=SMALL)
    rng = np.random.default_rng(4)
    _check_dynamics(env, [plant], rng.uniform(-0.5, 0.5, size=(60, 1)), np.array([0.1]))


@pytest.mark.parametrize("axes", [1, 2])
def test_disturbance_enters_through_bw(axes):
    """x(k+1) = Ad x + Bd u + Bwd w, with w replayed from the env's seeded generator."""
    from gymnasium.utils.seeding import np_random

    plant = Plant(A=[[0.0, -400.0], [1.0, -0.6]], B=[[1.0], [0.0]], C=[[0.0, 900.0]],
                  Bw=[[0.3], [2.0]])
    dist = White(std=0.5)
    timing = Timing(frame_steps=10, exposure_steps=4, start_step=3)
    cam = noiseless() if axes == 1 else noiseless((40, 40), GaussianKernel(2.0, 3e4, (20, 20)))
    env = make(plant=plant, timing=timing, camera=cam, axes=axes, disturbance=dist)
    base = env.unwrapped
    d = discretize(plant, timing.tf)
    Ad = block_diag(*[d.A] * axes)
    Bd = block_diag(*[d.B] * axes)
    Bwd = block_diag(*[d.Bw] * axes)
    assert not np.allclose(d.Bw, d.B)
    x = np.zeros(2 * axes)
    env.reset(seed=11, options={"state": x})
    rng, _ = np_random(11)
    state = dist.init(rng, axes, timing.tf)
    rng2 = np.random.default_rng(5)
    for _block in range(4):
        w_block, state = dist.sample(state, rng, timing.frame_steps)
        for w in w_block:
            a = rng2.uniform(-0.2, 0.2, size=axes)
            _, _, term, _, info = env.step(a)
            u = a * base.action_scale
            x = Ad @ x + Bd @ u + Bwd @ w
            np.testing.assert_allclose(info["state"], x, rtol=1e-9, atol=1e-12)
            assert not term


def test_reset_state_option_sets_state():
    env = make(camera=camera_2d(32), axes=2)
    x0 = np.array([0.1, 0.002, -0.2, 0.001])
    _, info = env.reset(seed=3, options={"state": x0})
    np.testing.assert_array_equal(info["state"], x0)
    np.testing.assert_allclose(info["output"], [900 * 0.002, 900 * 0.001])
    np.testing.assert_array_equal(env.unwrapped.state, x0)
    assert info["frame_index"] == -1 and info["frame_ready"] is False and info["step"] == 0
    # None means: draw
    _, info = env.reset(seed=3, options={"state": None})
    assert not np.array_equal(info["state"], x0)


def test_disturbance_enters_the_dynamics():
    dist = BandLimited(std=50.0, cutoff=20.0)
    env_d = make(timing=SMALL, disturbance=dist)
    env_0 = make(timing=SMALL)
    acts = np.zeros((50, 1), dtype=np.float32)
    _, sd = run(env_d, acts, seed=0, options={"state": [0.0, 0.0]})
    _, s0 = run(env_0, acts, seed=0, options={"state": [0.0, 0.0]})
    np.testing.assert_array_equal(s0[-1][4]["state"], 0.0)
    assert np.abs(sd[-1][4]["state"]).max() > 0
    # the input reported is the control input only
    np.testing.assert_array_equal(sd[-1][4]["input"], 0.0)


# --- reproducibility -----------------------------------------------------------------------------


def _episode(env, seed, n):
    rng = np.random.default_rng(100)
    acts = rng.uniform(-1, 1, size=(n, env.unwrapped.axes)).astype(np.float32)
    return run(env, acts, seed=seed)


def _assert_same(ep1, ep2):
    (o1, i1), s1 = ep1
    (o2, i2), s2 = ep2
    np.testing.assert_array_equal(o1["image"], o2["image"])
    np.testing.assert_array_equal(i1["state"], i2["state"])
    assert len(s1) == len(s2)
    for a, b in zip(s1, s2, strict=True):
        np.testing.assert_array_equal(a[0]["image"], b[0]["image"])
        assert a[0]["new_frame"] == b[0]["new_frame"]
        assert a[1:4] == b[1:4]
        assert a[4].keys() == b[4].keys()
        for key in a[4]:
            np.testing.assert_array_equal(a[4][key], b[4][key])


@pytest.mark.parametrize(
    "kwargs",
    [
        {"timing": SMALL},
        {"timing": SMALL, "camera": camera_2d(32), "axes": 2, "disturbance": BandLimited()},
        {"timing": Timing(frame_steps=50, exposure_steps=20, start_step=5),
         "disturbance": {"kind": "white", "std": 1.0}},
    ],
    ids=["default_camera", "two_axes_band_limited", "white"],
)
def test_same_seed_same_episode_different_seed_different(kwargs):
    env1, env2 = make(**kwargs), make(**kwargs)
    e1 = _episode(env1, 42, 120)
    e2 = _episode(env2, 42, 120)
    _assert_same(e1, e2)
    # and again on the same env instance
    _assert_same(_episode(env1, 42, 120), e1)
    e3 = _episode(env2, 43, 120)
    assert not np.array_equal(e1[0][1]["state"], e3[0][1]["state"])
    frames1 = [s[0]["image"] for s in e1[1] if s[4]["frame_ready"]]
    frames3 = [s[0]["image"] for s in e3[1] if s[4]["frame_ready"]]
    assert frames1 and frames3
    assert not np.array_equal(frames1[0], frames3[0])


def test_same_state_and_seed_same_noise():
    env = make(timing=SMALL)
    x0 = {"state": [0.1, 0.01]}
    acts = np.zeros((30, 1), dtype=np.float32)
    _, s1 = run(env, acts, seed=5, options=x0)
    _, s2 = run(env, acts, seed=5, options=x0)
    _, s3 = run(env, acts, seed=6, options=x0)
    k = SMALL.delivery_step(0)
    np.testing.assert_array_equal(s1[k][0]["image"], s2[k][0]["image"])
    assert not np.array_equal(s1[k][0]["image"], s3[k][0]["image"])  # read/shot noise differs


# --- episode end ---------------------------------------------------------------------------------


def test_terminates_when_spot_leaves_sensor_under_large_constant_action():
    env = make(max_frames=None)
    base = env.unwrapped
    env.reset(seed=0, options={"state": [0.0, 0.0]})
    for k in range(2000):  # noqa: B007  (k is checked after the loop)
        _, _, term, trunc, info = env.step(np.array([1.0], dtype=np.float32))
        on = bool(base.camera.on_sensor(info["output"]))
        assert term == (not on)
        assert not trunc
        if term:
            break
    assert term, "a resonant mirror overshoots off the sensor under a full constant input"
    assert k > 10


def test_terminates_immediately_with_large_initial_state():
    env = make()
    env.reset(seed=0, options={"state": [0.0, 1.0]})  # y = 900 px: 1700 > 1599.5
    _, _, term, trunc, info = env.step(np.zeros(1, dtype=np.float32))
    assert term and not trunc
    assert info["output"][0] == pytest.approx(900.0)


def test_terminates_on_second_axis():
    env = make(camera=camera_2d(32), axes=2)
    env.reset(seed=0, options={"state": [0.0, 0.0, 0.0, 0.02]})  # y_v = 18 px > 15.5
    _, _, term, _, _ = env.step(np.zeros(2, dtype=np.float32))
    assert term


@pytest.mark.parametrize("max_frames", [1, 3])
def test_truncation_at_max_frames(max_frames):
    env = make(timing=SMALL, max_frames=max_frames)
    last = SMALL.start_step + max_frames * SMALL.frame_steps
    env.unwrapped.reset(seed=0, options={"state": [0.0, 0.0]})
    for k in range(1, last + 1):
        _, _, term, trunc, info = env.unwrapped.step(np.zeros(1, dtype=np.float32))
        assert not term
        assert info["step"] == k
        assert trunc == (k == last)


@pytest.mark.parametrize(
    "timing",
    [SMALL, Timing(frame_steps=10, exposure_steps=4, readout_steps=6),
     Timing(frame_steps=7, exposure_steps=6, start_step=5, readout_steps=1)],
    ids=str,
)
def test_every_frame_of_an_episode_is_delivered(timing):
    """With readout_steps <= N - Ne the last frame arrives at or before truncation."""
    assert timing.readout_steps <= timing.frame_steps - timing.exposure_steps
    env = make(timing=timing, max_frames=4)
    env.reset(seed=0, options={"state": [0.0, 0.0]})
    got = []
    while True:
        _, _, term, trunc, info = env.step(np.zeros(1, dtype=np.float32))
        if info["frame_ready"]:
            got.append(info["frame_index"])
        if term or trunc:
            break
    assert got == [0, 1, 2, 3]


def test_no_truncation_without_max_frames():
    env = make(timing=SMALL, max_frames=None)
    env.reset(seed=0, options={"state": [0.0, 0.0]})
    for _ in range(500):
        _, _, _, trunc, _ = env.step(np.zeros(1, dtype=np.float32))
        assert not trunc


def test_default_episode_is_thirty_frames():
    env = make()
    base = env.unwrapped
    assert base.max_frames == 30
    env.reset(seed=0, options={"state": [0.0, 0.0]})
    n = 0
    frames = 0
    while True:
        _, _, term, trunc, info = base.step(np.zeros(1, dtype=np.float32))
        n += 1
        frames += info["frame_ready"]
        if term or trunc:
            break
    assert trunc and not term
    assert n == 30 * 400
    assert frames == 30


# --- starting state ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"camera": camera_2d(64), "axes": 2}, {"plant": fsm_with_lag(), "timing": SMALL}],
    ids=["default", "two_axes", "third_order"],
)
def test_default_reset_keeps_spot_on_sensor(kwargs):
    env = make(**kwargs)
    base = env.unwrapped
    d = [discretize(p, base.timing.tf) for p in base.plants]
    horizon = base.timing.start_step + base.timing.frame_steps * base.max_frames
    states = []
    for seed in range(200):
        _, info = env.reset(seed=seed)
        assert bool(base.camera.on_sensor(info["output"])), seed
        states.append(info["state"])
    states = np.array(states).reshape(200, base.axes, base.n)
    assert np.std(states[:, 0, -1]) > 0  # the draws are random
    # and the free response stays within 90 % of the range over the whole episode
    for a in range(base.axes):
        x = states[:, a, :].T.copy()
        peak = np.zeros(200)
        for _ in range(horizon):
            peak = np.maximum(peak, np.abs(d[a].C @ x)[0])
            x = d[a].A @ x
        assert np.all(peak <= 0.9 * base._half_range[a] * (1 + 1e-9) + 1e-9)


def test_reset_info_and_observation():
    env = make()
    obs, info = env.reset(seed=0)
    assert obs["new_frame"] == 0
    assert obs["image"].dtype == np.float32
    np.testing.assert_array_equal(obs["image"], 0.0)
    assert env.observation_space.contains(obs)
    assert set(info) >= {"state", "output", "input", "frame_index", "frame_ready", "step"}
    np.testing.assert_allclose(info["output"], Plant.fsm().C @ info["state"])


# --- objects and rendering -----------------------------------------------------------------------


def test_each_step_returns_new_objects():
    env = make(timing=SMALL)
    obs0, info0 = env.reset(seed=0)
    seen_images = [obs0["image"]]
    seen_states = [info0["state"]]
    for _ in range(30):
        obs, _, _, _, info = env.step(np.zeros(1, dtype=np.float32))
        assert all(obs["image"] is not im for im in seen_images)
        assert all(info["state"] is not s for s in seen_states)
        assert not np.shares_memory(obs["image"], seen_images[-1])
        assert not np.shares_memory(info["state"], seen_states[-1])
        seen_images.append(obs["image"])
        seen_states.append(info["state"])
    # mutating what was returned does not change the env
    before = env.unwrapped.state
    img = obs["image"].copy()
    obs["image"][...] = -1.0
    info["state"][...] = 1e9
    info["input"][...] = 1e9
    np.testing.assert_array_equal(env.unwrapped.state, before)
    obs, *_ = env.step(np.zeros(1, dtype=np.float32))
    np.testing.assert_array_equal(obs["image"], img)


def test_earlier_outputs_not_overwritten():
    env = make(timing=SMALL)
    env.reset(seed=0)
    records = []
    for _ in range(40):
        _, _, _, _, info = env.step(np.array([0.5], dtype=np.float32))
        records.append((info["output"], info["output"].copy()))
    for live, frozen in records:
        np.testing.assert_array_equal(live, frozen)


@pytest.mark.parametrize(
    "kwargs", [{}, {"camera": camera_2d(32), "axes": 2}], ids=["row", "two_axes"]
)
def test_rgb_array_render(kwargs):
    env = make(timing=SMALL, render_mode="rgb_array", **kwargs)
    env.reset(seed=0)
    pic = env.render()
    assert pic.dtype == np.uint8 and pic.ndim == 3 and pic.shape[2] == 3
    for _ in range(SMALL.delivery_step(0) + 1):
        env.step(env.action_space.sample() * 0)
    pic = env.render()
    assert pic.dtype == np.uint8 and pic.ndim == 3 and pic.shape[2] == 3
    H, W = env.unwrapped.camera.shape
    assert pic.shape[1] == W and pic.shape[0] >= H
    assert pic.max() > 0
    env.close()


def test_human_render_draws_with_matplotlib():
    import matplotlib

    matplotlib.use("Agg")  # no display here: the figure is drawn, not shown
    env = make(timing=SMALL, render_mode="human")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # Agg cannot show a window
        env.reset(seed=0)
        for _ in range(SMALL.delivery_step(1) + 1):
            env.step(np.zeros(1, dtype=np.float32))
    fig = env.unwrapped._fig
    assert fig is not None
    assert "frame 1" in fig.axes[0].get_title()
    env.close()
    assert env.unwrapped._fig is None


def test_render_without_mode_warns_and_returns_none():
    env = make(timing=SMALL)
    env.unwrapped.reset(seed=0)
    with pytest.warns(UserWarning):
        assert env.unwrapped.render() is None


# --- bad input -----------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_raises(bad):
    env = make(timing=SMALL)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.unwrapped.step(np.array([bad], dtype=np.float32))
    env2 = make(timing=SMALL, camera=camera_2d(32), axes=2)
    env2.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env2.unwrapped.step(np.array([0.0, bad]))


@pytest.mark.parametrize(
    ("axes", "action"),
    [(1, np.zeros(2)), (1, np.zeros((1, 1))), (2, np.zeros(1)), (2, np.zeros(3)), (2, 0.0),
     (1, np.array(["a"]))],
)
def test_wrong_action_shape_raises(axes, action):
    cam = camera_2d(32) if axes == 2 else None
    env = make(timing=SMALL, camera=cam, axes=axes)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.unwrapped.step(action)


@pytest.mark.parametrize("axes", [0, 3, -1, 1.5, True])
def test_bad_axes_raises(axes):
    with pytest.raises(ValueError, match="axes"):
        make(axes=axes)


def test_two_axes_with_row_sensor_raises():
    with pytest.raises(ValueError, match="axes=2"):
        make(axes=2)


def test_plants_with_different_orders_raise():
    with pytest.raises(ValueError, match="order"):
        make(plant=[Plant.fsm(), fsm_with_lag()], camera=camera_2d(32), axes=2)


def test_wrong_number_of_plants_raises():
    with pytest.raises(ValueError, match="plant"):
        make(plant=[Plant.fsm()], camera=camera_2d(32), axes=2)
    with pytest.raises(TypeError, match="plant"):
        make(plant="fsm")


@pytest.mark.parametrize("state", [[0.0], [0.0, 0.0, 0.0], np.zeros((2, 2)), []])
def test_bad_state_option_shape_raises(state):
    env = make()
    with pytest.raises(ValueError, match=r"options\['state'\]"):
        env.reset(seed=0, options={"state": state})


def test_non_finite_state_option_raises():
    env = make()
    with pytest.raises(ValueError, match=r"options\['state'\]"):
        env.reset(seed=0, options={"state": [0.0, np.nan]})


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"max_frames": 0}, "max_frames"),
        ({"max_frames": 2.5}, "max_frames"),
        ({"render_mode": "ansi"}, "render_mode"),
        ({"reward_scale": 0.0}, "reward_scale"),
        ({"action_penalty": -1.0}, "action_penalty"),
        ({"action_scale": 0.0}, "action_scale"),
        ({"action_scale": [1.0, 2.0]}, "action_scale"),
        ({"reference": [np.nan]}, "reference"),
        ({"init_spread": -0.1}, "init_spread"),
        ({"disturbance": {"kind": "pink"}}, "kind"),
    ],
)
def test_bad_constructor_arguments_raise(kwargs, field):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium's own note about an unknown render_mode
        with pytest.raises(ValueError, match=field):
            make(**kwargs)


def test_bad_component_types_raise():
    with pytest.raises(TypeError, match="timing"):
        make(timing=400)
    with pytest.raises(TypeError, match="camera"):
        make(camera=(1, 1600))


# --- reward --------------------------------------------------------------------------------------


def test_reward_is_the_mean_of_a_sharp_and_a_wide_half_of_the_scaled_pointing_error():
    env = make(timing=SMALL, action_penalty=0.5, reference=3.0)
    env.reset(seed=0, options={"state": [0.0, 0.01]})  # y = 9 px
    _, r, _, _, info = env.step(np.array([0.4], dtype=np.float32))
    y = info["output"][0]
    assert y == pytest.approx(9.0)
    c0 = (env.unwrapped.reward_width / 15.0) ** 2  # the cost at which the wide half has fallen to 1/2
    c = (y - 3.0) ** 2 / 15.0**2 + 0.5 * 0.4**2
    assert r == pytest.approx(0.5 / (1.0 + c) + 0.5 / (1.0 + c / c0), rel=1e-6)
    env.reset(seed=0, options={"state": [0.0, 0.001]})  # y = 0.9 px: nearer, more reward
    assert r < env.step(np.zeros(1, dtype=np.float32))[1] <= 1.0


def test_step_before_reset_raises():
    env = blur_env.TipTiltMirrorEnv()
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(np.zeros(1, dtype=np.float32))


@pytest.mark.parametrize("state", ["ab", [1j, 1.0], {}])
def test_non_numeric_reset_state_raises(state):
    env = make()
    with pytest.raises(TypeError, match="state"):
        env.reset(options={"state": state})


def test_overflowing_reset_state_and_unknown_options_raise():
    env = make()
    with pytest.raises(ValueError, match="state"):
        env.reset(options={"state": [1e308, 1e308]})
    with pytest.raises(ValueError, match="State"):
        env.reset(options={"State": [0.0, 0.0]})


def test_fast_diverging_axis_still_constructs():
    with pytest.warns(blur_env.ModelWarning, match="unstable"):  # legal, and the user is told
        plants = [Plant(A=[[100.0]], B=[1.0], C=[1.0]), Plant(A=[[-1.0]], B=[1.0], C=[1.0])]
    env = blur_env.TipTiltMirrorEnv(plant=plants, camera=camera_2d(64), axes=2)
    _, info = env.reset(seed=0)
    assert np.all(np.isfinite(info["state"]))
    assert env.camera.on_sensor(info["output"]).all()


def test_static_stray_light_array_raises_the_delivered_frame_by_its_mean():
    Yd = blur_env.ramp((1, 1600), 0.0, 200.0)  # mean 100 counts per frame

    def frames(camera):
        env = gymnasium.make("TipTiltMirror-v0", camera=camera)
        env.reset(seed=4)
        got = []
        for _ in range(300):
            obs, _, term, trunc, info = env.step(np.zeros(1, dtype=np.float32))
            assert not term and not trunc
            if info["frame_ready"]:
                got.append(obs["image"].astype(float))
        return got

    dark, lit = frames(Camera()), frames(Camera(stray_light=Yd))
    assert len(dark) == len(lit) == 1  # the frame delivered at step 99
    rise = lit[0] - dark[0]  # same seed: same path, independent noise draws
    assert rise.mean() == pytest.approx(Yd.mean(), abs=2.0)
    # and it has the ramp's shape: the right half gains three times the left half
    assert rise[0, :800].mean() == pytest.approx(Yd[0, :800].mean(), abs=2.0)
    assert rise[0, 800:].mean() == pytest.approx(Yd[0, 800:].mean(), abs=2.0)


# --- docstring -----------------------------------------------------------------------------------


def test_docstring_examples_run():
    import doctest

    import blur_env.env

    result = doctest.testmod(blur_env.env, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 5
    assert result.failed == 0


def test_docstring_has_an_arguments_table_of_every_constructor_argument():
    import inspect

    doc = blur_env.TipTiltMirrorEnv.__doc__
    table = doc[doc.index("## Arguments") :]
    for name in inspect.signature(blur_env.TipTiltMirrorEnv).parameters:
        assert f"| `{name}`" in table, name


# --- the exception rule, values that stayed finite only on paper ---------------------------------


@pytest.mark.parametrize("scale", [1e-200, 1e200, 1e-51, 1e51])
def test_reward_scale_out_of_range_raises_naming_it(scale):
    with pytest.raises(ValueError, match=r"reward_scale must lie in \[1e-50, 1e\+50\]"):
        blur_env.TipTiltMirrorEnv(reward_scale=scale)


@pytest.mark.parametrize("scale", [1e-50, 1e50])
def test_reward_scale_at_the_limits_gives_finite_rewards(scale):
    env = blur_env.TipTiltMirrorEnv(timing=SMALL, reward_scale=scale)
    env.reset(seed=0, options={"state": [0.0, 0.5]})  # y = 450 px
    _, r, _, _, _ = env.step(np.zeros(1))
    assert 0.0 <= r <= 1.0  # about 0 and 1


@pytest.mark.parametrize(
    ("kwargs", "exc", "field"),
    [
        ({"axes": "1"}, InvalidInputError, "axes"),
        ({"axes": 1.0}, InvalidInputError, "axes"),
        ({"axes": 3}, ValueError, "axes"),
        ({"timing": "t"}, InvalidInputError, "timing"),
        ({"camera": (1, 1600)}, InvalidInputError, "camera"),
        ({"plant": "fsm"}, InvalidInputError, "plant"),
        ({"render_mode": 1}, InvalidInputError, "render_mode"),
        ({"reference": "a"}, InvalidInputError, "reference"),
        ({"reference": True}, InvalidInputError, "reference"),
        ({"reference": 1j}, InvalidInputError, "reference"),
        ({"reference": 1e300}, ValueError, "reference"),
        ({"action_scale": True}, InvalidInputError, "action_scale"),
        ({"action_scale": np.array([1.0 + 0j])}, InvalidInputError, "action_scale"),
        ({"action_scale": 1e300}, ValueError, "action_scale"),
        ({"action_penalty": 1e300}, ValueError, "action_penalty"),
        ({"action_penalty": "0"}, InvalidInputError, "action_penalty"),
        ({"exit_penalty": 100.5}, ValueError, "exit_penalty"),
        ({"exit_penalty": -1.0}, ValueError, "exit_penalty"),
        ({"exit_penalty": "0"}, ValueError, "exit_penalty"),
        ({"exit_penalty": True}, InvalidInputError, "exit_penalty"),
        ({"init_spread": 1e300}, ValueError, "init_spread"),
        ({"init_spread": np.True_}, InvalidInputError, "init_spread"),
        ({"max_frames": True}, InvalidInputError, "max_frames"),
        ({"disturbance": "white"}, InvalidInputError, "disturbance"),
        ({"disturbance": {"kind": "white", "sigma": 1.0}}, ValueError, "sigma"),
        ({"disturbance": White(std=1e99)}, ValueError, "disturbance"),
        ({"disturbance": Vibration(frequencies=(3.2,), amplitudes=(1e100,))}, ValueError, "disturbance"),
        ({"camera": Camera(kernel=GaussianKernel(peak=1e22))}, ValueError, r"Camera\.kernel\.peak"),
    ],
)
def test_constructor_follows_the_exception_rule(kwargs, exc, field):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(exc, match=field) as info:
            blur_env.TipTiltMirrorEnv(**kwargs)
    if exc is ValueError:
        assert not isinstance(info.value, InvalidInputError)


def test_huge_action_scale_is_rejected_before_the_reward_overflows():
    with pytest.raises(ValueError, match=r"action_scale 1e\+300 of axis 0: full-scale input moves the plant.s output"):
        blur_env.TipTiltMirrorEnv(action_scale=1e300)
    env = blur_env.TipTiltMirrorEnv(action_scale=1e90)  # the largest it lets in still rewards finitely
    env.reset(seed=0)
    for _ in range(400):
        _, r, term, _, info = env.step(np.ones(1))
        assert np.isfinite(r) and np.all(np.isfinite(info["state"]))
        if term:
            break
    assert term


def test_large_disturbance_that_is_let_in_rewards_finitely():
    env = blur_env.TipTiltMirrorEnv(disturbance=White(std=1e90))
    env.reset(seed=0)
    _, r, term, _, info = env.step(np.zeros(1))
    for _ in range(50):
        _, r, term, _, info = env.step(np.zeros(1))
        assert np.isfinite(r) and np.all(np.isfinite(info["state"]))
        if term:
            break


def test_init_spread_at_its_limit_starts_finite_on_the_sensor():
    env = blur_env.TipTiltMirrorEnv(init_spread=1e6)
    _, info = env.reset(seed=0)
    assert np.all(np.isfinite(info["state"]))
    assert env.camera.on_sensor(info["output"]).all()


@pytest.mark.parametrize("options", [[("state", [0.0, 0.0])], "state", ("state",), 5])
def test_options_that_are_no_dict_raise_invalid_input(options):
    env = blur_env.TipTiltMirrorEnv()
    with pytest.raises(InvalidInputError, match="options must be None or a dict"):
        env.reset(options=options)


@pytest.mark.parametrize(
    "state",
    [np.array([1j, 0.0]), np.array([1.0 + 0j, 0.0]), [0.0, 1j], np.array([True, False]), [0.0, True], ["0", "1"]],
)
def test_reset_state_of_the_wrong_kind_raises_invalid_input(state):
    env = blur_env.TipTiltMirrorEnv()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no ComplexWarning: nothing is cast quietly
        with pytest.raises(InvalidInputError, match=r"options\['state'\]"):
            env.reset(options={"state": state})


@pytest.mark.parametrize("state", [[0.0, 1e160], [1e160, 0.0], [0.0, 1e99], [1e101, 0.0]])
def test_reset_state_beyond_the_bounds_raises(state):
    env = blur_env.TipTiltMirrorEnv()
    with pytest.raises(ValueError, match=r"options\['state'\]") as info:
        env.reset(options={"state": state})
    assert not isinstance(info.value, InvalidInputError)


def test_large_reset_state_that_is_let_in_rewards_finitely():
    env = blur_env.TipTiltMirrorEnv()
    _, info = env.reset(options={"state": [1e90, -1e90]})
    _, r, term, _, info = env.step(np.zeros(1))
    assert np.isfinite(r) and term and np.all(np.isfinite(info["state"]))


@pytest.mark.parametrize(
    "action", [True, np.True_, np.array([True]), [True], np.array([1j]), [0.5 + 0j], "0.5", [None], None]
)
def test_action_of_the_wrong_kind_raises_invalid_input(action):
    env = blur_env.TipTiltMirrorEnv(timing=SMALL)
    env.reset(seed=0)
    with pytest.raises(InvalidInputError, match="action"):
        env.step(action)


def test_integer_actions_are_numbers():
    env = blur_env.TipTiltMirrorEnv(timing=SMALL)
    env.reset(seed=0, options={"state": [0.0, 0.0]})
    _, _, _, _, info = env.step(np.array([1]))
    assert info["input"][0] == env.action_scale[0]


@pytest.mark.parametrize(("seed", "exc"), [(-1, ValueError), ("0", InvalidInputError), (1.0, InvalidInputError),
                                           (True, InvalidInputError)])
def test_bad_seed_raises_naming_it(seed, exc):
    env = blur_env.TipTiltMirrorEnv()
    with pytest.raises(exc, match="seed"):
        env.reset(seed=seed)


def test_numpy_integer_seed_is_the_same_seed():
    a, b = blur_env.TipTiltMirrorEnv(), blur_env.TipTiltMirrorEnv()
    np.testing.assert_array_equal(a.reset(seed=np.int64(5))[1]["state"], b.reset(seed=5)[1]["state"])


def test_render_before_reset_raises_reset_needed():
    env = blur_env.TipTiltMirrorEnv(render_mode="rgb_array")
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.render()


def test_gramian_overflowing_over_a_frame_period_still_constructs():
    # e-fold per fast step: W_N of N = 400 steps overflows, the check horizon is cut
    with pytest.warns(blur_env.ModelWarning, match="unstable"):
        plant = Plant(A=[[1000.0]], B=[1.0], C=[1.0])
    env = blur_env.TipTiltMirrorEnv(plant=plant)
    _, info = env.reset(seed=0)
    assert np.all(np.isfinite(info["state"])) and np.all(np.isfinite(env._init_cov[0]))
    for _ in range(50):
        _, r, term, _, info = env.step(np.ones(1))
        assert np.isfinite(r)
        if term:
            break
    assert term


# --- the shared helpers the env uses -------------------------------------------------------------


def test_env_uses_the_shared_helpers():
    from blur_env.plant import controllability_gramian, stack_axes

    cam = camera_2d(64)
    plants = [Plant.fsm(), second_order(30.0, 0.1, 0.5)]
    env = blur_env.TipTiltMirrorEnv(plant=plants, camera=cam, axes=2, timing=SMALL)
    st = stack_axes([discretize(p, SMALL.tf) for p in plants])
    for name in ("A", "B", "Bw", "C", "D"):
        np.testing.assert_array_equal(getattr(env.stacked, name), getattr(st, name))
        np.testing.assert_array_equal(getattr(env.step_model, name), getattr(st, name))
    d = env.discrete[1]
    W = controllability_gramian(d.A, d.B, SMALL.frame_steps)
    s2 = (env.init_spread * env._half_range[1]) ** 2 / float((d.C @ W @ d.C.T)[0, 0])
    np.testing.assert_allclose(env._init_cov[1], s2 * W, rtol=1e-12)
    np.testing.assert_allclose(env._half_range, cam.room(2))


def test_half_range_on_a_sensor_narrower_than_the_margin():
    cam = noiseless((1, 40), GaussianKernel(sigma=15.0, center=(20.0, 0.0)))
    env = blur_env.TipTiltMirrorEnv(camera=cam)
    np.testing.assert_allclose(env._half_range, cam.room(1, 0.0))  # 20.5 px: the whole room


@pytest.mark.parametrize(
    ("axes", "state"),
    [(1, [[0.0, 0.0]]), (1, [[0.0], [0.0]]), (2, np.zeros((2, 2))), (2, np.zeros((1, 4))), (1, np.zeros((1, 1, 2)))],
)
def test_state_option_of_another_shape_is_not_flattened(axes, state):
    cam = Camera(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64, 64))) if axes == 2 else None
    env = make(axes=axes, camera=cam)
    nx = 2 * axes
    shape = re.escape(str(np.shape(state)))
    with pytest.raises(ValueError, match=rf"options\['state'\] must have shape \({nx},\).*got shape {shape}"):
        env.reset(seed=0, options={"state": state})
    _, info = env.reset(seed=0, options={"state": np.zeros(nx)})  # the flat state still works
    assert info["state"].shape == (nx,)


def test_constructor_refuses_a_non_string_render_mode():
    # gymnasium.make reads render_mode (str methods) before our constructor runs: its
    # AttributeError, not ours; the constructor itself refuses it by the project's rule
    with pytest.raises(InvalidInputError, match="render_mode"):
        blur_env.TipTiltMirrorEnv(render_mode=1)


@pytest.mark.parametrize(("call", "field"), [
    (lambda: blur_env.TipTiltMirrorEnv(reference=[1.0, 2.0]), "reference"),
    (lambda: blur_env.TipTiltMirrorEnv(reward_scale=1e60), "reward_scale"),
    (lambda: blur_env.TipTiltMirrorEnv(exit_penalty="never"), "exit_penalty"),
    (lambda: blur_env.TipTiltMirrorEnv(action_scale=-1.0), "action_scale"),
    (lambda: blur_env.TipTiltMirrorEnv(action_scale=1e200), "action_scale"),
    (lambda: blur_env.TipTiltMirrorEnv(disturbance=White(std=1e99)), "disturbance"),
    (lambda: blur_env.TipTiltMirrorEnv(render_mode="ansi"), "render_mode"),
    (lambda: blur_env.TipTiltMirrorEnv().reset(options={"state": [1e200, 0.0]}), "options['state']"),
    (lambda: blur_env.TipTiltMirrorEnv().reset(options={"speed": 1}), "options"),
    (lambda: blur_env.TipTiltMirrorEnv().reset(options=[1]), "options"),
])
def test_errors_carry_the_field_they_name(call, field):
    """Every error names its field in the message and as ``field`` (a config reader turns it
    into the key path: ``env.reference``)."""
    with pytest.raises(ValueError) as info:
        call()
    assert info.value.field == field and field in str(info.value)


@pytest.mark.parametrize(("action", "error"), [
    (np.array([np.nan], np.float32), ValueError), (np.zeros(2), ValueError), (np.array([True]), InvalidInputError),
    ("0.5", InvalidInputError), ([[0.1], [0.2, 0.3]], InvalidInputError)])
def test_action_errors_carry_the_field(action, error):
    env = blur_env.TipTiltMirrorEnv()
    env.reset(seed=0)
    with pytest.raises(error, match="action") as info:
        env.step(action)
    assert info.value.field == "action"


# --- stray light that changes while the camera runs ----------------------------------------------

from blur_env import Changing, Linear, StrayLight, Switching, Table  # noqa: E402
from blur_env.stray import Ring  # noqa: E402


def _frames_of(env, n_steps, seed, state, reset_every=None):
    """Every delivered frame (float64) with its index, stepping zero actions; reset with the
    same state every ``reset_every`` steps (the frame index restarts at 0)."""
    env.reset(seed=seed, options={"state": state})
    got = []
    for k in range(n_steps):
        if reset_every and k and k % reset_every == 0:
            env.reset(options={"state": state})
        obs, _, term, trunc, info = env.step(np.zeros(env.unwrapped.axes, dtype=np.float32))
        assert not term and not trunc
        if info["frame_ready"]:
            got.append((info["frame_index"], obs["image"].astype(float)))
    return got


@pytest.mark.parametrize("light", [StrayLight(80.0, (300.0, 0.0), 60.0), Ring((900.0, 0.0), 200.0, 30.0, 50.0),
                                   blur_env.stray.Ramp(10.0, 40.0)])
def test_a_still_steady_changing_light_gives_the_static_lights_frames_bit_for_bit(light):
    timing = Timing(frame_steps=10, exposure_steps=4, start_step=3, readout_steps=2)
    still = [make(timing=timing, camera=Camera(stray_light=c), max_frames=5)
             for c in (light, Changing(light), Changing(light, unit="step"))]
    runs = [_frames_of(env, 60, seed=3, state=[0.01, 0.002], reset_every=25) for env in still]
    assert len(runs[0]) >= 5
    for other in runs[1:]:
        assert [j for j, _ in other] == [j for j, _ in runs[0]]
        for (_, a), (_, b) in zip(runs[0], other):
            np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("light", [
    Changing(StrayLight(300.0, (100.0, 0.0), 150.0), velocity=(50.0, 0.0)),  # a drifting reflection
    Changing(StrayLight(200.0, (1600.0, 0.0), 100.0), profile=Linear(12.0)),  # brightening from the edge
    Changing(StrayLight(300.0, (1400.0, 0.0), 80.0), profile=Switching(3.0)),  # far light switching
    Changing(StrayLight(300.0, (100.0, 0.0), 40.0), velocity=(3.0, 0.0), profile=Table([0.5, 2.0, 1.0]),
             unit="step"),  # smeared during each exposure
    Changing(Ring((800.0, 0.0), 300.0, 20.0, 60.0), velocity=(-1.5, 0.0), unit="step"),
], ids=["drift", "brighten", "switch", "step-table", "step-ring"])
def test_each_frame_shows_the_light_of_its_index_and_exposure(light):
    timing = Timing(frame_steps=10, exposure_steps=4, start_step=3, readout_steps=2)
    cam = noiseless()
    lit = make(timing=timing, camera=dataclasses.replace(cam, stray_light=light), max_frames=None)
    dark = make(timing=timing, camera=cam, max_frames=None)
    state = [0.01, 0.002]
    a = _frames_of(lit, 80, seed=1, state=state, reset_every=47)
    b = _frames_of(dark, 80, seed=1, state=state, reset_every=47)
    assert [j for j, _ in a] == [j for j, _ in b] and [j for j, _ in a].count(0) == 2  # restarted at 0
    for (j, frame), (_, plain) in zip(a, b):
        want = light.frame_image(cam.shape, j, timing.frame_start(j), timing.exposure_steps)
        np.testing.assert_allclose(frame - plain, want, rtol=0, atol=1e-4 * (1.0 + np.abs(plain).max()))
    # the light differs between frames
    assert not np.allclose(a[1][1] - b[1][1], a[2][1] - b[2][1])


def test_the_step_model_knows_each_frames_exposure_start():
    timing = Timing(frame_steps=7, exposure_steps=6, start_step=5)
    model = make(timing=timing).unwrapped._step_model
    for j in range(5):
        assert model.exposure_start(j) == timing.frame_start(j)
        assert model.frame_of(model.exposure_start(j)) == j
        k_close = model.exposure_start(j) + timing.exposure_steps - 1
        assert model.closes(model.exposure(k_close)[0]) and model.frame_of(k_close) == j
    np.testing.assert_array_equal(model.exposure_start(np.arange(4)), [timing.frame_start(j) for j in range(4)])


def test_a_changing_light_passes_the_envs_count_check():
    # 1e15 - 1000 counts at the gain's largest (frame 0 is dark): the camera takes it, the spot's a Te = 3000 not
    light = Changing(StrayLight(1e14, (800.0, 0.0), 50.0), profile=Linear(3.0, high=(1e15 - 1100.0) / 1e14))
    camera = Camera(stray_light=light, gain=None, bits=None)
    assert camera.stray_image.max() == 0.0
    with pytest.raises(ValueError, match="expected counts"):
        make(camera=camera)
    make(camera=dataclasses.replace(camera, stray_light=Changing(light.light, profile=Linear(3.0, high=9.0))))
