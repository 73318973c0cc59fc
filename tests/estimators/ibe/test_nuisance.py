"""The IBE's free kernel nuisance (estimators.ibe: NuisanceSettings, IBE(nuisance=...)): its
settings, the off switch, its estimate and diagnostics, the batch, and worlds whose spot is
brighter or wider than the model's, run as a user runs them."""

from __future__ import annotations

import dataclasses
import functools

import gymnasium as gym
import numpy as np
import pytest

import blur_env  # noqa: F401  (registers the env)
from blur_env import Camera, GaussianKernel, Plant, Timing
from blur_env.errors import InvalidInputError
from estimators import IBE, FastStateObservation
from estimators.core.batch import update_many
from estimators.ibe import NuisanceSettings
from estimators.ibe.problem import NUISANCE_LIMIT, nuisance_kernel, scaled_kernel


# settings ------------------------------------------------------------------------------------
@pytest.mark.parametrize("field, value, error", [
    ("flux_std", 0.0, ValueError), ("width_std", -0.1, ValueError), ("flux_std", 2.0, ValueError),
    ("flux_walk", -1e-3, ValueError), ("width_walk", "small", InvalidInputError),
    ("width_std", float("nan"), ValueError),
])
def test_bad_nuisance_settings_raise_naming_the_field(field, value, error):
    with pytest.raises(error, match=f"NuisanceSettings.{field}"):
        NuisanceSettings(**{field: value})


def test_the_nuisance_switch_and_its_components():
    """On by default; True: the defaults; None / False: off; anything else a clear error. One
    isotropic width on a row sensor or with one axis, sx and sy on a 2-D sensor with two."""
    assert IBE().nuisance == NuisanceSettings() and IBE().nn == 2
    assert IBE(nuisance=True).nuisance == NuisanceSettings()
    assert IBE(nuisance=None).nn == IBE(nuisance=False).nn == 0
    assert IBE(nuisance=None).nuisance is None and IBE(nuisance=None).nuisance_estimate is None
    cam2 = Camera(shape=(64, 64), kernel=GaussianKernel((2.5, 2.0), 20000.0, (32.0, 32.0)))
    assert IBE(camera=cam2, axes=2).nn == 3 and IBE(camera=cam2, axes=1).nn == 2
    with pytest.raises(InvalidInputError, match="nuisance"):
        IBE(nuisance="on")
    mean, cov = IBE(nuisance=NuisanceSettings(flux_std=0.3, width_std=0.05)).nuisance_estimate
    np.testing.assert_array_equal(mean, np.zeros(2))
    np.testing.assert_allclose(cov, np.diag([0.09, 0.0025]))


def test_the_nuisance_kernel_is_the_camera_kernel_scaled():
    """``nu = [log f, log s]``: the peak times f, sigma times s (per axis with three
    components); nu = 0 is the kernel itself; the log scales are clipped to the limit."""
    k = GaussianKernel((15.0, 10.0), 30000.0, (800.0, 3.0))
    assert nuisance_kernel(k, np.zeros(2)) is k
    s = nuisance_kernel(k, [np.log(1.1), np.log(0.9)])
    np.testing.assert_allclose(s.std, 0.9 * k.std)
    assert s.peak == pytest.approx(1.1 * k.peak)
    np.testing.assert_array_equal(s.center, k.center)
    a = nuisance_kernel(k, [0.0, np.log(1.2), np.log(0.8)])
    np.testing.assert_allclose(a.std, [1.2 * 15.0, 0.8 * 10.0])
    wild = nuisance_kernel(k, [10.0, -10.0])
    assert wild.peak == pytest.approx(np.exp(NUISANCE_LIMIT) * k.peak)
    np.testing.assert_allclose(wild.std, np.exp(-NUISANCE_LIMIT) * k.std)


# runs ----------------------------------------------------------------------------------------
STIFF = Plant(A=[[0.0, -3600.0], [1.0, -1.8]], B=[[1.0], [0.0]], C=[[0.0, 900.0]])


def _frames(est: IBE, world: Camera, seed: int, n: int, u_std: float = 20.0):
    rng = np.random.default_rng(seed)
    L, x, out = est.lifted, np.zeros(est.nx), []
    for _ in range(n):
        us = rng.normal(0.0, u_std, (est.timing.frame_steps, est.axes))
        y = L.exposure_outputs(x, us)
        out.append((world.capture(y, est.timing.tf, rng), us, y))
        x = L.next_start(x, us)
    return out


def _world(camera: Camera, flux: float = 1.0, width: float = 1.0) -> Camera:
    return dataclasses.replace(camera, kernel=scaled_kernel(camera.kernel, flux, width))


def test_off_switch_runs_the_exact_kernel_ibe():
    """``nuisance=None`` and ``False`` are one estimator (the same estimates to the bit), with
    the kernel exact: no nuisance in the diagnostics, the camera's own kernel as the estimate
    (the fingerprint holds it to the IBE before the nuisance, bit for bit)."""
    a, b = IBE(nuisance=None), IBE(nuisance=False)
    assert a.model.nb == a.nb and a.kernel_estimate is a.camera.kernel
    for Y, us, _ in _frames(a, _world(a.camera, 1.0, 1.1), 0, 4):
        np.testing.assert_array_equal(a.update(Y, us), b.update(Y, us))
        np.testing.assert_array_equal(a.P_post, b.P_post)
        assert a.diagnostics.nuisance is None and a.diagnostics.nuisance_cov is None


def test_the_first_frame_holds_the_nuisance_and_the_next_ones_free_it():
    """A cold start holds the nuisance at its prior mean (one frame alone cannot tell a wider
    spot from a longer path) and gives it its prior covariance back, the state's covariance
    carrying its uncertainty (the consider covariance: larger than the kernel-exact one);
    the tracked frames move it, and the diagnostics report the estimate with its
    covariance, shrinking."""
    est = IBE()
    data = _frames(est, _world(est.camera, 1.0, 1.1), 1, 6)
    est.update(*data[0][:2])
    exact = IBE(nuisance=None)
    exact.update(*data[0][:2])
    assert np.all(np.diag(est.P_post) > np.diag(exact.P_post))
    mean, cov = est.nuisance_estimate  # the next frame's prior: the prior and one frame's walk
    np.testing.assert_allclose(mean, 0.0, atol=1e-3)
    np.testing.assert_allclose(cov, np.diag(est.nuisance.prior_std(2) ** 2 + est.nuisance.walk_std(2) ** 2),
                               rtol=1e-9)
    for Y, us, _ in data[1:]:
        est.update(Y, us)
    d = est.diagnostics
    mean, cov = est.nuisance_estimate
    np.testing.assert_array_equal(d.nuisance, mean)
    assert d.nuisance_cov.shape == (2, 2) and np.all(np.diag(d.nuisance_cov) < 0.01 * est.nuisance.prior_std(2) ** 2)
    assert mean[1] > 0.02  # moving toward the world's log(1.1) = 0.095
    k = est.kernel_estimate
    np.testing.assert_allclose(k.std, np.exp(mean[1]) * est.camera.kernel.std)
    assert k.peak == pytest.approx(np.exp(mean[0]) * est.camera.kernel.peak)


def test_a_spot_as_modelled_keeps_the_nuisance_at_the_model():
    """On a world whose kernel is the model's, the freed nuisance's estimate stays inside
    ``ANCHOR_SIGMAS`` of zero: it is reported at the model (zero), the state conditioned on
    it, while its variance shrinks (the information accumulates); a 10 % wider world frees
    the width at once, its estimate off zero, while the brightness, as modelled, stays
    anchored at it (per component: free, the brightness would trade with the width)."""
    from estimators.ibe.estimator import ANCHOR_SIGMAS
    est, wide = IBE(), IBE()
    data = _frames(est, est.camera, 2, 8)
    data_wide = _frames(wide, _world(wide.camera, 1.0, 1.1), 2, 8)
    for (Y, us, _), (Yw, usw, _) in zip(data, data_wide):
        est.update(Y, us)
        wide.update(Yw, usw)
    mean, cov = est.nuisance_estimate
    np.testing.assert_array_equal(mean, 0.0)
    assert np.all(np.diag(cov) < 0.01 * est.nuisance.prior_std(2) ** 2)
    assert est._anchor.all()
    m, c = wide.nuisance_estimate
    assert not wide._anchor[1] and m[1] > ANCHOR_SIGMAS * np.sqrt(c[1, 1])
    assert wide._anchor[0] and m[0] == 0.0


def test_the_frame_after_a_cold_start_is_fitted_with_it_the_nuisance_freed():
    """The start-up holds the nuisance on its frame; the next tracked frame refits both frames
    together with it freed (a window of two; the frame alone, under the first's posterior
    linearized in the nuisance, settled this scene at ``[log f, log s] = [-0.031, -0.089]``
    against the truth ``[0, log 0.9 = -0.105]``, and its path 1.2 px off for frames on
    end); then the window is one frame again."""
    est = IBE()
    data = _frames(est, _world(est.camera, 1.0, 0.9), 4, 3)
    est.update(*data[0][:2])
    assert est.diagnostics.extra["horizon"] == 1
    x = est.update(*data[1][:2])
    assert est.diagnostics.extra["horizon"] == 2
    mean, cov = est.nuisance_estimate
    np.testing.assert_allclose(mean, [0.0, np.log(0.9)], atol=0.006)
    err = np.sqrt(np.mean((est.lifted.exposure_outputs(x, data[1][1]) - data[1][2]) ** 2))
    assert err < 0.1, err
    est.update(*data[2][:2])
    assert est.diagnostics.extra["horizon"] == 1 and len(est.tracking.window) == 1


def _paper_row_rms(est: IBE, data) -> float:
    """RMS error (px) of the exposure paths of the estimated x(j, 0) from frame 3 on."""
    est.reset()
    sq = []
    for j, (Y, us, y) in enumerate(data):
        x = est.update(Y, us)
        if j >= 3:
            sq.append(np.mean((est.lifted.exposure_outputs(x, us) - y) ** 2))
    return float(np.sqrt(np.mean(sq)))


@pytest.mark.slow
@pytest.mark.parametrize("flux, width", [(0.9, 1.0), (1.1, 1.0), (1.0, 0.9), (1.0, 1.1)])
def test_a_kernel_ten_percent_off_costs_little_against_the_exact_kernel(flux, width):
    """The paper's row, a world whose spot is 10 % dimmer, brighter, narrower or wider than
    the model: on the same frames (8 seeds x 20 frames, from frame 3 on), the default IBE on
    the nominal camera is within 1.2x the error of the default IBE told the world's kernel
    (medians over seeds; measured 1.01-1.14x; with the anchor all or nothing, the modelled
    component freed with the other, 1.17-1.24x; before the two-frame refit after the
    start-up, 1.21-1.35x and 1.90x for the narrower spot) and at most half
    MomentEKF(order=2)'s (measured about a tenth)."""
    from estimators import MomentEKF
    nominal = IBE()
    world = _world(nominal.camera, flux, width)
    exact, mbe2 = IBE(camera=world), MomentEKF(order=2)
    r = {"nominal": [], "exact": [], "mbe2": []}
    for seed in range(8):
        data = _frames(nominal, world, seed, 20)
        for name, est in (("nominal", nominal), ("exact", exact), ("mbe2", mbe2)):
            r[name].append(_paper_row_rms(est, data))
    m = {k: float(np.median(v)) for k, v in r.items()}
    assert m["nominal"] <= 1.2 * m["exact"] and m["nominal"] <= 0.5 * m["mbe2"], m


@pytest.mark.slow
@pytest.mark.parametrize("flux, width", [(1.0, 1.1), (0.9, 1.0)])
def test_the_nuisance_converges_to_the_truth_on_a_long_run(flux, width):
    """40 frames of a world 10 % wider (or 10 % dimmer) than the model: the estimate of
    ``[log f, log s]`` lands within 0.01 of the truth (a tenth of the prior's width sd)."""
    est = IBE()
    for Y, us, _ in _frames(est, _world(est.camera, flux, width), 3, 40):
        est.update(Y, us)
    mean, _ = est.nuisance_estimate
    np.testing.assert_allclose(mean, [np.log(flux), np.log(width)], atol=0.01)


def test_a_batch_of_ibes_updates_as_each_alone():
    """update_many serves the IBEs' solves in batches (each env its own kernel): the
    estimates and nuisance estimates are each IBE's own updates', to rounding."""
    world = _world(Camera(), 1.05, 1.08)
    single, batch = [IBE() for _ in range(3)], [IBE() for _ in range(3)]
    runs = [_frames(single[0], world, seed, 5) for seed in range(3)]
    for j in range(5):
        want = [e.update(*runs[i][j][:2]) for i, e in enumerate(single)]
        got = update_many(batch, [r[j][0] for r in runs], [r[j][1] for r in runs])
        for w, g, a, b in zip(want, got, single, batch):
            np.testing.assert_allclose(g, w, rtol=1e-7, atol=1e-9)
            np.testing.assert_allclose(b.nuisance_estimate[0], a.nuisance_estimate[0], rtol=1e-6, atol=1e-8)


# a user's path: IBE.from_env on the nominal env, run through FastStateObservation on the world
@functools.cache
def _user_rms(world_flux: float, world_width: float, nuisance: bool, seed: int) -> float:
    """RMS output error (px) of the fast-rate estimate from frame 4 on, 16 frames of a world
    whose spot is ``world_flux`` brighter and ``world_width`` wider than the nominal camera
    the IBE was built from (``IBE.from_env`` of the nominal env), cold started through
    FastStateObservation on the stiff plant."""
    nominal = gym.make("TipTiltMirror-v0", plant=STIFF, max_frames=20)
    est = IBE.from_env(nominal, nuisance=True if nuisance else None)
    world_cam = _world(nominal.unwrapped.camera, world_flux, world_width)
    env = FastStateObservation(gym.make("TipTiltMirror-v0", plant=STIFF, camera=world_cam, max_frames=18), est)
    C = np.asarray(STIFF.C, float).ravel()
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    sq, got = [], 0
    while got < 16:
        obs, _, term, trunc, info = env.step(rng.normal(0.0, 0.05, 1).astype(np.float32))
        got += bool(info["frame_ready"])
        if got >= 4:
            sq.append(float(C @ (np.asarray(obs, float) - np.asarray(info["state"], float))) ** 2)
        if term or trunc:
            break
    return float(np.sqrt(np.mean(sq)))


@pytest.mark.slow
@pytest.mark.parametrize("flux, width", [(1.1, 1.0), (1.0, 1.1)])
def test_a_user_with_a_brighter_or_wider_spot_than_modelled(flux, width):
    """A spot 10 % brighter or 10 % wider than the camera model: the default IBE's error
    (median of three seeds, frames 4 to 16) is within 1.5x its own error on the exact world
    (measured 0.82x brighter, 1.30x wider) and at most half the exact-kernel IBE's on the
    same world (which puts the misfit down to the path; measured 0.12x and 0.18x)."""
    seeds = range(3)
    on = np.median([_user_rms(flux, width, True, s) for s in seeds])
    exact = np.median([_user_rms(1.0, 1.0, True, s) for s in seeds])
    off = np.median([_user_rms(flux, width, False, s) for s in seeds])
    assert on <= 1.5 * exact and on <= 0.5 * off, (on, exact, off)


@pytest.mark.slow
def test_two_axes_on_a_two_d_sensor_estimate_sx_and_sy():
    """2-D sensor, two axes, a spot 10 % wider in x and 10 % narrower in y than modelled: the
    three-component nuisance follows both (their signs right, within 0.03 after 15 frames)
    and the error is within 1.5x of the exact world's."""
    cam = Camera(shape=(64, 64), kernel=GaussianKernel((2.5, 2.0), 20000.0, (32.0, 32.0)))
    kw = dict(plant=[Plant.fsm()] * 2, timing=Timing(frame_steps=100, exposure_steps=40), camera=cam, axes=2)

    def rms(world, keep=None):
        est = IBE(**kw)
        sq = []
        for j, (Y, us, y) in enumerate(_frames(est, world, 5, 15, u_std=3.0)):
            x = est.update(Y, us)
            if j >= 3:
                sq.append(np.mean((est.lifted.exposure_outputs(x, us) - y) ** 2))
        if keep is not None:
            keep.append(est.nuisance_estimate[0])
        return float(np.sqrt(np.mean(sq)))

    nu = []
    wide = dataclasses.replace(cam, kernel=scaled_kernel(cam.kernel, 1.0, (1.1, 0.9)))
    off, exact = rms(wide, nu), rms(cam)
    np.testing.assert_allclose(nu[0], [0.0, np.log(1.1), np.log(0.9)], atol=0.03)
    assert off <= 1.5 * exact, (off, exact)


# the background's cold prior: a clean first frame is not charged for light it does not have
def _paper_scene(read_fraction: float):
    """The paper's scene frame (tests/data) on a read-noise camera at ``read_fraction`` of
    the streak's peak: the clean image, the camera, the truth, the inputs."""
    with np.load("tests/data/paper_scene_frame0.npz") as v:
        x0, us = np.asarray(v["x0"], float), np.asarray(v["inputs"], float)[:, None]
    base = Camera(read_noise=1.0, gain=None, bits=None, background=100.0)
    est = IBE(camera=base)
    clean = base.expected(est.lifted.exposure_outputs(x0, us), est.timing.tf)
    peak = float((clean - base.background).max())
    return clean, dataclasses.replace(base, read_noise=read_fraction * peak), x0, us


def test_a_cold_start_fits_light_under_the_streak_with_the_loose_prior():
    """A clean frame's start-up is fitted under the clean background prior (the background
    at zero); a blob of stray light under the streak leaves that fit unexplained, and the
    start-up fits again with the loose prior about the background's guess, which learns it."""
    clean, cam, x0, us = _paper_scene(0.01)
    noise = np.random.default_rng(1).normal(0.0, cam.read_noise, clean.shape)
    est = IBE(camera=cam)
    start = est._start(clean + noise, us)
    assert start.clean and np.all(start.background[: est.nb] == 0.0)
    blob = blur_env.StrayLight(peak=0.3 * float(clean.max() - 100.0), center=(850.0, 0.0), sigma=100.0)
    Y = clean + blob.image(cam.shape) + noise
    assert not est._start(Y, us).clean
    est.update(Y, us)
    assert est.background_image.max() > 0.5 * blob.peak
    off = IBE(camera=cam, nuisance=None)  # the loose prior alone, as before the self-calibration
    assert not off._start(clean + noise, us).clean


@pytest.mark.slow
@pytest.mark.parametrize("read_fraction", [0.01, 0.05])
def test_a_clean_first_frame_costs_what_a_known_background_costs(read_fraction):
    """Cold starts on one clean frame of the paper's scene, read noise 1 % and 5 % of the
    streak's peak, 200 noise draws (the same for both): the default IBE's single-frame
    efficiency against the known-background Cramer-Rao bound, over the draws that land in
    the truth's basin (within 6 bound sigmas: one frame cannot always tell a path from its
    reversal), is at least 0.8 per state and at least 0.9x that of the IBE told the
    background (``background=None``), with at most 5 % of the draws more out of the basin
    (measured with 200 draws: 0.89 and 1.09 at 1 %, 0.88 and 1.07 at 5 %, 0 and 7 draws
    out; before the self-calibration: 0.45-0.6x at 1 %; at 5 % the fit was biased by 10-40
    sigmas)."""
    from estimators import cramer_rao_bound

    clean, cam, x0, us = _paper_scene(read_fraction)
    noise = np.random.default_rng(7).normal(0.0, cam.read_noise, (200,) + clean.shape)
    eff, out = {}, {}
    for name, kw in (("default", {}), ("known", {"background": None, "nuisance": None})):
        est = IBE(camera=cam, **kw)
        err = []
        for n in noise:
            est.reset()
            err.append(est.update(clean + n, us) - x0)
        bound = np.diag(cramer_rao_bound(est.lifted, cam, x0, us, noise_std=cam.read_noise))
        err = np.array(err)
        basin = np.all(np.abs(err) <= 6.0 * np.sqrt(bound), axis=1)
        eff[name], out[name] = bound / np.mean(np.square(err[basin]), axis=0), int((~basin).sum())
    assert np.all(eff["default"] >= 0.8) and np.all(eff["default"] >= 0.9 * eff["known"]), (eff, out)
    assert out["default"] <= out["known"] + 10, (eff, out)
