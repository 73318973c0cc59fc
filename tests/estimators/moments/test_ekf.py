"""MomentEKF (MBEp, Sec. V-C): filterpy's EKF on moments 1..p, eq. 13-14 and 39-41."""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from hypothesis import given, settings
from hypothesis import strategies as st

from blur_env import Camera, GaussianKernel, Plant, combined_moment
from blur_env.noise import apply_noise
from estimators.moments.ekf import MomentEKF

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None)
X0 = np.array([1.2, 0.25])
X0_2D = np.array([0.12, 0.025, -0.1, 0.02])


def _noiseless(shape=(1, 1600), kernel=None) -> Camera:
    kernel = GaussianKernel() if kernel is None else kernel
    return Camera(shape=shape, kernel=kernel, read_noise=0, gain=None, bits=None, background=0)


def _camera_2d(**noise) -> Camera:
    kw = {"read_noise": 0, "gain": None, "bits": None, "background": 0} | noise
    return Camera(
        shape=(120, 160), kernel=GaussianKernel(sigma=3.0, peak=30000.0, center=(80.0, 60.0)),
        **kw,
    )


def _frames(est, x0, J, cam, rng, noisy=False, input_scale=20.0):
    lf, tf = est.lifted, est.timing.tf
    x = np.asarray(x0, dtype=float).copy()
    for _ in range(J):
        us = rng.normal(scale=input_scale, size=(est.timing.frame_steps, est.axes))
        y = lf.exposure_outputs(x, us)
        Y = cam.capture(y, tf, rng) if noisy else cam.expected(y, tf)
        yield x.copy(), Y, us
        x = lf.next_start(x, us)


def _run(est, x0, guess, J, cam, seed, **kw):
    """Relative a priori errors ||x - x_next|| / ||x0|| before each of J frames, and the last."""
    est.reset(x0=guess)
    errs = []
    for x_true, Y, us in _frames(est, x0, J, cam, np.random.default_rng(seed), **kw):
        errs.append(np.linalg.norm(x_true - est.x_next) / np.linalg.norm(x0))
        est.update(Y, us)
    return np.array(errs)


def test_filterpy_is_used_and_predict_update_is_not(monkeypatch):
    est = MomentEKF(camera=_noiseless())
    assert isinstance(est.ekf, ExtendedKalmanFilter)
    assert est.ekf.dim_x == 2 and est.ekf.dim_z == 2
    np.testing.assert_array_equal(est.ekf.F, est.lifted.As)

    def forbidden(*args, **kwargs):
        raise AssertionError("predict_update stores the wrong prior")

    monkeypatch.setattr(est.ekf, "predict_update", forbidden)
    errs = _run(est, X0, X0 * [1.3, 0.7], 3, _noiseless(), 0)
    assert errs[-1] < errs[0]
    assert est.ekf.x.shape == (2,) and np.asarray(est.ekf.y).shape == (2,)


@pytest.mark.parametrize("order", [1, 2, 3])
@pytest.mark.parametrize("factor", [[1.3, 0.7], [0.7, 1.3], [1.3, 1.3]])
def test_noiseless_converges(order, factor):
    cam = _noiseless()
    est = MomentEKF(camera=cam, order=order)
    errs = _run(est, X0, X0 * factor, 30, cam, 1)
    assert errs[0] > 0.2
    assert errs[-1] < 1e-3
    assert np.all(errs[-5:] < 1e-3)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_noisy_error_decreases(order):
    cam = Camera()  # read noise, shot noise, background, 12-bit ADC
    est = MomentEKF(camera=cam, order=order)
    errs = _run(est, X0, X0 * [1.3, 0.7], 30, cam, 2, noisy=True)
    assert errs[0] > 0.2
    assert np.mean(errs[-10:]) < 0.1 * errs[0]
    P = est.P
    np.testing.assert_allclose(P, P.T, rtol=0, atol=1e-12 * np.abs(P).max())
    assert np.all(np.linalg.eigvalsh(P) > 0)
    assert np.trace(P) < 1e-2 * np.trace(MomentEKF(camera=cam, order=order).P)


@pytest.mark.parametrize("order", [1, 2, 3])
def test_two_axes_noiseless_converges(order):
    cam = _camera_2d()
    est = MomentEKF(camera=cam, axes=2, order=order)
    assert est.dim_z == (order + 1) * (order + 2) // 2 - 1
    errs = _run(est, X0_2D, X0_2D * [1.3, 0.7, 0.8, 1.2], 30, cam, 3, input_scale=2.0)
    assert errs[-1] < 1e-3


def test_two_axes_noisy_error_decreases():
    cam = _camera_2d(read_noise=5.0, gain=4.0, background=100.0, bits=12)
    est = MomentEKF(camera=cam, axes=2, order=2)
    errs = _run(est, X0_2D, X0_2D * [1.3, 0.7, 0.8, 1.2], 20, cam, 4, noisy=True,
                input_scale=2.0)
    assert np.mean(errs[-5:]) < 0.2 * errs[0]


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    order=st.integers(1, 4),
    axes=st.sampled_from([1, 2]),
    spread=st.floats(0.1, 2.0),
)
def test_analytic_jacobian_matches_finite_differences(seed, order, axes, spread):
    rng = np.random.default_rng(seed)
    cam = _noiseless() if axes == 1 else _camera_2d()
    est = MomentEKF(camera=cam, axes=axes, order=order)
    base = X0 if axes == 1 else X0_2D
    x = base * rng.uniform(-spread, spread, size=base.shape)
    us = rng.normal(scale=5.0, size=(est.timing.frame_steps, axes))
    H = est.jacobian(x, us)
    assert H.shape == (est.dim_z, est.nx)
    Hfd = np.empty_like(H)
    for k in range(est.nx):
        h = 1e-5 * max(np.abs(base[k]), 1e-12)
        dx = np.zeros(est.nx)
        dx[k] = h
        Hfd[:, k] = (est.h(x + dx, us) - est.h(x - dx, us)) / (2 * h)
    scale = np.abs(Hfd).max(axis=1, keepdims=True) + 1e-300
    np.testing.assert_allclose(H / scale, Hfd / scale, rtol=0, atol=1e-6)
    # and the Hessian of the second-order term: finite differences of the Jacobian
    Hs = est.hessian(x, us)
    assert Hs.shape == (est.dim_z, est.nx, est.nx)
    np.testing.assert_allclose(Hs, np.swapaxes(Hs, 1, 2), rtol=0, atol=1e-9 * np.abs(Hs).max())
    Hsfd = np.empty_like(Hs)
    for k in range(est.nx):
        h = 1e-5 * max(np.abs(base[k]), 1e-12)
        dx = np.zeros(est.nx)
        dx[k] = h
        Hsfd[:, :, k] = (est.jacobian(x + dx, us) - est.jacobian(x - dx, us)) / (2 * h)
    hscale = np.abs(Hsfd).max(axis=(1, 2), keepdims=True) + 1e-300
    np.testing.assert_allclose(Hs / hscale, Hsfd / hscale, rtol=0, atol=1e-6)


@pytest.mark.parametrize("axes", [1, 2])
def test_h_is_eq14_and_matches_the_noiseless_frame(axes):
    rng = np.random.default_rng(5)
    cam = _noiseless() if axes == 1 else _camera_2d()
    est = MomentEKF(camera=cam, axes=axes, order=3)
    x = (X0 if axes == 1 else X0_2D) * 0.8
    us = rng.normal(scale=5.0 if axes == 1 else 1.0, size=(est.timing.frame_steps, axes))
    y = est.outputs(x, us)
    h = est.h(x, us)
    # eq. 14 about the kernel centre: blur_env's combined moment of a kernel centred at 0
    k0 = GaussianKernel(sigma=cam.kernel.sigma, peak=cam.kernel.peak, center=(0.0, 0.0))
    want = [combined_moment(k0, y, p, q) for p, q in est.orders]
    np.testing.assert_allclose(h, want, rtol=1e-12, atol=1e-9)
    z = est.measure(cam.expected(y, est.timing.tf))
    np.testing.assert_allclose(z, h, rtol=1e-8, atol=1e-6)


def test_default_R_matches_monte_carlo_moment_noise():
    cam = Camera(read_noise=5.0, gain=None, bits=None, background=100.0)
    est = MomentEKF(camera=cam, order=2)
    rng = np.random.default_rng(6)
    us = rng.normal(scale=20.0, size=(est.timing.frame_steps, 1))
    E = cam.expected(est.outputs(X0, us), est.timing.tf)
    R = est.noise_cov(E)  # the expected frame stands for the measured one here
    np.testing.assert_allclose(R, R.T)
    assert np.all(np.linalg.eigvalsh(R) > 0)
    Z = est.measure(apply_noise(np.broadcast_to(E, (3000,) + E.shape), rng, read_noise=5.0))
    assert Z.shape == (3000, 2)
    C = np.cov(Z.T)
    np.testing.assert_allclose(np.sqrt(np.diag(C)), np.sqrt(np.diag(R)), rtol=0.05)
    corr = R[0, 1] / np.sqrt(R[0, 0] * R[1, 1])
    assert corr == pytest.approx(C[0, 1] / np.sqrt(C[0, 0] * C[1, 1]), abs=0.06)


def test_diagnostics_and_covariance_bookkeeping():
    cam = Camera()
    est = MomentEKF(camera=cam, order=2)
    est.reset(x0=X0 * 1.2)
    P_prior = est.P_prior.copy()
    np.testing.assert_array_equal(est.P, P_prior)
    rng = np.random.default_rng(7)
    (x_true, Y, us), = list(_frames(est, X0, 1, cam, rng, noisy=True))
    est.update(Y, us)
    d = est.diagnostics
    assert d.moment_residual.shape == (2,) and d.innovation_cov.shape == (2, 2)
    innov, S = d.moment_residual, d.innovation_cov
    assert d.cost == pytest.approx(float(innov @ np.linalg.solve(S, innov)), rel=1e-9)
    assert d.nis == d.cost
    assert d.cost >= 0 and d.converged and d.iterations == 0
    assert np.trace(est.P) < np.trace(P_prior)
    np.testing.assert_allclose(est.P, est.ekf.P_post, atol=1e-12 * np.abs(est.P).max())
    As = est.lifted.As
    np.testing.assert_array_equal(est.P_prior, P_prior)  # the prior the frame was fused with
    np.testing.assert_allclose(est.P_next, As @ est.P @ As.T + est.Q, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(est.ekf.x, est.x_next)  # the filter waits at the next prior
    np.testing.assert_array_equal(est.ekf.P, est.P_next)
    # a frame missed: the covariance propagates through As, Q
    before = est.P_next.copy()
    est.predict(np.zeros((est.timing.frame_steps, 1)))
    np.testing.assert_allclose(est.P_next, As @ before @ As.T + est.Q, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(est.P, est.P_next)
    np.testing.assert_array_equal(est.ekf.P, est.P_next)
    # a frame without a spot: skipped, no information
    before = est.P_next.copy()
    est.update(np.full(cam.shape, cam.background), np.zeros((est.timing.frame_steps, 1)))
    assert est.diagnostics.skipped
    np.testing.assert_allclose(est.P, before)
    np.testing.assert_allclose(est.P_next, As @ before @ As.T + est.Q, rtol=1e-9, atol=1e-15)


@pytest.mark.filterwarnings("ignore::scipy.linalg.LinAlgWarning")  # the plain EKF's blow-up
def test_second_order_term_keeps_a_poor_prior_from_diverging():
    cam = _noiseless()
    guess = X0 * [1.5, 0.5]  # 50 % off: the plain EKF's first update overshoots
    plain = _run(MomentEKF(camera=cam, order=2, second_order=False), X0, guess, 30, cam, 1)
    assert not plain[-1] < 1e-3
    robust = _run(MomentEKF(camera=cam, order=2), X0, guess, 30, cam, 1)
    assert robust[-1] < 1e-9
    # it fades once P has converged: the linearization covariance is then negligible
    est = MomentEKF(camera=cam, order=2)
    _run(est, X0, X0 * [1.3, 0.7], 10, cam, 1)
    us = np.zeros((est.timing.frame_steps, 1))
    lin = est.linearization_cov(est.x_next, us, est.P_next)
    first = est.linearization_cov(est.x_next, us, est.P0)
    assert np.trace(lin) < 1e-6 * np.trace(first)


def test_given_Q_R_P0_are_used():
    cam = _noiseless()
    P0 = np.diag([0.1, 0.01])
    est = MomentEKF(camera=cam, order=2, Q=np.eye(2) * 1e-9, R=[1e-2, 1e-1], P0=P0)
    np.testing.assert_array_equal(est.P_prior, P0)
    np.testing.assert_array_equal(est.R, np.diag([1e-2, 1e-1]))
    np.testing.assert_array_equal(est.noise_cov(np.zeros(cam.shape)), est.R)
    errs = _run(est, X0, X0 * [1.1, 0.9], 10, cam, 8)
    assert errs[-1] < 0.1 * errs[0]


@pytest.mark.parametrize(
    ("kwargs", "err", "match"),
    [
        ({"order": 0}, ValueError, "order"),
        ({"order": 1.5}, TypeError, "order"),
        ({"R": np.eye(3)}, ValueError, "R"),
        ({"R": -1.0}, ValueError, "R"),
        ({"Q": np.eye(3)}, ValueError, "Q"),
        ({"P0": np.full((2, 2), np.nan)}, ValueError, "P0"),
    ],
)
def test_bad_arguments_raise(kwargs, err, match):
    with pytest.raises(err, match=match):
        MomentEKF(camera=_noiseless(), **kwargs)


def test_other_plant_order():
    # n = 3, poles -1 and -3 +- 30j rad/s: (s + 1)(s^2 + 6 s + 909), DC gain 200 px
    plant = Plant(
        A=[[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-909.0, -915.0, -7.0]],
        B=[[0.0], [0.0], [909.0]],
        C=[[200.0, 0.0, 0.0]],
    )
    cam = _noiseless()
    est = MomentEKF(plant=plant, camera=cam, order=3)
    x0 = np.array([1.0, -20.0, 100.0])
    errs = _run(est, x0, x0 * [1.2, 0.8, 1.2], 30, cam, 9, input_scale=0.5)
    assert errs[0] > 0.1 and errs[-1] < 1e-3


def _one_update(axes=1, seed=11):
    """A filter after one noisy update from a poor prior: (filter, frame, inputs, prior, P_prior)."""
    cam = Camera() if axes == 1 else _camera_2d(read_noise=2.0, gain=4.0, background=20.0)
    est = MomentEKF(camera=cam, order=2, axes=axes)
    x0 = X0 if axes == 1 else X0_2D
    est.reset(x0=x0 * 1.2)
    (_, Y, us), = list(_frames(est, x0, 1, cam, np.random.default_rng(seed), noisy=True))
    prior, P_prior = est.x_next.copy(), est.P_next.copy()
    est.update(Y, us)
    return est, Y, us, prior, P_prior


@pytest.mark.parametrize("axes", [1, 2])
def test_the_stacked_update_is_filterpys_update(axes):
    """After an update the filter object holds what filterpy's own update gives from the
    same prior, measurement, Jacobian and noise (in the filter's scaled units), and its
    likelihoods are filterpy's from them."""
    est, Y, us, prior, P_prior = _one_update(axes)
    scale = est._scale
    ref = ExtendedKalmanFilter(dim_x=est.nx, dim_z=est.dim_z)
    ref.x, ref.P = prior.copy(), P_prior.copy()
    R = est.noise_cov(Y) + est.linearization_cov(prior, us, P_prior)
    H = est.jacobian(prior, us) / scale[:, None]
    h = est.h(prior, us) / scale
    ref.update(est.measure(Y) / scale, lambda x: H, lambda x: h, R=R / est._scale2)
    ekf = est.ekf
    for attr in ("x_post", "P_post", "y", "S", "SI", "K", "z"):
        np.testing.assert_allclose(getattr(ekf, attr), getattr(ref, attr), rtol=1e-9, atol=1e-12, err_msg=attr)
    for attr in ("log_likelihood", "likelihood", "mahalanobis"):
        assert getattr(ekf, attr) == pytest.approx(getattr(ref, attr), rel=1e-9), attr
    assert ekf.mahalanobis**2 == pytest.approx(est.diagnostics.nis, rel=1e-12)
    # the estimator's names: the prior the frame was fused with, its posterior
    np.testing.assert_array_equal(est.x_prior, prior)
    np.testing.assert_array_equal(ekf.x_post, est.x_post)
    np.testing.assert_allclose(ekf.P_post, est.P_post, rtol=1e-12, atol=1e-15 * np.abs(est.P_post).max())


def test_the_filter_is_left_at_the_prior_as_filterpys_predict_leaves_it():
    est = MomentEKF(camera=_noiseless())
    ekf = est.ekf
    assert ekf.log_likelihood == ExtendedKalmanFilter(dim_x=2, dim_z=2).log_likelihood  # before any update
    np.testing.assert_array_equal(ekf.x_prior, ekf.x)
    np.testing.assert_array_equal(ekf.P_prior, est.P0)
    est, *_ = _one_update()
    ekf = est.ekf
    for got, want in ((ekf.x, est.x_next), (ekf.x_prior, est.x_next), (ekf.P, est.P_next), (ekf.P_prior, est.P_next)):
        np.testing.assert_array_equal(got, want)
    assert ekf.x_prior is not ekf.x and ekf.P_prior is not ekf.P  # copies, as filterpy's predict makes
    est.predict(np.zeros((est.timing.frame_steps, 1)))
    np.testing.assert_array_equal(ekf.x_prior, est.x_next)
    np.testing.assert_array_equal(ekf.P_prior, est.P_next)


@pytest.mark.parametrize("axes", [1, 2])
def test_a_batch_of_corrections_is_each_filters_own(axes):
    """The stacked correction of several filters, one of them on a frame without light,
    gives each its own correction (None for the dark one) and leaves its filter object so."""
    est, Y, us, prior, P_prior = _one_update(axes)
    dark = np.full(est.camera.shape, est.camera.background, dtype=float)
    frames = [Y, dark, Y * 1.01]
    filters = []
    for _ in frames:
        f = MomentEKF(camera=est.camera, order=2, axes=axes)
        f.x_prior, f.P_prior = prior.copy(), P_prior.copy()
        filters.append(f)
    own = [f._correct(f._inspect_frame(F)[0], us) for f, F in zip(filters, frames)]
    own_y = [f.ekf.y.copy() for f in filters]
    m, R = zip(*(f._moments_and_noise(f._inspect_frame(F)[0]) for f, F in zip(filters, frames)))
    R = np.array([np.full((est.dim_z, est.dim_z), np.nan) if r is None else r for r in R])
    c = est.lifted.input_outputs(np.array([us] * len(frames)))
    got = MomentEKF._correct_stacked(filters, np.array(m), R, c)
    assert got[1] is None and own[1].diagnostics.skipped
    for b in (0, 2):
        np.testing.assert_allclose(got[b].x_post, own[b].x_post, rtol=1e-9)
        np.testing.assert_allclose(got[b].P_post, own[b].P_post, rtol=1e-9, atol=1e-15)
        assert got[b].diagnostics.nis == pytest.approx(own[b].diagnostics.nis, rel=1e-9)
        assert got[b].on_sensor == own[b].on_sensor
        np.testing.assert_allclose(filters[b].ekf.y, own_y[b], rtol=1e-9)


def test_the_inverse_of_old_scipy_is_the_same(monkeypatch):
    """SciPy before 1.16 inverts one matrix at a time: the same bits as a batched call."""
    from estimators.moments import ekf as module

    S = np.random.default_rng(3).normal(size=(5, 3, 3)) + 4 * np.eye(3)
    batched = module._inv(S)
    monkeypatch.setattr(module, "_SCIPY_BATCHES", False)
    np.testing.assert_array_equal(module._inv(S), batched)
    for s, si in zip(S, batched):
        np.testing.assert_allclose(s @ si, np.eye(3), atol=1e-12)


def test_the_inverse_is_scipys_checked_one_bit_for_bit():
    """The inverse scans S for finiteness itself and calls SciPy unchecked: the same bits as
    ``scipy.linalg.inv`` on finite S (huge entries too), and SciPy's ValueError for a NaN or
    an infinite entry."""
    from scipy import linalg

    from estimators.moments import ekf as module

    S = np.random.default_rng(4).normal(size=(6, 2, 2)) + 3 * np.eye(2)
    np.testing.assert_array_equal(module._inv(S), linalg.inv(S))
    huge = np.array([[[1.5e308, 1e300], [1e300, 1.5e308]]])  # finite, near the float range
    np.testing.assert_array_equal(module._inv(huge), linalg.inv(huge))
    for bad in (np.nan, np.inf):
        S_bad = S.copy()
        S_bad[2, 0, 1] = bad
        with pytest.raises(ValueError, match="infs or NaNs"):
            module._inv(S_bad)


@pytest.mark.parametrize("axes, order, second_order, R", [
    (1, 1, True, None), (1, 2, True, None), (1, 3, False, None), (1, 2, False, 0.05), (2, 2, True, None),
])
def test_one_filters_2d_products_are_the_stacked_matmuls_bit_for_bit(axes, order, second_order, R, monkeypatch):
    """One filter's update takes its products as 2-D ones (``_mm``: ``ndarray.dot``) where a
    batch takes stacked ``matmul``s: the same BLAS calls, so over a run of frames the
    estimates, covariances, gains and NIS are those of ``matmul`` everywhere, bit for bit."""
    from estimators.moments import ekf as module

    cam = Camera() if axes == 1 else Camera(shape=(48, 48), kernel=GaussianKernel((2.5, 3.0), 30000.0, (24, 24)))
    rng = np.random.default_rng(7)
    us = rng.normal(0, 20, size=(400, axes))
    x = np.array([1.1, 0.3] * axes) / axes
    frames = [cam.capture(MomentEKF(camera=cam, axes=axes).lifted.exposure_outputs(x, us), 1e-3, rng)
              for _ in range(4)]

    def run():
        f = MomentEKF(camera=cam, axes=axes, order=order, second_order=second_order, R=R)
        f.reset(x0=x * 1.05)
        out = []
        for Y in frames:
            out += [f.update(Y, us), f.P_post.copy(), f.ekf.K.copy(), np.array([f.diagnostics.nis]), f.P_next.copy()]
        return out

    dotted = run()
    monkeypatch.setattr(module, "_mm", np.matmul)
    for a, b in zip(dotted, run()):
        np.testing.assert_array_equal(a, b)


def test_a_non_finite_posterior_is_not_converged_and_not_checked_on_the_sensor(monkeypatch):
    """A posterior with a NaN is reported as not converged, with no on-sensor verdict, while
    the other filters of its batch are unaffected (their diagnostics are taken per filter
    from batch-wide arrays)."""
    from estimators.moments import ekf as module

    cam = Camera()
    filters, frames, us = [], [], np.zeros((400, 1))
    for seed in range(3):
        f = MomentEKF(camera=cam, order=2)
        x = np.array([1.0 + 0.1 * seed, 0.2])
        frames.append(f._inspect_frame(cam.capture(f.lifted.exposure_outputs(x, us), 1e-3,
                                                   np.random.default_rng(seed)).astype(float))[0])
        f.reset(x0=x * 1.01)
        f.x_prior, f.P_prior = f.x_next, f.P_next
        filters.append(f)
    m, R = zip(*(f._moments_and_noise(F) for f, F in zip(filters, frames)))
    c = filters[0].lifted.input_outputs(np.array([us] * 3))
    real = module._kalman_update

    def one_nan(*args):
        up = real(*args)
        up.x[1, 0] = np.nan
        return up

    monkeypatch.setattr(module, "_kalman_update", one_nan)
    got = MomentEKF._correct_stacked(filters, np.array(m), np.array(R), c)
    assert not got[1].diagnostics.converged and got[1].on_sensor is None
    assert all(got[b].diagnostics.converged and got[b].on_sensor for b in (0, 2))


@pytest.mark.parametrize("axes", [1, 2])
def test_one_pass_moments_of_a_stack_are_each_frames_own(axes):
    """The one-pass moments and noise of a stack holding a frame without net light: each lit
    frame's are its own (one frame alone, and the masked-pixel path's moments to rounding),
    the dark frame's NaN."""
    est, Y, us, _, _ = _one_update(axes)
    dark = np.full(est.camera.shape, est.camera.background, dtype=float)
    m, R = est._one_pass(np.array([Y, dark, Y * 1.01]))
    assert np.isnan(m[1]).all() and np.isnan(R[1]).all()
    for b, F in ((0, Y), (2, Y * 1.01)):
        m1, R1 = est._one_pass(F)
        np.testing.assert_allclose(m[b], m1, rtol=1e-12)
        np.testing.assert_allclose(R[b], R1, rtol=1e-12, atol=1e-15 * np.abs(R1).max())
        np.testing.assert_allclose(m1, est._moments(est._power_sums(est.signal(F))), rtol=1e-9)
        assert np.isfinite(R1).all() and np.allclose(R1, R1.T)
