"""The IBE on stray light that changes while the camera runs (issue 24), and unit tests of
the background's innovation test (:func:`estimators.ibe.background.light_change`).

The acceptance scenes run as ``changing_light_table.py`` does (its runner is imported):
a cold-started default IBE on arrays, frames of the default camera with
``Camera(stray_light=Changing(...))``, the pooled RMS output error over 6 seeds from frame
6 on against the clean scene's. Tests marked ``xfail`` are not passed yet (strict=False);
their reason gives the figure measured when they were written.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pytest

from blur_env import Camera, Changing, StrayLight
from estimators import IBE, MBE1, MomentEKF
from estimators.ibe.background import SplineBackground, light_change, light_shift, predict_light

sys.path.insert(0, str(Path(__file__).parent))
from changing_light_table import pooled_rms, scene_run  # noqa: E402

SEEDS = range(12)


@pytest.fixture(scope="module")
def clean_rms() -> float:
    return pooled_rms("clean", SEEDS)[0]


ACCEPTANCE = [
    # 12 seeds: 1.81x with the light carried on its motion (4.96x without, 2.6-41x before)
    pytest.param("drift 50 px/frame, sigma 150"),
    pytest.param("edge brightening over 12 frames"),  # 1.60x
    pytest.param("far switching every 3 frames"),  # 1.70x
    # held-out-like: a slow wide drift (1.96x), a dimming (1.79x), a brightening over 24 frames (1.61x)
    pytest.param("drift 10 px/frame, sigma 300"),
    pytest.param("edge dimming over 6 frames"),
    pytest.param("edge brightening over 24 frames"),
]


@pytest.mark.slow
@pytest.mark.parametrize("scene", ACCEPTANCE)
def test_changing_light_within_twice_the_clean_error(scene, clean_rms):
    """The issue's three scenes and three like them: the default IBE within 2x its clean
    error from frame 6 on, 12 seeds."""
    err, fires = pooled_rms(scene, SEEDS)
    assert fires > 0
    assert err <= 2.0 * clean_rms, f"{scene}: {err:.4f} px vs clean {clean_rms:.4f} px (x{err / clean_rms:.2f})"


@pytest.mark.slow
def test_the_old_background_fails_the_moving_scenes(clean_rms):
    """The scenes the test is for fail without it (``background_test=None``, the IBE before)."""
    for scene in ("drift 50 px/frame, sigma 150", "edge brightening over 12 frames"):
        err, fires = pooled_rms(scene, SEEDS, None)
        assert fires == 0 and err > 2.0 * clean_rms, (scene, err, clean_rms)


def test_the_diagnostics_report_the_change():
    """A light switched on near the path: the frame it appears on says so, widened; a frame
    of steady light does not, inflation 1.0."""
    sq, diags = scene_run("near switching every 3 frames", 0, frames=8)
    changed = [d.extra["background_changed"] for d in diags]
    inflation = [d.extra["background_inflation"] for d in diags]
    assert changed[3] and changed[6] and inflation[3] > 1.0, (changed, inflation)
    assert not changed[4] and inflation[4] == 1.0


@pytest.mark.slow
def test_the_drift_fails_without_carrying_the_light(clean_rms, monkeypatch):
    """The drifting reflection with the light's motion not carried (the test's widening
    alone, the IBE of the last session) is over 2x its clean error on these 12 seeds
    (measured 4.96x): the carrying is what meets the bound."""
    import estimators.ibe.estimator as module

    monkeypatch.setattr(module, "predict_light", lambda background, history: None)
    err, _ = pooled_rms("drift 50 px/frame, sigma 150", SEEDS)
    assert err > 2.0 * clean_rms, (err, clean_rms)


def test_a_drifting_light_is_carried_and_reported():
    """On the drifting reflection the background's prior is carried on the light's motion
    from the third changing frame on, and the diagnostics say so; the clean scene never is."""
    _, diags = scene_run("drift 50 px/frame, sigma 150", 2, frames=10)
    carried = [d.extra["background_carried"] for d in diags]
    assert not any(carried[:3]) and sum(carried[3:]) >= 5, carried
    _, clean = scene_run("clean", 2, frames=10)
    assert not any(d.extra["background_carried"] for d in clean)


@pytest.mark.slow
def test_no_alarm_on_static_light_over_200_frames():
    """Static light (far 20 % and a blob on the path) and the clean scene, 4 seeds x 200
    frames: the test, at its false-alarm rate of 1e-6 a frame, never fires (800 frames:
    one alarm or more has a probability of 8e-4)."""
    rng_states = []
    for seed in range(4):
        light = (StrayLight(peak=200.0, center=(0.0, 0.0), sigma=90.0),
                 StrayLight(peak=333.0, center=(850.0, 0.0), sigma=300.0))[seed % 2]
        world = Camera(stray_light=light)
        est = IBE(camera=Camera())
        rng = np.random.default_rng(seed)
        L = est.lifted
        x = np.zeros(est.nx)
        fired = 0
        for _ in range(200):
            us = rng.normal(0.0, 20.0, (est.timing.frame_steps, 1))
            est.update(world.capture(L.exposure_outputs(x, us), est.timing.tf, rng), us)
            fired += bool(est.diagnostics.extra.get("background_changed"))
            fired += bool(est.diagnostics.extra.get("background_carried"))
            x = L.next_start(x, us)
        rng_states.append(fired)
    assert sum(rng_states) == 0, rng_states


# unit tests of the innovation test ----------------------------------------------------------
def _noise_case(rng, bg, P, shift=None, far=None):
    H, W = bg.shape
    sigma = 7.0
    d = np.linalg.cholesky(P) @ rng.normal(size=bg.nb)
    r = bg.image(d) + rng.normal(0.0, sigma, (H, W))
    if shift is not None:
        r = r + shift
    w = np.full((H, W), 1.0 / sigma**2)
    far = np.ones((H, W), dtype=bool) if far is None else far
    info = bg.prior_information(300.0, 30.0)
    return light_change(bg, r, w, far, P, info, 0.05)


def test_the_statistic_is_chi_square_while_the_light_is_steady():
    """Residuals drawn from the steady model (the prior's spread and the noise), part of the
    sensor hidden: the test fires at its false-alarm rate (0.05 over 400 draws: 20 +- 9) and
    T averages its degrees of freedom."""
    bg = SplineBackground((1, 800), 60.0)
    rng = np.random.default_rng(0)
    P = 0.5**2 * np.eye(bg.nb)
    far = np.ones((1, 800), dtype=bool)
    far[0, 300:500] = False
    outs = [_noise_case(rng, bg, P, far=far) for _ in range(400)]
    fires = sum(o.changed for o in outs)
    assert 5 <= fires <= 38, fires
    ratio = np.mean([o.statistic / o.dof for o in outs])
    assert 0.9 <= ratio <= 1.1, ratio
    assert all(not o.changed and not o.extra_variance.any() for o in outs if o.statistic <= o.threshold)


def test_a_step_change_fires_and_widens_where_it_is():
    """A step of 20 counts (3 noise sigmas) over the first quarter of the sensor fires; the
    widening lies over the step (the last coefficients, far from it, get a fraction of it)."""
    bg = SplineBackground((1, 800), 60.0)
    rng = np.random.default_rng(1)
    P = 0.5**2 * np.eye(bg.nb)
    step = np.zeros((1, 800))
    step[0, :200] = 20.0
    out = _noise_case(rng, bg, P, shift=step)
    assert out.changed and out.statistic > 10 * out.threshold
    q = out.extra_variance
    assert np.sqrt(q[:3]).min() > 10.0 and np.sqrt(q[-4:]).max() < 5.0, np.round(np.sqrt(q))


def test_an_outlier_pixel_does_not_fire_under_huber():
    """One hot pixel of 1000 sigmas: under Huber's clip the test stays quiet."""
    bg = SplineBackground((1, 800), 60.0)
    rng = np.random.default_rng(2)
    P = 0.5**2 * np.eye(bg.nb)
    sigma = 7.0
    r = rng.normal(0.0, sigma, (1, 800))
    r[0, 123] += 1000 * sigma
    w = np.full((1, 800), 1.0 / sigma**2)
    out = light_change(bg, r, w, np.ones((1, 800), bool), P, bg.prior_information(300.0, 30.0), 1e-6, 3.0)
    assert not out.changed


def test_a_hidden_region_takes_the_change_seen_about_it():
    """Coefficients under the streak take the largest change seen within half their region's
    width of them: a change far away leaves them alone, one beside them reaches them."""
    from estimators.ibe.background import _extend_hidden

    seen = np.ones((1, 30), dtype=bool)
    seen[0, 12:18] = False  # six hidden coefficients: the reach is three
    far = np.zeros((1, 30))
    far[0, :6] = 900.0
    assert np.all(_extend_hidden(far, seen)[0, 12:18] == 0.0)
    near = far.copy()
    near[0, 20] = 9.0  # three steps from the region's last coefficient
    out = _extend_hidden(near, seen)
    assert np.all(out[0, 12:18] == 9.0) and np.array_equal(out[seen], near[seen])
    assert np.array_equal(_extend_hidden(far, np.ones_like(seen)), far)


def _spline(bg, image):
    return np.linalg.solve(bg.gram_unit, bg.project(image))


@pytest.mark.parametrize("shape, shift", [((1, 800), (0.0, 37.3)), ((1, 800), (0.0, -90.0)),
                                          ((64, 80), (-4.6, 7.2)), ((64, 80), (9.0, -3.5))])
def test_the_light_shift_is_the_displacement(shape, shift):
    """A Gaussian light moved by ``shift``: the cross-correlation's peak finds it to a tenth
    of a pixel (on a row, y is 0)."""
    H, W = shape
    yy, xx = np.mgrid[:H, :W].astype(float)
    blob = lambda cy, cx: 300.0 * np.exp(-0.5 * ((yy - cy) ** 2 + (xx - cx) ** 2) / (0.1 * W) ** 2)  # noqa: E731
    cy, cx = (0.0 if H == 1 else H / 2), W / 2
    found = light_shift(blob(cy, cx), blob(cy + shift[0], cx + shift[1]))
    np.testing.assert_allclose(found, shift, atol=0.1)


def test_the_forecast_carries_a_drift_and_a_ramp():
    """A light drifting at a constant velocity and one brightening linearly: the forecast
    from three frames misses the fourth by under 5 % of the frame's change, its standard
    deviation under 10 % of it; a light switched on (nothing, then on, on) gets no forecast."""
    bg = SplineBackground((1, 1600), 60.0)
    x = np.arange(1600.0)[None]
    for frames in ([333 * np.exp(-0.5 * ((x - 400 - 50 * j) / 150) ** 2) for j in range(4)],
                   [333 * j / 12 * np.exp(-0.5 * (x / 350) ** 2) for j in range(1, 5)]):
        cs = [_spline(bg, f) for f in frames]
        out = predict_light(bg, tuple(cs[:3]))
        change = np.abs(bg.image(cs[3]) - bg.image(cs[2])).max()
        assert out is not None and np.abs(bg.image(out.mean) - bg.image(cs[3])).max() < 0.05 * change
        assert np.sqrt(out.extra_variance.max()) < 0.1 * change
    on = _spline(bg, 200 * np.exp(-0.5 * (x / 90) ** 2))
    assert predict_light(bg, (0 * on, on, on)) is None


def test_nothing_seen_never_fires():
    bg = SplineBackground((1, 200), 60.0)
    out = light_change(bg, np.ones((1, 200)), np.ones((1, 200)), np.zeros((1, 200), bool), np.eye(bg.nb),
                       np.eye(bg.nb), 0.5)
    assert not out.changed and out.dof == 0


# the estimators refuse changing light as known background -----------------------------------
@pytest.mark.parametrize("cls", [IBE, MBE1, MomentEKF])
def test_estimators_refuse_light_that_changes_as_known(cls):
    cam = Camera(stray_light=Changing(StrayLight(peak=100.0, center=(0.0, 0.0), sigma=90.0), velocity=(5.0, 0.0)))
    with pytest.raises(ValueError, match="camera.stray_light") as info:
        cls(camera=cam)
    assert info.value.field == "camera.stray_light"
    cls(camera=dataclasses.replace(cam, stray_light=None))  # without it: fine


@pytest.mark.parametrize("value", [0.0, 1.0, -1e-3, 2.0])
def test_background_test_is_a_rate(value):
    with pytest.raises(ValueError, match="background_test"):
        IBE(background_test=value)


def _two_axis_rms(background_test, seeds=(0, 1), frames=10) -> float:
    """A 96 x 96 sensor, two axes, a compact light (5 kernel widths) beside the path
    switched on and off every 3 frames: the RMS exposed-path error from frame 4 on."""
    from blur_env import GaussianKernel
    from blur_env.stray import Switching

    kernel = GaussianKernel((2.5, 3.0), 30000.0, (48, 48))
    light = Changing(StrayLight(peak=300.0, center=(40.0, 48.0), sigma=15.0), profile=Switching(period=6.0))
    world = Camera(shape=(96, 96), kernel=kernel, stray_light=light)
    err = []
    for seed in seeds:
        est = IBE(camera=Camera(shape=(96, 96), kernel=kernel), axes=2, background_test=background_test)
        rng = np.random.default_rng(seed)
        L, x = est.lifted, np.zeros(est.nx)
        for j in range(frames):
            us = rng.normal(0.0, 10.0, (est.timing.frame_steps, 2))
            xe = est.update(world.capture(L.exposure_outputs(x, us), est.timing.tf, rng, frame=j), us)
            if j >= 4:
                err.append(np.mean((L.exposure_outputs(xe, us) - L.exposure_outputs(x, us)) ** 2))
            x = L.next_start(x, us)
    return float(np.sqrt(np.mean(err)))


@pytest.mark.slow
def test_a_light_switched_beside_the_path_on_a_2d_sensor():
    """The light switched on again beside the path draws the steady fit to it (its streak's
    margin would hide it): the test on the prior's far pixels still sees it. Within 0.1 px
    (measured 0.02-0.05 per frame; the clean scene's 0.016); without the test over 0.5 px."""
    assert _two_axis_rms(1e-6) < 0.1
    assert _two_axis_rms(None) > 0.5


def test_batched_updates_follow_the_light_as_single_ones():
    """update_many serves the test's refit (two solves at once) as the single updates do:
    the same estimates up to rounding, the test firing."""
    from estimators.core.batch import update_many

    world = Camera(stray_light=Changing(StrayLight(peak=333.0, center=(400.0, 0.0), sigma=150.0),
                                        velocity=(50.0, 0.0)))
    batched, single = [IBE() for _ in range(3)], [IBE() for _ in range(3)]
    for e in batched + single:
        e.reset(x0=np.zeros(e.nx))
    rngs = [np.random.default_rng(s) for s in range(3)]
    L = batched[0].lifted
    xs = [np.zeros(batched[0].nx) for _ in range(3)]
    fired = 0
    for j in range(6):
        Ys, Us = [], []
        for i in range(3):
            us = rngs[i].normal(0.0, 20.0, (400, 1))
            Ys.append(world.capture(L.exposure_outputs(xs[i], us), 1e-3, rngs[i], frame=j))
            Us.append(us)
            xs[i] = L.next_start(xs[i], us)
        out = update_many(batched, Ys, Us)
        for i in range(3):
            np.testing.assert_allclose(out[i], single[i].update(Ys[i], Us[i]), rtol=1e-9, atol=1e-9)
            fired += bool(batched[i].diagnostics.extra["background_changed"])
    assert fired > 0


def test_take_over_while_the_light_is_carried_goes_on_bit_for_bit():
    """An IBE that takes over mid-drift, while the background is carried on the light's
    motion, goes on bit for bit as the one it took over from (the forecast's history, its
    alarm and the carried flag are part of :attr:`IBE.CARRIED`)."""
    world = Camera(stray_light=Changing(StrayLight(peak=333.0, center=(400.0, 0.0), sigma=150.0),
                                        velocity=(50.0, 0.0)))
    a, ref = IBE(), IBE()
    for e in (a, ref):
        e.reset(x0=np.zeros(e.nx))
    rng, L = np.random.default_rng(3), a.lifted
    x, frames = np.zeros(a.nx), []
    for j in range(12):
        us = rng.normal(0.0, 20.0, (400, 1))
        frames.append((world.capture(L.exposure_outputs(x, us), 1e-3, rng, frame=j), us))
        x = L.next_start(x, us)
    handed = None
    for j, (Y, us) in enumerate(frames):
        expected = ref.update(Y, us)
        if handed is None and j >= 4 and ref.diagnostics.extra["background_carried"]:
            a.update(Y, us)
            handed = IBE()
            handed.take_over(a)
            continue
        got = (handed or a).update(Y, us)
        np.testing.assert_array_equal(got, expected)
        if handed is not None:
            assert handed.diagnostics.extra["background_carried"] == ref.diagnostics.extra["background_carried"]
    assert handed is not None, "the light was never carried"
