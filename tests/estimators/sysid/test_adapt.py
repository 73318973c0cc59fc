"""Adaptive: online re-identification of the plant under the IBE (estimators.sysid.adapt).

The worlds are the paper's (``blur-env record``: the env's excitation, the mirror ringing from
its start); the nominal model is the truth's or its natural frequency 5 % off.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from sysid_worlds import mirror

import blur_env  # noqa: F401  (registers the env)
from blur_env.cli import excitation
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.plant import discretize
from estimators import IBE, AdaptationSettings, Adaptive, DisturbanceModel, FastStateObservation
from estimators.core.lifting import lift
from estimators.experiments.episode import paper_setup
from estimators.experiments.logs import record
from estimators.sysid.adapt import fuse, model_noise
from estimators.sysid.model import AxisModel

TRUTH = {"axis0.natural_frequency": 20.0, "axis0.damping": 0.015, "axis0.gain": 2.25}


@pytest.fixture(scope="module")
def long_recording():
    """80 frames of the paper's world (a constant plant, the truth ``TRUTH``)."""
    return record(paper_setup(frames=80), 0)


def output_errors(recording, result) -> np.ndarray:
    """RMS output error (px) of a run's a posteriori fast-rate trajectory per frame."""
    J, N = recording.n_frames, recording.timing.frame_steps
    d = (recording.states[: J * N] - result.trajectory[: J * N]) @ recording.plants[0].C[0]
    return np.sqrt(np.mean(d.reshape(J, N) ** 2, axis=1))


def model(recording, omega: float = 20.0) -> dict:
    return dict(recording.model_kwargs(), plant=mirror(omega))


@pytest.mark.slow
def test_a_plant_5_percent_off_converges_to_the_truth(long_recording):
    """Every parameter within 3 std of the truth after 80 frames (6 windows), the
    identification tests' margin (measured: within 1 std, max |z| 0.76); the last 30
    frames' error 1.10x the true-model IBE's (the nominal IBE's 25x Adaptive's)."""
    rec = long_recording
    est = Adaptive(**model(rec, 21.0))
    res = est.run(rec.frames, rec.inputs)
    assert est.adaptations >= 5 and est.refusals == 0
    for name, truth in TRUTH.items():
        assert abs(est.params[name] - truth) < 3.0 * est.std[name], (name, est.params[name], est.std[name])
    assert est.std["axis0.natural_frequency"] < 1e-3 * 20.0  # known to 0.1 %, from a prior of 10 %
    e_ad = output_errors(rec, res)[50:]
    e_true = output_errors(rec, IBE(**rec.model_kwargs()).run(rec.frames, rec.inputs))[50:]
    e_nominal = output_errors(rec, IBE(**model(rec, 21.0)).run(rec.frames, rec.inputs))[50:]
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    assert rms(e_ad) <= 1.5 * rms(e_true), (rms(e_ad), rms(e_true))
    assert rms(e_nominal) > 5.0 * rms(e_ad)
    # the diagnostics report the estimate as it was at every frame
    d = res.diagnostics[-1].extra
    assert np.array_equal(d["plant"], est.theta) and d["plant_std"].shape == (3,)
    assert sum(r.extra["adapted"] for r in res.diagnostics) == est.adaptations


@pytest.mark.slow
def test_a_constant_exact_plant_is_not_made_worse(long_recording):
    """Measured 1.12x the IBE's error on the exact plant and kernel over frames 3-79 (the
    first window's fit comes after frame 19): the tracked kernel's estimate (to 0.1 %, its
    drift rate from few windows) costs a little where the nominal kernel is exact; 1.06x with
    the plant alone re-identified (``kernel=None``)."""
    rec = long_recording
    rms = lambda e: float(np.sqrt(np.mean(e**2)))  # noqa: E731
    e_ibe = rms(output_errors(rec, IBE(**rec.model_kwargs()).run(rec.frames, rec.inputs))[3:])
    for kernel, bound in (("scale", 1.15), (None, 1.1)):
        est = Adaptive(**rec.model_kwargs(), adaptation=AdaptationSettings(kernel=kernel))
        e_ad = rms(output_errors(rec, est.run(rec.frames, rec.inputs))[3:])
        assert est.adaptations >= 5
        assert e_ad <= bound * e_ibe, (kernel, e_ad / e_ibe)


def test_through_fast_state_observation_on_the_env():
    """The user's path: Adaptive.from_env in the wrapper, the inputs committed by the wrapper."""
    env = gym.make("TipTiltMirror-v0", **paper_setup(frames=14))
    settings_ = AdaptationSettings(every=4, window=6)
    est = Adaptive.from_env(env, adaptation=settings_)
    wrapped = FastStateObservation(env, est)
    obs, info = wrapped.reset(seed=1)
    actions = excitation(np.arange(20 * 400), env.unwrapped.timing.tf, 1)
    errors, k, done = [], 0, False
    while not done:
        obs, _, term, trunc, info = wrapped.step(actions[k])
        k += 1
        done = term or trunc
        if info["estimate_frame"] >= 3:
            errors.append(abs(float((obs - info["state"]) @ np.array([0.0, 900.0]))))
    assert info["estimate_frame"] == 13
    assert est.adaptations >= 1 and est.identification is not None
    assert "plant" in info["estimator"] and info["estimator"]["plant"].shape == (3,)
    assert np.sqrt(np.mean(np.square(errors))) < 1.0  # px, the estimate the controller sees
    # the window holds the committed inputs, not the zeros an update saw of the running period
    window = est._window
    assert all(np.count_nonzero(u) == u.size for u in list(window.inputs)[:-1])


def test_determinism(long_recording):
    rec = long_recording
    s = AdaptationSettings(every=4, window=6)
    runs = [Adaptive(**model(rec, 20.4), adaptation=s).run(rec.frames[:16], rec.inputs[:16]) for _ in range(2)]
    assert np.array_equal(runs[0].trajectory, runs[1].trajectory)
    assert np.array_equal(runs[0].P_post, runs[1].P_post)
    assert np.array_equal(runs[0].diagnostics[-1].extra["plant"], runs[1].diagnostics[-1].extra["plant"])


def test_a_window_without_the_spot_is_refused_and_the_model_kept(long_recording):
    """Frames the spot never reaches do not determine the plant: the fit fails, the window
    is refused, the model stays and the estimator goes on."""
    rec = long_recording
    est = Adaptive(**rec.model_kwargs(), adaptation=AdaptationSettings(every=3, window=3, rate_std=0.0))
    dark = np.full(rec.camera.shape, rec.camera.background)
    for j in range(4):  # three lit frames: their window is used before frame 3
        est.update(rec.frames[j] if j < 3 else dark, rec.inputs[j])
    assert est.adaptations == 1 and est.refusals == 0
    theta, cov = est.theta.copy(), est.theta_cov.copy()
    for j in range(4, 7):  # frames 3-5 dark: their window before frame 6 is refused
        est.update(dark, rec.inputs[j])
    assert est.adaptations == 1 and est.refusals == 1
    assert np.array_equal(est.theta, theta) and np.all(np.diag(est.theta_cov) > np.diag(cov))  # the walk only
    assert not est.diagnostics.extra["adapted"]
    assert "refused" in est.diagnostics.reason


def test_fuse_refuses_a_fit_far_outside_the_gate():
    theta, P = np.array([20.0, 0.015, 2.25]), np.diag([0.1, 1e-3, 0.01]) ** 2
    R = np.diag([0.01, 1e-4, 1e-3]) ** 2
    far = theta + np.array([2.0, 0.0, 0.0])  # 20 prior sigmas
    out, cov, d2, ok = fuse(theta, P, far, R, gate=0.999)
    assert not ok and d2 > 100 and np.array_equal(out, theta) and np.array_equal(cov, P)
    out, cov, d2, ok = fuse(theta, P, far, R, gate=None)
    assert ok and out[0] > 21.9


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-3, 3), min_size=3, max_size=3), st.floats(1e-3, 1e3))
def test_fuse_is_the_information_form_and_never_adds_uncertainty(offset, ratio):
    """The Kalman update equals the information form ``P+ = (P^-1 + R^-1)^-1``,
    ``theta+ = P+ (P^-1 theta + R^-1 m)``; ``P+ <= P`` and ``P+ <= R``."""
    theta, P = np.array([20.0, 0.015, 2.25]), np.diag([0.1, 1e-3, 0.01]) ** 2
    R = P * ratio
    m = theta + np.sqrt(np.diag(P + R)) * np.array(offset)
    out, cov, _, ok = fuse(theta, P, m, R, gate=None)
    info = np.linalg.inv(P) + np.linalg.inv(R)
    assert ok
    np.testing.assert_allclose(cov, np.linalg.inv(info), rtol=1e-9)
    np.testing.assert_allclose(out, np.linalg.solve(info, np.linalg.solve(P, theta) + np.linalg.solve(R, m)),
                               rtol=1e-9)
    assert np.all(np.linalg.eigvalsh(P - cov) >= -1e-15) and np.all(np.linalg.eigvalsh(R - cov) >= -1e-15)


def test_model_noise_is_the_first_order_spread_of_the_next_start(long_recording):
    """``Q_theta`` against the spread of ``As(theta) x + Bs(theta) us`` over parameters drawn
    from their covariance (the linearization is exact to first order: a small spread)."""
    rec = long_recording
    timing = rec.timing
    m = AxisModel.from_plant(mirror())
    P = np.diag([0.01, 1e-4, 2e-3]) ** 2
    X, U = rec.states[:: timing.frame_steps][:12], rec.inputs[:12, :, 0]
    Z = np.concatenate([X, U], axis=1)
    Q = model_noise([m], m.theta0, P, timing, Z.T @ Z / len(Z))
    rng = np.random.default_rng(0)
    thetas = rng.multivariate_normal(m.theta0, P, size=400)
    nominal = lift([discretize(m.plant(m.theta0), timing.tf)], timing, 1)
    base = np.array([nominal.next_start(x, u[:, None]) for x, u in zip(X, U)])
    spread = np.zeros((2, 2))
    for th in thetas:
        lf = lift([discretize(m.plant(th), timing.tf)], timing, 1)
        d = np.array([lf.next_start(x, u[:, None]) for x, u in zip(X, U)]) - base
        spread += d.T @ d / len(d)
    spread /= len(thetas)
    np.testing.assert_allclose(Q, spread, rtol=0.15, atol=1e-3 * np.abs(spread).max())


@pytest.mark.parametrize("field, value, error", [
    ("every", 0, InvalidValueError), ("every", 2.0, InvalidInputError), ("window", 1, InvalidValueError),
    ("prior_std", 0.0, InvalidValueError), ("prior_std", (0.1, 0.2), InvalidValueError),
    ("walk", -1e-3, InvalidValueError), ("walk", "x", InvalidInputError), ("kernel", "sampled", InvalidValueError),
    ("gate", 1.0, InvalidValueError), ("inflate", 1, InvalidInputError), ("max_iter", 0, InvalidValueError),
])
def test_bad_settings_name_the_field(field, value, error):
    with pytest.raises(error, match=f"AdaptationSettings.{field}") as info:
        AdaptationSettings(**{field: value})
    assert info.value.field == f"AdaptationSettings.{field}"


def test_bad_arguments_name_them(long_recording):
    rec = long_recording
    with pytest.raises(InvalidInputError, match="adaptation") as info:
        Adaptive(**rec.model_kwargs(), adaptation={"every": 3})
    assert info.value.field == "adaptation"
    with pytest.raises(InvalidValueError, match="disturbance"):
        Adaptive(**rec.model_kwargs(), disturbance=DisturbanceModel(frequencies=(50.0,)))
    with pytest.raises(InvalidValueError, match="process_noise"):  # the window fit's, before any frame
        Adaptive(**rec.model_kwargs(), adaptation=AdaptationSettings(process_noise=-1.0))
    with pytest.raises(InvalidValueError, match="process_noise"):
        Adaptive(**rec.model_kwargs(), adaptation=AdaptationSettings(process_noise=np.eye(3)))
    with pytest.raises(ValueError, match="horizon"):  # the IBE's own options are checked as the IBE checks them
        Adaptive(**rec.model_kwargs(), horizon=0)
    from blur_env import Plant

    with pytest.raises(InvalidValueError, match="second-order"):
        Adaptive(plant=Plant(A=[[-1.0]], B=[[1.0]], C=[[100.0]]), timing=rec.timing, camera=rec.camera)
    est = Adaptive(**rec.model_kwargs())
    with pytest.raises(ValueError, match="image must have shape"):
        est.update(np.zeros((2, 2)), rec.inputs[0])
    assert est.frame == -1  # nothing changed


def test_reset_keeps_the_model_and_forget_returns_to_the_nominal(long_recording):
    rec = long_recording
    est = Adaptive(**model(rec, 20.4), adaptation=AdaptationSettings(every=4, window=6))
    est.run(rec.frames[:12], rec.inputs[:12])
    assert est.adaptations >= 1
    theta = est.theta.copy()
    est.reset()
    assert np.array_equal(est.theta, theta) and est.x_post is None and len(est._window.frames) == 0
    assert est.plants[0].A[0, 1] == pytest.approx(-theta[0] ** 2)
    est.forget()
    assert np.array_equal(est.theta, est._theta0) and est.adaptations == 0 and est.identification is None
    assert repr(est).startswith("Adaptive(axes=1, nx=2, every=4, window=6")


@pytest.mark.slow
def test_two_axes_on_a_2d_sensor_adapt_each_axis():
    """Both axes' parameters within 3 std of the truth after two windows (measured: within
    1 std, max |z| 0.53; 4.4 s)."""
    rec = record(paper_setup(axes=2, frames=7), 0)
    est = Adaptive(**rec.model_kwargs(), adaptation=AdaptationSettings(every=3, window=3))
    est.run(rec.frames, rec.inputs)
    assert est.names == tuple(f"axis{a}.{n}" for a in (0, 1) for n in ("natural_frequency", "damping", "gain"))
    assert est.adaptations == 2 and est.Q.shape == (4, 4)
    for name, value in est.params.items():
        truth = TRUTH[name.replace("axis1", "axis0")]
        assert abs(value - truth) < 3.0 * est.std[name], (name, value, est.std[name])
