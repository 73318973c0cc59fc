"""Scenes and inputs that once killed an episode or corrupted an estimate: each a regression test.

Frames without information mean "predict only"; impossible pixels are masked; divergence is
noticed and the estimator restarts; bad arguments get an error naming them.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from blur_env import Camera, GaussianKernel, Plant, SampledKernel, StrayLight, Timing
from blur_env.errors import InvalidInputError
from estimators import IBE, MBE1, FastStateObservation, MomentEKF, calibrate_kernel, lift
from estimators.core.base import spot_excess
from estimators.ibe import StartupSettings

ESTIMATORS = [MBE1, MomentEKF, IBE]
Z = np.zeros(1, np.float32)
U = np.zeros((400, 1))
X0 = np.array([0.12, 0.03])


def _frame(cam: Camera, x, rng, est) -> np.ndarray:
    return cam.capture(est.lifted.exposure_outputs(x, U), 1e-3, rng)


@pytest.mark.parametrize("cls", ESTIMATORS, ids=lambda c: c.__name__)
def test_wrapper_survives_a_first_frame_without_spot(cls):
    env = gym.make("TipTiltMirror-v0", camera=Camera(kernel=GaussianKernel(peak=300.0)))
    w = FastStateObservation(env, cls.from_env(env))
    w.reset(seed=0)
    for _ in range(900):
        obs, *_, info = w.step(Z)
        assert np.all(np.isfinite(obs))
    assert info["estimator"]["skipped"] and "no spot" in info["estimator"]["reason"]


@pytest.mark.parametrize(
    "make",
    [
        lambda env: MomentEKF.from_env(env, stray_light_known=True),
        lambda env: MomentEKF(camera=Camera(background=250.0)),
        lambda env: MBE1(camera=Camera(background=250.0)),
    ],
    ids=["ekf-known-saturating-stray", "ekf-background-too-high", "mbe1-background-too-high"],
)
def test_no_net_light_means_predict_only(make):
    cam = Camera(stray_light=StrayLight(peak=1e5, center=(800, 0), sigma=200))
    env = gym.make("TipTiltMirror-v0", camera=cam, max_frames=12)
    w = FastStateObservation(env, make(env))
    w.reset(seed=0)
    reasons = set()
    done = False
    while not done:
        obs, _, term, trunc, info = w.step(Z)
        assert np.all(np.isfinite(obs)) and w.observation_space.contains(obs)
        reasons.add(info["estimator"]["reason"])
        done = term or trunc
    assert w.estimator.frame >= 1
@pytest.mark.slow


def test_moment_ekf_under_unknown_saturating_stray_light_stays_finite():
    cam = Camera(stray_light=StrayLight(peak=1e5, center=(800, 0), sigma=200))
    env = gym.make("TipTiltMirror-v0", camera=cam, max_frames=None)
    w = FastStateObservation(env, MomentEKF.from_env(env))
    rng = np.random.default_rng(0)
    w.reset(seed=0)
    for _ in range(30_000):  # the issue saw -inf after about 21 000 steps
        obs, _, term, trunc, info = w.step(rng.uniform(-1, 1, 1).astype(np.float32))
        assert np.all(np.isfinite(obs)) and w.observation_space.contains(obs)
        if term or trunc:
            w.reset(seed=int(rng.integers(1000)))
    assert np.all(np.isfinite(w.estimator.P))


class _Diverging(MomentEKF):
    """A correction that throws the estimate far off the sensor, as a diverged filter does."""

    batched_correction = False  # its own correction, not MomentEKF's batch

    def _correct(self, Y, us):
        corr = super()._correct(Y, us)
        if not self.restarts:
            corr.x_post = corr.x_post + np.array([1e3, 1e5])
            corr.on_sensor = None  # the base checks the moved estimate
            corr.x_next = None  # and propagates it
        return corr

    restarts = 0

    def _reinitialize(self):
        type(self).restarts += 1


# the correction from the diverged prior itself is ill-conditioned (filterpy says so): the
# point is what comes after it
@pytest.mark.filterwarnings("ignore::scipy.linalg.LinAlgWarning")
def test_divergence_is_noticed_and_the_estimator_restarts():
    cam = Camera()
    est = _Diverging(camera=cam)
    est.reset(x0=X0)
    rng = np.random.default_rng(1)
    x = X0.copy()
    seen = []
    for _ in range(4):
        est.update(_frame(cam, x, rng, est), U)
        seen.append((est.diagnostics.converged, est.diagnostics.reinitialized, est.diagnostics.reason))
        x = est.lifted.next_start(x, U)
    # the first bad frame is flagged, the second restarts from the start-up (P back to P0)
    assert seen[0][:2] == (False, False) and "off the sensor" in seen[0][2]
    assert seen[1][1] and "diverged" in seen[1][2] and seen[1][0]
    assert _Diverging.restarts == 1 and not seen[2][1]
    assert np.all(np.isfinite(est.x_next)) and np.all(np.abs(est.x_next) < 10)


class _DivergingOnce(_Diverging):
    """The same, counting its own restarts (the class attribute above is another test's)."""

    restarts = 0


@pytest.mark.filterwarnings("ignore::scipy.linalg.LinAlgWarning")
def test_a_restart_frame_keeps_the_prediction_it_arrived_with_as_its_prior():
    """On a divergence restart, x_prior/P_prior (and RunResult's) are the prediction the frame
    arrived with, which the restart abandoned; x_post is the start-up's fresh estimate."""
    cam = Camera()
    est = _DivergingOnce(camera=cam)
    rng = np.random.default_rng(1)
    x, frames = X0.copy(), []
    for _ in range(3):
        frames.append(_frame(cam, x, rng, est))
        x = est.lifted.next_start(x, U)
    est.reset(x0=X0)
    arrived, seen = [], []
    for Y in frames:
        arrived.append((est.x_next.copy(), est.P_next.copy()))
        est.update(Y, U)
        seen.append((est.x_prior.copy(), est.P_prior.copy(), est.x_post.copy(), est.diagnostics.reinitialized))
    assert [s[3] for s in seen] == [False, True, False]
    for (x_arrived, P_arrived), (x_prior, P_prior, _, _) in zip(arrived, seen):
        np.testing.assert_array_equal(x_prior, x_arrived)
        np.testing.assert_array_equal(P_prior, P_arrived)
    # the abandoned prediction puts the spot far off the sensor; the restarted estimate does not
    assert np.abs(seen[1][0]).max() > 100.0 and np.abs(seen[1][2]).max() < 10.0
    # RunResult's rows are the attributes after each update, the restart frame's included
    _DivergingOnce.restarts = 0
    res = _DivergingOnce(camera=cam).run(np.stack(frames), np.zeros((3, 400, 1)), x0=X0)
    assert [d.reinitialized for d in res.diagnostics] == [False, True, False]
    np.testing.assert_array_equal(res.x_prior, np.stack([s[0] for s in seen]))
    np.testing.assert_array_equal(res.P_prior, np.stack([s[1] for s in seen]))


@pytest.mark.parametrize("cls", ESTIMATORS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("value", [4095.0, np.nan])
def test_saturated_or_empty_frames_carry_no_position(cls, value):
    est = cls()
    est.reset(x0=X0)
    prior, P_prior = est.x_prior.copy(), None if est.P_prior is None else est.P_prior.copy()
    x = est.update(np.full((1, 1600), value), U)
    d = est.diagnostics
    assert d.skipped and not d.converged and d.reason
    np.testing.assert_array_equal(x, prior)
    if P_prior is not None:  # a skipped frame is a prediction: no information comes in
        As = est.lifted.As
        np.testing.assert_allclose(est.P_next, As @ P_prior @ As.T + est.Q, rtol=1e-9)
        assert est.P_prior is not None and np.array_equal(est.P_prior, P_prior)  # what it was fused with


@pytest.mark.parametrize("cls", ESTIMATORS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("bad", [1e300, -1e300, -1e6, np.inf, -np.inf, np.nan, 4095.0, 2500.0])
def test_one_impossible_pixel_is_masked(cls, bad):
    cam = Camera()
    ref, est = cls(camera=cam), cls(camera=cam)
    rng = np.random.default_rng(3)
    x = X0.copy()
    for e in (ref, est):
        e.reset(x0=X0 * 1.1)
    for _ in range(3):
        Y = _frame(cam, x, rng, est)
        Yb = Y.copy()
        Yb[0, 300] = bad
        xr = ref.update(np.where(np.arange(1600) == 300, np.nan, Y), U)
        xb = est.update(Yb, U)
        assert est.diagnostics.masked == 1 and est.diagnostics.pixels == 1599
        np.testing.assert_allclose(xb, xr, rtol=1e-9, atol=1e-12)
        x = est.lifted.next_start(x, U)


def test_ibe_with_minus_inf_pixel_on_a_cold_start():
    env = gym.make("TipTiltMirror-v0")
    est = IBE.from_env(env)
    obs, info = env.reset(seed=0)
    for _ in range(400):
        obs, *_, info = env.step(Z)
    Y = obs["image"].astype(float)
    Y[0, 10] = -np.inf
    est.update(Y, U)
    assert est.diagnostics.masked == 1 and np.all(np.isfinite(est.x_next))


# bad arguments: an error naming the field ---------------------------------------------------
BAD = [
    (lambda: MBE1(poles=[1e200, 1e200]), ValueError, "poles"),
    (lambda: MBE1(L="ab"), InvalidInputError, "L"),
    (lambda: MomentEKF(second_order="no"), InvalidInputError, "second_order"),
    (lambda: MomentEKF(R=[[1.0, 0.5], [0.0, 1.0]]), ValueError, "R must be symmetric"),
    (lambda: MomentEKF(order=1.5), InvalidInputError, "order"),
    (lambda: MomentEKF(P0="x"), InvalidInputError, "P0"),
    (lambda: MBE1().reset(x0=[1j, 0]), InvalidInputError, "x0"),
    (lambda: MBE1().reset(x0=[1e300, 0]), ValueError, "x0"),
    (lambda: IBE(weighting=3), InvalidInputError, "weighting"),
    (lambda: IBE(loss="x"), ValueError, "loss"),
    (lambda: IBE(background=1), InvalidInputError, "background"),
    (lambda: IBE(use_prior=1), InvalidInputError, "use_prior"),
    (lambda: IBE.from_env(gym.make("CartPole-v1")), InvalidInputError, "env"),
    (lambda: lift("a", Timing()), InvalidInputError, "plants"),
    (lambda: calibrate_kernel(np.full((2, 1, 50), 5.0), "x"), InvalidInputError, "exposure_time"),
    (lambda: calibrate_kernel(np.full((2, 1, 50), 5.0), 0.1, "x"), InvalidInputError, "background"),
    (lambda: MBE1().update(np.zeros((1, 1600), complex), U), InvalidInputError, "image"),
    (lambda: MBE1().update(np.zeros((1, 1600)), np.zeros(400, bool)), InvalidInputError, "inputs"),
    (lambda: MBE1().run(np.zeros((3, 1, 1600)), np.zeros((2, 400))), ValueError, "inputs"),
    (lambda: MBE1(poles=[2.0, 3.0]), ValueError, "unit circle"),
    (lambda: MBE1(poles=[True, False]), InvalidInputError, "poles"),
    (lambda: MBE1(L=[1e300, 1e300]), ValueError, "unit circle"),
    (lambda: MomentEKF(order=55), ValueError, "order"),
    (lambda: IBE(startup=StartupSettings(candidates=10**9)), ValueError, "candidates"),
    (lambda: IBE(startup=StartupSettings(hypotheses=10**4)), ValueError, "hypotheses"),
    (lambda: IBE(horizon=10**4), ValueError, "horizon"),
    (lambda: MBE1.from_env(gym.make("TipTiltMirror-v0"), stray_light_known="no"), InvalidInputError,
     "stray_light_known"),
    (lambda: MBE1().reset(x0=[[0.0, 0.0]]), ValueError, "x0"),
    (lambda: MomentEKF(Q=-1.0), ValueError, "Q"),
    (lambda: IBE(plant=Plant(A=[[-1.0]], B=[[1.0]], C=[[0.0]])), ValueError, "plant"),
    (lambda: IBE(plant=Plant(A=[[-1.0]], B=[[1.0]], C=[[1e300]])), ValueError, "plant"),
]


@pytest.mark.parametrize("cls", ESTIMATORS, ids=lambda c: c.__name__)
def test_inputs_beyond_the_limit_are_refused(cls):
    est = cls()
    est.reset(x0=[0.0, 0.0])
    with pytest.raises(ValueError, match="inputs"):
        est.predict(np.full((400, 1), 1.7e308))
    with pytest.raises(ValueError, match="inputs"):
        est.update(np.full((1, 1600), 100.0), np.full((400, 1), 1e307))


@pytest.mark.parametrize("cls", [MBE1, MomentEKF], ids=lambda c: c.__name__)
def test_a_reset_covariance_without_a_state_is_the_start_ups(cls):
    cam = Camera()
    Y = _frame(cam, X0, np.random.default_rng(5), MBE1())
    runs = []
    for P0 in (None, 7.0 * MBE1().default_P0()):
        est = cls(camera=cam)
        est.reset(P0=P0)
        est.update(Y, U)
        runs.append(est.P_next.copy())
    assert not np.allclose(runs[0], runs[1])


def test_plant_states_must_fit_the_float32_observation():
    env = gym.make("TipTiltMirror-v0", plant=Plant(A=[[-1.0]], B=[[1.0]], C=[[1e-28]]))
    with pytest.raises(ValueError, match="float32"):
        FastStateObservation(env, MBE1.from_env(env))
    env = gym.make("TipTiltMirror-v0", plant=Plant(A=[[-1.0]], B=[[1.0]], C=[[1e-25]]))
    w = FastStateObservation(env, MBE1.from_env(env))
    with pytest.raises(ValueError, match="float32"):
        w.reset(options={"estimate": [1e36]})
    from types import MappingProxyType

    w.reset(seed=0, options=MappingProxyType({"estimate": [1e20]}))  # any mapping


@pytest.mark.filterwarnings("ignore::blur_env.ModelWarning")  # C = 0 is refused by the IBE, after the plant's warning
@pytest.mark.parametrize("make, exc, field", BAD, ids=[b[2] + str(i) for i, b in enumerate(BAD)])
def test_bad_arguments_name_the_field(make, exc, field):
    with pytest.raises(exc, match=field):
        make()


def test_wrapper_reset_options_are_checked():
    env = gym.make("TipTiltMirror-v0")
    w = FastStateObservation(env, MBE1.from_env(env))
    with pytest.raises(InvalidInputError, match="options"):
        w.reset(options="abc")
    with pytest.raises(ValueError, match="estimate"):
        w.reset(options={"estimate": [1e300, 0.0]})
    with pytest.raises(ValueError, match="estimate"):
        w.reset(options={"estimate": [1.0, 0.0, 0.0]})
    with pytest.raises(InvalidInputError, match="estimate"):
        w.reset(options={"estimate": [1j, 0.0]})
    with pytest.raises(InvalidInputError, match="estimator"):
        FastStateObservation(env, "ibe")


class _Runaway(MBE1):
    """An estimator that hands the wrapper an estimate far outside float32's range."""

    def update(self, image, inputs):
        super().update(image, inputs)
        self.x_post = np.array([1e36, 0.0])
        return self.x_post.copy()


def test_wrapper_never_hands_out_an_estimate_outside_its_space():
    env = gym.make("TipTiltMirror-v0", max_frames=3)
    w = FastStateObservation(env, _Runaway.from_env(env))
    w.reset(seed=0)
    restarted = False
    for _ in range(3 * 400):
        obs, *_, info = w.step(Z)
        assert np.all(np.isfinite(obs)) and w.observation_space.contains(obs)
        restarted |= "observation space" in info["estimator"]["reason"]
    assert restarted


@pytest.mark.parametrize("sigma", [0.7, 1.0, 2.0, 15.0])
@pytest.mark.parametrize("shape", [(1, 200), (30, 40)])
def test_the_spot_itself_is_never_a_spike(sigma, shape):
    """Frames of the brightest spot the model allows, at rest or streaking, mask nothing."""
    H, W = shape
    axes = 2 if H > 1 else 1
    cam = Camera(shape=shape, kernel=GaussianKernel(sigma=sigma, peak=3.5e4, center=(W / 2, (H - 1) / 2)),
                 mode="integrated" if sigma < 1 else "point")
    est = MBE1(camera=cam, axes=axes)
    rng = np.random.default_rng(int(sigma * 10) + H)
    for scale in (0.0, 0.3, 3.0):  # at rest, a short and a long streak
        x = rng.normal(0.0, scale, est.nx)
        y = est.lifted.exposure_outputs(x, np.zeros((400, axes)))
        for Y in (cam.expected(y, 1e-3), cam.capture(y, 1e-3, rng)):
            est.reset(x0=np.zeros(est.nx))
            est.update(Y, np.zeros((400, axes)))
            assert est.diagnostics.masked == 0, (sigma, shape, scale)


@pytest.mark.parametrize("shape", [(1, 120), (40, 40)])
def test_a_sharp_sampled_psf_at_rest_is_not_a_spike(shape):
    """A PSF with a sharp core on wide wings (two Gaussians, 0.6 and 2 px) at rest: its
    peak pixel stands above its neighbours by far more than a Gaussian of its width would,
    and the spike screen (bounded by the kernel's own excess, core.base.spot_excess) must
    not mask it."""
    H, W = shape
    y, x = np.mgrid[-24:25, -24:25] / 4.0
    psf = np.exp(-(x**2 + y**2) / (2 * 0.6**2)) + 0.3 * np.exp(-((x - 2) ** 2 + y**2) / (2 * 2.0**2))
    axes = 2 if H > 1 else 1
    for shift in (0.0, 0.25, 0.5, 0.75):  # the core on a pixel, between pixels
        kernel = SampledKernel(psf, oversampling=4, flux=3e5, center=(W / 2 + shift, (H - 1) / 2 + shift * (H > 1)))
        cam = Camera(shape=shape, kernel=kernel, read_noise=0.0, gain=None, bits=None)
        est = MBE1(camera=cam, axes=axes)
        Y = cam.expected(est.lifted.exposure_outputs(np.zeros(est.nx), np.zeros((400, axes))), 1e-3)
        est.reset(x0=np.zeros(est.nx))
        est.update(Y, np.zeros((400, axes)))
        assert est.diagnostics.masked == 0, shift
    gaussian = GaussianKernel(sigma=float(np.min(kernel.std)), peak=kernel.peak, center=kernel.center)
    at_rest = kernel.peak * 1e-3 * est.timing.exposure_steps
    assert spot_excess(cam, at_rest) > spot_excess(Camera(shape=shape, kernel=gaussian), at_rest)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_wrong_kernel_model_never_raises_from_the_wrapper(seed):
    """IBE told the spot is 8 px wide when it is 3: its fits go astray, the episode goes on."""
    timing = Timing(frame_steps=50, exposure_steps=10)
    env = gym.make("TipTiltMirror-v0", axes=2, timing=timing, max_frames=15,
                   camera=Camera(shape=(64, 96), kernel=GaussianKernel(sigma=3, center=(48, 32))))
    est = IBE(plant=list(env.unwrapped.plants), timing=timing, axes=2,
              camera=Camera(shape=(64, 96), kernel=GaussianKernel(sigma=8, center=(48, 32))))
    w = FastStateObservation(env, est)
    w.reset(seed=seed)
    rng = np.random.default_rng(seed)
    done = False
    while not done:
        obs, _, term, trunc, _ = w.step(rng.uniform(-1, 1, 2).astype(np.float32))
        assert np.all(np.isfinite(obs)) and w.observation_space.contains(obs)
        done = term or trunc


def test_run_takes_missed_frames_and_names_a_bad_one():
    est = MBE1()
    rng = np.random.default_rng(0)
    Y = _frame(est.camera, X0, rng, est)
    # a missed first frame keeps the cold start waiting: the second frame starts it
    res = est.run([None, Y], np.zeros((2, 400, 1)))
    assert "frame missed" in res.diagnostics[0].reason and res.diagnostics[0].skipped
    assert not res.diagnostics[1].skipped and np.any(res.x_post[1] != 0)
    assert np.all(np.isnan(res.P_prior[0]))  # no prior yet: documented as NaN
    with pytest.raises(InvalidInputError, match="frames"):
        est.run((f for f in [Y]), np.zeros((1, 400, 1)))
    with pytest.raises(ValueError, match=r"frames\[1\]"):
        est.run([Y, np.zeros((1, 5))], np.zeros((2, 400, 1)))


@pytest.mark.parametrize("cls", ESTIMATORS, ids=lambda c: c.__name__)
def test_measure_checks_its_frame(cls):
    est = cls()
    with pytest.raises(InvalidInputError, match="image"):
        est.measure("abc")
    with pytest.raises(ValueError, match="image"):
        est.measure(np.full((2, 2), 500.0))
    Y = np.full((1, 1600), 100.0)
    Y[0, 500] = 4095.0  # a hot pixel: no light of the spot's
    assert np.all(np.isnan(est.measure(Y)))
