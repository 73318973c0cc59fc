"""The window predictor's Cramer-Rao bound: the camera's full pixel variance, overrides, errors."""

from __future__ import annotations

import numpy as np
import pytest

from blur_env import Camera, GaussianKernel, Plant, Timing
from blur_env.noise import pixel_variance
from estimators.core.lifting import lift
from estimators.core.streak import cramer_rao_bound, window_model

TIMING = Timing(frame_steps=40, exposure_steps=10)
KERNEL = GaussianKernel(sigma=3.0, peak=3e4, center=(100.0, 0.0))
THETA = np.array([0.05, 0.02])


def _camera(**kw) -> Camera:
    base = dict(shape=(1, 200), kernel=KERNEL, read_noise=1.5, gain=4.0, background=20.0, bits=12)
    base.update(kw)
    return Camera(**base)


def _inputs(K: int) -> np.ndarray:
    return np.random.default_rng(1).normal(0.0, 20.0, size=(K, TIMING.frame_steps, 1))


def _fisher_bound(J: np.ndarray, var: np.ndarray, nx: int) -> np.ndarray:
    Jf = np.moveaxis(J, 1, -1).reshape(-1, nx)
    return np.linalg.inv(Jf.T @ np.diag(1.0 / var.reshape(-1)) @ Jf)


@pytest.mark.parametrize("K", [1, 2])
def test_adc_camera_bound_includes_quantization(K):
    lf = lift(Plant.fsm(), TIMING)
    cam = _camera()
    us = _inputs(K)
    img, J = window_model(lf, cam, THETA, us)
    var = cam.read_noise**2 + img / cam.gain + 1.0 / 12.0
    np.testing.assert_allclose(
        var, pixel_variance(img, read_noise=cam.read_noise, gain=cam.gain, bits=cam.bits)
    )
    want = _fisher_bound(J, var, lf.nx)
    np.testing.assert_allclose(cramer_rao_bound(lf, cam, THETA, us), want, rtol=1e-10)
    # without the ADC the 1/12 term is gone and the bound is tighter
    no_adc = cramer_rao_bound(lf, _camera(bits=None), THETA, us)
    np.testing.assert_allclose(no_adc, _fisher_bound(J, var - 1.0 / 12.0, lf.nx), rtol=1e-10)
    assert np.all(np.diag(no_adc) < np.diag(want))


def test_quantization_alone_bounds_a_noise_free_adc_camera():
    lf = lift(Plant.fsm(), TIMING)
    cam = _camera(read_noise=0.0, gain=None)
    us = _inputs(1)
    _, J = window_model(lf, cam, THETA, us)
    want = _fisher_bound(J, np.full(J.shape[:1] + J.shape[2:], 1.0 / 12.0), lf.nx)
    np.testing.assert_allclose(cramer_rao_bound(lf, cam, THETA, us[0]), want, rtol=1e-10)


def test_noise_std_overrides_the_camera():
    lf = lift(Plant.fsm(), TIMING)
    us = _inputs(1)
    _, J = window_model(lf, _camera(), THETA, us)
    want = _fisher_bound(J, np.full(J.shape[:1] + J.shape[2:], 4.0), lf.nx)
    for cam in (_camera(), _camera(read_noise=0.0, gain=None, bits=None)):
        np.testing.assert_allclose(cramer_rao_bound(lf, cam, THETA, us, noise_std=2.0), want, rtol=1e-10)


def test_bound_without_noise_raises():
    lf = lift(Plant.fsm(), TIMING)
    us = _inputs(1)
    with pytest.raises(ValueError, match="positive noise variance"):
        cramer_rao_bound(lf, _camera(read_noise=0.0, gain=None, bits=None), THETA, us)
    with pytest.raises(ValueError, match="positive noise variance"):
        cramer_rao_bound(lf, _camera(), THETA, us, noise_std=0.0)


def test_bound_of_an_unlit_window_raises():
    """A spot far off the sensor carries no information: the Fisher matrix is singular."""
    lf = lift(Plant.fsm(), TIMING)
    cam = _camera()
    with pytest.raises(ValueError, match="singular"):
        cramer_rao_bound(lf, cam, np.array([0.0, 10.0]), np.zeros((1, TIMING.frame_steps, 1)))
