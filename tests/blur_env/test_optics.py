"""blur_env.optics: pupil PSFs from HCIPy as SampledKernels, against HCIPy's own propagation."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from scipy.special import j1

from blur_env import Camera, SampledKernel, render
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.optics import pupil_image, pupil_kernel, still_frames

hcipy = pytest.importorskip("hcipy")

CENTER = (16.0, 16.0)
SHAPE = (33, 33)
PUPILS = {
    "circular": {},
    "obstructed": {"pupil": "obstructed", "obstruction": 0.35, "spiders": 3, "spider_width": 0.03},
    "aberrated": {"zernike": {4: 0.4, 7: 0.3, 11: 0.2}},
}


@pytest.mark.parametrize("mode", ["point", "integrated"])
@pytest.mark.parametrize("name", sorted(PUPILS))
def test_renderer_matches_hcipy_propagation_of_the_tilted_pupil(name, mode):
    """The renderer moves the table; HCIPy tilts the pupil (a linear phase) and propagates
    onto the pixel centres (or the pixel integrals by the midpoint rule on 8 x 8 and 16 x 16
    points, extrapolated): the same frame, to the interpolation error (a cubic spline at 8
    samples per lambda/D: ~1e-4 of the peak) and the factorization's rtol (1e-5 here)."""
    kw = PUPILS[name]
    kernel = pupil_kernel(center=CENTER, rtol=1e-5, **kw)
    pos = np.array([[CENTER[0] + 0.37, CENTER[1] - 0.21], [CENTER[0] - 0.12, CENTER[1] + 0.45]])
    ref = pupil_image(pos, SHAPE, 1e-3, center=CENTER, mode=mode, supersampling=8, **kw)
    if mode == "integrated":  # the midpoint rule's error falls as 1/s^2: Richardson's extrapolation
        fine = pupil_image(pos, SHAPE, 1e-3, center=CENTER, mode=mode, supersampling=16, **kw)
        ref = (4.0 * fine - ref) / 3.0
    img = render(pos, kernel, SHAPE, 1e-3, mode=mode)
    peak = float(ref.max())
    assert np.max(np.abs(img - ref)) <= 3e-4 * peak
    assert np.max(np.abs(img - ref)) > 0  # two computations, not one
    # at the default rtol the factorization dominates, still within half a percent of the peak
    coarse = render(pos, pupil_kernel(center=CENTER, **kw), SHAPE, 1e-3, mode=mode)
    assert np.max(np.abs(coarse - ref)) <= 6e-3 * peak


def test_table_is_the_analytic_airy_pattern():
    """A clear pupil's table against I(u) = (pi/4) (2 J1(pi u) / (pi u))^2 (unit power, D = lambda = 1),
    which HCIPy does not use: the pupil's sampling (256 across, edges 4 x 4 supersampled) only."""
    kernel = pupil_kernel(center=CENTER, oversampling=4, pixels_per_lambda_d=2.0, radius=6.0)
    m = kernel.psf.shape[0] // 2
    assert kernel.psf.shape == (2 * m + 1, 2 * m + 1) and m == 48
    np.testing.assert_array_equal(kernel.origin, [m, m])
    u = (np.arange(2 * m + 1) - m) / 8.0  # resolution elements: 2 px x 4 samples
    r = np.hypot(u[None, :], u[:, None])
    r[m, m] = 1e-12
    airy = (np.pi / 4) * (2 * j1(np.pi * r) / (np.pi * r)) ** 2
    # the kernel's flux is the default flux times the table's share of the pupil's light
    share = kernel.flux / pupil_kernel.__kwdefaults__["flux"]
    np.testing.assert_allclose(share, float(np.sum(airy)) / 64.0, rtol=2e-4)
    np.testing.assert_allclose(kernel.psf / kernel.psf.max(), airy / airy.max(), atol=5e-5)


@pytest.mark.parametrize("name", ["circular", "obstructed"])
def test_flux_is_conserved(name):
    """A frame that holds the whole table sums to the kernel's flux times the exposure (the
    pixel integrals of the spline), and the kernel's flux is the pupil's light on the table:
    what HCIPy's propagation puts on the same area."""
    kw = PUPILS[name]
    kernel = pupil_kernel(center=(30.0, 30.0), radius=6.0, flux=1e6, rtol=1e-5, **kw)  # a 24 px wide table
    frame = render(np.array([[30.2, 29.9]]), kernel, (61, 61), 0.01, mode="integrated")
    np.testing.assert_allclose(frame.sum(), kernel.flux * 0.01, rtol=1e-6)
    # HCIPy's propagation onto the pixels: the light on the table's square (pixel centres
    # within +-12 px), and nearly all of the pupil's on a sensor of +-30 lambda/D
    ref = pupil_image(np.array([[60.0, 60.0]]), (121, 121), 0.01, center=(60.0, 60.0), flux=1e6,
                      mode="integrated", supersampling=4, **kw) / 0.01
    np.testing.assert_allclose(kernel.flux, ref[48:73, 48:73].sum(), rtol=3e-3)
    assert kernel.flux < 0.98 * 1e6 < ref.sum() <= 1e6  # the spiders' spikes reach furthest


def test_airy_first_dark_ring_is_at_1_22_lambda_over_d():
    ppl = 2.0
    kernel = pupil_kernel(center=CENTER, pixels_per_lambda_d=ppl)
    d = np.linspace(0.9, 1.6, 701) * ppl  # pixels from the spot centre
    # pixel (16, 16) of a spot at (16 - d, 16) sees Psi at offset d along eta_x; likewise along eta_y
    along_x = render(np.stack([CENTER[0] - d, np.full_like(d, CENTER[1])], -1)[:, None, :], kernel, (17, 17))
    along_y = render(np.stack([np.full_like(d, CENTER[0]), CENTER[1] - d], -1)[:, None, :], kernel, (17, 17))
    for profile in (along_x[:, 16, 16], along_y[:, 16, 16]):
        ring = d[np.argmin(profile)] / ppl
        assert abs(ring - 1.2197) <= 2e-3
        assert profile.min() <= 1e-4 * kernel.peak  # dark: zero up to the table's interpolation
    # a central obstruction moves the first dark ring inward (1.12 lambda/D at 0.3)
    obstructed = pupil_kernel(pupil="obstructed", spiders=0, obstruction=0.3, center=CENTER, pixels_per_lambda_d=ppl)
    prof = render(np.stack([CENTER[0] - d, np.full_like(d, CENTER[1])], -1)[:, None, :], obstructed, (17, 17))
    assert 1.0 < d[np.argmin(prof[:, 16, 16])] / ppl < 1.2


def test_zernike_tilt_moves_the_psf():
    """Noll mode 2 (2 rho cos theta, unit rms) of a radians rms is the phase 4 a x over the
    pupil: the PSF moves by 2 a / pi lambda/D along +eta_x, otherwise unchanged (but for the
    pupil's edge samples, whose centres lie beyond the radius where HCIPy cuts the Zernike
    modes: about 1e-3 of the peak)."""
    ppl, a = 2.0, 0.3
    tilted = pupil_kernel(center=CENTER, zernike={2: a}, rtol=1e-5)
    plain = pupil_kernel(center=CENTER, rtol=1e-5)
    shift = 2 * a / np.pi * ppl
    moved = render(np.array([[CENTER[0] + shift, CENTER[1]]]), plain, SHAPE)
    at_rest = render(np.array([CENTER]), tilted, SHAPE)
    assert np.max(np.abs(moved - at_rest)) <= 1.5e-3 * moved.max()
    off = render(np.array([[CENTER[0] + 1.02 * shift, CENTER[1]]]), plain, SHAPE)  # 2 % more: clearly worse
    assert np.max(np.abs(off - at_rest)) > 3 * np.max(np.abs(moved - at_rest))


def test_user_pupil_array_and_field_give_the_named_pupil():
    grid = hcipy.make_pupil_grid(128, 1.0)
    field = hcipy.evaluate_supersampled(hcipy.make_circular_aperture(1.0), grid, 4)
    named = pupil_kernel(center=CENTER, pupil_samples=128, radius=4.0)
    from_field = pupil_kernel(field, center=CENTER, radius=4.0)
    from_array = pupil_kernel(np.asarray(field).reshape(128, 128) * 3.0, center=CENTER, radius=4.0)  # any scale
    a = np.asarray(field)
    for k in (from_field, from_array):
        np.testing.assert_allclose(k.psf / k.psf.sum(), named.psf / named.psf.sum(), rtol=1e-9, atol=1e-15)
        # a user field's light is its |E|^2; a named pupil's its open area (the edge samples' fractions)
        np.testing.assert_allclose(k.flux, named.flux * np.sum(a) / np.sum(a**2), rtol=1e-12)
    # a phase step across half the pupil is not the clear pupil
    stepped = np.asarray(field).reshape(128, 128) * np.where(np.arange(128) < 64, 1.0, 1j)[None, :]
    assert not np.allclose(pupil_kernel(stepped, center=CENTER, radius=4.0).psf, named.psf, atol=1e-3)


@pytest.mark.parametrize("diameter", [8.0, 0.3, 2.0])
def test_a_field_pupil_on_a_grid_not_in_units_of_d_is_refused(diameter):
    """A Field's grid must be in units of the pupil diameter: an 8 m (or 0.3 m) telescope's
    grid in metres would give a PSF 8 (0.3) times too narrow (wide), silently; a unit pupil on
    a grid of twice the diameter would too. Zero padding (a grid wider than the pupil) is fine."""
    grid = hcipy.make_pupil_grid(64, diameter)
    field = hcipy.make_circular_aperture(diameter)(grid)
    with pytest.raises(InvalidValueError, match="units of the pupil diameter") as err:
        pupil_kernel(field, center=CENTER, radius=4.0)
    assert err.value.field == "pupil"
    if diameter == 2.0:  # the same grid holding a unit pupil: in units of D, zero padded
        padded = pupil_kernel(hcipy.make_circular_aperture(1.0)(grid), center=CENTER, radius=4.0)
        assert padded.psf.shape == (65, 65)
    with pytest.raises(InvalidValueError, match="units of the pupil diameter"):
        pupil_image(np.array([CENTER]), (8, 8), pupil=field, center=CENTER)


def test_pupil_image_documents_each_argument():
    """The strict docs build parses Google-style Args one name per entry: every parameter of
    pupil_image has its own entry (a comma-separated group broke mkdocs --strict)."""
    import inspect

    doc = inspect.getdoc(pupil_image)
    args = doc.split("Args:")[1].split("Returns:")[0]
    entries = [line.split(":")[0].strip() for line in args.splitlines() if line.startswith("    ") and
               not line.startswith("        ") and ":" in line]
    assert entries == list(inspect.signature(pupil_image).parameters)


def test_pupil_kernel_is_a_sampled_kernel_for_the_camera_and_env():
    kernel = pupil_kernel(pupil="obstructed", center=(16.0, 16.0), flux=2e6)
    assert isinstance(kernel, SampledKernel)
    assert kernel.oversampling == 4 and kernel.psf.shape == (193, 193)
    camera = Camera(shape=(32, 32), kernel=kernel, mode="integrated")
    env = gym.make("TipTiltMirror-v0", camera=camera, axes=2)
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step(env.action_space.sample())
    assert obs["image"].shape == (32, 32)
    env.close()


def test_still_frames_are_the_camera_s_frames_at_the_offsets():
    kernel = pupil_kernel(center=(16.0, 15.0), flux=2e6)
    camera = Camera(shape=(32, 32), kernel=kernel, mode="integrated", bits=None)
    offsets = np.array([[0.25, 0.0], [0.0, -0.5], [0.3, 0.4]])
    frames = still_frames(camera, offsets, 0.01, np.random.default_rng(1))
    again = still_frames(camera, offsets, 0.01, np.random.default_rng(1))
    np.testing.assert_array_equal(frames, again)  # all noise from the generator
    positions = (np.array([16.0, 15.0]) + offsets)[:, None, :]  # one still "step" of Te per frame
    clean = render(positions, kernel, (32, 32), 0.01, mode="integrated") + camera.background
    noise = np.sqrt(camera.read_noise**2 + clean / camera.gain)
    z = (frames - clean) / noise
    assert abs(float(z.mean())) < 0.05 and 0.9 < float(z.std()) < 1.1
    row = Camera(kernel=pupil_kernel(center=(800.0, 0.0), pixels_per_lambda_d=1.0))
    assert still_frames(row, [[0.1], [0.2]], 0.01, np.random.default_rng(0)).shape == (2, 1, 1600)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"pupil": "square"}, "pupil"),
        ({"pupil": np.ones((8, 9))}, "pupil"),
        ({"pupil": np.zeros((16, 16))}, "pupil"),
        ({"pupil": np.full((16, 16), np.nan)}, "pupil"),
        ({"obstruction": 1.0}, "obstruction"),
        ({"obstruction": -0.1}, "obstruction"),
        ({"spiders": 2.0}, "spiders"),
        ({"spider_width": 1.5}, "spider_width"),
        ({"zernike": {0: 0.1}}, "zernike"),
        ({"zernike": {4.0: 0.1}}, "zernike"),
        ({"zernike": {4: np.inf}}, "zernike[4]"),
        ({"zernike": [(4, 0.1)]}, "zernike"),
        ({"pixels_per_lambda_d": 0.0}, "pixels_per_lambda_d"),
        ({"oversampling": 0}, "oversampling"),
        ({"radius": -1.0}, "radius"),
        ({"radius": 1000.0}, "radius"),
        ({"flux": 0.0}, "flux"),
        ({"pupil_samples": 4}, "pupil_samples"),
    ],
)
def test_bad_arguments_name_the_field(kwargs, field):
    with pytest.raises(ValueError) as err:
        pupil_kernel(**kwargs)
    assert err.value.field == field
    assert field.split("[")[0] in str(err.value)


def test_bad_kinds_are_input_errors():
    with pytest.raises(InvalidInputError):
        pupil_kernel(pupil=None)
    with pytest.raises(InvalidInputError):
        pupil_kernel(pupil=np.ones((16, 16), dtype=bool))
    with pytest.raises(InvalidInputError):
        still_frames("camera", np.zeros((1, 2)), 0.01, np.random.default_rng(0))
    with pytest.raises(InvalidValueError, match="offsets"):
        still_frames(Camera(), np.zeros((2, 3)), 0.01, np.random.default_rng(0))
    with pytest.raises(InvalidInputError, match="rng"):
        still_frames(Camera(), np.zeros((2, 1)), 0.01, 0)
    with pytest.raises(InvalidValueError, match="mode"):
        pupil_image(np.zeros((1, 2)), (4, 4), mode="binned")


def test_without_hcipy_the_error_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "hcipy", None)  # import hcipy now raises ImportError
    with pytest.raises(ImportError, match=r'pip install "blur-env\[optics\]"'):
        pupil_kernel()
    with pytest.raises(ImportError, match=r"optics"):
        pupil_image(np.zeros((1, 2)), (4, 4))


def test_importing_blur_env_and_optics_does_not_import_hcipy():
    code = "import sys, blur_env, blur_env.optics; print('hcipy' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
