"""The shared estimator interface: start-up, validation, known stray light, causal propagation."""

from __future__ import annotations

import numpy as np
import pytest

from blur_env import Camera, StrayLight
from estimators import IBE, MBE1, MomentEKF

U = np.zeros((400, 1))
X0 = np.array([-4.52659295, 0.01730615])


def frame(cam, x, rng):
    est = IBE(camera=cam)
    return cam.capture(est.lifted.exposure_outputs(x, U), 1e-3, rng)


def test_spotless_first_frame_waits_for_the_start_up():
    cam = Camera()
    rng = np.random.default_rng(0)
    est = IBE(camera=cam)
    est.reset()
    x = est.update(np.full(cam.shape, cam.background), U)
    assert est.diagnostics.skipped and est.x_prior is None
    np.testing.assert_array_equal(x, np.zeros(2))
    est.update(frame(cam, X0, rng), U)
    est.update(frame(cam, est.lifted.next_start(X0, U), rng), U)
    assert np.linalg.norm(est.x_post - est.lifted.next_start(X0, U)) < 0.01 * np.linalg.norm(X0)


@pytest.mark.parametrize("make", [IBE, MBE1, MomentEKF])
def test_modelled_stray_light_is_background_not_a_spot(make):
    cam = Camera(stray_light=StrayLight(peak=500.0, center=(0.0, 0.0), sigma=100.0))
    est = make(camera=cam)
    est.reset(x0=[0.5, 0.1])
    prior = est.x_prior.copy()
    empty = cam.capture(np.full((100, 1), 5000.0), 1e-3, np.random.default_rng(1))  # spot far off
    np.testing.assert_array_equal(est.update(empty, U), prior)
    assert est.diagnostics.skipped


def test_ibe_with_known_stray_light_fits_the_streak():
    cam = Camera(stray_light=StrayLight(peak=500.0, center=(700.0, 0.0), sigma=300.0))
    est = IBE(camera=cam)
    est.reset(x0=X0 * 1.02)
    x = est.update(frame(cam, X0, np.random.default_rng(2)), U)
    assert np.linalg.norm(x - X0) < 0.01 * np.linalg.norm(X0)


def test_huber_cost_is_the_huber_loss_of_the_residual():
    cam = Camera(read_noise=5.0, gain=None, bits=None, background=100.0)
    est = IBE(camera=cam, loss="huber", huber_delta=3.0)
    rng = np.random.default_rng(3)
    img = frame(cam, X0, rng)
    img[0, 100:110] += 2000.0  # outliers
    est.reset(x0=X0 * 1.01)
    x = est.update(img, U)
    r = (img - cam.expected(est.lifted.exposure_outputs(x, U), 1e-3)) / est.noise_std()
    z = np.abs(r)
    want = np.sum(np.where(z <= 3.0, 0.5 * z * z, 3.0 * z - 4.5))
    assert est.diagnostics.cost == pytest.approx(want, rel=1e-3)
    assert np.linalg.norm(x - X0) < 0.01 * np.linalg.norm(X0)


def test_off_sensor_estimate_is_flagged():
    cam = Camera()
    est = IBE(camera=cam, max_iter=5)
    est.reset(x0=[0.0, 4.5])  # a prior 4000 px off the sensor: no light, no gradient
    est.update(frame(cam, X0, np.random.default_rng(4)), U)
    assert not est.diagnostics.converged
    assert "off the sensor" in est.diagnostics.reason


def test_propagate_checks_shape_and_runs_past_the_period():
    est = IBE()
    est.reset(x0=[1.0, 0.2])
    with pytest.raises(ValueError, match="inputs"):
        est.propagate(np.zeros((3, 2)))
    with pytest.raises(TypeError, match="inputs"):
        est.propagate("abc")
    x = est.propagate(np.zeros((800, 1)))
    np.testing.assert_allclose(x, est.lifted.next_start(est.lifted.next_start(est.x_prior, U), U))


@pytest.mark.parametrize(
    "kwargs, error",
    [
        ({"x0": "ab"}, TypeError),
        ({"x0": [0.0, 0.0], "P0": [[1.0, 2.0], [3.0, 4.0]]}, ValueError),
        ({"x0": [0.0, 0.0], "P0": [[1.0, 0.0], [0.0, -4.0]]}, ValueError),
    ],
)
def test_bad_reset_raises(kwargs, error):
    with pytest.raises(error, match="x0|P0"):
        IBE().reset(**kwargs)


@pytest.mark.parametrize(
    "kwargs, error",
    [
        ({"huber_delta": "a"}, TypeError),
        ({"candidates": 0}, ValueError),
        ({"hypotheses": -3}, ValueError),
        ({"horizon": 1.5}, TypeError),
        ({"stat_tol": -1.0}, ValueError),
    ],
)
def test_bad_ibe_options_raise(kwargs, error):
    with pytest.raises(error, match=next(iter(kwargs))):
        IBE(**kwargs)


def test_numpy_integer_options_are_accepted():
    assert IBE(horizon=np.int64(2)).horizon == 2


def test_wrong_kind_of_input_is_both_value_and_type_error():
    from blur_env import InvalidInputError

    est = IBE()
    est.reset(x0=[0.0, 0.0])
    for bad in (np.zeros((1, 1600), dtype=complex), np.zeros((1, 1600), dtype=bool)):
        with pytest.raises(ValueError, match="image"):
            est.update(bad, U)
        with pytest.raises(TypeError, match="image"):
            est.update(bad, U)
    with pytest.raises(InvalidInputError, match="inputs"):
        est.update(np.zeros((1, 1600)), [["a"]] * 400)
