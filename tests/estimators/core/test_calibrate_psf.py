"""calibrate_psf: a SampledKernel from still frames, super-resolved from known offsets, with its uncertainty."""

import warnings

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from blur_env import Camera, GaussianKernel, SampledKernel, render
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.validation import ModelWarning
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
    # the variance at the background (most pixels) is well determined; c0 and c1 apart scatter
    # by 15 % over noise realizations (few bright pixels set the slope)
    assert abs(c0 + 100.0 * c1 - 50.0) < 0.05 * 50.0
    assert abs(c0 - 25.0) < 0.25 * 25.0 and abs(c1 - 0.25) < 0.25 * 0.25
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
        ({"size": 200.0, "oversampling": 2}, "size"),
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


@pytest.mark.slow
def test_noise_model_without_a_camera_is_unbiased_on_a_diffraction_sized_table(diffraction):
    """Without a camera the pixel variance c0 + c1 E comes from the residuals. A 45 x 45 table's
    unknowns sit over the spot, so its pixels' residuals shrink most: each squared residual is
    corrected by its own share of the noise (leverage), not one global factor (which put the
    core's missing variance into c0: c0 ~ 30, c1 ~ 0.2 on average here, down to 0.12, and the
    noise at the core 0.7x the camera's), and (c0, c1) are fitted non-negative. Over noise
    realizations the fitted noise averages to the camera's, the noise at the core matches it
    in each, and the flux's and centre's normalized errors have an rms near 1."""
    truth = diffraction["obstructed"]
    camera = _camera(truth, bits=None)  # variance 25 + 0.25 E
    offsets = np.random.default_rng(3).uniform(-0.5, 0.5, (8, 2))
    core = camera.background + float(np.max(render((truth.center + offsets)[:, None, :], truth, SHAPE, TE,
                                                       mode="integrated")))  # the brightest pixel's counts
    noise, ratio, z_flux, z_center = [], [], [], []
    for seed in range(8):
        frames = _still(camera, offsets, seed)
        cal = calibrate_psf(frames, TE, camera.background, offsets=offsets, mode="integrated")
        assert cal.table.shape == (45, 45) and 0.95 < cal.chi2 < 1.05
        noise.append(cal.noise)
        ratio.append(np.sqrt((cal.noise[0] + cal.noise[1] * core) / (25.0 + 0.25 * core)))
        true = _truth_at_samples(cal, truth)
        ix, _ = _axis_integrals(cal.table.shape[1], cal.oversampling)
        iy, _ = _axis_integrals(cal.table.shape[0], cal.oversampling)
        z_flux.append((cal.flux - iy @ true @ ix) / cal.flux_std)
        z_center.append((cal.center - truth.center) / cal.center_std)
    c0, c1 = np.mean(noise, axis=0)
    assert abs(c1 - 0.25) < 0.1 * 0.25, noise  # 0.239 (the old global correction: 0.205)
    assert abs(c0 - 25.0) < 0.2 * 25.0, noise  # 27.4 (light beyond the table adds to it)
    assert np.all(np.array(noise) >= 0.0)
    assert abs(np.mean(ratio) - 1.0) < 0.05 and min(ratio) > 0.8, ratio  # the std at the core
    assert 0.7 < float(np.sqrt(np.mean(np.square(z_flux)))) < 1.3
    assert 0.7 < float(np.sqrt(np.mean(np.square(z_center)))) < 1.3


def test_frames_at_offsets_given_without_them_get_a_refitted_noise_model():
    """Frames taken at offsets but passed without: the table cannot fit them, the noise fit
    absorbs the misfit. Least squares on (1, E) then gives c0 < 0; it is not clipped with c1
    left as fitted (c0 ~ 1e-9, chi2 ~ 0.01 and a flux std 30x too large) but refitted: the
    noise model describes the residuals (chi2 ~ 1) and both coefficients are >= 0."""
    _, truth = _gaussian_truth()
    camera = _camera(truth, bits=None)
    offsets = np.random.default_rng(7).uniform(-0.5, 0.5, (8, 2))
    frames = _still(camera, offsets, 7)
    cal = calibrate_psf(frames, TE, camera.background, mode="integrated")
    assert cal.noise[0] >= 0.0 and cal.noise[1] > 0.0
    assert 0.9 < cal.chi2 < 1.1


def test_a_table_that_reaches_beyond_the_frames_is_refused():
    """A spot 5 px from the sensor's edge and size=20: the table's outer samples lie beyond
    every frame, no pixel sees them, and their prior weighed nothing (flux 1.7e8 +- 6e9 for the
    true 1.4e6, centre x = -4.95 for 5.0). Refused, naming size and the largest that fits; the
    default size stays on the sensor and measures the spot."""
    g = GaussianKernel(sigma=1.5, peak=1e5, center=(5.0, 16.0))
    camera = _camera(SampledKernel.from_gaussian(g, oversampling=4))
    offsets = np.random.default_rng(1).uniform(-0.5, 0.5, (8, 2))
    frames = _still(camera, offsets, 1)
    with pytest.raises(InvalidValueError, match=r"size=20 reaches 10 px along x.*at most 11") as err:
        calibrate_psf(frames, TE, camera.background, offsets=offsets, camera=camera, size=20)
    assert err.value.field == "size"
    fits = calibrate_psf(frames, TE, camera.background, offsets=offsets, camera=camera, size=(11, 20))
    default = calibrate_psf(frames, TE, camera.background, offsets=offsets, camera=camera)
    for cal in (fits, default):
        assert abs(cal.flux - g.flux) < 4 * cal.flux_std + 0.01 * g.flux
        np.testing.assert_allclose(cal.center, g.center, atol=4 * float(np.max(cal.center_std)) + 0.01)
    # frames all offset to one side: the default table stays where some frame sees it
    shifted = np.full((8, 2), 3.0) + offsets
    far = _still(camera, shifted, 2)
    cal = calibrate_psf(far, TE, camera.background, offsets=shifted, camera=camera)
    assert abs(cal.center[0] - 5.0) < 0.05 and np.all(np.isfinite(cal.std))


def test_samples_under_masked_pixels_are_the_prior_s_with_a_large_std():
    """A dead block over the spot's wing in every frame: its samples are seen by no pixel. Their
    prior weighs a share of the least informed seen sample's information (not 1e-12 of the
    largest), so the fit stays finite, the table within its reported std of the truth, and
    those samples' std says that the data do not determine them."""
    _, truth = _gaussian_truth(center=(15.3, 16.6))
    camera = _camera(truth)
    offsets = np.random.default_rng(1).uniform(-0.5, 0.5, (8, 2))
    frames = _still(camera, offsets, 1)
    frames[:, 10:23, 20:26] = np.nan  # x >= 19.5 px: the table's last 2.5 px on the right
    cal = calibrate_psf(frames, TE, camera.background, offsets=offsets, camera=camera, size=14)
    true = _truth_at_samples(cal, truth)
    z = (cal.table - true) / cal.std
    assert np.all(np.isfinite(z)) and np.max(np.abs(z)) < 4.0
    h, w = cal.table.shape
    x = cal.kernel.center[0] + (np.arange(w) - cal.kernel.resolved_origin[0]) / cal.oversampling
    hidden, seen = cal.std[h // 2, x > 20.5], cal.std[h // 2, x < 18.0]
    assert hidden.min() > 10 * seen.max()
    assert abs(cal.flux - truth.flux) < 3 * cal.flux_std


def test_offsets_that_do_not_cover_the_sub_pixel_phases():
    """Offsets all zero (every frame at rest) or repeating two sub-pixel positions cannot
    resolve a finer grid: the default oversampling drops to what they resolve, with a
    ModelWarning on offsets that says so; an explicit oversampling they cannot resolve is
    refused."""
    _, truth = _gaussian_truth()
    camera = _camera(truth)
    zeros = np.zeros((8, 2))
    frames = _still(camera, zeros, 4)
    with pytest.warns(ModelWarning, match="offsets are all zero") as record:
        cal = calibrate_psf(frames, TE, camera.background, offsets=zeros, camera=camera, size=10)
    assert record[0].message.field == "offsets"
    assert cal.oversampling == 1
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        same = calibrate_psf(frames, TE, camera.background, camera=camera, size=10)  # None: no warning
    np.testing.assert_array_equal(cal.table, same.table)
    # two positions on the diagonal: x and y phases move together, 3 of the 4 aliases at o = 2
    diagonal = np.array([[0.0, 0.0], [0.5, 0.5]] * 4)
    frames = _still(camera, diagonal, 5)
    with pytest.warns(ModelWarning, match="resolve only oversampling 1"):
        assert calibrate_psf(frames, TE, camera.background, offsets=diagonal, camera=camera,
                             size=10).oversampling == 1
    for d in (zeros, diagonal):
        with pytest.raises(InvalidValueError, match="oversampling=2 needs offsets that cover") as err:
            calibrate_psf(frames, TE, camera.background, offsets=d, camera=camera, oversampling=2)
        assert err.value.field == "oversampling"
    # the four half-pixel corners cover o = 2, a row sensor's 3 distinct phases o = 3 (not 4)
    corners = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5], [0.5, 0.5]] * 2)
    frames = _still(camera, corners, 6)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert calibrate_psf(frames, TE, camera.background, offsets=corners, camera=camera,
                             size=10).oversampling == 2
    row = Camera(shape=(1, 200), kernel=GaussianKernel(sigma=3.0, peak=2e5, center=(100.3, 0.0)), mode="integrated",
                 read_noise=5.0, gain=4.0, background=100.0, bits=None)
    three = np.array([[0.0], [1 / 3], [2 / 3], [0.0], [1 / 3], [2 / 3]])
    frames = row.capture(three[:, None, :], TE, np.random.default_rng(0))
    with pytest.warns(ModelWarning, match="resolve only oversampling 3"):
        assert calibrate_psf(frames, TE, 100.0, offsets=three, camera=row).oversampling == 3


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"rtol": 2.0}, "rtol"),
        ({"rtol": "1e-3"}, "rtol"),
        ({"size": 0.0}, "size"),
        ({"size": (5.0, 5.0, 5.0)}, "size"),
        ({"threshold": -1.0}, "threshold"),
        ({"regularization": np.inf}, "regularization"),
        ({"oversampling": 9}, "oversampling"),  # 8 frames cannot cover 81 phase pairs
        ({"offsets": np.zeros((8, 2)), "oversampling": 2}, "oversampling"),
        ({"background": np.zeros((2, 2))}, "background"),
        ({"exposure_time": -1.0}, "exposure_time"),
        ({"camera": None, "frames": "one"}, "frames"),
    ],
)
def test_every_argument_is_checked_before_any_work(frames8, monkeypatch, kwargs, field):
    """A bad argument is refused before the frames are read or the table is solved (rtol was
    checked only after the solve, size after the frames' statistics)."""
    import estimators.core.calibration as calibration

    camera, frames, offsets = frames8

    def no_work(*args, **kw):
        raise AssertionError("calibrate_psf started working before checking its arguments")

    monkeypatch.setattr(calibration, "_psf_data", no_work)
    monkeypatch.setattr(calibration, "_psf_solve", no_work)
    args = {"offsets": offsets, "camera": camera, "background": camera.background, "exposure_time": TE}
    args.update(kwargs)
    data = frames[:1] if args.pop("frames", None) == "one" else frames
    background, te = args.pop("background"), args.pop("exposure_time")
    if field == "frames":
        args["offsets"] = offsets[:1]
    with pytest.raises(ValueError) as err:
        calibrate_psf(data, te, background, **args)
    assert err.value.field == field


def test_calibration_uses_only_public_spline_functions_of_the_kernel():
    """calibrate_psf fits with the renderer's own interpolant through blur_env.kernel's public
    spline_operator / spline_integrals, not its private classes."""
    import estimators.core.calibration as calibration

    private = [name for name, value in vars(calibration).items()
               if getattr(value, "__module__", "") == "blur_env.kernel" and name.startswith("_")]
    assert private == []


@pytest.mark.parametrize("mode", ["point", "integrated"])
def test_residual_share_matches_the_dense_hat_matrix(mode):
    """The leverage h_i = w_i x_i^T C x_i and g_i = w_i x_i^T C N C x_i, contracted through the
    per-axis operators, against the explicit pixels x samples design matrix: the noise fit's
    correction E r_i^2 / Var_i = 1 - 2 h_i + g_i, and the fit's spent degrees of freedom."""
    import estimators.core.calibration as calibration

    _, truth = _gaussian_truth(sigma=1.2, center=(6.2, 5.7))
    camera = Camera(shape=(12, 13), kernel=truth, mode=mode, read_noise=5.0, gain=4.0, background=100.0, bits=None)
    offsets = np.random.default_rng(4).uniform(-0.5, 0.5, (4, 2))
    frames = _still(camera, offsets, 4)
    frames[1, 3, 4] = np.nan  # a masked pixel has no residual
    J, H, W = frames.shape
    bg, mode = calibration._psf_inputs(frames, camera.background, camera, None)
    data = calibration._psf_data(frames, bg, camera, mode)
    grid = calibration._psf_grid(data, offsets, 2, np.array([2.5, 2.5]), 5.0)
    design = calibration._PsfDesign(grid, offsets, 2, mode, (H, W))
    w = calibration._psf_weights(data, data.coeffs, np.maximum(data.D, 0.0) + bg)
    fit = calibration._psf_solve(design, data.D, w, TE, 3e-3, True)
    X = TE * np.einsum("jra,jcb->jrcab", design.Ay, design.Ax).reshape(J * H * W, -1)  # dense design
    wv = w.reshape(-1)
    N = X.T @ (wv[:, None] * X)
    C = np.linalg.inv(N + fit.prior.toarray())
    np.testing.assert_allclose(C, fit.C, rtol=1e-8, atol=1e-12 * float(np.max(np.abs(C))))
    Hat = X @ C @ X.T * wv[None, :]  # the hat matrix X C X^T W
    ok = wv > 0
    # diag((I - Hat) W^-1 (I - Hat)^T) w: 1 - 2 Hat_ii + w_i sum_k Hat_ik^2 / w_k
    share = 1.0 - 2.0 * np.diag(Hat) + wv * np.sum(Hat[:, ok] ** 2 / wv[None, ok], axis=1)
    got = calibration._residual_share(design, fit, TE).reshape(-1)
    np.testing.assert_allclose(got[ok], share[ok], rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(fit.dof, float(np.sum(1.0 - share[ok])), rtol=1e-8)
    assert np.all((got[ok] > 0) & (got[ok] <= 1.0)) and np.min(got[ok]) < 0.9  # the spot's pixels absorb most
