"""The IBE's one Gauss-Newton solver (estimators.ibe.solver) on its MAP problems
(estimators.ibe.problem): the pieces, the minimum, Huber's polish, and one solver for a single
fit and a batch."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.linalg import block_diag

from blur_env import Camera
from estimators import IBE
from estimators.ibe import GaussNewtonSettings
from estimators.ibe.problem import BatchProblem, Entry, WindowProblem
from estimators.ibe.solver import GaussNewton, SolveRequest


def _problem(loss: str, with_prior: bool, seed: int = 0, nuisance=True):
    """A one-frame MAP problem on the default camera (uniform weights: exact gradients), the
    kernel's nuisance free (``nuisance``) or not; ``c`` holds the background's coefficients
    and the nuisance (a few percent off the camera's kernel)."""
    rng = np.random.default_rng(seed)
    est = IBE(camera=Camera(), weighting="uniform", loss=loss, huber_delta=1.0, nuisance=nuisance)
    us = rng.normal(0.0, 20.0, (est.timing.frame_steps, 1))
    x_true = np.array([0.3, -0.05])
    frame = est.camera.capture(est.lifted.exposure_outputs(x_true, us), est.timing.tf, rng)
    nz = est.nx + est.nc
    if with_prior:
        A = rng.normal(size=(nz, nz))
        info, zbar = A @ A.T / nz + np.eye(nz), rng.normal(0.0, 0.1, nz)
    else:
        info, zbar = None, None
    problem = WindowProblem(est.model, [Entry(frame, us, zbar, info)], zbar, info)
    theta = x_true + np.array([0.02, 0.004])
    c = np.concatenate([rng.normal(0.0, 1.0, est.nb), rng.normal(0.0, 0.05, est.nn)])
    return est, problem, theta, c


@pytest.mark.parametrize("nuisance", [True, None], ids=["nuisance", "exact kernel"])
@pytest.mark.parametrize("loss", ["l2", "huber"])
@pytest.mark.parametrize("with_prior", [False, True])
def test_normal_equations_gradient_is_minus_the_cost_slope(loss, with_prior, nuisance):
    """``g = J^T W r - Lambda (z - zbar)`` is minus the gradient of the MAP cost (exact with
    uniform weights, for Huber's loss too: ``W`` holds ``rho'(s) / s``), over the state, the
    background and the kernel's nuisance (its columns ``d C_hat / d [log f, log s]``)."""
    est, p, theta, c = _problem(loss, with_prior, nuisance=nuisance)
    nx = est.nx

    def cost(z):
        r, pred, _ = p.residual(z[:nx], z[nx:], False)
        return p.cost(r, p.weights(pred)) + p.prior(z[:nx], z[nx:])

    r, pred, J = p.residual(theta, c, True)
    wb = p.weights(pred)
    H, g = p.system(r, p.irls_weights(r, wb), J, theta, c)
    assert H.shape == (nx + est.nc,) * 2 and np.allclose(H, H.T)
    z = np.concatenate([theta, c])
    h = np.concatenate([1e-7 * np.ones(nx), 1e-4 * np.ones(est.nb), 1e-6 * np.ones(est.nn)])
    numeric = np.array([(cost(z + h[i] * e) - cost(z - h[i] * e)) / (2 * h[i]) for i, e in enumerate(np.eye(len(z)))])
    np.testing.assert_allclose(-g, numeric, rtol=2e-4, atol=1e-6 * np.abs(numeric).max())
    # the state's block alone is the joint system's leading block, to the last bit
    Hx, gx = p.system(r, p.irls_weights(r, wb), J, theta, c, joint=False)
    np.testing.assert_array_equal(Hx, H[:nx, :nx])
    np.testing.assert_array_equal(gx, g[:nx])


def test_gauss_newton_reaches_the_minimum_and_reports_the_hessian():
    """From a start a few percent off, the solve converges where the gradient vanishes (to
    the noise: a step below stat_tol standard deviations) and returns the joint Hessian."""
    est, p, theta, c = _problem("l2", True)
    tight = GaussNewtonSettings(xtol=0.0, ftol=0.0, stat_tol=1e-6)
    fit = GaussNewton(p, tight).run([theta], [c])[0]
    assert fit.converged and fit.iterations <= 30 and fit.outliers == 0
    r, pred, J = p.residual(fit.theta, fit.c, True)
    H, g = p.system(r, p.irls_weights(r, p.weights(pred)), J, fit.theta, fit.c)
    step = np.linalg.solve(H, g)
    assert float(step @ H @ step) <= 1e-6  # within a thousandth of a standard deviation
    assert fit.hessian.shape == H.shape
    np.testing.assert_allclose(fit.hessian, H, rtol=1e-3)
    assert fit.expected == 0.5 * est.camera.shape[1]


def test_the_settings_rule_the_solve():
    """``max_iter`` bounds the iterations (a fit cut short is not converged); a coarse solve
    stops within ``near`` standard deviations, no later than the fine one, with the state's
    steps alone (the background is left where it started)."""
    est, p, theta, c = _problem("l2", True)
    far = theta + np.array([0.2, 0.0])
    cut = GaussNewton(p, GaussNewtonSettings(max_iter=1, stat_tol=0.0, trusted=0.0)).run([far], [c])[0]
    assert cut.iterations == 1 and not cut.converged
    fine = GaussNewton(p, GaussNewtonSettings()).run([far], [c])[0]
    coarse = GaussNewton(p, GaussNewtonSettings(), coarse=True).run([far], [c])[0]
    assert fine.converged and coarse.converged and coarse.iterations <= fine.iterations
    np.testing.assert_array_equal(coarse.c, c)
    assert not np.allclose(fine.c, c)


def _hot_frame(seed: int = 3):
    rng = np.random.default_rng(seed)
    est = IBE(camera=Camera(), background=None, nuisance=None)
    us = rng.normal(0.0, 20.0, (est.timing.frame_steps, 1))
    x_true = np.array([0.2, 0.03])
    clean = est.camera.capture(est.lifted.exposure_outputs(x_true, us), est.timing.tf, rng)
    dirty = clean.copy()
    hot = np.array([780, 795, 810])
    dirty[0, hot] += 1500.0  # below full scale (a saturated pixel is left out anyway)
    return est, us, x_true, dirty, hot


def test_huber_drops_gross_outliers_and_polishes():
    """Hot pixels far beyond ``huber_reject`` thresholds of a converged fit are left out
    (counted in ``outliers``); the polished fit is the one without them."""
    est, us, x_true, dirty, hot = _hot_frame()

    def solve(frame):
        p = WindowProblem(est.model, [Entry(frame, us, None, None)], None, None)
        return p, GaussNewton(p, est.solver).run([x_true * 1.02], [None])[0]

    p, fit = solve(dirty)
    assert fit.converged and fit.outliers == len(hot)
    assert not p.valid[0, 0, hot].any() and p.valid.sum() == p.valid.size - len(hot)  # (K, H, W)
    _, ref = solve(np.where(np.isin(np.arange(dirty.shape[1]), hot)[None], np.nan, dirty))
    np.testing.assert_allclose(fit.theta, ref.theta, atol=0.05 * np.sqrt(np.diag(np.linalg.inv(ref.hessian))).max())
    # no outlier rejection beyond what the settings allow: none, at a tenth of a pixel in a thousand
    strict = GaussNewton(WindowProblem(est.model, [Entry(dirty, us, None, None)], None, None),
                         GaussNewtonSettings(huber_reject_max=1e-4)).run([x_true * 1.02], [None])[0]
    assert strict.outliers == 0


def test_a_batch_polishes_its_outlier_fits_as_a_single_fit_does():
    """In a batch, the fit with hot pixels drops them and is polished in the batch; the
    others are left as they were; each agrees with its single fit."""
    est, us, x_true, dirty, hot = _hot_frame()
    clean = dirty.copy()
    clean[0, hot] -= 1500.0
    requests = [SolveRequest(est.model, [Entry(Y, us, None, None)], x_true * 1.02, None, None, None)
                for Y in (clean, dirty, clean)]
    batch = SolveRequest.solve_many(requests)
    assert [f.outliers for f in batch] == [0, len(hot), 0]
    for request, got in zip(requests, batch):
        want = request.solve()
        assert (got.iterations, got.converged, got.outliers) == (want.iterations, want.converged, want.outliers)
        np.testing.assert_allclose(got.theta, want.theta, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(got.hessian, want.hessian, rtol=1e-7)
        assert got.expected == want.expected


def _requests(est: IBE, seed: int, shift: float):
    """Like requests of the default IBE on a frame of the paper's scene, from a start
    ``shift`` (a fraction of the state) off: tracked (a prior on the state), cold (the
    background's and nothing of the state), coarse, two frames."""
    rng = np.random.default_rng(seed)
    us = rng.normal(0.0, 20.0, (est.timing.frame_steps, 1))
    x0 = np.array([0.6, -0.05]) * (1.0 + 0.2 * rng.uniform(-1.0, 1.0, 2))
    frames = [est.camera.capture(est.lifted.exposure_outputs(x, us), est.timing.tf, rng)
              for x in (x0, est.lifted.next_start(x0, us))]
    c0 = est._cold_c(frames[0], clean=False)  # the background's guess and the nuisance's prior mean
    cold_zbar, cold_info = est._cold_prior(c0)
    tracked_info = block_diag(np.linalg.inv(est.P0), *est._secondary_info(held=False))
    tracked_zbar = np.concatenate([x0, c0])
    one = [Entry(frames[0], us, None, None)]
    two = [Entry(frames[0], us, None, None), Entry(frames[1], us, None, None)]
    theta = x0 * (1.0 + shift)
    return {
        "tracked": SolveRequest(est.model, one, theta, c0, tracked_zbar, tracked_info),
        "cold": SolveRequest(est.model, one, theta, c0, cold_zbar, cold_info),
        "coarse": SolveRequest(est.model, one, theta, c0, cold_zbar, cold_info, coarse=True),
        "two frames": SolveRequest(est.model, two, theta, c0, tracked_zbar, tracked_info),
    }


@pytest.fixture(scope="module", params=[True, None], ids=["nuisance", "exact kernel"])
def default_ibe(request):
    """The default IBE, with its free kernel nuisance (the default) and without."""
    return IBE(camera=Camera(), nuisance=request.param)


@pytest.mark.parametrize("kind", ["tracked", "cold", "coarse", "two frames"])
def test_a_single_fit_and_a_batch_of_the_same_requests_agree(default_ibe, kind):
    """One solver for both: a batch of like requests gives each its single fit up to the
    rounding of the batched sums (the same decisions: iterations, convergence), and a batch
    of two copies of one request gives both the same fit."""
    requests = [_requests(default_ibe, seed, shift)[kind] for seed, shift in ((0, 0.01), (1, 0.05), (2, 0.2))]
    assert len({r.batch_key() for r in requests}) == 1
    batch = SolveRequest.solve_many(requests)
    for request, got in zip(requests, batch):
        want = request.solve()
        assert (got.iterations, got.converged) == (want.iterations, want.converged)
        sigma = np.sqrt(np.diag(np.linalg.inv(want.hessian)))
        np.testing.assert_allclose(got.theta, want.theta, rtol=0, atol=1e-7 * sigma[:2].max())
        np.testing.assert_allclose(got.c, want.c, rtol=0, atol=1e-7 * sigma[2:].max())
        np.testing.assert_allclose(got.hessian, want.hessian, rtol=1e-7, atol=1e-9 * np.abs(want.hessian).max())
        assert got.cost == pytest.approx(want.cost, rel=1e-10)
        assert got.expected == want.expected
        np.testing.assert_allclose(got.last_path, want.last_path, rtol=1e-9, atol=1e-9)
    twins = SolveRequest.solve_many([requests[1], requests[1]])
    np.testing.assert_array_equal(twins[0].theta, twins[1].theta)
    np.testing.assert_array_equal(twins[0].hessian, twins[1].hessian)


def test_a_single_fit_is_bit_for_bit_its_solve(default_ibe):
    """``SolveRequest.solve`` is the solver on the one window's problem (a batch of one):
    running it by hand gives the same bits, so the decisions and the arithmetic are those."""
    request = _requests(default_ibe, 3, 0.05)["tracked"]
    by_hand = GaussNewton(WindowProblem(request.model, request.window, request.zbar, request.info),
                          request.model.solver).run([request.theta0], [request.c0])[0]
    fit = request.solve()
    np.testing.assert_array_equal(fit.theta, by_hand.theta)
    np.testing.assert_array_equal(fit.hessian, by_hand.hessian)
    assert fit.iterations == by_hand.iterations


@settings(max_examples=12, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(seed=st.integers(0, 10_000), shift=st.floats(-0.3, 0.3), kind=st.sampled_from(["tracked", "cold", "coarse"]))
def test_batched_and_single_decisions_agree_for_any_start(default_ibe, seed, shift, kind):
    """For any start within 30 % of the state the batch makes the single fit's decisions:
    the same iterations and verdict, estimates equal to rounding."""
    request = _requests(default_ibe, seed, shift)[kind]
    other = _requests(default_ibe, seed + 1, 0.0)[kind]
    got = SolveRequest.solve_many([request, other])[0]
    want = request.solve()
    assert (got.iterations, got.converged) == (want.iterations, want.converged)
    scale = np.sqrt(np.diag(np.linalg.inv(want.hessian)))[:2].max()
    np.testing.assert_allclose(got.theta, want.theta, rtol=0, atol=1e-6 * scale)


def test_batch_keys_group_only_like_requests(default_ibe):
    """Requests batch together only with one model (camera, background, settings), one window
    length and one kind."""
    r = _requests(default_ibe, 0, 0.01)
    assert r["tracked"].batch_key() == r["cold"].batch_key()  # the prior is each request's own
    assert r["tracked"].batch_key() != r["coarse"].batch_key()
    assert r["tracked"].batch_key() != r["two frames"].batch_key()
    other = IBE(camera=default_ibe.camera, solver=GaussNewtonSettings(max_iter=10))
    assert r["tracked"]._replace(model=other.model).batch_key() != r["tracked"].batch_key()
    same = IBE(camera=default_ibe.camera, nuisance=default_ibe.nuisance)
    assert r["tracked"]._replace(model=same.model).batch_key() == r["tracked"].batch_key()
    switched = IBE(camera=default_ibe.camera, nuisance=None if default_ibe.nuisance else True)
    assert r["tracked"]._replace(model=switched.model).batch_key() != r["tracked"].batch_key()


def test_the_batch_problem_computes_the_window_problems_pieces(default_ibe):
    """The batch's arithmetic is the single window's, up to rounding: residuals, weights,
    costs, normal equations (joint and the state's block) and steps, with a left-out pixel."""
    reqs = list(_requests(default_ibe, 4, 0.02).values())[:2]
    frame = reqs[1].window[0].Y.copy()
    frame[0, 800] = np.nan
    reqs[1] = reqs[1]._replace(window=[Entry(frame, reqs[1].window[0].us, None, None)])
    batch = BatchProblem(reqs[0].model, [(r.window, r.model.lifted, r.zbar, r.info) for r in reqs])
    e = np.arange(2)
    theta = np.stack([r.theta0 for r in reqs])
    c = np.stack([r.c0 for r in reqs])
    r, pred, J = batch.evaluate(e, theta, c, True)
    wb = batch.base_weights(e, pred)
    w = batch.irls_weights(r, wb)
    for joint in (True, False):
        H, g = batch.normal_equations(e, r, w, J, theta, c, joint)
        for b, req in enumerate(reqs):
            one = WindowProblem(req.model, req.window, req.zbar, req.info)
            rb, pb, Jb = one.residual(req.theta0, req.c0, True)
            wbb = one.weights(pb)
            np.testing.assert_allclose(r[b], rb, rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose(wb[b], wbb, rtol=1e-12)
            assert batch.data_cost(r, wb)[b] == pytest.approx(one.cost(rb, wbb), rel=1e-12)
            assert batch.prior_cost(e, theta, c)[b] == pytest.approx(one.prior(req.theta0, req.c0), rel=1e-12)
            Hb, gb = one.system(rb, one.irls_weights(rb, wbb), Jb, req.theta0, req.c0, joint)
            np.testing.assert_allclose(H[b], Hb, rtol=1e-9, atol=1e-9 * np.abs(Hb).max())
            np.testing.assert_allclose(g[b], gb, rtol=1e-7, atol=1e-7 * np.abs(gb).max())
            k = len(gb)
            step, m2 = batch.step(H[b : b + 1], g[b : b + 1], k)
            sb, m2b = one.solve_step(Hb, gb, k)
            np.testing.assert_allclose(step[0], sb, rtol=1e-6, atol=1e-9 * np.abs(sb).max())
            assert m2[0] == pytest.approx(m2b, rel=1e-6)
