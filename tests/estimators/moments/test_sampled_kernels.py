"""MBE1 and MomentEKF with a sampled PSF (blur_env.SampledKernel): eq. 14 composes the
kernel's numerical moments, so a sampled Gaussian estimates as the Gaussian does, and a PSF
whose origin is off its centroid is no bias."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from blur_env import Camera, GaussianKernel, SampledKernel, render
from blur_env.moments import kernel_moment_function
from estimators import MBE1, MomentEKF
from estimators.experiments.episode import paper_setup
from estimators.experiments.logs import estimate, record

ROW = GaussianKernel()  # the paper's: sigma 15 px on the 1 x 1600 row
SQUARE = GaussianKernel(2.5, 30000.0, (32.0, 32.0))  # a 64 x 64 sensor


def _camera(kernel, mode: str, axes: int, **noise) -> Camera:
    shape = (1, 1600) if axes == 1 else (64, 64)
    return Camera(shape=shape, kernel=kernel, mode=mode, **noise)


def _steady_error(camera: Camera, axes: int, name: str, seed: int, model: Camera | None = None) -> np.ndarray:
    """The steady-state RMS output error (px, per axis) of estimator ``name`` on an episode of
    the paper's excitation seen by ``camera``, the estimator assuming ``model`` (default: it)."""
    rec = record(paper_setup(axes=axes, frames=10, camera=camera), seed)
    if model is not None:
        rec = dataclasses.replace(rec, camera=model)
    return np.array(estimate(rec, name)["steady_state"]["rms_output"])


@pytest.mark.parametrize("name", ["mbe1", "mbe2"])
@pytest.mark.parametrize("mode", ["point", "integrated"])
@pytest.mark.parametrize("axes", [1, 2])
def test_a_sampled_gaussian_estimates_as_the_gaussian(name, mode, axes):
    """The same seeds, the same excitation: the frames of SampledKernel.from_gaussian(g) and of
    g differ by the table's interpolation (~1e-4 of the peak), and so may the errors, by 10 %
    at most (RMS over the seeds and axes)."""
    gaussian = ROW if axes == 1 else SQUARE
    sampled = SampledKernel.from_gaussian(gaussian)
    errors = np.array([[_steady_error(_camera(k, mode, axes), axes, name, seed) for k in (gaussian, sampled)]
                       for seed in range(3)])  # (seeds, kernel, axes)
    rms = np.sqrt(np.mean(errors**2, axis=(0, 2)))
    assert np.all(np.isfinite(errors)) and rms[0] > 0
    assert abs(rms[1] / rms[0] - 1.0) < 0.10, (rms, errors)


def _asymmetric(origin_at_peak: bool) -> SampledKernel:
    """Two offset Gaussians (2 samples per pixel): a PSF no Gaussian is, its centroid 0.8 px
    right of and 0.4 px below its peak."""
    o = 2
    d = np.arange(-14 * o, 14 * o + 1) / o
    x, y = d[None, :], d[:, None]
    table = np.exp(-0.125 * ((x + 1.0) ** 2 + y**2)) + 0.5 * np.exp(-0.25 * ((x - 3.0) ** 2 + (y - 2.0) ** 2))
    row, col = np.unravel_index(np.argmax(table), table.shape)
    origin = (float(col), float(row)) if origin_at_peak else None
    return SampledKernel(table, oversampling=o, flux=8e5, center=(32.0, 32.0), origin=origin)


def test_mbe1_predicts_the_kernels_first_moment_about_its_centre():
    at_peak = MBE1(camera=_camera(_asymmetric(True), "point", 2), axes=2)
    about = kernel_moment_function(at_peak.camera.kernel, "point", about="center")
    offset = np.array([about(1, 0), about(0, 1)])
    np.testing.assert_allclose(offset, [0.8, 0.4], atol=1e-6)
    np.testing.assert_allclose(at_peak.predict_moment(np.zeros(4), np.zeros((400, 2))), offset, rtol=1e-12)
    centroid = MBE1(camera=_camera(_asymmetric(False), "point", 2), axes=2)
    np.testing.assert_allclose(centroid.predict_moment(np.zeros(4), np.zeros((400, 2))), 0.0, atol=1e-9)
    gaussian = MBE1(camera=_camera(SQUARE, "point", 2), axes=2)
    assert np.array_equal(gaussian.predict_moment(np.zeros(4), np.zeros((400, 2))), np.zeros(2))


@pytest.mark.parametrize("estimator", ["mbe1", "mbe2"])
@pytest.mark.parametrize("mode", ["point", "integrated"])
def test_a_psf_whose_origin_is_off_its_centroid_is_no_bias(estimator, mode):
    """Noiseless frames (the model is then the only error): with its origin at its peak the
    asymmetric PSF estimates as well as with its origin at its centroid, and as a Gaussian; the
    same frames with the origin taken for the centroid (a model 0.9 px off) are far worse."""
    noiseless = {"read_noise": 0.0, "gain": None, "bits": None}
    for seed in range(2):
        at_peak = _camera(_asymmetric(True), mode, 2, **noiseless)
        right = _steady_error(at_peak, 2, estimator, seed)
        centroid = _steady_error(_camera(_asymmetric(False), mode, 2, **noiseless), 2, estimator, seed)
        gaussian = _steady_error(_camera(SQUARE, mode, 2, **noiseless), 2, estimator, seed)
        wrong = _steady_error(at_peak, 2, estimator, seed, model=_camera(_asymmetric(False), mode, 2, **noiseless))
        scale = max(np.linalg.norm(gaussian), 1e-3)  # MBE2 is exact here (~0), MBE1 is not
        assert np.linalg.norm(right) <= 1.1 * np.linalg.norm(centroid) + 1e-3, (right, centroid)
        assert np.linalg.norm(right) <= 1.1 * np.linalg.norm(gaussian) + 1e-3, (right, gaussian)
        assert np.linalg.norm(wrong) > np.linalg.norm(right) + 0.3 * scale + 0.1, (wrong, right)


def test_the_ekf_composes_a_sampled_kernels_moments():
    """Eq. 14's matrix of a sampled Gaussian is the Gaussian's (its numerical moments)."""
    for mode in ("point", "integrated"):
        g = MomentEKF(camera=_camera(SQUARE, mode, 2), axes=2, order=3)
        s = MomentEKF(camera=_camera(SampledKernel.from_gaussian(SQUARE), mode, 2), axes=2, order=3)
        np.testing.assert_allclose(s._K, g._K, rtol=1e-3, atol=1e-3 * np.abs(g._K).max())


def _non_separable_row_psf(sigma: float = 4.0) -> SampledKernel:
    """Two Gaussians, the dim one offset along x AND y (2 samples per pixel): its cut along the
    row through its centre is not its marginal, so a row sensor sees other moments than the
    plane's (at sigma 4: the first 0.036 px right, the second 0.3 % larger)."""
    o = 2
    d = np.arange(-8 * sigma * o, 8 * sigma * o + 1) / o
    x, y = d[None, :], d[:, None]
    s2 = sigma * sigma
    table = np.exp(-0.5 * ((x + 0.3 * sigma) ** 2 + y**2) / s2) + 0.5 * np.exp(
        -((x - sigma) ** 2 + (y - 0.7 * sigma) ** 2) / s2
    )
    return SampledKernel(table, oversampling=o, flux=ROW.flux, center=(800.0, 0.0))


@pytest.mark.parametrize("mode", ["point", "integrated"])
def test_on_a_row_sensor_the_moment_estimators_see_the_psfs_cut(mode):
    """A 1 x 1600 camera images the non-separable PSF's cut along its row: MBE1's and MomentEKF's
    predicted moments of the spot at rest are the still frame's measured ones (the plane's
    moments, which they composed before, are 0.036 px and 0.3 % off)."""
    kern = _non_separable_row_psf()
    cam = _camera(kern, mode, 1, read_noise=0.0, gain=None, bits=None)
    still = render(np.repeat(kern.center[None], 400, axis=0), kern, cam.shape, 1e-3, mode=mode)
    # the frame's moments about eta0 (eq. 12), from the light itself (the estimators' spike
    # screen, which assumes a Gaussian's peak, is not under test here)
    dx = np.arange(cam.shape[1]) - kern.center[0]
    measured = [float(still[0] @ dx**p / still.sum()) for p in (1, 2)]
    mbe1 = MBE1(camera=cam)
    assert mbe1.predict_moment(np.zeros(2), np.zeros((400, 1)))[0] == pytest.approx(measured[0], abs=1e-9)
    plane = kernel_moment_function(kern, mode, about="center")
    assert abs(plane(1, 0) - measured[0]) > 0.03  # what the estimators composed before
    ekf = MomentEKF(camera=cam, order=2)
    np.testing.assert_allclose(ekf.h(np.zeros(2), np.zeros((400, 1))), measured, rtol=1e-9, atol=1e-9)
    assert abs(plane(2, 0) - measured[1]) > 2e-3 * measured[1]


@pytest.mark.parametrize("mode", ["point", "integrated"])
def test_mbe2_is_exact_on_a_row_sensor_with_a_non_separable_psf(mode):
    """Noiseless frames: MBE2 tracks the path exactly with the PSF's cut (1e-7 px, as with a
    Gaussian); with the plane's moments its steady error was 0.03-0.06 px."""
    noiseless = {"read_noise": 0.0, "gain": None, "bits": None}
    for sigma in (4.0, 8.0):
        err = _steady_error(_camera(_non_separable_row_psf(sigma), mode, 1, **noiseless), 1, "mbe2", 0)
        assert np.all(np.isfinite(err)) and np.linalg.norm(err) < 1e-4, err
