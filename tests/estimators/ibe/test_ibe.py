"""IBE: deadbeat on ideal frames, efficiency against the Cramer-Rao bound, stray light, start-up."""

from __future__ import annotations

import numpy as np
import pytest

from blur_env import Camera, GaussianKernel, Plant, StrayLight, Timing
from estimators import IBE, MBE1, MomentEKF, cramer_rao_bound, fast_trajectory, lift


def ideal(shape=(1, 1600), kernel=None):
    return Camera(shape=shape, kernel=kernel or GaussianKernel(), read_noise=0.0, gain=None,
                  background=0.0, bits=None)


@pytest.fixture(scope="module")
def vec(paper_vector):
    """The test vector of tests/data/README.md (one frame of the paper's scene)."""
    return paper_vector


def test_reproduces_vector_solution(vec):
    cam = ideal(kernel=GaussianKernel(float(vec["sigma"]), float(vec["peak"]), vec["center"]))
    est = IBE(camera=cam, horizon=1)
    est.reset(x0=vec["ibe_guess"])
    x = est.update(vec["image"], vec["inputs"][:, None])
    np.testing.assert_allclose(x, vec["ibe_solution"], rtol=1e-8)
    assert est.diagnostics.converged and est.diagnostics.iterations <= 12


@pytest.mark.parametrize("seed", range(6))
def test_deadbeat_within_50_percent_prior(seed):
    rng = np.random.default_rng(seed)
    est = IBE(camera=ideal(), horizon=1)
    x_true = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-0.3, 0.3)])
    us = rng.normal(0, 30, size=(400, 1))
    y = est.lifted.exposure_outputs(x_true, us)
    img = est.camera.expected(y, est.timing.tf)
    est.reset(x0=x_true * (1 + rng.uniform(-0.5, 0.5, size=2)))
    x = est.update(img, us)
    assert np.linalg.norm(x - x_true) <= 1e-8 * np.linalg.norm(x_true)


def test_deadbeat_two_axes_third_order():
    lag = Plant(A=[[0, -400, 0], [1, -0.6, 0], [0, 50, -50]], B=[1, 0, 0], C=[[0, 0, 900]])
    cam = ideal((64, 64), GaussianKernel((2.5, 2.0), 20000.0, (32, 30)))
    est = IBE(plant=lag, camera=cam, axes=2, timing=Timing(frame_steps=100, exposure_steps=40))
    rng = np.random.default_rng(0)
    x_true = rng.normal(0, [0.3, 0.01, 0.01, 0.3, 0.01, 0.01])
    us = rng.normal(0, 5, size=(100, 2))
    img = cam.expected(est.lifted.exposure_outputs(x_true, us), est.timing.tf)
    est.reset(x0=x_true * 1.3)
    x = est.update(img, us)
    assert np.linalg.norm(x - x_true) <= 1e-8 * np.linalg.norm(x_true)


def test_crlb_reproduces_vector(vec):
    cam = ideal(kernel=GaussianKernel(float(vec["sigma"]), float(vec["peak"]), vec["center"]))
    L = lift(Plant.fsm(), Timing())
    bound = cramer_rao_bound(L, cam, vec["x0"], vec["inputs"][:, None],
                             noise_std=float(vec["read_noise"]))
    np.testing.assert_allclose(bound, vec["crlb"], rtol=1e-6)


def test_error_covariance_near_cramer_rao_bound(vec):
    """Read noise only: IBE is the ML estimator, its error covariance sits on the bound."""
    sigma = float(vec["read_noise"])
    cam = Camera(kernel=GaussianKernel(float(vec["sigma"]), float(vec["peak"]), vec["center"]),
                 read_noise=sigma, gain=None, background=0.0, bits=None)
    # the paper's IBE, its kernel exact (nuisance=None: with the free nuisance held on a
    # frame after a reset, the reported covariance also carries the kernel's prior
    # uncertainty, the consider covariance, far above this bound)
    est = IBE(camera=cam, horizon=1, background=None, use_prior=False, nuisance=None)
    us = vec["inputs"][:, None]
    clean = vec["image"]
    rng = np.random.default_rng(7)
    errors = []
    for _ in range(500):
        est.reset(x0=vec["x0"])
        errors.append(est.update(clean + rng.normal(0, sigma, clean.shape), us) - vec["x0"])
    cov = np.cov(np.array(errors).T)
    bound = vec["crlb"]
    # the covariance the estimator reports is the bound at its solution
    np.testing.assert_allclose(est.P, bound, rtol=0.05)
    ratio = np.diag(cov) / np.diag(bound)
    assert np.all(np.abs(ratio - 1) < 0.2), ratio


def _run_frames(est, cam, x0, frames, rng, stray=None):
    L = est.lifted
    us = np.zeros((est.timing.frame_steps, 1))
    x = x0.copy()
    errs = []
    for _ in range(frames):
        img = cam.capture(L.exposure_outputs(x, us), est.timing.tf, rng)
        if stray is not None:
            img = img + stray
        errs.append(np.linalg.norm(est.update(img, us) - x) / np.linalg.norm(x0))
        x = L.next_start(x, us)
    return np.array(errs)


def test_stray_light_away_from_the_streak_leaves_ibe_unchanged():
    cam = Camera()
    x0 = np.array([1.2, 0.25])
    stray = StrayLight(peak=500.0, center=(0.0, 0.0), sigma=100.0).image(cam.shape)
    est = IBE(camera=cam)
    est.reset(x0=x0 * 0.8)
    clean = _run_frames(est, cam, x0, 12, np.random.default_rng(3))
    est.reset(x0=x0 * 0.8)
    dirty = _run_frames(est, cam, x0, 12, np.random.default_rng(3), stray)
    assert abs(dirty[2:].mean() / clean[2:].mean() - 1) < 0.1


def test_stray_light_away_from_the_streak_degrades_moment_estimators():
    """Fig. 12-14: a dim source at eta_x = 0 biases the moments, not the IBE."""
    cam = Camera()
    x0 = np.array([1.2, 0.25])
    stray = StrayLight(peak=50.0, center=(0.0, 0.0), sigma=100.0).image(cam.shape)
    for make in (lambda: MBE1(camera=cam), lambda: MomentEKF(camera=cam, order=2)):
        clean_est, dirty_est = make(), make()
        clean_est.reset(x0=x0 * 0.8)
        dirty_est.reset(x0=x0 * 0.8)
        clean = _run_frames(clean_est, cam, x0, 12, np.random.default_rng(3))
        dirty = _run_frames(dirty_est, cam, x0, 12, np.random.default_rng(3), stray)
        assert dirty[2:].mean() > 1.5 * clean[2:].mean(), (type(clean_est).__name__, clean, dirty)


def test_background_term_handles_overlapping_stray_light():
    cam = Camera()
    x0 = np.array([1.2, 0.25])
    stray = StrayLight(peak=500.0, center=(0.0, 0.0), sigma=850.0).image(cam.shape)
    plain, robust = IBE(camera=cam, background=None), IBE(camera=cam)  # the spline background by default
    for est in (plain, robust):
        est.reset(x0=x0 * 0.8)
    e_plain = _run_frames(plain, cam, x0, 8, np.random.default_rng(5), stray)
    e_bg = _run_frames(robust, cam, x0, 8, np.random.default_rng(5), stray)
    assert e_bg[2:].mean() < 0.5 * e_plain[2:].mean()
@pytest.mark.slow


def test_cold_start_within_one_percent_by_the_third_frame():
    """Default reset distribution, no prior: e_i(2) of eq. 33 <= 1 % for >= 99 % of starts.

    The default estimator also learns an unknown background, which a single frame pins down
    only where the streak is not: a third frame (e_i(2)) is where it reaches 1 %.
    """
    import gymnasium as gym

    env = gym.make("TipTiltMirror-v0").unwrapped
    est = IBE.from_env(env)
    L, cam, tf = est.lifted, env.camera, env.timing.tf
    us = np.zeros((env.timing.frame_steps, 1))
    rng = np.random.default_rng(1)
    trials, ok = 120, 0
    for seed in range(trials):
        _, info = env.reset(seed=seed)
        x = x0 = info["state"]
        est.reset()
        for j in range(3):
            xe = est.update(cam.capture(L.exposure_outputs(x, us), tf, rng), us)
            # a first-frame fit may leave the sensor (2 of these 120 starts), never unflagged
            on = cam.on_sensor(L.exposure_outputs(xe, us)).all()
            assert on or (j == 0 and not est.diagnostics.converged)
            x_last, x = x, L.next_start(x, us)
        e = np.linalg.norm(fast_trajectory(L, x_last, us) - est.trajectory(), axis=0)
        e /= np.linalg.norm(fast_trajectory(L, x0, us), axis=0)
        ok += bool(np.all(e <= 0.01))
    assert ok >= 0.99 * trials


def test_time_reversal_resolved_by_second_frame(vec):
    """The mirrored state fits one frame almost as well; the second frame rejects it."""
    cam = Camera()
    est = IBE(camera=cam)
    us = np.zeros((400, 1))
    x0 = vec["x0"]
    rng = np.random.default_rng(0)
    est.reset()
    x = x0
    for _ in range(2):
        est.update(cam.capture(est.lifted.exposure_outputs(x, us), 1e-3, rng), us)
        x_last, x = x, est.lifted.next_start(x, us)
    assert np.linalg.norm(est.x_post - x_last) < 0.01 * np.linalg.norm(x_last)


def test_no_spot_frame_keeps_prior_and_flags():
    cam = Camera()
    est = IBE(camera=cam)
    est.reset(x0=[1.0, 0.2])
    prior = est.x_prior.copy()
    x = est.update(np.full(cam.shape, cam.background), np.zeros((400, 1)))
    np.testing.assert_array_equal(x, prior)
    assert est.diagnostics.skipped and "no spot" in est.diagnostics.reason


def test_nan_and_saturated_pixels_are_excluded(vec):
    cam = Camera(read_noise=0.0, gain=None, background=0.0, bits=10)
    est = IBE(camera=cam, horizon=1)
    us = vec["inputs"][:, None]
    img = np.minimum(np.rint(cam.expected(est.lifted.exposure_outputs(vec["x0"], us), 1e-3)),
                     cam.saturation)
    assert (img == cam.saturation).sum() > 0  # the streak peak saturates a 10-bit ADC
    img[0, 700:705] = np.nan
    est.reset(x0=vec["x0"] * 1.1)
    x = est.update(img, us)
    assert np.all(np.isfinite(x))
    assert np.linalg.norm(x - vec["x0"]) < 1e-3 * np.linalg.norm(vec["x0"])


@pytest.mark.parametrize(
    "kwargs",
    [{"horizon": 0}, {"weighting": "cauchy"}, {"loss": "l1"}, {"huber_delta": -1.0},
     {"background": "poly"}, {"background_spacing": -1.0}, {"background_drift": -1.0},
     {"solver": {"max_iter": 0}}, {"startup": 4}],
)
def test_bad_options_raise(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        IBE(**kwargs)


def test_the_weighting_has_no_alias():
    """``weighting="poisson"`` (once the camera's weights under another name) is refused,
    naming the value and the accepted ones."""
    with pytest.raises(ValueError, match="weighting must be 'camera' or 'uniform', got 'poisson'"):
        IBE(weighting="poisson")


@pytest.mark.parametrize("old, value", [("max_iter", 2), ("xtol", 0.5), ("ftol", 0.5), ("stat_tol", 0.5),
                                        ("hypotheses", 2), ("candidates", 2)])
def test_the_tuned_internals_are_settings_objects(old, value):
    """The solver's and the start-up's numbers moved into their settings objects: the old flat
    keyword is an unknown argument, and the settings object takes it."""
    from estimators.ibe import GaussNewtonSettings, StartupSettings

    with pytest.raises(TypeError, match=old):
        IBE(**{old: value})
    if old in ("hypotheses", "candidates"):
        est = IBE(startup=StartupSettings(**{old: value}))
        assert getattr(est.startup, old) == value and est.solver == GaussNewtonSettings()
    else:
        est = IBE(solver=GaussNewtonSettings(**{old: value}))
        assert getattr(est.solver, old) == value and est.model.solver is est.solver
        assert est.startup == StartupSettings()


def test_bad_update_input_raises():
    est = IBE()
    est.reset(x0=[0.0, 0.0])
    with pytest.raises(ValueError, match="image"):
        est.update(np.zeros((1, 10)), np.zeros((400, 1)))
    with pytest.raises(TypeError, match="image"):
        est.update(np.zeros((1, 1600), dtype=complex), np.zeros((400, 1)))
    with pytest.raises(ValueError, match="inputs"):
        est.update(np.zeros((1, 1600)), np.full((400, 1), np.nan))
    with pytest.raises(ValueError, match="inputs"):
        est.update(np.zeros((1, 1600)), np.zeros((100, 1)))
    with pytest.raises(ValueError, match="x0"):
        est.reset(x0=[np.nan, 0.0])


def test_robust_options_run_on_noisy_frames(vec):
    cam = Camera()
    us = vec["inputs"][:, None]
    rng = np.random.default_rng(2)
    img = cam.capture(lift(Plant.fsm(), Timing()).exposure_outputs(vec["x0"], us), 1e-3, rng)
    for est in (IBE(camera=cam, weighting="camera"), IBE(camera=cam, loss="huber")):
        est.reset(x0=vec["x0"] * 0.7)
        x = est.update(img, us)
        assert np.linalg.norm(x - vec["x0"]) < 0.02 * np.linalg.norm(vec["x0"])


def test_moving_horizon_lowers_the_error_under_noise():
    """More frames in the cost average more noise away (the paper's future-work MHE)."""
    cam = Camera()
    x0 = np.array([1.2, 0.25])
    errs = {}
    for horizon in (1, 3):
        est = IBE(camera=cam, horizon=horizon)
        est.reset(x0=x0 * 0.9)
        errs[horizon] = _run_frames(est, cam, x0, 16, np.random.default_rng(9))[4:].mean()
        assert est.diagnostics.extra["horizon"] == horizon
    assert errs[3] < 0.8 * errs[1]


def test_moving_horizon_is_deadbeat_on_ideal_frames(vec):
    est = IBE(camera=ideal(), horizon=3)
    us = vec["inputs"][:, None]
    x = vec["x0"]
    est.reset(x0=x * 1.3)
    for _ in range(4):
        img = est.camera.expected(est.lifted.exposure_outputs(x, us), 1e-3)
        post = est.update(img, us)
        assert np.linalg.norm(post - x) <= 1e-8 * np.linalg.norm(x)
        x = est.lifted.next_start(x, us)


def test_cold_start_two_axes():
    """Tip and tilt: per-axis candidates from the marginal profiles, joined on the 2-D frame."""
    import gymnasium as gym

    cam = Camera(shape=(128, 128), kernel=GaussianKernel(3.0, 30000.0, (64, 64)))
    env = gym.make("TipTiltMirror-v0", axes=2, camera=cam).unwrapped
    est = IBE.from_env(env)
    L = est.lifted
    us = np.zeros((400, 2))
    rng = np.random.default_rng(1)
    for seed in range(8):
        _, info = env.reset(seed=seed)
        x = x0 = info["state"]
        est.reset()
        for _ in range(5):  # the 2-D background is learned over a few frames too
            est.update(cam.capture(L.exposure_outputs(x, us), 1e-3, rng), us)
            x_last, x = x, L.next_start(x, us)
        e = np.linalg.norm(fast_trajectory(L, x_last, us) - est.trajectory(), axis=0)
        assert np.all(e <= 0.01 * np.linalg.norm(fast_trajectory(L, x0, us), axis=0)), seed


def test_online_updates_converge_in_a_few_iterations():
    """Warm starts from the last frame: no zig-zag to max_iter in curved cost valleys."""
    cam = Camera()
    est = IBE(camera=cam)
    L = est.lifted
    rng = np.random.default_rng(4)
    x = np.array([1.2, 0.25])
    est.reset()
    iterations = []
    for _ in range(40):
        us = rng.normal(0, 20, (400, 1))
        est.update(cam.capture(L.exposure_outputs(x, us), 1e-3, rng), us)
        iterations.append(est.diagnostics.iterations)
        assert est.diagnostics.converged
        x = L.next_start(x, us)
    assert max(iterations[2:]) <= 6, iterations


def _frames(est, n, seed, u_std=30.0):
    rng = np.random.default_rng(seed)
    L, x, out = est.lifted, np.zeros(est.nx), []
    for _ in range(n):
        us = rng.normal(0, u_std, (est.timing.frame_steps, est.axes))
        out.append((est.camera.capture(L.exposure_outputs(x, us), est.timing.tf, rng), us, x.copy()))
        x = L.next_start(x, us)
    return out


@pytest.mark.parametrize("horizon", [1, 3])
def test_contest_reports_the_newest_frame_state(horizon):
    """A compact flash the model lacks on two frames opens a contest; whatever the horizon, the
    estimate reported is x(j, 0) of the newest frame (not of the window's first). The kernel
    is exact (``nuisance=None``): the 0.2 px bound on every frame is an exact kernel's (a
    free nuisance costs up to 0.26 px on the first free frame, before it is learnt)."""
    # the background's innovation test off: it would take the flash for light that changed
    # (issue 24), and no contest would open
    est = IBE(horizon=horizon, nuisance=None, background_test=None)
    data = _frames(est, 10, seed=1)
    blob = StrayLight(peak=3000.0, center=(200.0, 0.0), sigma=15.0).image(est.camera.shape)
    est.reset(x0=np.zeros(est.nx))
    contested = False
    for j, (Y, us, x) in enumerate(data):
        if j in (5, 6):
            Y = np.minimum(Y + blob, est.camera.saturation)
        xe = est.update(Y, us)
        contested |= bool(est.diagnostics.extra.get("contest"))
        L = est.lifted
        path_error = np.abs(L.exposure_outputs(xe, us) - L.exposure_outputs(x, us)).max()
        assert path_error < 0.2, (j, path_error)  # px, against a 15 px spot
    assert contested


def test_covariance_after_a_frame_without_a_spot_is_the_prior():
    est = IBE()
    data = _frames(est, 6, seed=2)
    est.reset(x0=np.zeros(est.nx))
    for j, (Y, us, _) in enumerate(data):
        est.update(np.full(est.camera.shape, est.camera.background) if j == 4 else Y, us)
        if j == 4:
            assert est.diagnostics.skipped
            np.testing.assert_array_equal(est.P, est.P_post)
            assert np.all(np.isfinite(est.P_post)) and np.all(np.diag(est.P_post) > 0)


def test_cold_start_fit_reaches_the_minimum_near_the_truth():
    """Without a background model the start-up's coarse refinements still step (they stop
    near a minimum, not at the candidate): the first-frame fit is as good as a fit started
    at the truth. (With the background, one frame can leave a nearby minimum that trades
    light with the background: the second frame decides, see the cold-start tests.)"""
    background = None
    bad = 0
    for seed in range(12):
        est = IBE(background=background)
        rng = np.random.default_rng(100 + seed)
        x = np.linalg.cholesky(est.default_P0()) @ rng.normal(size=est.nx)  # the prior's spread
        us = np.zeros((est.timing.frame_steps, 1))
        Y = est.camera.capture(est.lifted.exposure_outputs(x, us), est.timing.tf, rng)
        est.reset()
        est.update(Y, us)
        got = est.diagnostics.cost
        ref = IBE(background=background)
        ref.reset(x0=x)
        ref.update(Y, us)
        bad += got > ref.diagnostics.cost + 20.0
    assert bad <= 1, bad


def test_start_up_uses_the_sampled_kernel_variance(monkeypatch):
    """The start-up's region moments take the kernel's variance as the camera samples it
    (``blur_env.moments.kernel_moment_function`` about the centre: ``sigma^2 + 1/12`` for
    integrating pixels; a 2-D sensor's plane moments, ``row=None``), the second moment
    along each axis."""
    import estimators.ibe.startup as ibe
    from blur_env.kernel import sampled_central_moment
    from blur_env.moments import kernel_moment_function

    calls = []

    def spy(kernel, mode="point", about="origin", row=None):
        f = kernel_moment_function(kernel, mode, about, row=row)

        def moment(r, s):
            calls.append((r, s, mode, about, row))
            return f(r, s)

        return moment

    monkeypatch.setattr(ibe, "kernel_moment_function", spy)
    k = GaussianKernel((2.0, 3.0), 20000.0, (32.0, 30.0))
    cam = Camera(shape=(64, 64), kernel=k, mode="integrated")
    est = IBE(camera=cam, axes=2, timing=Timing(frame_steps=100, exposure_steps=40))
    us = np.random.default_rng(0).normal(0, 5, size=(100, 2))
    est.update(cam.expected(est.lifted.exposure_outputs(np.array([0.2, 0.0, -0.1, 0.0]), us), est.timing.tf), us)
    assert set(calls) == {(2, 0, "integrated", "center", None), (0, 2, "integrated", "center", None)}
    assert sampled_central_moment(k, 2, 0, "integrated") == pytest.approx(4.0 + 1.0 / 12.0, rel=1e-12)
    assert sampled_central_moment(k, 0, 2, "point") == pytest.approx(9.0, rel=1e-12)


class _Marked(IBE):
    """Runs the IBE's own start-up and correction through the generator hooks, marking both."""

    def _start_steps(self, Y, us):
        start = yield from super()._start_steps(Y, us)
        self.starts = getattr(self, "starts", 0) + 1
        return start

    def _correct_steps(self, Y, us, start=None):
        corr = yield from super()._correct_steps(Y, us, start)
        corr.diagnostics.extra["marked"] = True
        return corr


def test_a_subclass_overrides_the_generator_hooks_and_every_update_runs_them():
    """The correction's and the start-up's generators are the hooks: ``update`` and a
    batch (:func:`~estimators.core.batch.update_many`) run a subclass's, which, calling
    the IBE's own, gives the IBE's estimates."""
    from estimators.core.batch import update_many

    cam = Camera()
    plain, marked = IBE(camera=cam), _Marked(camera=cam)
    batch = [_Marked(camera=cam) for _ in range(2)]
    rng = np.random.default_rng(5)
    x = np.array([0.6, -0.05])
    for _ in range(3):
        us = rng.normal(0.0, 10.0, (plain.timing.frame_steps, 1))
        Y = cam.capture(plain.lifted.exposure_outputs(x, us), plain.timing.tf, rng)
        want = plain.update(Y, us)
        np.testing.assert_array_equal(marked.update(Y, us), want)
        for got in update_many(batch, [Y, Y], [us, us]):
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-9)
        assert marked.diagnostics.extra["marked"] and all(e.diagnostics.extra["marked"] for e in batch)
        x = plain.lifted.next_start(x, us)
    assert marked.starts == 1 and [e.starts for e in batch] == [1, 1]


@pytest.mark.parametrize("driver", ["_correct", "_start"])
def test_a_subclass_that_overrides_a_driver_is_refused_naming_the_hook(driver):
    """``_correct`` and ``_start`` only drive the generators an update runs: an override of
    either would be passed by, so the class is refused when it is made."""
    with pytest.raises(TypeError, match=f"override {driver}_steps instead"):
        type("Overriding", (IBE,), {driver: lambda self, Y, us: None})
