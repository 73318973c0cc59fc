import numpy as np
import pytest

from blur_env import Camera, GaussianKernel
from estimators import calibrate_kernel


@pytest.mark.parametrize(
    "camera",
    [Camera(), Camera(shape=(48, 64), kernel=GaussianKernel([[9, 2], [2, 5]], 20000.0, (30.3, 23.7)))],
)
def test_fit_recovers_kernel_from_still_frames(camera):
    rng = np.random.default_rng(0)
    still = np.zeros((100, 1))
    frames = np.stack([camera.capture(still, 1e-3, rng) for _ in range(20)])
    k = calibrate_kernel(frames, exposure_time=0.1, background=camera.background)
    np.testing.assert_allclose(k.peak, camera.kernel.peak, rtol=0.01)
    np.testing.assert_allclose(k.center, camera.kernel.center, atol=0.02)
    np.testing.assert_allclose(k.cov[0, 0], camera.kernel.cov[0, 0], rtol=0.01)
    if camera.shape[0] > 1:
        np.testing.assert_allclose(k.cov, camera.kernel.cov, rtol=0.02, atol=0.05)


def test_empty_frames_raise():
    with pytest.raises(ValueError, match="no light"):
        calibrate_kernel(np.zeros((2, 1, 50)), 0.1)
    with pytest.raises(ValueError, match="exposure_time"):
        calibrate_kernel(np.ones((1, 50)), -1.0)


# --- masked pixels, bounded rates, enough pixels, a spot ------------------------------------------


@pytest.fixture(scope="module")
def row_frames():
    cam = Camera()
    rng = np.random.default_rng(1)
    return cam, np.stack([cam.capture(np.zeros((100, 1)), 1e-3, rng) for _ in range(5)])


def _close(k, cam, rtol=0.02):
    np.testing.assert_allclose(k.peak, cam.kernel.peak, rtol=rtol)
    np.testing.assert_allclose(k.center, cam.kernel.center, atol=0.1)
    np.testing.assert_allclose(k.std[0], cam.kernel.std[0], rtol=rtol)


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_non_finite_pixels_are_ignored(row_frames, bad):
    cam, frames = row_frames
    F = frames.copy()
    F[0, 0, 790] = bad  # on the spot, one frame
    F[:, 0, 10] = bad  # off the spot, every frame
    _close(calibrate_kernel(F, 0.1, cam.background), cam)


def test_brightness_scale_does_not_matter(row_frames):
    cam, frames = row_frames
    k = calibrate_kernel(frames, 0.1, cam.background)
    big = calibrate_kernel(frames * 1e300, 0.1, cam.background * 1e300)
    np.testing.assert_allclose(big.peak, k.peak * 1e300, rtol=1e-6)
    np.testing.assert_allclose(big.center, k.center, rtol=1e-9)
    tiny_te = calibrate_kernel(frames, 1e-300, cam.background)  # a rate of 3e303 counts/s: finite
    np.testing.assert_allclose(tiny_te.peak, k.peak * 1e299, rtol=1e-6)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((5e-324, 100.0), "exposure_time=5e-324 is too short"),
        ((0.1, -1e300), "no spot"),  # the spot drowns in the rounding of frames + 1e300
        ((0.1, 1e300), "no light above the background"),
        ((0.1, -1.79e308), "background=-1.79e\\+308 puts frames - background beyond the float range"),
    ],
)
def test_rates_that_leave_the_float_range_are_refused(row_frames, args, match):
    _, frames = row_frames
    with pytest.raises(ValueError, match=match):
        calibrate_kernel(frames * (1e304 if args[1] == -1.79e308 else 1.0), *args)


@pytest.mark.parametrize(
    ("frames", "match"),
    [
        (np.ones((1, 1)), "at least 3 pixels along each axis"),
        (np.ones((2, 2)), "at least 3 pixels along each axis"),
        (np.ones((1, 2)), "row sensor: W >= 3"),
        (np.ones((5, 2)), "at least 3 pixels along each axis"),
        (np.full((1, 50), np.nan), "at least 3 finite pixels"),
        (np.where(np.eye(4, dtype=bool), 1.0, np.nan), "at least 6 finite pixels"),
    ],
)
def test_too_few_pixels_are_refused_saying_how_many(frames, match):
    with pytest.raises(ValueError, match=match):
        calibrate_kernel(frames, 1.0)


@pytest.mark.parametrize(
    "frames",
    [
        np.ones((5, 5)),
        np.full((3, 1, 50), 7.0),
        100.0 + np.random.default_rng(0).normal(0.0, 5.0, (1, 1600)),  # noise, no spot
        100.0 + np.random.default_rng(1).normal(0.0, 5.0, (64, 64)),
        100.0 + np.random.default_rng(2).poisson(5.0, (20, 1, 1600)),
    ],
)
def test_frames_without_a_spot_are_refused(frames):
    with pytest.raises(ValueError, match="no spot: no pixel stands out of the rest"):
        calibrate_kernel(frames, 1.0, background=0.0)


@pytest.mark.parametrize(
    "camera",
    [
        Camera(shape=(1, 40), kernel=GaussianKernel(15.0, 30000.0, (20.0, 0.0))),  # wider than the sensor
        Camera(shape=(5, 5), kernel=GaussianKernel(0.5, 30000.0, (2.0, 2.0))),  # the smallest 2-D frame
    ],
)
def test_small_and_wide_spots_still_fit(camera):
    rng = np.random.default_rng(3)
    frame = camera.capture(np.zeros((100, 1)), 1e-3, rng)
    _close(calibrate_kernel(frame, 0.1, camera.background), camera, rtol=0.03)
