"""The wrappers' per-env bookkeeping (estimators.wrappers.bookkeeping), driven without a wrapper."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st

import blur_env  # noqa: F401
from blur_env import Camera, GaussianKernel, InvalidInputError, Plant, Timing
from estimators import MBE1, DisturbanceModel, FastStateObservation, MomentEKF
from estimators.core.lifting import fast_trajectory
from estimators.wrappers.bookkeeping import (
    LIMIT,
    EstimatorTrack,
    TrackArrays,
    TrackModel,
    add_info,
    check_estimator,
    inside,
    reset_options,
    state_space,
)

TWO_AXES = Camera(shape=(96, 96), kernel=GaussianKernel((2.5, 3.0), 30000.0, (48, 48)))


class SpyMBE1(MBE1):
    """Records what the track hands it: (method, frame or None, inputs) per call."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.calls = []

    def update(self, image, inputs):
        self.calls.append(("update", self.frame + 1, np.array(inputs)))
        return super().update(image, inputs)

    def predict(self, inputs):
        self.calls.append(("predict", self.frame + 1, np.array(inputs)))
        return super().predict(inputs)

    def commit_inputs(self, inputs):
        self.calls.append(("commit", self.frame, np.array(inputs)))
        return super().commit_inputs(inputs)


def _track(env, est, control_steps=1):
    model = TrackModel(est, control_steps)
    return EstimatorTrack(est, model, TrackArrays(1, model), 0)


def _drive(env, track, rng, hide=()):
    """Step ``env`` to its episode's end with random actions, handing every step to ``track``;
    frames in ``hide`` are kept from it (as if the env never delivered them). Returns the
    input of every fast step and the frames delivered."""
    applied, delivered = [], []
    M = env.unwrapped.control_steps
    done = False
    while not done:
        obs, _, term, trunc, info = env.step(rng.uniform(-0.2, 0.2, size=env.action_space.shape).astype(np.float32))
        applied += [np.array(info["input"])] * M
        ready = info["frame_ready"] and info["frame_index"] not in hide
        delivered += [int(info["frame_index"])] if info["frame_ready"] else []
        track.advance_to(info["step"], info["input"], int(info["frame_index"]) if ready else None, obs["image"])
        done = term or trunc
    return np.array(applied), delivered


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 50), st.integers(0, 12), st.integers(-1, 70), st.booleans()),
                min_size=1, max_size=8),
       st.integers(-1, 60))
def test_inside_is_any_event_step_in_the_window_elementwise(envs, start_step):
    """``inside`` holds exactly where some step k0+1..k0+count is the commit step or (with a
    guess) the start step; the same over arrays of envs as env by env."""
    start_step = start_step if start_step > 0 else -1
    k0, count, commit, guess = (np.array(v) for v in zip(*envs))
    batch = inside(k0, count, commit, guess, start_step)
    for i, (a, c, m, g) in enumerate(envs):
        steps = range(a + 1, a + c + 1)
        expected = m in steps or (g and start_step in steps)
        assert bool(inside(a, c, m, g, start_step)) == expected == bool(batch[i])


class _InfoEnv(gym.Env):
    """An env whose every step gives one fixed info dict (Gymnasium's vector env batches it)."""

    observation_space = spaces.Box(0.0, 1.0, (1,), np.float32)
    action_space = spaces.Discrete(2)

    def __init__(self, info: dict):
        self.info = info

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        return np.zeros(1, np.float32), 0.0, False, False, self.info


def test_infos_batch_as_gymnasiums_vector_envs_batch_them():
    infos = [
        {"iterations": 3, "cost": None, "converged": True, "reason": "", "chi": np.float64(1.5),
         "cov": np.eye(2), "extra": {"contest": 1}},
        {},
        {"iterations": 5, "cost": 2.5, "converged": False, "reason": "no spot", "chi": np.float64(-1.0),
         "cov": np.zeros((2, 2)), "extra": {"contest": 0, "other": "x"}},
    ]
    vec = gym.vector.SyncVectorEnv([lambda d=d: _InfoEnv(d) for d in infos])
    vec.reset(seed=0)
    *_, theirs = vec.step(np.zeros(3, dtype=np.int64))
    ours: dict = {}
    for i, info in enumerate(infos):
        ours = add_info(ours, info, i, 3)

    def same(a, b):
        assert a.keys() == b.keys()
        for key in a:
            if isinstance(a[key], dict):
                same(a[key], b[key])
            else:
                assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
                assert a[key].tolist() == b[key].tolist(), key

    same(ours, theirs)
    assert ours["_cost"].tolist() == [True, False, True] and ours["cost"].dtype == object


def test_held_maps_are_the_steps_one_by_one():
    env = gym.make("TipTiltMirror-v0")
    est = MomentEKF.from_env(env, disturbance=DisturbanceModel(bias=True))
    model = TrackModel(est, 7)
    A, B = est.lifted.A, est.lifted.B
    x, u = np.arange(1.0, est.nx + 1.0) * 1e-2, np.array([0.3])
    ref = x
    for _ in range(7):
        ref = A @ ref + B @ u
    prop = model.propagation
    np.testing.assert_allclose(prop.held_map(7) @ np.concatenate([x, u]), ref, rtol=1e-12)
    Ax, Bu = prop.held_map_T(7)
    np.testing.assert_allclose(x @ Ax + u @ Bu, ref, rtol=1e-12)
    assert prop.held_map(7) is prop.held_map(7)  # cached
    assert model.log_steps == est.timing.frame_steps * 3 + 7
    assert model.use_step(2) == est.timing.delivery_step(2) + 1


@pytest.mark.parametrize("timing", [Timing(readout_steps=30), Timing(readout_steps=450, start_step=120)],
                         ids=["frame before its period ends", "frame after it"])
@pytest.mark.parametrize("M", [1, 9])
def test_a_track_uses_each_frame_after_its_delivery_and_commits_its_period(timing, M):
    """Driven by hand: every frame is used on the step after its delivery step with the inputs
    of its period applied so far (zeros after them); a period still running commits its full
    inputs at its end; held steps give the estimate of stepping one by one."""
    env = gym.make("TipTiltMirror-v0", timing=timing, max_frames=4, control_steps=M)
    est = SpyMBE1.from_env(env)
    track = _track(env, est, M)
    env.reset(seed=1)
    track.reset()
    log, delivered = _drive(env, track, np.random.default_rng(0))
    N, end = timing.frame_steps, int(track.rows.k[0])
    updates = [c for c in est.calls if c[0] == "update"]
    commits = [c for c in est.calls if c[0] == "commit"]
    assert [c[1] for c in updates] == delivered == list(range(len(delivered))) and len(delivered) >= 3
    assert track.frame == delivered[-1] and not [c for c in est.calls if c[0] == "predict"]
    for _, j, us in updates:
        start = timing.frame_start(j)
        known = min(timing.delivery_step(j) + 1 - start, N)  # used on the step after its delivery
        np.testing.assert_array_equal(us[:known], log[start : start + known])
        assert np.all(us[known:] == 0.0)
    # a frame used before its period ends commits the period's inputs at its end
    running = [j for j in delivered if track.model.use_step(j) < timing.frame_start(j) + N <= end]
    assert [c[1] for c in commits] == running
    assert bool(running) == (timing.readout_steps < N)
    for _, j, us in commits:
        np.testing.assert_array_equal(us, log[timing.frame_start(j) : timing.frame_start(j) + N])
    # the estimate at the end: the last posterior propagated through every input since its period began
    last = timing.frame_start(delivered[-1])
    np.testing.assert_allclose(track.x, fast_trajectory(est.lifted, est.x_post, log[last:end])[-1], rtol=1e-9)


def test_a_frame_never_delivered_is_predicted_blind_with_its_periods_inputs():
    env = gym.make("TipTiltMirror-v0", max_frames=4)
    est = SpyMBE1.from_env(env)
    track = _track(env, est)
    env.reset(seed=2)
    track.reset()
    applied, _ = _drive(env, track, np.random.default_rng(1), hide={1})
    t = est.timing
    calls = [c for c in est.calls if c[0] != "commit"]
    assert [c[:2] for c in calls] == [("update", 0), ("predict", 1), ("update", 2), ("update", 3)]
    np.testing.assert_array_equal(calls[1][2], applied[t.frame_start(1) : t.frame_start(2)])
    assert track.next_frame == 4 and track.frame == 3


def test_inputs_no_longer_logged_are_an_error_not_a_silent_guess():
    env = gym.make("TipTiltMirror-v0", max_frames=6)
    track = _track(env, SpyMBE1.from_env(env))
    env.reset(seed=3)
    track.reset()
    with pytest.raises(RuntimeError, match="no longer logged"):
        _drive(env, track, np.random.default_rng(2), hide={1, 2, 3})  # frame 4's catch-up


def test_an_initial_guess_is_the_estimate_and_the_estimators_x0_at_the_start_step():
    timing = Timing(start_step=40)
    env = gym.make("TipTiltMirror-v0", timing=timing, max_frames=2)
    est = MBE1.from_env(env)
    track = _track(env, est)
    guess = track.check_guess([0.01, -0.02])
    env.reset(seed=0)
    track.reset(guess)
    np.testing.assert_array_equal(track.x, guess)
    assert est.x_next is None  # set at the start step, after the propagation to it
    x = guess
    for _ in range(40):
        obs, *_, info = env.step(np.zeros(1, np.float32))
        x = track.propagation.AB @ np.concatenate([x, info["input"]])
        track.advance_to(info["step"], info["input"], None, obs["image"])
    np.testing.assert_allclose(est.x_next, x, rtol=1e-12)
    track.reset()
    assert not track.rows.guess[0] and np.all(track.x == 0.0) and est.x_next is None
    for bad, error in (([1e300, 0.0], ValueError), ([0.0], ValueError), ([1j, 0.0], InvalidInputError)):
        with pytest.raises(error, match="estimate"):
            track.check_guess(bad)


class _Runaway(MBE1):
    def update(self, image, inputs):
        super().update(image, inputs)
        self.x_post = np.array([1e36, 0.0])
        return self.x_post.copy()


def test_the_guard_restarts_an_estimator_that_leaves_the_float32_range():
    env = gym.make("TipTiltMirror-v0", timing=Timing(readout_steps=30), max_frames=2)
    est = _Runaway.from_env(env)
    track = _track(env, est)
    env.reset(seed=0)
    track.reset()
    track.rows.touched[:] = False
    _drive(env, track, np.random.default_rng(3))
    assert np.all(np.abs(track.x) <= LIMIT) and track.rows.touched[0]
    assert track.diagnostics["reinitialized"] and "observation space" in track.diagnostics["reason"]
    assert "seconds" not in track.diagnostics
    assert track.rows.commit[0] == -1 and est.frame == -1 == track.frame  # restarted: nothing to commit


def test_estimators_that_cannot_run_on_the_env_are_refused_by_name():
    env = gym.make("TipTiltMirror-v0").unwrapped
    assert check_estimator(MBE1.from_env(env), env, True)
    with pytest.raises(InvalidInputError, match="estimator"):
        check_estimator("mbe1", env, False)
    with pytest.raises(ValueError, match="timing"):
        check_estimator(MBE1(timing=Timing(frame_steps=200)), env, False)
    with pytest.raises(ValueError, match="axes"):
        check_estimator(MBE1.from_env(gym.make("TipTiltMirror-v0", axes=2, camera=TWO_AXES)), env, False)
    tiny = gym.make("TipTiltMirror-v0", plant=Plant(A=[[-1.0]], B=[[1.0]], C=[[1e-28]])).unwrapped
    with pytest.raises(ValueError, match="float32"):
        check_estimator(MBE1.from_env(tiny), tiny, False)


def test_the_state_space_names_the_plant_and_the_disturbance():
    env = gym.make("TipTiltMirror-v0", axes=2, camera=TWO_AXES)
    assert state_space(MBE1.from_env(env)) == spaces.Box(-np.finfo(np.float32).max, np.finfo(np.float32).max,
                                                         (4,), np.float32)
    est = MomentEKF.from_env(env, disturbance=DisturbanceModel(frequencies=(5.0,)))
    space = state_space(est)
    assert space["plant"].shape == (4,) and space["disturbance"].shape == (len(est.disturbance_index),)
    model = TrackModel(est, 1)
    x = np.arange(est.nx, dtype=float)
    obs = model.observation(np.stack([x, -x]))
    np.testing.assert_array_equal(obs["plant"][1], -x[est.plant_index])
    assert space.contains(model.observation(x))


def test_reset_options_split_the_guess_from_the_envs_options():
    from types import MappingProxyType

    assert reset_options(None) == (None, {})
    options = {"estimate": [0.1, 0.0], "state": [0.2, 0.0]}
    guess, rest = reset_options(MappingProxyType(options))
    assert guess == [0.1, 0.0] and rest == {"state": [0.2, 0.0]} and "estimate" in options  # not consumed
    with pytest.raises(InvalidInputError, match="options"):
        reset_options("estimate")


def test_a_track_follows_an_estimator_that_swaps_its_plant():
    """An estimator that re-identifies its plant online (sysid.Adaptive) swaps ``lifted``
    between frames: its track then propagates with the new model, its held-input maps
    made anew, not with the one it was built with; a model of the same A and B keeps the
    propagation (the vector wrapper's envs stay one batch)."""
    from estimators.wrappers.bookkeeping import Propagation

    env = gym.make("TipTiltMirror-v0", max_frames=3)
    est = MBE1.from_env(env)
    stiffer = MBE1(Plant(A=[[0.0, -441.0], [1.0, -0.6]], B=[[1.0], [0.0]], C=[[0.0, 900.0]]), est.timing,
                   est.camera)
    track = _track(env, est)
    prop = track.propagation
    old = prop.held_map(3).copy()
    assert track.follow() is prop and not track.rows.moved  # the same model: nothing made
    est.lifted = copy.deepcopy(est.lifted)  # another object of the same A and B
    assert track.follow() is prop and not track.rows.moved
    est.lifted = stiffer.lifted
    new = track.follow()
    assert isinstance(new, Propagation) and new is not prop and new.lifted is stiffer.lifted and track.rows.moved
    np.testing.assert_array_equal(new.AB, np.hstack([stiffer.lifted.A, stiffer.lifted.B]))
    assert not np.allclose(new.held_map(3), old)
    assert track.model.propagation is prop  # the wrapper's start model is kept for the others
    wrapper = FastStateObservation(gym.make("TipTiltMirror-v0", max_frames=3), MBE1.from_env(env))
    wrapper.reset(seed=0)
    wrapper.estimator.lifted = stiffer.lifted
    wrapper.step(np.zeros(1, np.float32))
    assert wrapper._track.propagation.lifted is stiffer.lifted


def test_a_step_without_events_is_the_step_by_step_path_bit_for_bit():
    """``advance_to``'s one-step shortcut (no frame, commit or guess in the step) gives the
    estimate :meth:`EstimatorTrack.steps` gives, bit for bit, on every step of an episode
    with a start step that sets a guess, frames and commits."""
    env = gym.make("TipTiltMirror-v0", timing=Timing(start_step=37), max_frames=5)
    fast, slow = (_track(env, MBE1.from_env(env)) for _ in range(2))
    env.reset(seed=4)
    guess = np.full(fast.estimator.nx, 0.05)
    fast.reset(guess)
    slow.reset(guess)
    seen = []

    class Both:
        def advance_to(self, k_new, u, frame, image):
            fast.advance_to(k_new, u, frame, image)
            k0 = slow.rows.k.item(0)  # the step-by-step path on every step
            slow._log[np.arange(k0, k_new) % slow.model.log_steps] = u
            slow.steps(k0, k_new - k0, u, frame, image)
            slow.rows.k[0] = k_new
            np.testing.assert_array_equal(fast.x, slow.x)
            seen.append((k_new, frame is not None))

    _drive(env, Both(), np.random.default_rng(1))
    assert (37, False) in seen and sum(f for _, f in seen) >= 4  # the guess's step and the frames ran
    assert fast.estimator.frame == slow.estimator.frame >= 3
    np.testing.assert_array_equal(fast.estimator.x_post, slow.estimator.x_post)
