"""One estimator interface: filterpy's names, a repr, a batch run, one moment frame."""

from __future__ import annotations

import numpy as np
import pytest

from blur_env import Camera
from estimators import IBE, MBE1, Diagnostics, MomentEKF, RunResult

ESTIMATORS = [MBE1, MomentEKF, IBE]
X0 = np.array([0.12, 0.03])
U = np.zeros((400, 1))


def _recording(est, frames: int, seed: int = 0, cam: Camera | None = None):
    cam = est.camera if cam is None else cam
    rng = np.random.default_rng(seed)
    x, Ys, xs = X0.copy(), [], []
    us = rng.normal(0.0, 5.0, size=(frames, 400, 1))
    for j in range(frames):
        xs.append(x)
        Ys.append(cam.capture(est.lifted.exposure_outputs(x, us[j]), 1e-3, rng))
        x = est.lifted.next_start(x, us[j])
    return np.array(Ys), us, np.array(xs)


@pytest.mark.parametrize("cls", ESTIMATORS, ids=lambda c: c.__name__)
def test_filterpy_names_and_repr(cls):
    est = cls()
    assert repr(est).startswith(f"{cls.__name__}(axes=1, nx=2") and "frame=-1" in repr(est)
    est.reset(x0=X0)
    assert est.x_post is None and est.P_post is None
    np.testing.assert_array_equal(est.x_prior, X0)
    assert est.x_next is est.x_prior and est.P_next is est.P_prior  # the coming frame's prior
    assert est.P_prior.shape == (2, 2) and est.P is est.P_prior
    P_reset = est.P_prior
    Y, us, _ = _recording(est, 1)
    x_post = est.update(Y[0], us[0])
    # filterpy's names: the prior the frame was fused with, its posterior, the next prior
    np.testing.assert_array_equal(est.x_prior, X0)
    assert est.P_prior is P_reset
    np.testing.assert_array_equal(est.x_post, x_post)
    assert est.x_post.shape == (2,) and est.P_post.shape == (2, 2)
    assert np.trace(est.P_post) < np.trace(est.P_prior) * 1e3  # a covariance, not a stale P0
    assert not np.array_equal(est.P_post, est.P_prior)
    assert est.P is est.P_post
    # the next frame's prior is the a posteriori estimate propagated
    As = est.lifted.As
    np.testing.assert_allclose(est.x_next, est.lifted.next_start(x_post, us[0]), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(est.P_next, As @ est.P_post @ As.T + est.Q, rtol=1e-9, atol=1e-18)
    # predict() keeps the posterior (as filterpy's does); the prediction is the new prior
    post, P_post, x_next, P_next = est.x_post, est.P_post, est.x_next, est.P_next
    x = est.predict(us[0])
    assert est.x_post is post and est.P_post is P_post
    np.testing.assert_array_equal(x, est.lifted.next_start(x_next, us[0]))
    np.testing.assert_allclose(est.P_next, As @ P_next @ As.T + est.Q, rtol=1e-9, atol=1e-18)
    assert est.x_prior is est.x_next and est.P_prior is est.P_next and est.P is est.P_next


@pytest.mark.parametrize("cls", ESTIMATORS, ids=lambda c: c.__name__)
def test_run_is_the_update_loop(cls):
    est = cls()
    Y, us, xs = _recording(est, 5, seed=1)
    Y[2] = np.nan  # a missed frame: predicted through
    res = est.run(Y, us, x0=X0 * 1.05)
    assert isinstance(res, RunResult)
    assert res.x_post.shape == (5, 2) and res.P_post.shape == (5, 2, 2)
    assert res.x_prior.shape == (5, 2) and res.P_prior.shape == (5, 2, 2)
    assert res.trajectory.shape == (5 * 400 + 1, 2)
    assert len(res.diagnostics) == 5 and all(isinstance(d, Diagnostics) for d in res.diagnostics)
    assert res.diagnostics[2].skipped
    # the same by hand
    ref = cls()
    ref.reset(x0=X0 * 1.05)
    for j in range(5):
        if j == 2:
            ref.predict(us[j])
            continue
        np.testing.assert_allclose(ref.x_next, res.x_prior[j], rtol=1e-12)
        np.testing.assert_allclose(ref.update(Y[j], us[j]), res.x_post[j], rtol=1e-12)
        np.testing.assert_allclose(ref.x_prior, res.x_prior[j], rtol=1e-12)
        np.testing.assert_allclose(ref.trajectory()[:-1], res.trajectory[j * 400 : (j + 1) * 400], rtol=1e-12)
    np.testing.assert_allclose(res.trajectory[-1], ref.x_next, rtol=1e-12)
    assert np.max(np.abs(res.x_post[-1] - xs[-1])) < 0.25 * np.max(np.abs(xs[-1]))


def test_measure_is_one_coordinate_frame():
    cam = Camera(read_noise=0.0, gain=None, bits=None)
    ests = [MBE1(camera=cam), MomentEKF(camera=cam, order=1), MomentEKF(camera=cam, order=3), IBE(camera=cam)]
    y = ests[0].lifted.exposure_outputs(X0, U)
    Y = cam.expected(y, 1e-3)
    m = [e.measure(Y)[0] for e in ests]
    np.testing.assert_allclose(m, m[0], rtol=1e-12)
    # about the kernel centre: the mean exposed output, and MBE1's prediction of it
    np.testing.assert_allclose(m[0], y.mean(), rtol=1e-6)
    np.testing.assert_allclose(ests[0].predict_moment(X0, U), m[0], rtol=1e-6)


def test_mbe1_covariance_is_honest():
    """MBE1's Joseph-form covariance matches its actual error over seeds (NEES ~ nx)."""
    cam = Camera()
    nees = []
    for seed in range(40):
        est = MBE1(camera=cam)
        Y, us, xs = _recording(est, 8, seed=seed)
        rng = np.random.default_rng(100 + seed)
        x0 = X0 + rng.multivariate_normal(np.zeros(2), est.default_P0())
        res = est.run(Y, us, x0=x0)
        e = res.x_post[-1] - xs[-1]
        nees.append(float(e @ np.linalg.solve(res.P_post[-1], e)))
    assert 1.0 < np.mean(nees) < 4.0, np.mean(nees)


def test_diagnostics_fields_are_named():
    est = IBE()
    Y, us, _ = _recording(est, 2, seed=3)
    est.reset(x0=X0)
    est.update(Y[0], us[0])
    d = est.diagnostics
    assert d.chi_square == pytest.approx(2 * d.cost) and d.expected_chi_square > 1000
    assert d.pixels == 1600 and d.masked == 0 and d.nis is None and d.moment_residual is None
    flat = d.as_dict()
    assert {"chi_square", "pixels", "masked", "reinitialized", "outliers"} <= set(flat)
