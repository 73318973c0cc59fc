"""MBE1 (eq. 21-25): exact error dynamics on noiseless frames, pole placement, validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blur_env import Camera, GaussianKernel, InvalidValueError, Plant, Timing
from blur_env.plant import matrix_powers
from estimators.experiments.episode import START_FRACTION
from estimators.moments.mbe import DEFAULT_POLE, MBE1, mbe1_gain, observer_gains

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None)
X0 = np.array([1.2, 0.25])  # the paper scene's x(0, 0): a streak of ~250 px


def _noiseless(shape=(1, 1600), kernel=None) -> Camera:
    kernel = GaussianKernel() if kernel is None else kernel
    return Camera(shape=shape, kernel=kernel, read_noise=0, gain=None, bits=None, background=0)


def _camera_2d() -> Camera:
    return _noiseless((120, 160), GaussianKernel(sigma=3.0, peak=30000.0, center=(80.0, 60.0)))


def _frames(est, x0, J, cam, rng, input_scale=20.0):
    """(true x(j,0), noiseless frame j, inputs of period j) for j < J."""
    lf, tf = est.lifted, est.timing.tf
    x = np.asarray(x0, dtype=float).copy()
    for _ in range(J):
        us = rng.normal(scale=input_scale, size=(est.timing.frame_steps, est.axes))
        yield x.copy(), cam.expected(lf.exposure_outputs(x, us), tf), us
        x = lf.next_start(x, us)


def _check_error_sequence(est, x0, guess, J, cam, rng, **kw):
    est.reset(x0=guess)
    E = est.lifted.As - est.L @ est.lifted.Cs
    e0 = x0 - est.x_next
    for j, (x_true, Y, us) in enumerate(_frames(est, x0, J, cam, rng, **kw)):
        e = x_true - est.x_next
        want = np.linalg.matrix_power(E, j) @ e0
        np.testing.assert_allclose(e, want, rtol=0, atol=1e-6 * np.abs(e0).max())
        est.update(Y, us)


def test_default_poles_error_follows_eq25():
    cam = _noiseless()
    est = MBE1(camera=cam)
    np.testing.assert_allclose(np.linalg.eigvals(est.error_matrix), [DEFAULT_POLE] * 2, atol=1e-6)
    _check_error_sequence(est, X0, X0 * [1.3, 0.7], 12, cam, np.random.default_rng(0))


@pytest.mark.parametrize("poles", [[0.2, 0.6], [0.4 + 0.3j, 0.4 - 0.3j], [0.0, 0.0], [-0.5, 0.8]])
def test_error_follows_eq25_for_poles(poles):
    cam = _noiseless()
    est = MBE1(camera=cam, poles=poles)
    _check_error_sequence(est, X0, X0 * [0.7, 1.3], 10, cam, np.random.default_rng(1))


def test_deadbeat_converges_in_n_frames():
    cam = _noiseless()
    est = MBE1(camera=cam, poles=[0.0, 0.0])
    est.reset(x0=X0 * [1.3, 0.7])
    errs = []
    for x_true, Y, us in _frames(est, X0, 4, cam, np.random.default_rng(2)):
        errs.append(np.linalg.norm(x_true - est.x_next) / np.linalg.norm(X0))
        est.update(Y, us)
    assert errs[0] > 0.1 and errs[2] < 1e-6 and errs[3] < 1e-6


def test_given_gain_and_interface_bookkeeping():
    cam = _noiseless()
    ref = MBE1(camera=cam, poles=[0.3, 0.5])
    est = MBE1(camera=cam, L=ref.L)
    np.testing.assert_array_equal(est.L, ref.L)
    np.testing.assert_allclose(est.lifted.As @ est.Lpost, est.L, atol=1e-12)
    est.reset(x0=X0 * 1.2)
    rng = np.random.default_rng(4)
    (x_true, Y, us), = list(_frames(est, X0, 1, cam, rng))
    prior = est.x_next.copy()
    x_post = est.update(Y, us)
    np.testing.assert_array_equal(est.x_prior, prior)  # the prior the frame was fused with
    resid = est.diagnostics.moment_residual
    m1 = est.measure(Y)
    np.testing.assert_allclose(resid, m1 - est.predict_moment(prior, us), atol=1e-9)
    np.testing.assert_allclose(x_post, prior + est.Lpost @ resid, atol=1e-12)
    # eq. 21, and the base's propagation of the a posteriori estimate agree
    eq21 = est.lifted.next_start(prior, us) + est.L @ resid
    np.testing.assert_allclose(est.x_next, eq21, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(est.lifted.next_start(x_post, us), eq21, rtol=1e-9, atol=1e-9)
    d = est.diagnostics
    assert d.iterations == 0 and d.converged and not d.skipped
    assert d.cost == pytest.approx(float(resid @ resid))
    # the measured first moment is the model's m1 of the true state (noiseless)
    np.testing.assert_allclose(m1, est.predict_moment(x_true, us), atol=1e-8)


def test_two_axes():
    cam = _camera_2d()
    est = MBE1(camera=cam, axes=2, poles=[[0.5, 0.5], [0.3, 0.6]])
    ev = np.sort_complex(np.linalg.eigvals(est.error_matrix))
    np.testing.assert_allclose(ev, np.sort_complex(np.array([0.5, 0.5, 0.3, 0.6])), atol=1e-6)
    x0 = np.array([0.12, 0.025, -0.1, 0.02])
    _check_error_sequence(
        est, x0, x0 * [1.3, 0.7, 0.8, 1.2], 10, cam, np.random.default_rng(5), input_scale=2.0
    )
    assert est.diagnostics.moment_residual.shape == (2,)


def test_two_axes_different_plants():
    cam = _camera_2d()
    p1 = Plant(A=[[0.0, -100.0], [1.0, -2.0]], B=[[1.0], [0.0]], C=[[0.0, 500.0]])
    est = MBE1(plant=[Plant.fsm(), p1], camera=cam, axes=2)
    x0 = np.array([0.12, 0.025, 0.0, 0.02])
    _check_error_sequence(
        est, x0, np.zeros(4), 8, cam, np.random.default_rng(6), input_scale=2.0
    )


def test_first_order_plant():
    plant = Plant(A=[[-5.0]], B=[[1.0]], C=[[100.0]])
    timing = Timing(frame_steps=40, exposure_steps=10)
    cam = _noiseless()
    est = MBE1(plant=plant, timing=timing, camera=cam, poles=[0.25])
    np.testing.assert_allclose(np.linalg.eigvals(est.error_matrix), [0.25], atol=1e-12)
    _check_error_sequence(est, np.array([2.0]), np.array([0.0]), 6, cam,
                          np.random.default_rng(7), input_scale=5.0)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"poles": [0.5]}, "poles"),
        ({"poles": [0.5, 0.5, 0.5]}, "poles"),
        ({"poles": [0.5, np.nan]}, "poles"),
        ({"poles": [0.5, np.inf]}, "poles"),
        ({"poles": [0.5 + 0.2j, 0.5]}, "poles"),
        ({"poles": [[0.5, 0.5]] * 3}, "poles"),
        ({"L": np.zeros((3, 1))}, "L"),
        ({"L": np.zeros((2, 2))}, "L"),
        ({"L": [[np.nan], [0.0]]}, "L"),
        ({"L": np.zeros((2, 1)), "poles": [0.5, 0.5]}, "L"),
    ],
)
def test_bad_poles_or_gain_raise(kwargs, field):
    with pytest.raises(ValueError, match=field):
        MBE1(**kwargs)


def test_unobservable_pair_raises():
    As = np.diag([0.9, 0.5])
    with pytest.raises(ValueError, match="observable"):
        mbe1_gain(As, np.array([[1.0, 0.0]]), [0.1, 0.2])


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    kind=st.sampled_from(["real", "complex", "repeated"]),
    a=st.floats(-0.9, 0.9),
    b=st.floats(-0.9, 0.9),
)
def test_gain_places_the_characteristic_polynomial(seed, kind, a, b):
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(2, 2))
    As = 0.9 * M / max(np.abs(np.linalg.eigvals(M)).max(), 1e-6)
    Cs = rng.normal(size=(1, 2))
    if kind == "real":
        poles = [a, b if abs(b - a) > 1e-3 else a + 0.05]
    elif kind == "complex":
        poles = [complex(a, abs(b) + 0.01), complex(a, -abs(b) - 0.01)]
    else:
        poles = [a, a]
    O = np.vstack([Cs, Cs @ As])
    if np.linalg.cond(O) > 1e6:  # a nearly unobservable draw: placement is ill-posed
        return
    L = mbe1_gain(As, Cs, poles)
    assert L.shape == (2, 1)
    np.testing.assert_allclose(np.poly(As - L @ Cs), np.real(np.poly(poles)), atol=1e-8)


@SETTINGS
@given(st.integers(0, 2**32 - 1), st.sampled_from([1, 2]))
def test_predicted_moments_of_a_stack_are_each_states_own(seed, axes):
    est = MBE1(camera=_noiseless() if axes == 1 else _camera_2d(), axes=axes)
    rng = np.random.default_rng(seed)
    X = rng.normal(scale=0.3, size=(4, est.nx))
    U = rng.normal(scale=20.0, size=(4, est.timing.frame_steps, axes))
    stacked = est.predict_moment(X, U)
    assert stacked.shape == (4, axes)
    for x, us, got in zip(X, U, stacked):
        lf = est.lifted
        want = lf.Cs @ x + lf.Ds @ np.swapaxes(us, 0, 1).reshape(-1)  # eq. 23
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)


@pytest.mark.parametrize("axes", [1, 2])
def test_a_batch_of_corrections_is_each_estimators_own(axes):
    """The stacked correction (eq. 21 and the Joseph covariance) of several estimators, one
    on a frame without light, gives each its own correction and None for the dark one."""
    cam = _noiseless() if axes == 1 else _camera_2d()
    x0 = X0 if axes == 1 else np.array([0.12, 0.025, -0.1, 0.02])
    ests = [MBE1(camera=cam, axes=axes, poles=[0.3, 0.5]) for _ in range(3)]
    (_, Y, us), = list(_frames(ests[0], x0, 1, cam, np.random.default_rng(2)))
    frames = np.array([Y, np.zeros(cam.shape), 1.01 * Y])
    for k, e in enumerate(ests):
        e.reset(x0=x0 * (1.1 + 0.1 * k))
        e.x_prior, e.P_prior = e.x_next, e.P_next
    got = MBE1._correct_stacked(ests, frames, np.array([us] * 3))
    own = [e._correct(F, us) for e, F in zip(ests, frames)]
    assert got[1] is None and own[1].diagnostics.skipped and own[1].P_post is None
    for b in (0, 2):
        for attr in ("x_post", "P_post", "x_next"):
            np.testing.assert_allclose(getattr(got[b], attr), getattr(own[b], attr), rtol=1e-12, atol=1e-14,
                                       err_msg=attr)
        resid = got[b].diagnostics.moment_residual
        np.testing.assert_allclose(resid, own[b].diagnostics.moment_residual, rtol=1e-12, atol=1e-12)
        assert got[b].diagnostics.cost == pytest.approx(float(resid @ resid), rel=1e-12)
        np.testing.assert_allclose(got[b].x_next, ests[b].lifted.next_start(ests[b].x_prior, us) + ests[b].L @ resid,
                                   rtol=1e-12, atol=1e-12)  # eq. 21


def test_a_disturbance_model_mbe1_cannot_observe_is_named():
    import gymnasium as gym

    from blur_env import InvalidValueError
    from estimators import DisturbanceModel

    env = gym.make("TipTiltMirror-v0")
    with pytest.raises(InvalidValueError, match=r"disturbance: MBE1 cannot observe .*frequencies=\(5\.0,\)") as info:
        MBE1.from_env(env, disturbance=DisturbanceModel(frequencies=(5.0,)))
    assert info.value.field == "disturbance"


# issue 24: a gain that does not amplify an ill-conditioned As ------------------------------------
#: the paper's mirror behind a 50 /s actuator lag: As has an eigenvalue exp(-50 Ts) = 2e-9
LAG_PLANT = Plant(A=[[0.0, -400.0, 1.0], [1.0, -0.6, 0.0], [0.0, 0.0, -50.0]], B=[[0.0], [0.0], [50.0]],
                  C=[[0.0, 900.0, 0.0]])


def _mirror(omega: float, zeta: float) -> Plant:
    """A mirror at ``omega`` rad/s, damping ``zeta``, with the paper mirror's DC gain."""
    return Plant(A=[[0.0, -omega**2], [1.0, -2.0 * zeta * omega]], B=[[1.0], [0.0]],
                 C=[[0.0, 900.0 * omega**2 / 400.0]])


def _period_rows(est) -> np.ndarray:
    """(N, n) C A^k, k < N: the free output over a frame period from x(j, 0) (one axis)."""
    d = est._discrete[0]
    return np.einsum("j,kji->ki", d.C[0], matrix_powers(d.A, est.timing.frame_steps))


def _start(est, rng, fraction: float = START_FRACTION) -> np.ndarray:
    """The experiments' start (estimators.experiments.episode): x(0, 0) in a random
    direction of P0, scaled so that its free output over period 0 peaks at ``fraction`` of
    the room to the sensor edge (188 px on the paper row); the estimators' guess is rest."""
    x = np.linalg.cholesky(est.default_P0()) @ rng.normal(size=est.nx)
    return x * (fraction * est.camera.room(1)[0] / np.abs(_period_rows(est) @ x).max())


def _path_errors(est, world: Camera, seed: int, J: int = 30) -> np.ndarray:
    """(J,) the largest output-path error |y_true(j, k) - y_est(j, k)| over each frame period
    (k < N, y = C x in pixels; the inputs' part is the same for both), the a posteriori
    x(j, 0) propagated, from :func:`_start` with the estimator at rest; inputs N(0, 20^2)
    per fast step."""
    rng = np.random.default_rng(seed)
    lf, tf, N = est.lifted, est.timing.tf, est.timing.frame_steps
    rows = _period_rows(est)
    x = _start(est, rng)
    est.reset(x0=np.zeros(est.nx))
    out = []
    for _ in range(J):
        us = rng.normal(0.0, 20.0, (N, est.axes))
        x_post = est.update(world.capture(lf.exposure_outputs(x, us), tf, rng), us)
        out.append(float(np.abs(rows @ (x - x_post)).max()))
        x = lf.next_start(x, us)
    return np.array(out)


def _read_noise_camera(est, fraction: float = 0.01) -> Camera:
    """A read-noise-only camera at ``fraction`` of the streak's peak on a typical frame."""
    quiet = Camera(gain=None, bits=None, read_noise=0.0)
    rng = np.random.default_rng(0)
    lf, N = est.lifted, est.timing.frame_steps
    x = _start(est, rng)
    peaks = []
    for _ in range(10):
        us = rng.normal(0.0, 20.0, (N, 1))
        peaks.append(float((quiet.expected(lf.exposure_outputs(x, us), est.timing.tf) - quiet.background).max()))
        x = lf.next_start(x, us)
    return Camera(gain=None, bits=None, read_noise=fraction * float(np.median(peaks)))


def test_third_order_plant_is_stable_on_every_seed():
    """Issue 24: the mirror behind a 50 /s lag, read noise 1 % of the streak's peak, ten
    seeds: MBE1's output-path error from frame 10 on is at most 10 px on every seed (the
    a posteriori gain As^-1 L of the old placement reached 6.9e6 per pixel: 1e7-1e10 px)."""
    cam = _read_noise_camera(MBE1(plant=LAG_PLANT))
    est = MBE1(plant=LAG_PLANT, camera=cam)
    assert np.abs(est.Lpost).max() < 1.0  # no amplified As^-1: the gain is bounded
    worst = [float(_path_errors(est, cam, seed)[10:].max()) for seed in range(10)]
    assert max(worst) <= 10.0, f"largest path error from frame 10 per seed: {np.round(worst, 2)}"


@pytest.mark.parametrize(
    ("plant", "name"),
    [(_mirror(10 * np.pi, 0.01), "5 Hz mirror, damping 0.01"), (Plant.fsm(), "the paper's mirror")],
)
def test_dim_lightly_damped_row_with_short_exposure_is_stable(plant, name):
    """Issue 24's dim row: kernel peak 3000 counts/s, Ne = 12, a lightly damped mirror
    (a 5 Hz mirror rings twice per frame period, so As is nearly 0.88 I and one moment
    barely sees its modes; the paper's mirror). The moment's noise is ~100 px; placing
    the poles at 0.5 amplifies it (22 px/px on the 5 Hz mirror: eq. 33 steady errors of
    11-35; 2-3 on the paper's), so MBE1 takes the Kalman gain: over four seeds the error
    from frame 3 on stays below the initial guess's (RMS over the periods)."""
    timing = Timing(exposure_steps=12)
    cam = Camera(kernel=GaussianKernel(peak=3000.0))
    est = MBE1(plant=plant, timing=timing, camera=cam)
    lf, tf, N = est.lifted, timing.tf, timing.frame_steps
    rows = _period_rows(est)
    for seed in range(4):
        rng = np.random.default_rng(seed)
        x = _start(est, rng)
        est.reset(x0=np.zeros(2))
        first = np.sqrt(np.mean((rows @ x) ** 2))  # the guess's error over period 0
        errs = []
        for _ in range(30):
            us = rng.normal(0.0, 20.0, (N, 1))
            x_post = est.update(cam.capture(lf.exposure_outputs(x, us), tf, rng), us)
            errs.append(np.sqrt(np.mean((rows @ (x - x_post)) ** 2)))
            x = lf.next_start(x, us)
        assert np.mean(errs[3:]) < first, f"{name}, seed {seed}: {np.round(errs, 1)}"
    assert est.design == "kalman", name
    placed = MBE1(plant=plant, timing=timing, camera=cam, poles=[DEFAULT_POLE] * 2)
    # the cause: the placement's steady error is many times the Kalman gain's
    assert placed.steady_output_error()[0] > 10.0 * est.steady_output_error()[0]


def test_a_fast_mode_is_kept_where_it_is():
    """A pole equal to an eigenvalue of As keeps that mode (no gain): the actuator's mode
    at 2e-9 keeps its place while the mirror's go to 0.5, the a posteriori gain is as small
    as the a priori one, and the error follows eq. 25 on noiseless frames."""
    cam = _noiseless()
    probe = MBE1(plant=LAG_PLANT, camera=cam)
    lam = probe.paper_poles()[0]
    assert np.sum(lam == DEFAULT_POLE) == 2 and abs(lam[2]) < 1e-8
    est = MBE1(plant=LAG_PLANT, camera=cam, poles=lam)
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(est.error_matrix)),
                               np.sort_complex(lam), atol=1e-6)
    np.testing.assert_allclose(est.lifted.As @ est.Lpost, est.L, atol=1e-12)
    assert np.abs(est.Lpost).max() < 10 * np.abs(est.L).max() + 1e-3
    x0 = np.array([1.2, 0.25, 0.5])
    _check_error_sequence(est, x0, x0 * [1.3, 0.7, 0.0], 10, cam, np.random.default_rng(8))


def test_deadbeat_on_the_third_order_plant():
    """Poles at 0 keep the 2e-9 actuator mode (within KEEP_TOLERANCE) and place the
    mirror's: the noiseless error is gone after n frames, with a bounded Lpost."""
    cam = _noiseless()
    est = MBE1(plant=LAG_PLANT, camera=cam, poles=[0.0, 0.0, 0.0])
    assert np.abs(est.Lpost).max() < 1.0
    x0 = np.array([1.2, 0.25, 0.5])
    est.reset(x0=x0 * [1.3, 0.7, 0.0])
    errs = []
    for x_true, Y, us in _frames(est, x0, 5, cam, np.random.default_rng(9)):
        errs.append(np.linalg.norm(x_true - est.x_next) / np.linalg.norm(x0))
        est.update(Y, us)
    assert errs[0] > 0.1 and max(errs[3:]) < 1e-6, errs


def test_the_refusals_name_the_field():
    """No stable first-moment observer: refused at construction, naming the field. An
    undamped mirror ringing once per frame period (As = I: the moment cannot see its
    modes, which never decay); poles that pull the 2e-9 mode of As to 0.5; a gain L on an
    ill-conditioned As (its a posteriori form is undefined)."""
    with pytest.raises(InvalidValueError, match=r"^plant: no stable first-moment observer exists") as info:
        MBE1(plant=_mirror(5 * np.pi, 0.0))
    assert info.value.field == "plant"
    with pytest.raises(ValueError, match=r"^poles .*mode of As at .*ill-conditioned.*keep that mode"):
        MBE1(plant=LAG_PLANT, poles=[0.5, 0.5, 0.5])
    good = MBE1(plant=LAG_PLANT)
    with pytest.raises(ValueError, match=r"^L: As is ill-conditioned"):
        MBE1(plant=LAG_PLANT, L=good.L)


@SETTINGS
@given(
    omega=st.floats(1.0, 300.0),
    zeta=st.floats(0.002, 0.3),
    exposure=st.integers(1, 399),
    peak=st.sampled_from([1e3, 3e3, 3e4, 3e5]),
    lag=st.one_of(st.none(), st.floats(1.0, 1e4)),
)
def test_the_default_gain_is_stable(omega, zeta, exposure, peak, lag):
    """For random stable, lightly damped mirrors (and the same behind an actuator lag), any
    exposure and brightness: MBE1's default gain gives error dynamics As - L Cs of spectral
    radius < 1, its a posteriori form obeys As Lpost = L, and it is the paper's placement
    (every pole at 0.5) or the steady-state Kalman gain."""
    plant = _mirror(omega, zeta)
    if lag is not None:
        A = np.zeros((3, 3))
        A[:2, :2], A[0, 2], A[2, 2] = plant.A, 1.0, -lag
        plant = Plant(A=A, B=[[0.0], [0.0], [lag]], C=[[0.0, float(plant.C[0, 1]), 0.0]])
    est = MBE1(plant=plant, timing=Timing(exposure_steps=exposure), camera=Camera(kernel=GaussianKernel(peak=peak)))
    assert np.max(np.abs(np.linalg.eigvals(est.error_matrix))) < 1.0
    scale = max(np.abs(est.L).max(), 1e-300)
    np.testing.assert_allclose(est.lifted.As @ est.Lpost, est.L, rtol=0, atol=1e-8 * scale + 1e-14)
    assert np.all(np.isfinite(est.steady_output_error()))
    if est.design == "poles":
        np.testing.assert_allclose(np.linalg.eigvals(est.error_matrix), DEFAULT_POLE, atol=1e-4)
    else:
        assert est.design == "kalman"


@SETTINGS
@given(seed=st.integers(0, 2**32 - 1), fast=st.floats(1e-12, 0.3))
def test_observer_gains_keep_a_mode_without_inverting_it(seed, fast):
    """observer_gains on a random 3 x 3 As with one mode at ``fast`` kept: L = As Lpost,
    the placed poles and the kept mode are the eigenvalues of As - L Cs, and Lpost does
    not grow as the kept mode goes to zero."""
    rng = np.random.default_rng(seed)
    V = rng.normal(size=(3, 3))
    if abs(np.linalg.det(V)) < 1e-2:
        return
    As = V @ np.diag([0.9, -0.7, fast]) @ np.linalg.inv(V)
    Cs = rng.normal(size=(1, 3))
    O = np.vstack([Cs, Cs @ As, Cs @ As @ As])
    if np.linalg.cond(O) > 1e6:
        return
    lam = np.linalg.eigvals(As)
    kept = lam[np.argmin(np.abs(lam - fast))]
    L, Lpost = observer_gains(As, Cs, [0.3, 0.5, kept])
    np.testing.assert_allclose(As @ Lpost, L, atol=1e-9 * max(1.0, np.abs(L).max()))
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(As - L @ Cs).real), np.sort([0.3, 0.5, kept.real]),
                               atol=1e-6)
    assert np.abs(Lpost).max() < 1e6 * max(1.0, np.abs(L).max())
