"""A sampled PSF from the streaks: the linear model is the renderer's, the table is recovered
within its reported std, identify(kernel="sampled") on Gaussian and diffraction worlds, errors."""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from sysid_worlds import ISSUE_OFFSETS, off_recording, output_error

from blur_env import Camera, GaussianKernel, SampledKernel
from blur_env.config import load_config
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.kernel import spline_integrals
from blur_env.noise import pixel_variance
from blur_env.rendering import render
from estimators import IBE, identify
from estimators.sysid import IdentificationWarning
from estimators.sysid import psf as psf_module
from estimators.sysid.psf import _StreakDesign, identify_sampled, psf_from_streaks, streak_positions


def _table(h: int, w: int, o: int, skew: float = 0.6) -> np.ndarray:
    """A smooth, skewed PSF table (two Gaussians), middle sample at the centre."""
    my, mx = (h - 1) // 2, (w - 1) // 2
    yy, xx = np.mgrid[-my:my + 1, -mx:mx + 1] / o
    return np.exp(-0.5 * (xx**2 / 1.7**2 + yy**2 / 1.5**2)) + skew * np.exp(-0.5 * ((xx - 1.8)**2 + yy**2) / 1.2**2)


def _kernel(T: np.ndarray, o: int, center, peak: float = 30000.0) -> SampledKernel:
    """The SampledKernel that renders the spline through ``T`` times ``peak / max T``."""
    T = T * (peak / T.max())
    ix, _ = spline_integrals(T.shape[1], o)
    iy, _ = spline_integrals(T.shape[0], o)
    h, w = T.shape
    return SampledKernel(psf=T, oversampling=o, flux=float(iy @ T @ ix), center=center,
                         origin=((w - 1) / 2, (h - 1) / 2), rtol=1e-9)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(row=st.booleans(), mode=st.sampled_from(["point", "integrated"]), o=st.integers(1, 4),
       seed=st.integers(0, 2**16), steps=st.integers(1, 12), spread=st.floats(0.0, 6.0))
def test_the_streak_design_is_the_renderer_for_any_table_and_paths(row, mode, o, seed, steps, spread):
    """``Tf X_j vec T`` equals ``render`` of the kernel through ``T`` at the same positions,
    to round-off, whatever the table, the sampling, the paths and the sensor (also paths that
    leave the sensor)."""
    rng = np.random.default_rng(seed)
    shape = (1, 60) if row else (18, 22)
    mx, my = int(rng.integers(2, 10)), 0 if row else int(rng.integers(1, 7))
    T = rng.random((2 * my + 1, 2 * mx + 1)) + 0.1
    anchor = np.array([30.3, 0.0]) if row else np.array([10.6, 8.2])
    d = rng.normal(0.0, spread + 1e-3, (3, steps, 2)) + rng.normal(0.0, 8.0, (3, 1, 2))
    if row:
        d[..., 1] = 0.0
    kernel = _kernel(T, o, tuple(anchor), peak=float(T.max()))
    expected = render(anchor + d, kernel, shape, 0.01, mode=mode)
    model = 0.01 * _StreakDesign(d, anchor, (mx, my), o, mode, shape).model(T)
    assert np.allclose(model, expected, rtol=0.0, atol=1e-11 * max(float(np.abs(expected).max()), 1.0))


@pytest.mark.parametrize("chunk", [1, 5_000, 60_000])
def test_a_small_chunk_bounds_the_design_and_gives_the_same_normal_equations(chunk):
    """Chunks of one frame's box rows (down to one row) or of a few frames: the same ``N``,
    ``b``, coverage and model to round-off, every chunk within the bound where a row fits."""
    rng = np.random.default_rng(4)
    shape, anchor, half, o = (20, 24), np.array([11.3, 9.6]), (4, 3), 2
    d = rng.normal(0.0, 2.0, (5, 7, 2))
    whole = _StreakDesign(d, anchor, half, o, "integrated", shape)
    small = _StreakDesign(d, anchor, half, o, "integrated", shape, chunk=chunk)
    assert len(whole.chunks) == 1 and len(small.chunks) > 1
    n = whole.shape[0] * whole.shape[1]
    row = small.box[0] * n
    for s, r in small.chunks:
        entries = (s.stop - s.start) * (r.stop - r.start) * row
        assert entries <= max(chunk, row), (s, r, entries)  # one row at the least
    w = rng.uniform(0.5, 2.0, (5, *shape)) * (rng.random((5, *shape)) > 0.1)
    D = rng.normal(0.0, 1.0, (5, *shape))
    (N0, b0), (N1, b1) = whole.normal(w, D), small.normal(w, D)
    scale = float(np.abs(N0).max())
    assert np.allclose(N1, N0, rtol=0.0, atol=1e-12 * scale) and np.allclose(b1, b0, rtol=1e-12, atol=1e-12)
    assert np.allclose(small.coverage(w > 0), whole.coverage(w > 0), rtol=1e-12)
    fresh = _StreakDesign(d, anchor, half, o, "integrated", shape, chunk=chunk)  # no normal() before
    assert np.allclose(fresh.coverage(w > 0.9), whole.coverage(w > 0.9), rtol=1e-12)
    T = rng.random(whole.shape)
    assert np.allclose(small.model(T), whole.model(T), rtol=0.0, atol=1e-12)


def test_the_kernel_of_a_gaussian_world_has_its_width_and_light():
    """The default table (8 std plus 2 px each side: mostly dark wings) keeps only the
    samples joined to the core: the kernel's std and flux within a few % of the true
    Gaussian's (the isolated noise samples above the threshold doubled its std)."""
    rng = np.random.default_rng(3)
    truth = GaussianKernel(sigma=1.5, peak=30000.0, center=(16.0, 15.0))
    camera = Camera(shape=(32, 32), kernel=truth, mode="integrated")
    t = np.arange(20) / 20
    amp, phase = rng.uniform(2.0, 6.0, (12, 1, 2)), rng.uniform(0, 2 * np.pi, (12, 1, 2))
    y = amp * np.sin(2 * np.pi * 0.7 * t[None, :, None] + phase)
    fit = psf_from_streaks(camera.capture(y, 2e-3, rng), camera.positions(y), camera, 2e-3)
    assert fit.table.shape == (29, 29)
    assert np.allclose(fit.kernel.std, truth.std, rtol=0.1), (fit.kernel.std, truth.std)  # 1.62, 1.50 (3.1 before)
    assert abs(fit.kernel.flux / truth.flux - 1.0) < 0.02, (fit.kernel.flux, truth.flux)  # +0.75 % (+10 % before)
    assert abs(fit.flux - truth.flux) < 3.0 * fit.flux_std


def _streak_world(shape, mode: str, frames: int = 12, steps: int = 20, seed: int = 0):
    """``(frames, positions, truth kernel, fitting camera, tf)``: a skewed PSF swept along
    sinusoids, the camera's noise (read 5, shot at 4 e-/count, 12-bit); the fitting camera
    has a Gaussian at the truth's centre (the table's anchor)."""
    o = 2
    row = shape[0] == 1
    h, w = (1, 25) if row else (13, 17)
    T = _table(h, w, o)
    center = (40.0, 0.0) if row else (16.0, 15.0)
    truth = _kernel(T[: 1] if row else T, o, center, peak=30000.0)
    rng = np.random.default_rng(seed)
    t = np.arange(steps) / steps
    amp, phase = rng.uniform(2.0, 6.0, (frames, 1, 2)), rng.uniform(0, 2 * np.pi, (frames, 1, 2))
    y = amp * np.sin(2 * np.pi * 0.7 * t[None, :, None] + phase)
    if row:
        y = y[..., :1]
    camera = Camera(shape=shape, kernel=truth, mode=mode)
    tf = 2e-3
    Y = camera.capture(y, tf, rng)
    nominal = dataclasses.replace(camera, kernel=GaussianKernel(sigma=1.8, peak=30000.0, center=center))
    return Y, camera.positions(y), truth, nominal, tf, truth.psf, ((w - 1) / o, max((h - 1) / o, 1.0))


@pytest.mark.parametrize("shape, mode", [((1, 80), "integrated"), ((1, 80), "point"), ((32, 32), "integrated")])
def test_the_table_is_recovered_within_its_reported_std(shape, mode):
    Y, P, truth, nominal, tf, T_true, size = _streak_world(shape, mode)
    fit = psf_from_streaks(Y, P, nominal, tf, oversampling=2, size=size)
    assert fit.table.shape == T_true.shape and fit.oversampling == 2 and fit.frames == len(Y)
    z = (fit.table - T_true) / fit.std
    assert np.mean(np.abs(z) < 3.0) > 0.97, np.abs(z).max()  # a smoothness prior's bias is within the noise
    assert abs(fit.flux - truth.flux) < 3.0 * fit.flux_std + 1e-3 * truth.flux, (fit.flux, truth.flux, fit.flux_std)
    assert abs(fit.chi2 - 1.0) < 0.1, fit.chi2  # the camera's noise model and the table describe the frames
    # the kernel renders the fitted frames: within a fraction of the pixels' noise of the truth's,
    # far below the Gaussian's misfit
    clean = render(P, truth, shape, tf, mode=mode)
    noise = math.sqrt(float(np.mean(pixel_variance(clean + nominal.background, read_noise=nominal.read_noise,
                                                   gain=nominal.gain, bits=nominal.bits))))
    at = fit.kernel.center + (P - nominal.kernel.center)  # the same outputs on a camera carrying the fit
    err = np.sqrt(np.mean((render(at, fit.kernel, shape, tf, mode=mode) - clean) ** 2))
    gauss = np.sqrt(np.mean((render(P, nominal.kernel, shape, tf, mode=mode) - clean) ** 2))
    assert err < 0.5 * noise and err < 0.2 * gauss, (err, noise, gauss)


def test_defaults_unusable_pixels_and_a_nan_frame_are_left_out():
    Y, P, truth, nominal, tf, T_true, size = _streak_world((1, 80), "integrated")
    fit = psf_from_streaks(Y, P, nominal, tf)  # default oversampling and size from the camera's Gaussian
    assert fit.oversampling == 1 and fit.regularization == 1e-4  # a spot of 1.8 px: a sample per pixel
    assert fit.table.shape == (1, 2 * math.ceil(8.0 * 1.8 + 2.0) + 1)
    narrow = dataclasses.replace(nominal, kernel=GaussianKernel(sigma=0.3, peak=30000.0, center=(40.0, 0.0)))
    fit = psf_from_streaks(Y, P, narrow, tf)  # a spot narrower than a pixel: ceil(1 / 0.3) samples per pixel
    assert fit.oversampling == 4 and fit.regularization == 3e-3
    Y2 = Y.copy()
    Y2[3] = np.nan  # a missed frame
    Y2[5, 0, 35:38] = np.inf
    Y2[6, 0, 40] = 4095.0  # at the ADC's full scale: says only "at least"
    P2 = P.copy()
    P2[7, :, 0] = 1e300  # a frame whose spot is far off the sensor sees none of the table
    fit2 = psf_from_streaks(Y2, P2, nominal, tf, oversampling=2, size=size)
    assert np.all(np.isfinite(fit2.table)) and np.all(np.isfinite(fit2.std))
    assert abs(fit2.flux - truth.flux) < 3.0 * fit2.flux_std + 1e-3 * truth.flux


def test_bad_input_names_the_field():
    Y, P, truth, nominal, tf, _, _ = _streak_world((1, 80), "integrated", frames=4)
    cases = [
        (dict(camera="cam"), InvalidInputError, "camera"),
        (dict(frames=Y[:, :, :50]), InvalidValueError, "frames"),
        (dict(positions=P[:3]), InvalidValueError, "positions"),
        (dict(positions=np.where(np.arange(P.shape[1])[None, :, None] == 2, np.nan, P)), InvalidValueError,
         "positions"),
        (dict(tf=0.0), InvalidValueError, "tf"),
        (dict(oversampling=0), InvalidValueError, "oversampling"),
        (dict(size=1e6), InvalidValueError, "size"),
        (dict(regularization=-1.0), InvalidValueError, "regularization"),
        (dict(rtol=1.5), InvalidValueError, "rtol"),
    ]
    base = dict(frames=Y, positions=P, camera=nominal, tf=tf)
    for change, error, field in cases:
        args = dict(base, **change)
        with pytest.raises(error) as info:
            psf_from_streaks(args.pop("frames"), args.pop("positions"), args.pop("camera"), args.pop("tf"), **args)
        assert getattr(info.value, "field", None) == field or field in str(info.value), (change, info.value)
    with pytest.raises(InvalidValueError, match=r"frames must be a stack \(J, H, W\) = \(frames, 1, 80\)") as info:
        psf_from_streaks(Y[0], P, nominal, tf)
    assert info.value.field == "frames"
    with pytest.raises(InvalidInputError) as info:
        psf_from_streaks(np.full(Y.shape, "x"), P, nominal, tf)
    assert info.value.field == "frames"
    # no usable pixel, or paths off the sensor: the streaks' own reasons, not calibrate_psf's
    for frames, positions in ((np.full(Y.shape, np.nan), P), (Y, P + [1e4, 0.0])):
        with pytest.raises(ValueError, match="psf_from_streaks: the streaks do not determine") as info:
            psf_from_streaks(frames, positions, nominal, tf)
        assert "calibrate_psf" not in str(info.value) and "offsets" not in str(info.value)
        assert "off the sensor" in str(info.value) and "raise regularization" in str(info.value)
    with pytest.raises(ValueError, match="psf_from_streaks: .* along these paths") as info:
        psf_from_streaks(np.full(Y.shape, nominal.baseline), P, nominal, tf)  # dark frames: no light
    assert "calibrate_psf" not in str(info.value)
    still = np.broadcast_to(P[:1, :1], P.shape)  # a spot that never moves cannot resolve the pixel
    with pytest.raises(InvalidValueError, match="sub-pixel phases") as info:
        psf_from_streaks(Y, still, nominal, tf, oversampling=2)
    assert info.value.field == "oversampling"
    with pytest.raises(InvalidValueError, match="kernel must be 'scale', 'sampled' or None"):
        identify(off_recording(0, ISSUE_OFFSETS, frames=4)[1], kernel="table")


@pytest.fixture(scope="module")
def gaussian_world():
    """The paper's row setup (Gaussian spot), the nominal model off by the issue's offsets."""
    rec, nominal, truth = off_recording(0, ISSUE_OFFSETS, frames=8)
    with warnings.catch_warnings():
        warnings.simplefilter("error", IdentificationWarning)  # a good fit has no problem to report
        ident = identify(nominal, kernel="sampled")
    return rec, nominal, truth, ident


@pytest.mark.slow
def test_identify_sampled_carries_the_table_and_its_uncertainty(gaussian_world, tmp_path):
    rec, nominal, truth, ident = gaussian_world
    assert isinstance(ident.camera.kernel, SampledKernel) and ident.psf is not None
    assert ident.camera.kernel is ident.psf.kernel and ident.psf.std.shape == ident.psf.table.shape
    assert ident.names == ("axis0.natural_frequency", "axis0.damping", "axis0.gain")  # the table is held
    z = {n: (ident.params[n] - truth[n]) / ident.std[n] for n in ident.names}
    assert max(map(abs, z.values())) < 3.0, z
    assert abs(ident.chi2_dof - 1.0) < 0.05 and ident.problems == ()
    assert ident.rounds_kept in (1, 2) and ident.process_noise is not None  # a kept 2nd round keeps round 1's q
    # the table is the true Gaussian's row at its samples, within 3 of their std (a row sensor,
    # point-sampled: a sample is the PSF's value on the row)
    p, k = ident.psf, ident.psf.kernel
    x = k.center[0] + (np.arange(p.table.shape[1]) - k.resolved_origin[0]) / k.oversampling
    g = rec.camera.kernel
    z = (p.table[0] - g.peak * np.exp(-0.5 * ((x - g.center[0]) / g.std[0]) ** 2)) / p.std[0]
    assert np.mean(np.abs(z) < 3.0) > 0.98, np.abs(z).max()  # measured 99.6 %
    assert abs(p.center[0] - g.center[0]) < 3.0 * p.center_std[0]
    # the paths are the identified model's: its positions render the frames it fitted
    assert streak_positions(ident, rec.inputs).shape == (8, rec.timing.exposure_steps, 2)
    # the TOML writes the table inline, reads back as the same camera, and reports the uncertainty
    path = tmp_path / "model.toml"
    ident.to_toml(path)
    text = path.read_text()
    assert "# kernel: a sampled PSF from the streaks" in text and f"{ident.psf.flux_std:.3g}" in text
    assert 'type = "sampled"' in text and "a given matrix" not in text and f"rounds kept {ident.rounds_kept}" in text
    assert load_config(path)["camera"] == ident.camera


@pytest.mark.slow
def test_identify_sampled_model_is_as_good_as_the_truth_on_a_gaussian_world(gaussian_world):
    rec, nominal, _, ident = gaussian_world
    e_true = output_error(rec, IBE(**rec.model_kwargs()))
    e_ident = output_error(rec, IBE(**ident.model_kwargs()))
    assert e_ident <= 1.5 * e_true, (e_ident, e_true)


@dataclasses.dataclass(frozen=True)
class _FakeIdent:
    """What identify_sampled reads of an Identification (and replaces)."""

    cost: float
    iterations: int
    process_noise: float | None
    Q: np.ndarray
    camera: Camera
    plants: tuple = ()
    x0: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(2))
    psf: object = None
    rounds_kept: int | None = None


@dataclasses.dataclass(frozen=True)
class _FakeRecording:
    frames: np.ndarray
    inputs: np.ndarray
    camera: Camera
    timing: object = dataclasses.field(default_factory=lambda: SimpleNamespace(tf=1e-3))
    plants: tuple = ()


def test_the_rounds_stop_when_the_cost_stops_falling_and_keep_the_first_process_noise(monkeypatch):
    """A scripted fit: the scale fit (cost 500), then refits of cost 100, 99 (kept: lower by
    more than ROUND_RTOL) and 99.5 (not lower: the rounds stop, the 4th is never run). The
    kept second round refits at the first's Q as a matrix (process_noise None from the
    fit): the result reports the first's factor."""
    camera = Camera(shape=(1, 40), kernel=GaussianKernel(sigma=1.5, peak=1000.0, center=(20.0, 0.0)))
    costs = iter([500.0, 100.0, 99.0, 99.5, 50.0])
    calls = []

    def fit(recording, *, frames, kernel, process_noise, x0, max_iter, tol, **options):
        calls.append((kernel, process_noise))
        first = len(calls) <= 2  # the scale fit and the first refit choose q = 0.7
        return _FakeIdent(cost=next(costs), iterations=10, process_noise=0.7 if first else None,
                          Q=np.full((2, 2), float(len(calls))), camera=recording.camera)

    tables = []

    def table(frames, positions, camera, tf):
        tables.append(SimpleNamespace(kernel=dataclasses.replace(camera.kernel, peak=1000.0 + len(tables))))
        return tables[-1]

    monkeypatch.setattr(psf_module, "psf_from_streaks", table)
    monkeypatch.setattr(psf_module, "streak_positions", lambda ident, inputs: np.zeros((3, 4, 2)))
    rec = _FakeRecording(frames=np.zeros((3, 1, 40)), inputs=np.zeros((3, 8, 1)), camera=camera)
    out = identify_sampled(fit, rec, frames=3, rounds=4)
    assert [k for k, _ in calls] == ["scale", None, None, None]
    assert out.cost == 99.0 and out.rounds_kept == 2 and out.psf is tables[1]
    assert out.process_noise == 0.7  # not None ("a given matrix"): the first round's factor
    assert calls[1][1] is None and np.array_equal(calls[2][1], np.full((2, 2), 2.0))  # round 2 at round 1's Q
    assert np.array_equal(calls[3][1], np.full((2, 2), 3.0))
    assert out.iterations == 40  # every fit's, the rejected round's too
    costs = iter([500.0, 100.0])  # the fit's script (read at each call): one round only
    one = identify_sampled(fit, rec, frames=3, rounds=1)
    assert one.rounds_kept == 1 and one.cost == 100.0 and len(calls) == 6


# --- diffraction frames (HCIPy) --------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("pupil, seed", [("circular", 0), ("obstructed", 1), ("aberrated", 2)])
def test_the_acceptance_on_diffraction_frames(pupil, seed, monkeypatch):
    """The default IBE on identify(kernel="sampled")'s model: at most 1.5x its error with the
    true sampled kernel on the same frames and below its error with the lab's Gaussian
    (``calibrate_kernel`` on 8 still frames); benchmarks/identify_psf.py has the table."""
    pytest.importorskip("hcipy")
    monkeypatch.syspath_prepend(str(Path(__file__).resolve().parents[3] / "benchmarks"))
    from identify_psf import output_error as ibe_error
    from identify_psf import scenario

    truth, nominal = scenario(pupil, seed, 20)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)
        ident = identify(nominal, kernel="sampled")
    e_true, e_gauss = ibe_error(truth, truth.model_kwargs()), ibe_error(truth, nominal.model_kwargs())
    e_sampled = ibe_error(truth, ident.model_kwargs())
    assert e_sampled <= 1.5 * e_true, (e_sampled, e_true)
    assert e_sampled < e_gauss, (e_sampled, e_gauss)


@pytest.mark.slow
def test_the_cli_writes_the_sampled_model_and_estimate_reads_it(gaussian_world, tmp_path, capsys):
    from estimators import cli

    _, nominal, _, _ = gaussian_world
    rec_path, model = tmp_path / "nominal.npz", tmp_path / "model.toml"
    nominal.save(rec_path)
    assert cli.main(["identify", str(rec_path), "--kernel", "sampled", "--out", str(model)]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[-1] == f"wrote {model}"
    line = next(t for t in out.splitlines() if t.startswith("sampled PSF "))
    assert " (oversampling 1, " in line and "counts/s, chi2/dof " in line, line
    assert cli.main(["identify", str(rec_path), "--kernel", "sampled", "--out", str(model), "--json"]) == 0
    captured = capsys.readouterr()
    psf = json.loads(captured.out)["psf"]
    assert "sampled PSF " in captured.err and psf["shape"][0] == 1 and psf["oversampling"] == 1
    assert psf["flux_std"] > 0 and len(psf["center"]) == 2 and psf["rounds_kept"] in (1, 2)
    assert f"{psf['flux']:.6g} +- {psf['flux_std']:.3g} counts/s" in captured.err
    assert cli.main(["identify", str(rec_path), "--kernel", "scale", "--out", str(tmp_path / "scale.toml"),
                     "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["psf"] is None
    camera = load_config(model)["camera"]
    assert isinstance(camera.kernel, SampledKernel)
    assert "# kernel: a sampled PSF from the streaks" in model.read_text()
    assert cli.main(["estimate", str(rec_path), "--model", str(model), "--out", str(tmp_path / "est.npz")]) == 0
