"""Batched updates (:mod:`estimators.core.batch`): ``update_many`` gives every estimator what its
own ``update`` gives, with the IBE's fits and the moment estimators' corrections served in
batches by the solve requests' ``solve_many`` (the batching protocol)."""

from __future__ import annotations

import numpy as np
import pytest

import estimators.core.batch as batch
from blur_env import Camera, GaussianKernel, Plant, Timing
from blur_env.env import TipTiltMirrorEnv
from blur_env.errors import InvalidInputError
from estimators import IBE, MBE1, DisturbanceModel, MomentEKF
from estimators.core.batch import update_many
from estimators.ibe.solver import SolveRequest

N_ENVS = 5


def _frames(frames: int, **env_kwargs) -> tuple[TipTiltMirrorEnv, list[list[np.ndarray]], np.ndarray]:
    """``N_ENVS`` seeds' frames of one env (zero inputs), frame by frame."""
    env = TipTiltMirrorEnv(**env_kwargs)
    out: list[list[np.ndarray]] = [[] for _ in range(frames)]
    a = np.zeros(env.action_space.shape, np.float32)
    for i in range(N_ENVS):
        env.reset(seed=10 + i)
        j = 0
        while j < frames:
            obs, _, _, _, info = env.step(a)
            if info["frame_ready"]:
                out[j].append(np.array(obs["image"], dtype=float))
                j += 1
    return env, out, np.zeros((env.timing.frame_steps, env.axes))


def _compare(make, frames, us, spy=None):
    """Run per-env updates and ``update_many`` side by side; the largest difference of the
    estimates in posterior sigmas, and the batched fits counted by ``spy``."""
    own = [make() for _ in range(N_ENVS)]
    batched = [make() for _ in range(N_ENVS)]
    worst = 0.0
    for Ys in frames:
        x_own = [e.update(Y, us) for e, Y in zip(own, Ys)]
        x_batch = update_many(batched, Ys, [us] * N_ENVS)
        for e, b, xo, xb in zip(own, batched, x_own, x_batch):
            assert e.diagnostics.iterations == b.diagnostics.iterations
            assert e.diagnostics.reason == b.diagnostics.reason
            if e.P_post is None:
                np.testing.assert_allclose(xb, xo, rtol=1e-9, atol=1e-12)
                continue
            sigma = np.sqrt(np.diag(e.P_post))
            worst = max(worst, float(np.max(np.abs(xb - xo) / sigma)))
            # in units of the standard deviations (a weakly seen state's block is ill-conditioned:
            # its entries carry the rounding of the two solvers' sums, amplified)
            assert float(np.max(np.abs(b.P_post - e.P_post) / np.outer(sigma, sigma))) < 1e-7
            np.testing.assert_allclose(b.x_next, e.x_next, rtol=1e-8, atol=1e-6 * float(sigma.max()))
    return worst


@pytest.fixture
def count_batched(monkeypatch):
    """How many fits the IBE's batches delivered, how many had gross outliers dropped (and
    were polished in the batch), and the kinds of batch: (frames, coarse, all tracked)."""
    counts = {"fits": 0, "outliers": 0, "kinds": set()}
    many = SolveRequest.solve_many.__func__

    def spy(cls, requests):
        fits = many(cls, requests)
        counts["fits"] += sum(f is not None for f in fits)
        counts["outliers"] += sum(f.outliers > 0 for f in fits)
        nx = requests[0].model.nx
        tracked = all(r.info is not None and np.any(r.info[:nx, :nx]) for r in requests)
        counts["kinds"].add((len(requests[0].window), bool(requests[0].coarse), tracked))
        return fits

    monkeypatch.setattr(SolveRequest, "solve_many", classmethod(spy))
    return counts


def test_the_default_ibe_batched_equals_its_own_updates(count_batched):
    env, frames, us = _frames(6)
    worst = _compare(lambda: IBE.from_env(env), frames, us)
    assert worst < 1e-6
    assert count_batched["fits"] >= 3 * N_ENVS
    # (frames, coarse, tracked): the start-up's coarse candidate fits and its full one on the
    # first frame, the contest's two-frame fits on the second, the tracked fits after
    assert {(1, True, False), (1, False, False), (2, False, False), (1, False, True)} <= count_batched["kinds"]
@pytest.mark.slow


def test_a_disturbance_model_and_held_actions_batched(count_batched):
    from estimators.experiments.scenarios import MODELS, SCENARIOS

    env, frames, us = _frames(5, disturbance=SCENARIOS["vibration"])
    worst = _compare(lambda: IBE.from_env(env, disturbance=MODELS["vibration"]), frames, us)
    assert worst < 1e-6
    assert count_batched["fits"] > 0


@pytest.mark.parametrize("options", [{"loss": "l2"}, {"weighting": "uniform", "loss": "l2"},
                                     {"background": None}, {"horizon": 2}])
@pytest.mark.slow
def test_other_ibe_options_batched_equal_their_own_updates(options, count_batched):
    env, frames, us = _frames(5)
    worst = _compare(lambda: IBE.from_env(env, **options), frames, us)
    assert worst < 1e-6
    assert count_batched["fits"] > 0


def test_left_out_pixels_and_gross_outliers(count_batched):
    env, frames, us = _frames(5)
    sat = env.camera.saturation
    for j in (2, 3):
        frames[j][0] = frames[j][0].copy()
        frames[j][0][0, 700:705] = sat  # full scale: left out of the cost
        frames[j][1] = frames[j][1].copy()
        frames[j][1][0, 800] = np.nan  # no information
        frames[j][2] = frames[j][2].copy()
        # pairs of hot pixels (not lone spikes, which every estimator masks): gross outliers
        # that Huber's loss drops, in the batch as in a single fit
        frames[j][2][0, [300, 301, 900, 901]] += 400.0
    worst = _compare(lambda: IBE.from_env(env), frames, us)
    assert worst < 1e-6
    assert count_batched["outliers"] >= 1  # the frames with gross outliers were polished in their batch


def test_a_two_axis_sensor_batched(count_batched):
    cam = Camera(shape=(48, 48), kernel=GaussianKernel(sigma=2.5, peak=20000.0, center=(24.0, 24.0)),
                 background=20.0, read_noise=2.0, gain=4.0, bits=12)
    plant = Plant(A=[[0.0, -400.0], [1.0, -4.0]], B=[[1.0], [0.0]], C=[[0.0, 40.0]])
    timing = Timing(frame_steps=40, exposure_steps=20)
    env, frames, us = _frames(5, camera=cam, axes=2, plant=plant, timing=timing)
    worst = _compare(lambda: IBE.from_env(env), frames, us)
    assert worst < 1e-6
    assert count_batched["fits"] > 0


def test_mixed_estimators_and_the_argument_checks():
    env, frames, us = _frames(3)
    makers = [lambda: IBE.from_env(env), lambda: MBE1.from_env(env), lambda: MomentEKF.from_env(env, order=2),
              lambda: IBE.from_env(env), lambda: IBE.from_env(env, disturbance=DisturbanceModel(bias=True))]
    own = [m() for m in makers]
    batched = [m() for m in makers]
    for Ys in frames:
        x_own = [e.update(Y, us) for e, Y in zip(own, Ys)]
        x_batch = update_many(batched, Ys, [us] * N_ENVS)
        for xo, xb in zip(x_own, x_batch):
            np.testing.assert_allclose(xb, xo, rtol=1e-7, atol=1e-9)
    with pytest.raises(ValueError, match="one of each"):
        update_many(batched, frames[0][:2], [us] * N_ENVS)
    with pytest.raises(ValueError, match="twice"):
        update_many([batched[0], batched[0]], frames[0][:2], [us, us])


def test_a_bad_frame_raises_after_the_others_are_updated():
    env, frames, us = _frames(3)
    own = [IBE.from_env(env) for _ in range(N_ENVS)]
    batched = [IBE.from_env(env) for _ in range(N_ENVS)]
    for Ys in frames[:2]:
        for e, Y in zip(own, Ys):
            e.update(Y, us)
        update_many(batched, Ys, [us] * N_ENVS)
    Ys = list(frames[2])
    Ys[1] = np.zeros((3, 3))  # the wrong shape
    with pytest.raises(ValueError, match="update_many: estimator 1: .*shape"):
        update_many(batched, Ys, [us] * N_ENVS)
    assert batched[1].frame == 1  # it did not update
    for i in (0, 2, 3, 4):  # the others did, as their own updates do
        np.testing.assert_allclose(batched[i].x_post, own[i].update(Ys[i], us), rtol=1e-7, atol=1e-9)


def test_a_failing_batch_falls_back_to_the_per_env_solver(monkeypatch):
    env, frames, us = _frames(4)
    calls = []

    def broken(cls, requests):
        calls.append(len(requests))
        raise np.linalg.LinAlgError("singular")

    monkeypatch.setattr(SolveRequest, "solve_many", classmethod(broken))
    assert _compare(lambda: IBE.from_env(env), frames, us) == 0.0
    assert calls and batch.MIN_BATCH >= 2


@pytest.fixture
def count_corrections(monkeypatch):
    """How many moment corrections the batched path delivered, by class."""
    counts = {"MBE1": 0, "MomentEKF": 0}
    for cls in (MBE1, MomentEKF):
        many = cls.correct_many.__func__

        def spy(klass, requests, many=many, name=cls.__name__):
            out = many(klass, requests)
            counts[name] += sum(c is not None for c in out)
            return out

        monkeypatch.setattr(cls, "correct_many", classmethod(spy))
    return counts


TWO_AXES = {
    "camera": Camera(shape=(48, 48), kernel=GaussianKernel(sigma=2.5, peak=20000.0, center=(24.0, 24.0)),
                     background=20.0, read_noise=2.0, gain=4.0, bits=12),
    "axes": 2, "plant": Plant(A=[[0.0, -400.0], [1.0, -4.0]], B=[[1.0], [0.0]], C=[[0.0, 40.0]]),
    "timing": Timing(frame_steps=40, exposure_steps=20),
}


@pytest.mark.parametrize("name, make, env_kwargs, batched", [
    ("MBE1", lambda env: MBE1.from_env(env), {}, True),
    ("MBE1", lambda env: MBE1.from_env(env, poles=[0.2, 0.3]), TWO_AXES, True),
    ("MomentEKF", lambda env: MomentEKF.from_env(env, order=2), {}, True),
    ("MomentEKF", lambda env: MomentEKF.from_env(env, order=3, second_order=False), {}, True),
    ("MomentEKF", lambda env: MomentEKF.from_env(env, order=1, R=0.05), {}, True),
    ("MomentEKF", lambda env: MomentEKF.from_env(env, order=2), TWO_AXES, True),
    ("MomentEKF", lambda env: MomentEKF.from_env(env, order=3, second_order=False), TWO_AXES, True),
], ids=["mbe1", "mbe1 two axes", "ekf2", "ekf3 first order", "ekf1 fixed R", "ekf2 two axes", "ekf3 two axes"])
def test_moment_estimators_batched_equal_their_own_updates(name, make, env_kwargs, batched, count_corrections):
    env, frames, us = _frames(5, **env_kwargs)
    worst = _compare(lambda: make(env), frames, us)
    assert worst < 1e-6
    assert count_corrections[name] == (5 * N_ENVS if batched else 0)


def test_batched_filters_are_left_as_their_own_updates_leave_them(count_corrections):
    env, frames, us = _frames(4)
    own = [MomentEKF.from_env(env, order=2) for _ in range(N_ENVS)]
    batched = [MomentEKF.from_env(env, order=2) for _ in range(N_ENVS)]
    for Ys in frames:
        for e, Y in zip(own, Ys):
            e.update(Y, us)
        update_many(batched, Ys, [us] * N_ENVS)
        for e, b in zip(own, batched):
            for attr in ("x", "P", "y", "S", "SI", "K", "z", "x_post", "P_post"):
                np.testing.assert_allclose(getattr(b.ekf, attr), getattr(e.ekf, attr), rtol=1e-7, atol=1e-12,
                                           err_msg=attr)
            d, db = e.diagnostics, b.diagnostics
            assert (db.converged, db.skipped) == (d.converged, d.skipped)
            np.testing.assert_allclose(db.nis, d.nis, rtol=1e-7)
            np.testing.assert_allclose(db.innovation_cov, d.innovation_cov, rtol=1e-7)
    assert count_corrections["MomentEKF"] == 4 * N_ENVS


def test_frames_off_the_batched_path_and_subclasses_take_their_own_correction(count_corrections):
    env, frames, us = _frames(4)
    base = np.asarray(env.camera.baseline, dtype=float) * np.ones(env.camera.shape)
    for j in (1, 2):
        frames[j][0] = frames[j][0].copy()
        frames[j][0][0, 800] = np.nan  # a masked pixel: the filter's slow path
        frames[j][1] = base.copy()  # no spot: skipped
    for make in (lambda: MomentEKF.from_env(env, order=2), lambda: MBE1.from_env(env)):
        assert _compare(make, frames, us) < 1e-6
    assert count_corrections["MomentEKF"] == 4 * N_ENVS - 4  # two frames on the slow path, two skipped
    assert count_corrections["MBE1"] == 4 * N_ENVS - 2  # the masked pixel is fine, the empty frames skipped

    class Damped(MBE1):
        batched_correction = False  # its own correction: MBE1's batch would not be it

        def _correct(self, Y, us):
            corr = super()._correct(Y, us)
            corr.x_post = 0.5 * corr.x_post
            return corr

    counted = count_corrections["MBE1"]
    own = [Damped.from_env(env) for _ in range(N_ENVS)]
    batched = [Damped.from_env(env) for _ in range(N_ENVS)]
    for Ys in frames:
        x_own = [e.update(Y, us) for e, Y in zip(own, Ys)]
        np.testing.assert_allclose(update_many(batched, Ys, [us] * N_ENVS), x_own, rtol=1e-9, atol=1e-12)
    assert count_corrections["MBE1"] == counted


def test_only_estimators_of_one_model_batch_together(count_corrections, monkeypatch):
    env, frames, us = _frames(3)
    other = TipTiltMirrorEnv()  # an equal camera, but another object: its own batches
    makers = [lambda: MBE1.from_env(env), lambda: MBE1.from_env(env, poles=[0.2, 0.3]),
              lambda: MBE1.from_env(env), lambda: MBE1.from_env(env, poles=[0.2, 0.3]), lambda: MBE1.from_env(other)]
    sizes = []
    many = MBE1.correct_many.__func__

    def spy(cls, requests):
        ests = [r.est for r in requests]
        sizes.append((len(ests), len({id(e.camera) for e in ests}), len({e.L.tobytes() for e in ests})))
        return many(cls, requests)

    monkeypatch.setattr(MBE1, "correct_many", classmethod(spy))
    own = [m() for m in makers]
    batched = [m() for m in makers]
    for Ys in frames:
        x_own = [e.update(Y, us) for e, Y in zip(own, Ys)]
        np.testing.assert_allclose(update_many(batched, Ys, [us] * N_ENVS), x_own, rtol=1e-9, atol=1e-9)
    # per frame the two pairs, each of one camera and one gain; the lone camera's estimator alone
    assert sizes == [(2, 1, 1)] * (2 * len(frames))


def test_the_batches_on_threads_give_the_same_estimates(count_batched, monkeypatch):
    """Solved on 3 threads, a round's batches (here of at most 2 fits: 5 envs make batches of
    2 and 2, and one fit for the per-env solver) give the estimates and covariances of one
    thread, bit for bit, frame by frame: start-up, contest and tracked fits alike."""
    monkeypatch.setattr(batch, "MAX_BATCH", 2)
    env, frames, us = _frames(5)
    threads_used = set()
    submit = batch.shared_pool

    def pool(threads):
        threads_used.add(threads)
        return submit(threads)

    monkeypatch.setattr(batch, "shared_pool", pool)
    serial = [IBE.from_env(env) for _ in range(N_ENVS)]
    threaded = [IBE.from_env(env) for _ in range(N_ENVS)]
    for Ys in frames:
        x1 = update_many(serial, Ys, [us] * N_ENVS)
        x3 = update_many(threaded, Ys, [us] * N_ENVS, threads=3)
        for a, b, xa, xb in zip(serial, threaded, x1, x3):
            np.testing.assert_array_equal(xa, xb)
            np.testing.assert_array_equal(a.P_post, b.P_post)
            assert a.diagnostics.iterations == b.diagnostics.iterations
    assert threads_used == {3}  # the pool ran the threaded rounds, never the serial ones
    assert {(1, True, False), (2, False, False), (1, False, True)} <= count_batched["kinds"]


@pytest.mark.parametrize("threads, error", [(0, ValueError), (65, ValueError), ("many", InvalidInputError),
                                            (2.0, InvalidInputError), (True, InvalidInputError)])
def test_bad_thread_counts_are_refused_before_any_update(threads, error):
    env, frames, us = _frames(1)
    ests = [IBE.from_env(env) for _ in range(N_ENVS)]
    with pytest.raises(error, match="threads"):
        update_many(ests, frames[0], [us] * N_ENVS, threads=threads)
    assert all(e.frame == -1 for e in ests)


def test_a_frame_of_the_wrong_kind_is_named_by_its_estimator():
    env, frames, us = _frames(1)
    ests = [IBE.from_env(env) for _ in range(N_ENVS)]
    Ys = list(frames[0])
    Ys[2] = Ys[2].astype(complex)
    with pytest.raises(InvalidInputError, match="update_many: estimator 2: ") as raised:
        update_many(ests, Ys, [us] * N_ENVS)
    assert isinstance(raised.value, TypeError) and isinstance(raised.value.__cause__, InvalidInputError)
    assert ests[2].frame == -1 and all(e.frame == 0 for i, e in enumerate(ests) if i != 2)


class _OnlySolve:
    """A solve without the rest of the batching protocol (no ``batch_key``, no ``solve_many``)."""

    def __init__(self, solve):
        self.solve = solve


class _Alone:
    """A solve request of the protocol that never batches (``batch_key()`` None)."""

    def __init__(self, solve):
        self._solve = solve

    def solve(self):
        return self._solve()

    def batch_key(self):
        return None

    @classmethod
    def solve_many(cls, requests):  # never called: no key, no batch
        raise AssertionError("a request without a batch key was batched")


class _YieldsOnlySolve(MBE1):
    """MBE1 whose correction is asked for as an :class:`_OnlySolve`."""

    batched_correction = False

    def _correct_steps(self, Y, us, start=None):
        return (yield _OnlySolve(lambda: self._correct(Y, us)))


class _YieldsAlone(MBE1):
    """MBE1 whose correction is asked for as an :class:`_Alone`."""

    batched_correction = False

    def _correct_steps(self, Y, us, start=None):
        return (yield _Alone(lambda: self._correct(Y, us)))


def test_a_yield_outside_the_protocol_is_refused_after_the_others_are_updated():
    env, frames, us = _frames(1)
    Ys = frames[0]
    own = [MBE1.from_env(env) for _ in range(N_ENVS)]
    ests = [MBE1.from_env(env) for _ in range(N_ENVS)]
    ests[3] = _YieldsOnlySolve.from_env(env)
    alone = _YieldsOnlySolve.from_env(env)
    np.testing.assert_array_equal(alone.update(Ys[3], us), own[3].update(Ys[3], us))  # drive() needs only solve()
    with pytest.raises(TypeError, match=r"update_many: estimator 3: an update yielded a _OnlySolve, not a solve "
                                        r"request \(estimators.core.base.BatchRequest"):
        update_many(ests, Ys, [us] * N_ENVS)
    assert ests[3].frame == -1
    for i in (0, 1, 2, 4):  # the others updated as their own updates do
        np.testing.assert_array_equal(ests[i].x_post, own[i].update(Ys[i], us))


def test_a_request_of_the_protocol_without_a_batch_key_is_solved_alone():
    env, frames, us = _frames(2)
    own = [MBE1.from_env(env) for _ in range(N_ENVS)]
    ests = [_YieldsAlone.from_env(env) for _ in range(N_ENVS)]
    for Ys in frames:
        x_own = [e.update(Y, us) for e, Y in zip(own, Ys)]
        np.testing.assert_array_equal(update_many(ests, Ys, [us] * N_ENVS), x_own)
