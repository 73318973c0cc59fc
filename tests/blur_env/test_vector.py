"""The batched env: the single env's trajectories, frames and rewards, env by env."""

import gymnasium as gym
import numpy as np
import pytest

import blur_env
from blur_env import BandLimited, Camera, Drift, GaussianKernel, InvalidInputError, Timing
from blur_env.vector import TipTiltMirrorVectorEnv

VIBRATION = blur_env.TASKS["TipTiltMirrorVibration-v0"]["disturbance"]
SQUARE = Camera(shape=(48, 48), kernel=GaussianKernel(3.0, 30000.0, (24.0, 24.0)))

SETUPS = {
    "row sensor": {},
    "vibration, held actions, restarts": {"disturbance": VIBRATION, "control_steps": 7, "max_frames": 3},
    # random disturbance blocks drawn inside held blocks (N = 40 M): the streams' order kept
    "band-limited noise, held blocks at period starts": {
        "disturbance": BandLimited(std=5.0, cutoff=3.0), "control_steps": 10, "max_frames": 3},
    "two axes, read-out longer than a period": {
        "axes": 2, "camera": SQUARE, "max_frames": 4, "disturbance": Drift(offset=2.0, amplitude=3.0),
        "timing": Timing(frame_steps=40, exposure_steps=10, start_step=5, readout_steps=50),
    },
}


def _run_both(kwargs, steps, num_envs=3, seed=10, scale=0.3, action_seed=1, bias=0.0):
    """Step the batch and num_envs single envs (autoresetting them as the batch does) with
    the same actions; every compared quantity, per step."""
    vec = TipTiltMirrorVectorEnv(num_envs=num_envs, **kwargs)
    singles = [gym.make("TipTiltMirror-v0", **kwargs) for _ in range(num_envs)]
    obs, info = vec.reset(seed=seed)
    for i, env in enumerate(singles):
        o, inf = env.reset(seed=seed + i)
        np.testing.assert_array_equal(inf["state"], info["state"][i])
    assert vec.observation_space.contains(obs)
    rng = np.random.default_rng(action_seed)
    pending = [False] * num_envs
    counts = {"frames": 0, "restarts": 0, "ends": 0}
    for _ in range(steps):
        actions = (bias + scale * rng.uniform(-1, 1, size=(num_envs, vec.env.axes))).astype(np.float32)
        obs, reward, terminated, truncated, info = vec.step(actions)
        assert vec.observation_space.contains(obs)
        assert reward.dtype == np.float64 and terminated.dtype == bool and truncated.dtype == bool
        for i, env in enumerate(singles):
            if pending[i]:
                o, inf = env.reset()
                r, te, tr = 0.0, False, False
                counts["restarts"] += 1
            else:
                o, r, te, tr, inf = env.step(actions[i])
            pending[i] = te or tr
            counts["ends"] += int(te or tr)
            assert (te, tr) == (terminated[i], truncated[i])
            assert r == pytest.approx(reward[i], rel=1e-9, abs=1e-9)
            np.testing.assert_allclose(info["state"][i], inf["state"], rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(info["output"][i], inf["output"], rtol=1e-9, atol=1e-9)
            np.testing.assert_array_equal(info["input"][i], inf["input"])
            assert info["frame_index"][i] == inf["frame_index"] and info["step"][i] == inf["step"]
            assert obs["new_frame"][i] == o["new_frame"] and obs["exposing"][i] == o["exposing"]
            assert obs["frame_age"][i, 0] == o["frame_age"][0]
            np.testing.assert_allclose(obs["image"][i], o["image"], atol=1e-3)
            counts["frames"] += int(o["new_frame"])
    return counts


@pytest.mark.slow
@pytest.mark.parametrize("name", list(SETUPS))
def test_the_batch_equals_the_single_env(name):
    counts = _run_both(SETUPS[name], 1500 if name == "row sensor" else 700)
    assert counts["frames"] > 0
    if name != "row sensor":  # episodes ended and restarted on the next step
        assert counts["restarts"] > 0


@pytest.mark.parametrize("control_steps", [1, 10])
def test_leaving_the_sensor_ends_one_env_and_restarts_it_next_step(control_steps):
    # pushed off the sensor; with held actions the exit falls inside a block of 10 steps
    counts = _run_both({"disturbance": VIBRATION, "control_steps": control_steps}, 400 // control_steps + 20,
                       scale=0.2, bias=0.8)
    assert counts["ends"] > 0 and counts["restarts"] > 0


def test_make_vec_uses_the_vector_entry_point():
    vec = gym.make_vec("TipTiltMirrorVibration-v0", num_envs=8, vectorization_mode="vector_entry_point")
    assert isinstance(vec, TipTiltMirrorVectorEnv) and vec.num_envs == 8
    # no registered time limit: the env's own episode, which the spec reports
    assert vec.max_episode_steps is None and vec.env.disturbance == VIBRATION
    assert vec.episode_steps == vec.spec.max_episode_steps == blur_env.EPISODE_STEPS
    assert vec.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    assert vec.single_action_space == gym.make("TipTiltMirror-v0").action_space
    obs, _ = vec.reset(seed=0)
    assert obs["image"].shape == (8, 1, 1600) and obs["image"].dtype == np.float32
    obs, *_ = vec.step(vec.action_space.sample())
    assert vec.observation_space.contains(obs)
    vec.close()


def test_seeds_fix_every_env_and_none_keeps_the_streams():
    def run(seed):
        vec = TipTiltMirrorVectorEnv(num_envs=3, disturbance=VIBRATION)
        _, info = vec.reset(seed=seed)
        out = [info["state"]]
        for _ in range(450):
            obs, r, *_ = vec.step(np.full((3, 1), 0.1))
        out += [r, obs["image"].copy()]
        _, info = vec.reset()  # no seed: the streams go on
        return out + [info["state"]]

    a, b, c = run(5), run(5), run([5, 6, 7])
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    for x, y in zip(a, c):  # an integer seed s seeds env i with s + i
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], a[-1])
    assert not np.array_equal(run(6)[0], a[0])


@pytest.mark.parametrize(
    "kwargs", [{}, {"axes": 2, "camera": SQUARE, "timing": Timing(frame_steps=40, exposure_steps=10)}],
    ids=["row sensor", "two axes"],
)
@pytest.mark.parametrize("threads", [1, 3])
def test_frames_rendered_in_chunks_equal_each_env_captured_alone(kwargs, threads):
    """Chunks of frames per render call, and (3 threads) the batch split across threads in
    parts of whole chunks and a partial one: every frame and stream is the env's alone."""
    import copy

    from blur_env.vector import CAPTURE_CHUNK, THREADED_CAPTURE_MIN

    n = THREADED_CAPTURE_MIN + 3  # full chunks and a partial one, enough to split
    vec = TipTiltMirrorVectorEnv(num_envs=n, capture_threads=threads, **kwargs)
    assert vec.capture_threads == threads and n % CAPTURE_CHUNK
    vec.reset(seed=3)
    rng = np.random.default_rng(0)
    exposure = rng.normal(0.0, 30.0, vec._exposure.shape) + np.cumsum(rng.normal(0, 2, vec._exposure.shape), axis=1)
    exposure[1] += 1e4  # a spot far off the sensor shares a chunk with spots on it
    vec._exposure[:] = exposure
    streams = copy.deepcopy(vec._rngs)
    vec._capture(np.arange(n), np.zeros(n, dtype=np.int64))
    cam, tf = vec.env.camera, vec.env.timing.tf
    for i in range(n):
        np.testing.assert_array_equal(vec._pend_img[i, 0], cam.capture(exposure[i], tf, streams[i]))
        assert vec._rngs[i].bit_generator.state == streams[i].bit_generator.state


def test_the_image_is_a_read_only_view_of_one_buffer():
    vec = TipTiltMirrorVectorEnv(num_envs=4)
    obs0, _ = vec.reset(seed=0)
    obs1, *_ = vec.step(np.zeros((4, 1)))
    assert np.shares_memory(obs0["image"], obs1["image"])  # no copy of the batch per step
    with pytest.raises(ValueError, match="read-only"):
        obs1["image"][0, 0, 0] = 1.0
    assert obs0["frame_age"] is not obs1["frame_age"]


def test_a_batch_of_256_row_sensors_holds_well_under_100_mb():
    vec = TipTiltMirrorVectorEnv(num_envs=256)
    held = sum(v.nbytes for v in vars(vec).values() if isinstance(v, np.ndarray))
    assert held < 20e6


def test_render_gives_one_picture_per_env():
    vec = TipTiltMirrorVectorEnv(num_envs=2, render_mode="rgb_array", max_frames=2)
    vec.reset(seed=0)
    for _ in range(450):
        vec.step(np.zeros((2, 1)))
    pictures = vec.render()
    assert len(pictures) == 2 and all(p.dtype == np.uint8 and p.ndim == 3 for p in pictures)


@pytest.mark.parametrize("kwargs, error, match", [
    ({"num_envs": 0}, ValueError, "num_envs"),
    ({"num_envs": 2.5}, InvalidInputError, "num_envs"),
    ({"render_mode": "human"}, ValueError, "render_mode"),
    ({"max_episode_steps": 0}, ValueError, "max_episode_steps"),
    ({"control_steps": 0}, ValueError, "control_steps"),
    ({"capture_threads": 0}, ValueError, "capture_threads"),
    ({"capture_threads": "many"}, InvalidInputError, "capture_threads"),
    ({"capture_threads": 1.5}, InvalidInputError, "capture_threads"),
])
def test_bad_construction(kwargs, error, match):
    with pytest.raises(error, match=match):
        TipTiltMirrorVectorEnv(**kwargs)
    assert 1 <= TipTiltMirrorVectorEnv().capture_threads <= 4  # "auto": the cores at hand, at most 4


def test_bad_steps_and_resets():
    vec = TipTiltMirrorVectorEnv(num_envs=2)
    with pytest.raises(gym.error.ResetNeeded):
        vec.step(np.zeros((2, 1)))
    with pytest.raises(ValueError, match="2 seeds"):
        vec.reset(seed=[1, 2, 3])
    with pytest.raises(ValueError, match="seed"):
        vec.reset(seed=-1)
    with pytest.raises(ValueError, match="unknown key"):
        vec.reset(options={"speed": 1})
    with pytest.raises(ValueError, match="options\\['state'\\] must have shape"):
        vec.reset(options={"state": np.zeros(2)})
    vec.reset(seed=0, options={"state": np.zeros((2, 2))})
    with pytest.raises(ValueError, match=r"shape \(2, 1\)"):
        vec.step(np.zeros((3, 1)))
    with pytest.raises(ValueError, match="finite"):
        vec.step(np.array([[0.0], [np.nan]]))
    with pytest.raises(InvalidInputError, match="real numbers"):
        vec.step(np.array([[True], [False]]))
    with pytest.raises(InvalidInputError, match="real numbers"):
        vec.step([["a"], ["b"]])
    obs, r, *_ = vec.step(np.zeros(2))  # one axis: (num_envs,) is accepted
    assert np.all(np.isfinite(r))


def test_same_step_autoreset_restarts_at_once_and_keeps_the_last_observation():
    vec = TipTiltMirrorVectorEnv(num_envs=3, autoreset_mode="SameStep", max_frames=1, control_steps=50)
    vec.reset(seed=0)
    steps = 0
    while True:
        obs, reward, terminated, truncated, info = vec.step(np.zeros((3, 1)))
        steps += 1
        if truncated.any():
            break
    assert truncated.all() and steps == 8  # max_frames=1: 400 fast steps, 50 per action
    assert np.all(info["step"] == 0) and np.all(info["final_info"]["step"] == 400)
    assert np.all(obs["frame_age"] == 0) and all(final["frame_age"] > 0 for final in info["final_obs"])
    assert info["_final_obs"].all()
    obs, reward, *_ = vec.step(np.zeros((3, 1)))  # the new episodes run: no step of reward 0
    assert np.all(reward > 0) and np.all(obs["frame_age"] == 50)
    with pytest.raises(ValueError, match="autoreset_mode"):
        TipTiltMirrorVectorEnv(autoreset_mode="Disabled")


def test_a_bad_state_row_changes_nothing():
    vec = TipTiltMirrorVectorEnv(num_envs=3, disturbance=VIBRATION)
    vec.reset(seed=0)
    for _ in range(450):
        vec.step(np.zeros((3, 1)))
    before = (vec._Z.copy(), vec._k.copy(), vec._frame_index.copy())
    with pytest.raises(ValueError, match="options\\['state'\\]"):
        vec.reset(options={"state": [[1e-3, 0.0], [np.nan, 0.0], [0.0, 0.0]]})
    with pytest.raises(ValueError, match="options\\['state'\\]"):
        vec.reset(options={"state": [[1e-3, 0.0], [0.0], [0.0, 0.0]]})  # ragged
    for a, b in zip(before, (vec._Z, vec._k, vec._frame_index)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(InvalidInputError, match="autoreset_mode"):
        TipTiltMirrorVectorEnv(autoreset_mode=3)


def test_final_info_holds_the_envs_info_only():
    vec = TipTiltMirrorVectorEnv(num_envs=2, autoreset_mode="SameStep", max_frames=1, control_steps=400)
    vec.reset(seed=0)
    _, _, _, truncated, info = vec.step(np.zeros((2, 1)))
    keys = {"state", "output", "input", "frame_index", "frame_ready", "step"}
    assert truncated.all() and set(info["final_info"]) == keys | {"_" + key for key in keys}
    assert info["_final_obs"] is not info["_final_info"]


def test_infos_are_laid_out_as_gymnasiums_sync_vector_env_lays_them_out():
    """The same keys, masks and final observations (one object per ended env) as
    ``SyncVectorEnv`` over single envs, after a reset and on the step where the envs end."""
    from gymnasium.vector import AutoresetMode

    kwargs = {"max_frames": 1, "control_steps": 100}
    ours = TipTiltMirrorVectorEnv(num_envs=3, autoreset_mode="SameStep", **kwargs)
    sync = gym.make_vec("TipTiltMirror-v0", num_envs=3, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP}, **kwargs)
    infos = []
    for vec in (ours, sync):
        _, reset_info = vec.reset(seed=0)
        vec.step(np.zeros((3, 1), np.float32))
        got = [vec.step(np.zeros((3, 1), np.float32)) for _ in range(3)]
        infos.append((reset_info, got[-1][4], got[-1][3]))
    (r_ours, i_ours, t_ours), (r_sync, i_sync, t_sync) = infos
    assert set(r_ours) == set(r_sync) and set(i_ours) == set(i_sync)
    np.testing.assert_array_equal(t_ours, t_sync)
    assert t_ours.all() and i_ours["final_obs"].dtype == object and len(i_ours["final_obs"]) == 3
    for key in r_sync:
        if key.startswith("_"):
            np.testing.assert_array_equal(r_ours[key], r_sync[key])
    assert set(i_ours["final_info"]) == set(i_sync["final_info"])
    for a, b in zip(i_ours["final_obs"], i_sync["final_obs"]):
        assert set(a) == set(b)
        np.testing.assert_array_equal(a["image"], b["image"])
        assert not np.shares_memory(a["image"], ours._frames)  # a copy: the batch's buffer moves on


def _threaded_frames(seed: int) -> np.ndarray:
    from blur_env.vector import THREADED_CAPTURE_MIN

    vec = TipTiltMirrorVectorEnv(num_envs=THREADED_CAPTURE_MIN, capture_threads=2)
    vec.reset(seed=seed)
    n = vec.num_envs
    vec._exposure[:] = np.random.default_rng(seed).normal(0.0, 30.0, vec._exposure.shape)
    vec._capture(np.arange(n), np.zeros(n, dtype=np.int64))
    return vec._pend_img[:, 0].copy()


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="needs fork")
def test_a_forked_child_captures_on_threads_of_its_own():
    """A process forked after a threaded capture (multiprocessing's default on Linux) has none
    of the parent's pool threads: its captures make their own pool instead of waiting forever."""
    import multiprocessing

    here = _threaded_frames(5)  # the parent's pool exists now
    with multiprocessing.get_context("fork").Pool(1) as pool:
        there = pool.apply_async(_threaded_frames, (5,)).get(timeout=120)
    np.testing.assert_array_equal(here, there)


def test_seed_arrays_and_huge_finite_actions():
    import warnings

    a, b = TipTiltMirrorVectorEnv(num_envs=3), TipTiltMirrorVectorEnv(num_envs=3)
    a.reset(seed=np.array([4, 9, 2]))
    b.reset(seed=[4, 9, 2])
    np.testing.assert_array_equal(a._Z, b._Z)
    with pytest.raises(ValueError, match="3 seeds"):
        a.reset(seed=np.array([1, 2]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # clipped as the single env clips them, without a warning
        _, r, *_ = a.step(np.array([[1e308], [1e308], [-1e308]]))
    assert np.all(np.isfinite(r))


@pytest.mark.parametrize("mode", ["NextStep", "SameStep"])
def test_the_batch_matches_gymnasiums_sync_vector_env_step_for_step(mode):
    """Gymnasium's own check of two envs (``utils.env_match``, which takes single envs), step
    for step through the batch against ``SyncVectorEnv`` of single envs on the same seed:
    spaces, observations, rewards, flags and infos (masks and final observations included)
    equivalent by Gymnasium's ``data_equivalence``, through restarts."""
    from gymnasium.utils.env_checker import data_equivalence
    from gymnasium.vector import AutoresetMode

    kwargs = {"max_frames": 2, "control_steps": 20, "disturbance": VIBRATION}
    ours = gym.make_vec("TipTiltMirror-v0", num_envs=3, vectorization_mode="vector_entry_point",
                        autoreset_mode=mode, **kwargs)
    sync = gym.make_vec("TipTiltMirror-v0", num_envs=3, vectorization_mode="sync",
                        vector_kwargs={"autoreset_mode": AutoresetMode(mode)}, **kwargs)
    assert isinstance(ours, TipTiltMirrorVectorEnv)
    assert ours.metadata["autoreset_mode"] == sync.metadata["autoreset_mode"]
    assert ours.action_space == sync.action_space and ours.observation_space == sync.observation_space
    ours.action_space.seed(3)
    assert data_equivalence(ours.reset(seed=3), sync.reset(seed=3))
    ends = 0
    for _ in range(130):
        action = ours.action_space.sample()
        got, want = ours.step(action), sync.step(action)
        assert ours.observation_space.contains(got[0])
        for name, a, b in zip(("obs", "reward", "terminated", "truncated", "info"), got, want):
            assert data_equivalence(a, b), name
        ends += int((got[2] | got[3]).sum())
    assert ends >= 6  # the envs' 2-frame episodes ended (or left the sensor) at least twice each


def test_errors_carry_the_field_they_name():
    vec = TipTiltMirrorVectorEnv(num_envs=2)
    calls = {
        "actions": lambda: vec.step(np.array([[0.0], [np.inf]])),
        "seed": lambda: vec.reset(seed=[1]),
        "options['state']": lambda: vec.reset(options={"state": np.zeros((3, 2))}),
        "autoreset_mode": lambda: TipTiltMirrorVectorEnv(autoreset_mode="Later"),
        "render_mode": lambda: TipTiltMirrorVectorEnv(render_mode=3),
    }
    vec.reset(seed=0)
    for field, call in calls.items():
        with pytest.raises(ValueError) as info:
            call()
        assert info.value.field == field and field in str(info.value), field
    with pytest.raises(ValueError, match=r"env\(s\) \[1\]"):
        vec.step(np.array([[0.0], [np.nan]]))


# --- stray light that changes: each env's own frame's light ------------------------------------

from blur_env import Changing, Linear, StrayLight, Switching, Table  # noqa: E402
from blur_env.stray import Ring  # noqa: E402

CHANGING_SETUPS = {
    # restarts at different times (vibration pushes some envs off): per-env frame indices
    "drifting reflection, restarts": {
        "camera": Camera(stray_light=Changing(StrayLight(300.0, (100.0, 0.0), 150.0), velocity=(50.0, 0.0),
                                              profile=Switching(3.0))),
        "disturbance": VIBRATION, "control_steps": 7, "max_frames": 3},
    "smeared per step, row sensor": {
        "camera": Camera(stray_light=Changing(StrayLight(200.0, (100.0, 0.0), 40.0), velocity=(5.0, 0.0),
                                              profile=Linear(150.0), unit="step")),
        "max_frames": 2},
    "two axes, correlated blob and ring, per step": {
        "axes": 2, "max_frames": 4,
        "camera": Camera(shape=(48, 48), kernel=GaussianKernel(3.0, 30000.0, (24.0, 24.0)),
                         stray_light=Changing((StrayLight(60.0, (5.0, 40.0), [[30.0, 10.0], [10.0, 20.0]]),
                                               StrayLight(20.0, (40.0, 5.0), 4.0)), velocity=(0.4, -0.3),
                                              profile=Table([1.0, 0.0, 2.0]), unit="step")),
        "timing": Timing(frame_steps=40, exposure_steps=10, start_step=5, readout_steps=50)},
    "two axes, ring per frame": {
        "axes": 2, "max_frames": 3, "disturbance": Drift(offset=2.0, amplitude=3.0),
        "camera": Camera(shape=(48, 48), kernel=GaussianKernel(3.0, 30000.0, (24.0, 24.0)),
                         stray_light=Changing(Ring((10.0, 10.0), 8.0, 2.0, 40.0), velocity=(3.0, 2.0))),
        "timing": Timing(frame_steps=40, exposure_steps=10)},
}


@pytest.mark.parametrize("name", list(CHANGING_SETUPS))
def test_the_batch_equals_the_single_env_with_a_changing_light(name):
    counts = _run_both(CHANGING_SETUPS[name], 900 if "row" in name else 400)
    assert counts["frames"] > 0
    if "restarts" in name:
        assert counts["restarts"] > 0


@pytest.mark.parametrize("threads", [1, 3])
def test_envs_at_different_frames_each_get_their_own_frames_light(threads):
    """Envs reset at different times are at different frames: each captured frame is the
    single env's capture of its own frame index and exposure start, in chunks and threads."""
    import copy

    from blur_env.vector import THREADED_CAPTURE_MIN

    light = Changing(StrayLight(300.0, (100.0, 0.0), 150.0), velocity=(50.0, 0.0), profile=Switching(3.0, low=0.2),
                     unit="step")
    n = THREADED_CAPTURE_MIN + 3
    vec = TipTiltMirrorVectorEnv(num_envs=n, capture_threads=threads, camera=Camera(stray_light=light))
    vec.reset(seed=3)
    rng = np.random.default_rng(0)
    exposure = rng.normal(0.0, 30.0, vec._exposure.shape)
    vec._exposure[:] = exposure
    frame = rng.integers(0, 6, n)
    vec._k[:] = vec._model.exposure_start(frame) + vec._model.exposure_steps - 1  # each closing its frame
    streams = copy.deepcopy(vec._rngs)
    vec._capture(np.arange(n), frame)
    cam, tf, timing = vec.env.camera, vec.env.timing, vec.env.timing
    for i in range(n):
        want = cam.capture(exposure[i], tf.tf, streams[i], frame=int(frame[i]),
                           first_step=timing.frame_start(int(frame[i])))
        np.testing.assert_array_equal(vec._pend_img[i, 0], want.astype(np.float32))
    assert len(set(frame.tolist())) > 1
