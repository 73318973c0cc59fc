"""calibrate_psf: a SampledKernel from still frames, super-resolved from known offsets, with its uncertainty."""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from blur_env import Camera, GaussianKernel, SampledKernel, render
from blur_env.errors import InvalidInputError, InvalidValueError
from estimators import PsfCalibration, calibrate_kernel, calibrate_psf
from estimators.core.calibration import _axis_integrals

TE = 0.01
CENTER = (15.0, 16.0)
SHAPE = (32, 32)
# sub-pixel positions the frames were not taken at: half pixels are where one position fails
TEST_SHIFTS = np.array([[0.5, 0.5], [0.25, -0.4], [0.0, 0.0], [-0.5, 0.1]])


def _camera(kernel, mode="integrated", **kw):
    opts = {"read_noise": 5.0, "gain": 4.0, "background": 100.0, "bits": 16}
    opts.update(kw)
    return Camera(shape=SHAPE, kernel=kernel, mode=mode, **opts)


def _still(camera, offsets, seed):
    from blur_env.optics import still_frames

    return still_frames(camera, offsets, TE, np.random.default_rng(seed))


def _gaussian_truth(sigma=1.5, center=CENTER):
    g = GaussianKernel(sigma=sigma, peak=3e6 / (2 * np.pi * np.prod(np.broadcast_to(sigma, 2))), center=center)
    return g, SampledKernel.from_gaussian(g, oversampling=4, rtol=1e-6)


def _frame_errors(cal: PsfCalibration, truth, camera) -> np.ndarray:
    """(positions,) rms over the pixels of (calibrated - true expected frame) / one frame's noise."""
    pos = np.asarray(truth.center) + TEST_SHIFTS
    true = render(pos[:, None, :], truth, camera.shape, TE, mode=camera.mode)
    mine = render((cal.kernel.center + TEST_SHIFTS)[:, None, :], cal.kernel, camera.shape, TE, mode=camera.mode)
    sigma = np.sqrt(camera.read_noise**2 + (true + camera.background) / camera.gain)
    return np.sqrt(np.mean(((mine - true) / sigma) ** 2, axis=(1, 2)))


def _truth_at_samples(cal: PsfCalibration, truth) -> np.ndarray:
    h, w = cal.table.shape
    o, k = cal.oversampling, cal.kernel
    ys, xs = np.mgrid[0:h, 0:w]
    eta = np.stack([k.center[0] + (xs - k.resolved_origin[0]) / o, k.center[1] + (ys - k.resolved_origin[1]) / o], -1)
    return truth.intensity(eta)


def _table_centroid(cal: PsfCalibration, samples: np.ndarray) -> np.ndarray:
    """The centroid (eta_x, eta_y) of the spline through ``samples`` on the calibration's grid."""
    h, w = samples.shape
    ix, kx = _axis_integrals(w, cal.oversampling)
    iy, ky = _axis_integrals(h, cal.oversampling)
    total = iy @ samples @ ix
    xs, ys = (iy @ samples @ kx) / total, (ky @ samples @ ix) / total
    return cal.kernel.center + (np.array([xs, ys]) - cal.kernel.resolved_origin) / cal.oversampling


@pytest.fixture(scope="module")
def diffraction():
    """Diffraction PSFs (HCIPy): undersampled (1 px per lambda/D), obstructed, aberrated."""
    optics = pytest.importorskip("blur_env.optics")
    pytest.importorskip("hcipy")
    return {
        "undersampled": optics.pupil_kernel(center=CENTER, pixels_per_lambda_d=1.0, flux=3e6, radius=8.0),
        "obstructed": optics.pupil_kernel(pupil="obstructed", center=CENTER, flux=3e6, radius=8.0),
        "aberrated": optics.pupil_kernel(center=CENTER, zernike={4: 0.3, 7: 0.25, 8: -0.2}, flux=3e6, radius=8.0),
    }


@pytest.mark.slow
@pytest.mark.parametrize("name", ["undersampled", "obstructed", "aberrated"])
def test_table_from_8_frames_at_known_offsets_renders_the_true_frames(diffraction, name):
    truth = diffraction[name]
    camera = _camera(truth)
    offsets = np.random.default_rng(3).uniform(-0.5, 0.5, (8, 2))
    cal = calibrate_psf(_still(camera, offsets, 3), TE, camera.background, offsets=offsets, camera=camera)
    assert cal.oversampling == 2 and cal.frames == 8 and isinstance(cal.kernel, SampledKernel)
    assert 0.8 < cal.chi2 < 1.25  # the noise model and the table describe the frames
    err = _frame_errors(cal, truth, camera)
    assert np.all(err < 1.0), err  # within one frame's noise, rms over the sensor, at new positions
    # the light on the table, and the rest position (the truth's optical axis: its centroid for these)
    assert abs(cal.flux - truth.flux) < 0.02 * truth.flux
    # the rest position: the centroid of the true PSF on the table; the kernel's, on the samples
    # it keeps (coma's faint wings, below the threshold, move it by a tenth of a pixel)
    true = _truth_at_samples(cal, truth)
    np.testing.assert_allclose(cal.center, _table_centroid(cal, true), atol=3 * float(np.max(cal.center_std)))
    kept = np.where(cal.kernel.psf > 0, true, 0.0)
    np.testing.assert_allclose(cal.kernel.center, _table_centroid(cal, kept), atol=0.03)
    assert np.all(cal.center_std < 0.02)


@pytest.mark.parametrize("mode", ["point", "integrated"])
def test_super_resolution_beats_one_position_on_an_undersampled_psf(diffraction, mode):
    truth = diffraction["undersampled"]  # 1 px per lambda/D: half the Nyquist rate
    camera = _camera(truth, mode=mode)
    offsets = np.random.default_rng(3).uniform(-0.5, 0.5, (8, 2))
    stepped = calibrate_psf(_still(camera, offsets, 3), TE, camera.background, offsets=offsets, camera=camera)
    one = calibrate_psf(_still(camera, np.zeros((8, 2)), 4), TE, camera.background, camera=camera)
    assert (stepped.oversampling, one.oversampling) == (2, 1)
    e_stepped, e_one = _frame_errors(stepped, truth, camera), _frame_errors(one, truth, camera)
    # one position is exact only at its own sub-pixel phase; between pixels it is far off
    assert e_one[2] < 2.0
    assert np.all(e_stepped[[0, 1, 3]] < 0.3 * e_one[[0, 1, 3]]), (e_stepped, e_one)
    assert np.max(e_stepped) < 1.6


@pytest.mark.parametrize(
    ("mode", "stepped"), [("point", True), ("point", False), ("integrated", True), ("integrated", False)]
)
def test_reported_std_is_honest(mode, stepped):
    """Over noise realizations, the table's, the flux's and the centre's errors divided by
    their reported standard deviations have an rms near 1 (the super-resolved, integrated
    table's per-sample std is conservative: its finest frequencies are the prior's)."""
    _, truth = _gaussian_truth(center=(15.3, 16.6))
    camera = _camera(truth, mode=mode)
    z_samples, z_flux, z_center = [], [], []
    for seed in range(10):
        offsets = np.random.default_rng(100 + seed).uniform(-0.5, 0.5, (8, 2)) if stepped else np.zeros((8, 2))
        frames = _still(camera, offsets, seed)
        cal = calibrate_psf(frames, TE, camera.background, offsets=offsets if stepped else None, camera=camera,
                            size=12)
        true = _truth_at_samples(cal, truth)
        z_samples.append(((cal.table - true) / cal.std).ravel())
        ix, _ = _axis_integrals(cal.table.shape[1], cal.oversampling)
        iy, _ = _axis_integrals(cal.table.shape[0], cal.oversampling)
        z_flux.append((cal.flux - iy @ true @ ix) / cal.flux_std)  # the truth's light on the table
        z_center.append((cal.center - truth.center) / cal.center_std)
    rms = lambda z: float(np.sqrt(np.mean(np.square(np.concatenate([np.ravel(v) for v in z])))))  # noqa: E731
    # a super-resolved, pixel-integrated table: the prior's share of the posterior makes its
    # standard deviations conservative (pixels barely see the grid's finest frequencies)
    conservative = (mode, stepped) == ("integrated", True)
    assert (0.45 if conservative else 0.85) < rms(z_samples) < 1.15
    assert (0.3 if conservative else 0.5) < rms(z_flux) < 1.5
    assert 0.5 < rms(z_center) < 1.5


@pytest.mark.parametrize("sigma", [1.5, (1.8, 1.3)])
def test_gaussian_world_agrees_with_calibrate_kernel(sigma):
    g, truth = _gaussian_truth(sigma=sigma, center=(15.4, 16.3))
    camera = _camera(g, mode="point")  # calibrate_kernel's model: the Gaussian at the pixel centres
    frames = camera.capture(np.zeros((10, 1, 2)), TE, np.random.default_rng(5))  # 10 frames at rest
    fit = calibrate_kernel(frames, TE, camera.background)
    cal = calibrate_psf(frames, TE, camera.background, camera=camera)
    assert cal.oversampling == 1
    np.testing.assert_allclose(cal.flux, fit.flux, rtol=0.01)
    np.testing.assert_allclose(cal.flux, g.flux, rtol=4 * cal.flux_std / cal.flux + 1e-3)
    np.testing.assert_allclose(cal.center, fit.center, atol=0.01)
    np.testing.assert_allclose(cal.center, g.center, atol=4 * float(np.max(cal.center_std)))
    # the second moments: the table's kept wing noise (a pedestal of 0.13 std per kept sample) adds a few %
    np.testing.assert_allclose(cal.kernel.cov, fit.cov, atol=0.05 * float(np.max(fit.cov)))
    np.testing.assert_allclose(cal.kernel.peak, fit.peak, rtol=0.02)


def test_row_sensor_one_row_table():
    g = GaussianKernel(sigma=3.0, peak=2e5, center=(100.3, 0.0))
    camera = Camera(shape=(1, 200), kernel=g, mode="integrated", read_noise=5.0, gain=4.0, background=100.0,
                    bits=None)
    offsets = np.random.default_rng(0).uniform(-0.5, 0.5, (8, 1))
    rng = np.random.default_rng(1)
    frames = camera.capture(offsets[:, None, :], TE, rng)
    cal = calibrate_psf(frames, TE, camera.background, offsets=offsets, camera=camera)
    assert cal.table.shape[0] == 1 and cal.oversampling == 4  # o <= J along the one axis, at most 4
    assert cal.center[1] == 0.0 and cal.center_std[1] == 0.0
    assert abs(cal.center[0] - 100.3) < 4 * cal.center_std[0] + 1e-3
    moved = np.array([[[100.8, 0.0]], [[99.9, 0.0]]])
    true = render(moved, g, (1, 200), TE, mode="integrated")
    mine = render(moved + (cal.center - g.center), cal.kernel, (1, 200), TE, mode="integrated")
    sigma = np.sqrt(25.0 + (true + 100.0) / 4.0)
    assert np.sqrt(np.mean(((mine - true) / sigma) ** 2)) < 0.5
    with pytest.raises(InvalidValueError, match="row sensor") as err:
        calibrate_psf(frames, TE, 100.0, offsets=np.c_[offsets, offsets], camera=camera)
    assert err.value.field == "offsets"


def test_noise_model_from_the_frames_without_a_camera():
    _, truth = _gaussian_truth()
    camera = _camera(truth, bits=None)
    offsets = np.random.default_rng(7).uniform(-0.5, 0.5, (8, 2))
    frames = _still(camera, offsets, 7)
    with_camera = calibrate_psf(frames, TE, camera.background, offsets=offsets, camera=camera)
    alone = calibrate_psf(frames, TE, camera.background, offsets=offsets, mode="integrated")
    assert with_camera.noise == (25.0, 0.25)
    c0, c1 = alone.noise
    assert abs(c0 - 25.0) < 0.15 * 25.0 and abs(c1 - 0.25) < 0.15 * 0.25
    np.testing.assert_allclose(alone.std, with_camera.std, rtol=0.15)
    np.testing.assert_allclose(alone.table, with_camera.table, atol=3 * float(np.max(with_camera.std)))


def test_noise_free_frames_are_reproduced_by_the_kernel():
    """The fitted model is the renderer's: a PSF the table can hold, from noise-free frames
    (weights from the residuals), renders those frames back to the factorization's rtol."""
    _, truth = _gaussian_truth(sigma=1.6)
    camera = _camera(truth, read_noise=0.0, gain=None, bits=None)
    offsets = np.random.default_rng(2).uniform(-0.5, 0.5, (6, 2))
    frames = camera.expected(offsets[:, None, :], TE)
    cal = calibrate_psf(frames, TE, camera.background, offsets=offsets, camera=camera, regularization=0.0,
                        threshold=0.0, rtol=1e-6, size=14)
    back = render((cal.center + offsets)[:, None, :], cal.kernel, SHAPE, TE, mode="integrated")
    peak = float(np.max(frames - camera.background))
    assert np.max(np.abs(back - (frames - camera.background))) < 1e-4 * peak


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(scale=st.floats(1e-3, 1e3), shift=st.tuples(st.integers(-3, 3), st.integers(-3, 3)))
def test_brightness_and_integer_shifts_are_equivariant(scale, shift):
    """Frames k times brighter (background too) give a table k times brighter; frames moved
    by whole pixels move the centre by as much (the noise estimated from the frames)."""
    _, truth = _gaussian_truth()
    camera = _camera(truth, bits=None)
    offsets = np.random.default_rng(9).uniform(-0.5, 0.5, (4, 2))
    frames = _still(camera, offsets, 9)
    base = calibrate_psf(frames, TE, camera.background, offsets=offsets, mode="integrated", size=10)
    moved = np.roll(frames, shift=(shift[1], shift[0]), axis=(1, 2)) * scale
    other = calibrate_psf(moved, TE, camera.background * scale, offsets=offsets, mode="integrated", size=10)
    np.testing.assert_allclose(other.table, base.table * scale, rtol=1e-6, atol=1e-9 * scale * base.table.max())
    np.testing.assert_allclose(other.std, base.std * scale, rtol=1e-6)
    np.testing.assert_allclose(other.center, base.center + np.array(shift), atol=1e-9)


@pytest.fixture(scope="module")
def frames8():
    _, truth = _gaussian_truth()
    camera = _camera(truth)
    offsets = np.random.default_rng(1).uniform(-0.5, 0.5, (8, 2))
    return camera, _still(camera, offsets, 1), offsets


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"offsets": np.zeros((7, 2))}, "offsets"),
        ({"offsets": np.zeros((8, 3))}, "offsets"),
        ({"offsets": np.full((8, 2), np.nan)}, "offsets"),
        ({"offsets": None, "oversampling": 2}, "oversampling"),
        ({"oversampling": 0}, "oversampling"),
        ({"oversampling": 1.5}, "oversampling"),
        ({"size": 200.0, "oversampling": 4}, "size"),
        ({"size": -1.0}, "size"),
        ({"regularization": -1.0}, "regularization"),
        ({"threshold": np.nan}, "threshold"),
        ({"mode": "point"}, "mode"),  # the camera's is "integrated"
        ({"mode": "binned", "camera": None}, "mode"),
        ({"camera": "camera"}, "camera"),
    ],
)
def test_bad_arguments_name_the_field(frames8, kwargs, field):
    camera, frames, offsets = frames8
    args = {"offsets": offsets, "camera": camera}
    args.update(kwargs)
    with pytest.raises(ValueError) as err:
        calibrate_psf(frames, TE, camera.background, **args)
    assert err.value.field == field


def test_bad_frames_and_numbers(frames8):
    camera, frames, offsets = frames8
    with pytest.raises(InvalidInputError):
        calibrate_psf(frames.astype(complex), TE, 100.0, camera=camera)
    with pytest.raises(ValueError, match="frames must have"):
        calibrate_psf(frames[:, :2, :], TE, 100.0, camera=camera)
    with pytest.raises(InvalidValueError) as err:
        calibrate_psf(frames, 0.0, 100.0, camera=camera)
    assert err.value.field == "exposure_time"
    with pytest.raises(InvalidValueError) as err:
        calibrate_psf(frames, TE, np.zeros((3, 3)), camera=camera)
    assert err.value.field == "background"
    with pytest.raises(ValueError, match="no light"):
        calibrate_psf(frames, TE, 1e9, camera=camera)
    with pytest.raises(InvalidValueError, match="camera=") as err:
        calibrate_psf(frames[0], TE, 100.0)  # one frame, no noise model
    assert err.value.field == "frames"


def test_background_image_and_masked_pixels(frames8):
    camera, frames, offsets = frames8
    base = calibrate_psf(frames, TE, camera.background, offsets=offsets, camera=camera, size=10)
    ramp = np.linspace(0.0, 50.0, SHAPE[1])[None, :] * np.ones((SHAPE[0], 1))
    lit = calibrate_psf(frames + ramp, TE, (camera.background + ramp).tolist(), offsets=offsets, camera=camera,
                        size=10)  # an (H, W) nested list is an array too
    # the same data above the background; only the shot-noise weights see the ramp's light
    np.testing.assert_allclose(lit.table, base.table, atol=0.5 * float(np.max(base.std)))
    holed = frames.copy()
    holed[0, 16, 15] = np.nan  # on the spot in one frame
    holed[:, 0, :] = np.inf  # a dead row in every frame
    masked = calibrate_psf(holed, TE, camera.background, offsets=offsets, camera=camera, size=10)
    assert np.all(np.isfinite(masked.table))
    np.testing.assert_allclose(masked.table, base.table, atol=2 * float(np.max(base.std)))
    assert masked.std[masked.table.shape[0] // 2, masked.table.shape[1] // 2] >= base.std[
        base.table.shape[0] // 2, base.table.shape[1] // 2]
