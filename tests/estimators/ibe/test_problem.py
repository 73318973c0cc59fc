"""The rules the IBE's two MAP problems share (estimators.ibe.problem), each written once:
the pixels' weights, the loss's cost, the expected cost, a degenerate system's step, a
trial's range and a prior on the state; the window and the batch agree on each."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from blur_env import Camera
from estimators import IBE
from estimators.core.streak import FAR_OFF_SENSOR
from estimators.ibe.problem import (
    BatchProblem,
    Entry,
    WindowProblem,
    expected_cost,
    jacobi_scaled,
    on_state,
    settled_steps,
    trials_in_range,
)

reals = st.floats(-1e6, 1e6, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(step=arrays(float, st.tuples(st.integers(1, 5), st.integers(1, 4)), elements=reals),
       pad=st.integers(0, 3), bad=st.lists(st.sampled_from([None, np.nan, np.inf, -np.inf]), min_size=5, max_size=5))
def test_a_degenerate_system_stays_put_and_every_other_step_is_kept_padded(step, pad, bad):
    n, k = step.shape
    m2 = np.abs(step).sum(axis=1)
    for i in range(n):  # some rows degenerate: a step or a length not finite
        if bad[i] is not None:
            if i % 2:
                step[i, i % k] = bad[i]
            else:
                m2[i] = bad[i]
    out, m2_out = settled_steps(step, m2, k + pad)
    assert out.shape == (n, k + pad) and m2_out.shape == (n,)
    for i in range(n):
        if bad[i] is None:
            np.testing.assert_array_equal(out[i, :k], step[i])
            assert m2_out[i] == m2[i]
        else:
            assert not out[i].any() and m2_out[i] == 0.0
    assert not out[:, k:].any()


def test_the_jacobi_scaling_gives_a_unit_diagonal_and_leaves_an_unconstrained_unknown_alone():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(3, 4, 4))
    H = A @ np.swapaxes(A, 1, 2)
    H[1, 2, :] = H[1, :, 2] = 0.0  # an unknown nothing constrains
    Hs, D = jacobi_scaled(H)
    assert D[1, 2] == 1.0
    diag = np.einsum("bii->bi", Hs)
    np.testing.assert_allclose(np.delete(diag.ravel(), 4 + 2), 1.0, rtol=1e-14)
    np.testing.assert_array_equal(jacobi_scaled(H[0])[0], Hs[0])  # one system: the 0-d batch case


def test_a_trial_is_in_range_only_finite_and_below_far_off_sensor():
    theta = np.array([[0.1, 0.0], [np.nan, 0.0], [0.0, np.inf], [0.1, 0.0], [FAR_OFF_SENSOR, 0.0]])
    c = np.array([[0.0], [0.0], [0.0], [np.inf], [0.0]])
    seen = []

    def outputs(t):
        seen.append(t.copy())
        return t[:, None, :] * np.array([1.0, 2.0])[None, :, None]

    assert trials_in_range(theta, c, outputs).tolist() == [True, False, False, False, False]
    assert np.isfinite(seen[0]).all()  # a non-finite state's outputs are not computed


def test_the_expected_cost_is_half_a_unit_per_valid_pixel_and_at_least_one_pixels():
    np.testing.assert_array_equal(expected_cost(np.array([0, 1, 10])), [0.5, 0.5, 5.0])


def test_a_prior_on_the_background_alone_is_not_one_on_the_state():
    info = np.zeros((3, 4, 4))
    info[1, 3, 3] = 1.0  # the background's only
    info[2, 0, 1] = -0.0  # a signed zero is no information
    info[0, 1, 1] = 2.0
    assert on_state(info, 2).tolist() == [True, False, False]
    assert bool(on_state(info[0], 2)) is True


@pytest.fixture(scope="module")
def scene():
    est = IBE(camera=Camera(), weighting="camera")
    rng = np.random.default_rng(3)
    us = rng.normal(0.0, 20.0, (est.timing.frame_steps, 1))
    frame = est.camera.capture(est.lifted.exposure_outputs(np.array([0.5, -0.04]), us), est.timing.tf, rng)
    frame[0, 700] = np.nan  # a left-out pixel
    return est, [Entry(frame, us, None, None)]


@pytest.mark.parametrize("weighting", ["camera", "uniform"])
@pytest.mark.parametrize("loss", ["l2", "huber"])
def test_the_window_and_the_batch_apply_the_shared_rules_alike(scene, weighting, loss):
    """Weights, costs, the expected cost, the trials' range and the prior's test: the batch
    of two (one window twice) equals the window, to rounding (its sums run in another order)."""
    est0, window = scene
    est = IBE(camera=est0.camera, weighting=weighting, loss=loss)
    one = WindowProblem(est.model, window, None, None)
    batch = BatchProblem(est.model, [(window, est.lifted, None, None)] * 2)
    e = [0, 1]
    theta = np.array([[0.5, -0.04], [0.52, -0.03]])
    c = np.zeros((2, est.nb))
    r, pred, _ = batch.evaluate(e, theta, c, False)
    wb = batch.base_weights(e, pred)
    assert not wb[0][~batch.valid[0]].any()
    for b in e:
        rw, pw, _ = one.evaluate([0], theta[b : b + 1], c[b : b + 1], False)
        ww = one.base_weights([0], pw)
        np.testing.assert_allclose(wb[b], ww[0], rtol=1e-12)
        np.testing.assert_allclose(batch.data_cost(r, wb)[b], one.data_cost(rw, ww)[0], rtol=1e-12)
    if weighting == "uniform":
        np.testing.assert_array_equal(wb[0][batch.valid[0]], est.model.uniform_weight)
    else:
        np.testing.assert_allclose(wb[0][batch.valid[0]], 1.0 / est.model.variance(pred[0][batch.valid[0]]))
    assert batch.expected(e).tolist() == [one.expected([0])[0]] * 2 == [0.5 * (window[0].Y.size - 1)] * 2
    trials = np.array([[0.5, -0.04], [np.inf, 0.0], [1e9, 0.0]])
    tc = np.zeros((3, est.nb))
    assert batch.images([0, 1, 0], trials, tc).tolist() == [True, False, False]
    assert [bool(one.images([0], trials[i : i + 1], tc[i : i + 1])[0]) for i in range(3)] == [True, False, False]
    assert not one.tracked[0] and not batch.tracked.any()


def test_a_scalar_weight_costs_as_the_per_pixel_weights_do(scene):
    """Uniform weights under the l2 loss with every pixel valid: the window's one scalar
    weight (a dot product) costs what the same weight per pixel does."""
    est0, window = scene
    clean = [Entry(np.where(np.isfinite(window[0].Y), window[0].Y, est0.camera.background), window[0].us, None, None)]
    est = IBE(camera=est0.camera, weighting="uniform", loss="l2")
    one = WindowProblem(est.model, clean, None, None)
    assert one.scalar_w
    r, pred, _ = one.residual(np.array([0.5, -0.04]), np.zeros(est.nb), False)
    w = one.weights(pred)
    assert np.ndim(w) == 0
    full = est.model.weights(pred)
    assert one.cost(r, w) == pytest.approx(float(np.sum(0.5 * full * r * r)), rel=1e-12)


@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(nx=st.integers(1, 6), nbg=st.integers(1, 12), nn=st.sampled_from([0, 2, 3]), batch=st.sampled_from([(), (3,)]),
       seed=st.integers(0, 2**31 - 1))
def test_the_system_is_assembled_in_the_unknowns_order(nx, nbg, nn, batch, seed):
    """``assemble_system`` puts the image's blocks (over ``a = [theta, nu]``), their coupling
    to the background and its Gram where ``z = [theta, c, nu]`` has them: the blocks
    scattered by the unknowns' indices, to the last bit."""
    from estimators.ibe.problem import assemble_system

    rng = np.random.default_rng(seed)
    na = nx + nn
    Haa, ga = rng.normal(size=batch + (na, na)), rng.normal(size=batch + (na,))
    Hac, gc = rng.normal(size=batch + (na, nbg)), rng.normal(size=batch + (nbg,))
    Hcc = rng.normal(size=batch + (nbg, nbg))
    H, g = assemble_system(Haa, ga, Hac, gc, Hcc, nx=nx)
    a = np.r_[0:nx, nx + nbg : nx + nbg + nn]  # theta, then nu after the background
    c = np.arange(nx, nx + nbg)
    ref = np.full(batch + (na + nbg, na + nbg), np.nan)
    ref[..., a[:, None], a[None, :]] = Haa
    ref[..., a[:, None], c[None, :]] = Hac
    ref[..., c[:, None], a[None, :]] = np.swapaxes(Hac, -1, -2)
    ref[..., c[:, None], c[None, :]] = Hcc
    gref = np.empty(batch + (na + nbg,))
    gref[..., a], gref[..., c] = ga, gc
    assert H.tobytes() == ref.tobytes() and g.tobytes() == gref.tobytes()
    assert assemble_system(Haa, ga, nx=nx) == (Haa, ga)  # no background: the image's system
