"""The shared estimator interface: start-up, validation, known stray light, causal propagation."""

from __future__ import annotations

import numpy as np
import pytest

from blur_env import Camera, StrayLight
from estimators import IBE, MBE1, MomentEKF
from estimators.ibe import GaussNewtonSettings, StartupSettings

U = np.zeros((400, 1))
X0 = np.array([-4.52659295, 0.01730615])


def frame(cam, x, rng):
    est = IBE(camera=cam)
    return cam.capture(est.lifted.exposure_outputs(x, U), 1e-3, rng)


def test_spotless_first_frame_waits_for_the_start_up():
    cam = Camera()
    rng = np.random.default_rng(0)
    est = IBE(camera=cam)
    est.reset()
    x = est.update(np.full(cam.shape, cam.background), U)
    assert est.diagnostics.skipped and est.x_prior is None and est.x_next is None
    np.testing.assert_array_equal(x, np.zeros(2))
    est.update(frame(cam, X0, rng), U)
    est.update(frame(cam, est.lifted.next_start(X0, U), rng), U)
    assert np.linalg.norm(est.x_post - est.lifted.next_start(X0, U)) < 0.01 * np.linalg.norm(X0)


@pytest.mark.parametrize("make", [IBE, MBE1, MomentEKF])
def test_modelled_stray_light_is_background_not_a_spot(make):
    cam = Camera(stray_light=StrayLight(peak=500.0, center=(0.0, 0.0), sigma=100.0))
    est = make(camera=cam)
    est.reset(x0=[0.5, 0.1])
    prior = est.x_prior.copy()
    empty = cam.capture(np.full((100, 1), 5000.0), 1e-3, np.random.default_rng(1))  # spot far off
    np.testing.assert_array_equal(est.update(empty, U), prior)
    assert est.diagnostics.skipped


def test_ibe_with_known_stray_light_fits_the_streak():
    cam = Camera(stray_light=StrayLight(peak=500.0, center=(700.0, 0.0), sigma=300.0))
    est = IBE(camera=cam)
    est.reset(x0=X0 * 1.02)
    x = est.update(frame(cam, X0, np.random.default_rng(2)), U)
    assert np.linalg.norm(x - X0) < 0.01 * np.linalg.norm(X0)


def test_huber_cost_is_the_huber_loss_of_the_residual():
    cam = Camera(read_noise=5.0, gain=None, bits=None, background=100.0)
    est = IBE(camera=cam, loss="huber", huber_delta=3.0, background=None)
    rng = np.random.default_rng(3)
    img = frame(cam, X0, rng)
    img[0, 100:110] += 2000.0  # outliers
    est.reset(x0=X0 * 1.01)
    x = est.update(img, U)
    r = (img - cam.expected(est.lifted.exposure_outputs(x, U), 1e-3)) / est.noise_std()
    z = np.abs(r)
    kept = z <= 30.0  # gross outliers (beyond ten thresholds) are left out of a converged fit
    want = np.sum(np.where(z <= 3.0, 0.5 * z * z, 3.0 * z - 4.5)[kept])
    assert est.diagnostics.cost == pytest.approx(want, rel=1e-3)
    assert est.diagnostics.extra["outliers"] == 10
    assert np.linalg.norm(x - X0) < 0.01 * np.linalg.norm(X0)


def test_off_sensor_estimate_is_flagged_or_reacquired():
    cam = Camera()
    img = frame(cam, X0, np.random.default_rng(4))
    est = IBE(camera=cam, solver=GaussNewtonSettings(max_iter=5), reacquire=None)
    est.reset(x0=[0.0, 4.5])  # a prior 4000 px off the sensor: no light, no gradient
    est.update(img, U)
    assert not est.diagnostics.converged
    assert "off the sensor" in est.diagnostics.reason
    est = IBE(camera=cam, solver=GaussNewtonSettings(max_iter=5))  # by default the start-up runs again on the frame
    est.reset(x0=[0.0, 4.5])
    x = est.update(img, U)
    assert est.diagnostics.extra["reacquired"] and "re-acquired" in est.diagnostics.reason
    assert np.linalg.norm(x - X0) < 0.01 * np.linalg.norm(X0)


def test_propagate_checks_shape_and_runs_past_the_period():
    est = IBE()
    est.reset(x0=[1.0, 0.2])
    with pytest.raises(ValueError, match="inputs"):
        est.propagate(np.zeros((3, 2)))
    with pytest.raises(TypeError, match="inputs"):
        est.propagate("abc")
    x = est.propagate(np.zeros((800, 1)))
    np.testing.assert_allclose(x, est.lifted.next_start(est.lifted.next_start(est.x_prior, U), U))


@pytest.mark.parametrize(
    "kwargs, error",
    [
        ({"x0": "ab"}, TypeError),
        ({"x0": [0.0, 0.0], "P0": [[1.0, 2.0], [3.0, 4.0]]}, ValueError),
        ({"x0": [0.0, 0.0], "P0": [[1.0, 0.0], [0.0, -4.0]]}, ValueError),
    ],
)
def test_bad_reset_raises(kwargs, error):
    with pytest.raises(error, match="x0|P0"):
        IBE().reset(**kwargs)


@pytest.mark.parametrize(
    "make, error, field",
    [
        (lambda: IBE(huber_delta="a"), TypeError, "huber_delta"),
        (lambda: IBE(startup=StartupSettings(candidates=0)), ValueError, "candidates"),
        (lambda: IBE(startup=StartupSettings(hypotheses=-3)), ValueError, "hypotheses"),
        (lambda: IBE(horizon=1.5), TypeError, "horizon"),
        (lambda: IBE(solver=GaussNewtonSettings(stat_tol=-1.0)), ValueError, "stat_tol"),
    ],
)
def test_bad_ibe_options_raise(make, error, field):
    with pytest.raises(error, match=field):
        make()


def test_numpy_integer_options_are_accepted():
    assert IBE(horizon=np.int64(2)).horizon == 2


def test_wrong_kind_of_input_is_both_value_and_type_error():
    from blur_env import InvalidInputError

    est = IBE()
    est.reset(x0=[0.0, 0.0])
    for bad in (np.zeros((1, 1600), dtype=complex), np.zeros((1, 1600), dtype=bool)):
        with pytest.raises(ValueError, match="image"):
            est.update(bad, U)
        with pytest.raises(TypeError, match="image"):
            est.update(bad, U)
    with pytest.raises(InvalidInputError, match="inputs"):
        est.update(np.zeros((1, 1600)), [["a"]] * 400)


def test_from_env_leaves_the_worlds_stray_light_out_of_the_model():
    import gymnasium as gym

    stray = StrayLight(peak=500.0, center=(0.0, 0.0), sigma=300.0)
    env = gym.make("TipTiltMirror-v0", camera=Camera(stray_light=stray))
    assert MBE1.from_env(env).camera.stray_light is None
    assert MBE1.from_env(env, stray_light_known=True).camera.stray_light is stray
    # unknown, it biases the moments (the paper's Fig. 13); known, it is background
    rng = np.random.default_rng(6)
    cam = env.unwrapped.camera
    errors = {}
    for known in (False, True):
        est = MBE1.from_env(env, stray_light_known=known)
        est.reset(x0=X0 * 0.9)
        x = X0.copy()
        for _ in range(8):
            est.update(cam.capture(est.lifted.exposure_outputs(x, U), 1e-3, rng), U)
            x = est.lifted.next_start(x, U)
        errors[known] = np.linalg.norm(est.x_next - x) / np.linalg.norm(X0)
    assert errors[False] > 5 * errors[True]


class _Lost(IBE):
    def _correct_steps(self, Y, us, start=None):  # a solve that claims success far off the sensor
        corr = yield from super()._correct_steps(Y, us, start)
        corr.x_post = corr.x_post + np.array([0.0, 10.0])
        corr.on_sensor = None  # the base checks the moved estimate
        return corr


def test_an_estimate_off_the_sensor_is_never_reported_converged():
    cam = Camera()
    est = _Lost(camera=cam, reacquire=None)
    est.reset(x0=X0)
    est.update(frame(cam, X0, np.random.default_rng(7)), U)
    assert not est.diagnostics.converged and "off the sensor" in est.diagnostics.reason


def test_ekf_models_pixel_integration():
    cam = Camera(read_noise=0.0, gain=None, bits=None, background=0.0, mode="integrated")
    est = MomentEKF(camera=cam, order=3)
    y = est.lifted.exposure_outputs(X0, U)
    np.testing.assert_allclose(est.measure(cam.expected(y, 1e-3)), est.h(X0, U), rtol=1e-7)


def test_ibe_keeps_tracking_small_2d_streaks():
    """Short exposures on a small 2-D sensor: distinct start-up minima, re-acquisition."""
    import gymnasium as gym

    from blur_env import GaussianKernel, Timing

    cam = Camera(shape=(40, 100), kernel=GaussianKernel(sigma=3, center=(50, 20)), mode="integrated")
    env = gym.make("TipTiltMirror-v0", axes=2, camera=cam, max_frames=None,
                   timing=Timing(frame_steps=50, exposure_steps=10))
    N, zeros = 50, np.zeros((50, 2))
    for seed in range(12):
        est = IBE.from_env(env)
        est.reset()
        _, info = env.reset(seed=seed)
        states, errors = [info["state"]], []
        for _ in range(8 * N):
            obs, _, _, _, info = env.step(np.zeros(2, np.float32))
            states.append(info["state"])
            if info["frame_ready"]:
                j = info["frame_index"]
                x = est.update(obs["image"], zeros)
                y_true = est.lifted.exposure_outputs(states[j * N], zeros)
                errors.append(np.abs(est.lifted.exposure_outputs(x, zeros) - y_true).max())
        assert max(errors[1:]) < 3.0, (seed, np.round(errors, 2))
