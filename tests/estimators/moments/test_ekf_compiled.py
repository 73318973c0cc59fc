"""The moment EKF's compiled row correction (``estimators.moments.compiled``, the ``fast``
extra) against its numpy path: the same filterpy update to rounding, frame by frame and
over tracked episodes, on every case the kernel serves (orders 1-4 and 8, the measured and
a fixed R, with and without the second-order term, a disturbance model, known stray light,
a pixel-integrated camera, batches with frames without light), and the numpy path on the
frames it does not (masked or negative pixels, a non-finite innovation covariance)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import linalg

from blur_env import Camera, GaussianKernel, StrayLight, compiled
from estimators import DisturbanceModel, MomentEKF, update_many
from estimators.moments import compiled as ekf_compiled

needs_numba = pytest.mark.skipif(not compiled.available(), reason="numba not installed (the 'fast' extra)")


def _frames(est: MomentEKF, seed: int, count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` frames of the estimator's camera along a random path near the centre."""
    rng = np.random.default_rng(seed)
    x = np.zeros(est.nx)
    x[:2] = rng.normal(0.0, [1.0, 0.2])
    N = est.timing.frame_steps
    out = []
    for _ in range(count):
        us = rng.normal(0.0, 15.0, size=(N, 1))
        out.append((est.camera.capture(est.lifted.exposure_outputs(x, us), 1e-3, rng), us))
        x = est.lifted.next_start(x, us)
    return out


def _run(make, frames, flag: bool) -> tuple[list, MomentEKF]:
    """Each frame's (x_post, P_post, nis, innovation, S, skipped, reason, the next prior
    x_next), the kernels on or off."""
    previous = compiled.set_enabled(flag)
    try:
        est = make()
        rows = []
        for img, us in frames:
            est.update(img, us)
            d = est.diagnostics
            rows.append((est.x_post.copy(), est.P_post.copy(), d.nis, d.moment_residual, d.innovation_cov, d.skipped,
                         d.reason, est.x_next.copy()))
        return rows, est
    finally:
        compiled.set_enabled(previous)


def _assert_rows_close(on, off) -> None:
    for a, b in zip(on, off):
        assert a[5] == b[5] and a[6] == b[6]  # the same decisions
        np.testing.assert_allclose(a[7], b[7], rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(b[7]).max())))
        if a[5]:
            continue
        for u, v in zip(a[:5], b[:5]):
            u, v = np.asarray(u, dtype=float), np.asarray(v, dtype=float)
            np.testing.assert_allclose(u, v, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(v).max())))


CASES = {
    "order 2 (MBE2)": dict(order=2),
    "order 1": dict(order=1),
    "order 3": dict(order=3),
    "order 4": dict(order=4),
    "first order (no second-order term)": dict(order=2, second_order=False),
    "fixed R": dict(order=2, R=np.diag([0.05, 40.0])),
    "disturbance model": dict(order=2, disturbance=DisturbanceModel(frequencies=(5.0, 12.0))),
    "order 8 (the highest)": dict(order=8),
    "known stray light": dict(order=2, camera=dict(stray_light=StrayLight(peak=300.0, center=(700.0, 0.0),
                                                                          sigma=200.0))),
    "pixel-integrated camera": dict(order=2, camera=dict(mode="integrated")),
    "no ADC (negative pixels: some frames on the numpy path)": dict(order=2, camera=dict(bits=None)),
}


@needs_numba
@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
@pytest.mark.parametrize("seed", [0, 1])
def test_the_compiled_correction_equals_the_numpy_path_to_rounding(case, seed):
    kw = dict(CASES[case])
    camera = Camera(read_noise=5.0, **kw.pop("camera", {}))

    def make():
        return MomentEKF(camera=camera, **kw)

    est = make()
    assert est._compiles or not compiled.enabled()
    frames = _frames(est, seed, 12)
    on, e_on = _run(make, frames, True)
    off, e_off = _run(make, frames, False)
    _assert_rows_close(on, off)
    # filterpy's attributes, left as its update leaves them
    for name in ("x", "P", "x_post", "P_post", "z", "y", "S", "SI", "K"):
        np.testing.assert_allclose(getattr(e_on.ekf, name), getattr(e_off.ekf, name), rtol=1e-9, atol=1e-12)
    assert e_on.ekf.x_post is not e_on.ekf.x and e_on.ekf.P_post is not e_on.ekf.P


@needs_numba
def test_the_kernel_serves_the_row_and_hands_other_frames_to_the_numpy_path(monkeypatch):
    est = MomentEKF(camera=Camera(read_noise=5.0), order=2)
    (img, us), (img2, us2) = _frames(est, 3, 2)
    calls = []
    real = MomentEKF._correct_stacked

    def spy(ests, m, R, c):
        calls.append(len(ests))
        return real(ests, m, R, c)

    monkeypatch.setattr(MomentEKF, "_correct_stacked", staticmethod(spy))
    est.update(img, us)
    assert calls == []  # a clean row frame: the kernel alone
    masked = img2.copy()
    masked[0, 10] = np.nan
    est.update(masked, us2)
    assert calls == [1]  # a masked pixel: the general moments and the numpy update
    assert not est.diagnostics.skipped
    two_axes = MomentEKF(camera=Camera(shape=(64, 64), kernel=GaussianKernel(2.5, 30000.0, (32.0, 32.0))), axes=2)
    assert not two_axes._compiles


@needs_numba
def test_a_batch_with_frames_without_light_and_masked_pixels_equals_one_by_one():
    def make():
        return [MomentEKF(camera=Camera(read_noise=5.0), order=2) for _ in range(5)]

    frames = [_frames(make()[0], s, 3) for s in range(5)]
    dark = np.zeros_like(frames[1][2][0])  # the modelled background alone: no net light
    frames[1][2] = (dark + Camera(read_noise=5.0).baseline, frames[1][2][1])
    masked = frames[3][1][0].copy()
    masked[0, 5] = np.nan
    frames[3][1] = (masked, frames[3][1][1])

    def run(flag, batched):
        previous = compiled.set_enabled(flag)
        try:
            ests = make()
            out = []
            for k in range(3):
                if batched:
                    update_many(ests, [f[k][0] for f in frames], [f[k][1] for f in frames])
                else:
                    for e, f in zip(ests, frames):
                        e.update(*f[k])
                out.append([(e.x_post.copy(), e.P_post.copy(), e.diagnostics.skipped) for e in ests])
            return out
        finally:
            compiled.set_enabled(previous)

    ref = run(False, False)
    for flag, batched in [(True, True), (True, False), (False, True)]:
        got = run(flag, batched)
        for frame_ref, frame_got in zip(ref, got):
            for (x0, P0, s0), (x1, P1, s1) in zip(frame_ref, frame_got):
                assert s0 == s1
                np.testing.assert_allclose(x1, x0, rtol=1e-9, atol=1e-12)
                np.testing.assert_allclose(P1, P0, rtol=1e-9, atol=1e-15)
    assert ref[2][1][2]  # the dark frame was skipped (no net light)


@needs_numba
def test_a_non_finite_innovation_covariance_goes_to_the_numpy_path_and_fails_as_it_does():
    rows = []
    for flag in (True, False):
        previous = compiled.set_enabled(flag)
        try:
            est = MomentEKF(camera=Camera(read_noise=5.0), order=2)
            (img, us), (img2, us2) = _frames(est, 0, 2)
            est.update(img, us)
            est.P_next = np.full((est.nx, est.nx), np.nan)  # a prior gone bad
            est.update(img2, us2)
            rows.append((est.diagnostics.skipped, est.diagnostics.reason))
        finally:
            compiled.set_enabled(previous)
    assert rows[0] == rows[1]
    assert rows[0][0] and "update failed" in rows[0][1]


@needs_numba
@pytest.mark.parametrize("seed", [0, 4])
def test_the_moment_ekf_tracks_an_env_episode_the_same_compiled_and_on_numpy(seed, episode_frames):
    env = gym.make("TipTiltMirror-v0")
    frames = episode_frames(env, seed, 10)
    on, _ = _run(lambda: MomentEKF.from_env(env), frames, True)
    off, _ = _run(lambda: MomentEKF.from_env(env), frames, False)
    _assert_rows_close(on, off)


@needs_numba
def test_the_kernels_status_codes_are_distinct():
    codes = [ekf_compiled.NO_LIGHT, ekf_compiled.DIVERGED, ekf_compiled.OFF_SENSOR, ekf_compiled.ON_SENSOR,
             ekf_compiled.NOT_FINITE, ekf_compiled.OFF_PATH]
    assert sorted(codes) == list(range(6))
    # the wrapper tells the fallbacks by ordering: every code above ON_SENSOR goes to numpy
    assert ekf_compiled.NOT_FINITE > ekf_compiled.ON_SENSOR and ekf_compiled.OFF_PATH > ekf_compiled.ON_SENSOR


@needs_numba
@settings(max_examples=60, deadline=None)
@given(st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_the_kernels_inverse_is_scipys_to_rounding(M, seed):
    from estimators.moments._numba_ekf import inverse
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(M, M))
    S = A @ A.T + 0.1 * np.eye(M) if seed % 2 else A + M * np.eye(M) * np.sign(rng.normal())
    ok, SI = inverse(S)
    assert ok
    np.testing.assert_allclose(SI, linalg.inv(S), rtol=1e-8, atol=1e-10 * np.abs(linalg.inv(S)).max())


@needs_numba
def test_the_kernels_inverse_reports_a_singular_matrix():
    from estimators.moments._numba_ekf import inverse
    assert not inverse(np.array([[1.0, 2.0], [2.0, 4.0]]))[0]
    assert not inverse(np.zeros((3, 3)))[0]
    ok, SI = inverse(np.array([[0.0, 2.0], [3.0, 0.0]]))  # a zero diagonal needs the pivot swap
    assert ok
    np.testing.assert_allclose(SI, [[0.0, 1 / 3], [0.5, 0.0]])
