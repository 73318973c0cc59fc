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
