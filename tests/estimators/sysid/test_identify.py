"""identify: the issue's acceptance (a nominal model off, 20 frames of ordinary excitation),
the block-arrow solve against a dense one, the options and the errors."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
from sysid_worlds import ISSUE_OFFSETS, mirror, off_recording, output_error

from blur_env import GaussianKernel
from blur_env.disturbance import White
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.noise import pixel_variance
from blur_env.plant import discretize
from estimators import IBE, MomentEKF, identify
from estimators.core.lifting import lift
from estimators.experiments.episode import paper_setup
from estimators.experiments.logs import record
from estimators.sysid import IdentificationError, IdentificationWarning
from estimators.sysid.identify import CHI2_LIMIT, _banded, _degenerate, _solve

# the issue's offsets and others of both signs (not tuned to one)
OFFSETS = [
    ISSUE_OFFSETS,
    {"natural_frequency": 0.95, "damping": 0.8, "brightness": 0.9, "width": 0.95, "gain": 1.0},
    {"natural_frequency": 0.97, "damping": 1.3, "brightness": 0.92, "width": 1.04, "gain": 0.95},
]


@pytest.mark.slow
@pytest.mark.parametrize("seed, offsets", [(0, OFFSETS[0]), (1, OFFSETS[0]), (2, OFFSETS[1]), (3, OFFSETS[2])])
def test_the_issues_acceptance_on_a_nominal_model_that_is_off(seed, offsets):
    """Every parameter within 3 reported std of the truth; the IBE on the identified model at
    most 1.5x its true-model error (measured 0.88-1.09x, default and nuisance=None) and at
    least 5x ahead of MBE2 on the nominal model (measured 95x and more)."""
    rec, nominal, truth = off_recording(seed, offsets)
    with warnings.catch_warnings():
        warnings.simplefilter("error", IdentificationWarning)  # a good fit has no problem to report
        ident = identify(nominal)
    assert ident.converged and ident.frames == 20 and ident.problems == ()
    assert abs(ident.chi2_dof - 1.0) < 0.05, ident.chi2_dof  # the model fits the frames
    assert ident.process_noise == pytest.approx(1e-4)  # no disturbance: the evidence's tightest tie
    z = {n: (ident.params[n] - truth[n]) / ident.std[n] for n in ident.names}
    assert set(z) == set(truth)
    assert max(abs(v) for v in z.values()) < 3.0, z
    e_mbe2 = output_error(rec, MomentEKF(**nominal.model_kwargs(), order=2))
    for options in ({}, {"nuisance": None}):  # the default IBE (free flux and width) and the exact-kernel one
        e_true = output_error(rec, IBE(**rec.model_kwargs(), **options))
        e_ident = output_error(rec, IBE(**ident.model_kwargs(), **options))
        assert e_ident <= 1.5 * e_true, (options, e_ident, e_true)
        assert e_mbe2 >= 5.0 * e_ident, (options, e_mbe2, e_ident)
        # the nominal model itself is far off: what identification is for
        assert output_error(rec, IBE(**nominal.model_kwargs(), **options)) > 10 * e_true


@pytest.mark.slow
def test_two_axes_on_a_2d_sensor_identify_each_axis_and_both_widths():
    offsets = dict(ISSUE_OFFSETS, width=(1.05, 0.97))
    _, nominal, truth = off_recording(0, offsets, frames=8, axes=2)
    ident = identify(nominal)
    assert ident.names == ("axis0.natural_frequency", "axis0.damping", "axis0.gain", "axis1.natural_frequency",
                           "axis1.damping", "axis1.gain", "kernel.brightness", "kernel.width_x", "kernel.width_y")
    z = [(ident.params[n] - truth[n]) / ident.std[n] for n in ident.names]
    assert max(map(abs, z)) < 3.0, z  # the issue's bound (measured max |z| 1.19)
    assert ident.problems == () and abs(ident.chi2_dof - 1.0) < 0.05
    assert len(ident.plants) == 2 and ident.x0.shape == (8, 4)


def test_a_held_kernel_and_fewer_frames():
    rec, nominal, truth = off_recording(0, dict(ISSUE_OFFSETS, brightness=1.0, width=1.0), frames=6)
    ident = identify(nominal, frames=4, kernel=None)
    assert ident.names == ("axis0.natural_frequency", "axis0.damping", "axis0.gain")
    assert ident.camera == rec.camera and ident.frames == 4 and ident.x0.shape == (4, 2)
    assert abs(ident.params["axis0.natural_frequency"] - 20.0) < 3 * ident.std["axis0.natural_frequency"]
    assert ident.cov.shape == (3, 3) and np.all(np.linalg.eigvalsh(ident.cov) > 0)


def test_the_fisher_bound_shrinks_with_frames():
    _, nominal, _ = off_recording(1, ISSUE_OFFSETS, frames=8)
    few, more = identify(nominal, frames=3), identify(nominal, frames=8)
    for name in few.names:
        assert more.std[name] < few.std[name], name


def test_the_block_arrow_solve_is_the_dense_solve():
    rng = np.random.default_rng(3)
    J, nx, P = 5, 2, 3
    A = rng.normal(size=(J * nx + P, J * nx + P + 4))
    H = A @ A.T
    mask = np.zeros_like(H, dtype=bool)  # keep the block-tridiagonal states' block and the arrow
    for j in range(J):
        for k in (j - 1, j, j + 1):
            if 0 <= k < J:
                mask[j * nx:(j + 1) * nx, k * nx:(k + 1) * nx] = True
    mask[J * nx:, :] = mask[:, J * nx:] = True
    H = np.where(mask, H, 0.0) + (J * nx + P) * 10 * np.eye(J * nx + P)
    g = rng.normal(size=J * nx + P)
    Hd = np.stack([H[j * nx:(j + 1) * nx, j * nx:(j + 1) * nx] for j in range(J)])
    Ho = np.stack([H[j * nx:(j + 1) * nx, (j + 1) * nx:(j + 2) * nx] for j in range(J - 1)])
    Hxt = H[: J * nx, J * nx:].reshape(J, nx, P)
    dx, dt, S, logdet = _solve(Hd, Ho, Hxt, H[J * nx:, J * nx:], g[: J * nx].reshape(J, nx), g[J * nx:], 0.0)
    want = np.linalg.solve(H, g)
    assert np.allclose(np.concatenate([dx.ravel(), dt]), want, rtol=1e-10, atol=1e-12)
    assert np.allclose(np.linalg.inv(S), np.linalg.inv(H)[J * nx:, J * nx:], rtol=1e-10)
    assert logdet == pytest.approx(np.linalg.slogdet(H)[1], rel=1e-12)  # the evidence's Laplace volume
    u = 2 * nx - 1
    ab = _banded(Hd, Ho)
    dense = np.zeros((J * nx, J * nx))
    for d in range(u + 1):
        idx = np.arange(u - d, J * nx)
        dense[idx - (u - d), idx] = ab[d, idx]
    assert np.allclose(np.triu(dense), np.triu(H[: J * nx, : J * nx]))


def test_bad_arguments_are_refused_naming_them():
    _, nominal, _ = off_recording(0, ISSUE_OFFSETS, frames=3)
    with pytest.raises(InvalidInputError, match="must be an estimators.Recording") as exc:
        identify(nominal.frames)
    assert exc.value.field == "identify: recording"
    for kwargs, field in [({"frames": 1}, "identify: frames"), ({"frames": 4}, "identify: frames"),
                          ({"plant": "cubic"}, "identify: plant"), ({"kernel": "gaussian"}, "identify: kernel"),
                          ({"lag": "yes"}, "identify: lag"), ({"lag": True, "plant": "canonical"}, "identify: lag"),
                          ({"lag": True}, "recording.plants[0]"), ({"process_noise": -1.0}, "identify: process_noise"),
                          ({"process_noise": np.eye(3)}, "identify: process_noise"),
                          ({"x0": np.zeros((2, 2))}, "identify: x0"), ({"max_iter": 0}, "identify: max_iter")]:
        with pytest.raises((InvalidValueError, InvalidInputError)) as exc:
            identify(nominal, **kwargs)
        assert exc.value.field == field, kwargs
    with pytest.raises(InvalidInputError) as exc:
        identify(nominal, process_noise="ibe")
    assert exc.value.field == "identify: process_noise"


def _disturbed(seed: int, std: float, frames: int = 20):
    """``(nominal_recording, truth)``: the paper's world under a white disturbance of ``std``
    (input units; its covariance per frame period is 0.058 std^2 times the IBE's ``Q``), the
    nominal model off by the issue's offsets."""
    rec = record(paper_setup(frames=frames, disturbance=White(std=std)), seed)
    k, o = rec.camera.kernel, ISSUE_OFFSETS
    kernel = GaussianKernel(sigma=k.std * o["width"], peak=k.peak * o["brightness"], center=k.center)
    nominal = dataclasses.replace(rec, plants=(mirror(20.0 * o["natural_frequency"], 0.015 * o["damping"]),),
                                  camera=dataclasses.replace(rec.camera, kernel=kernel))
    truth = {"axis0.natural_frequency": 20.0, "axis0.damping": 0.015, "axis0.gain": 2.25,
             "kernel.brightness": 1 / o["brightness"], "kernel.width": 1 / o["width"]}
    return nominal, truth


@pytest.mark.slow
@pytest.mark.parametrize("seed, std", [(0, 1.0), (1, 1.0), (2, 0.3)])
def test_under_a_white_disturbance_the_process_noise_is_chosen_from_the_data(seed, std):
    """The default chooses the tie from the evidence (the truth's factor: 0.058 std^2): every
    parameter within 3 std (measured max |z| 1.8 over these seeds; the fixed tie 1e-4 gave
    up to 16, and says so: its continuity residuals are far beyond their process noise)."""
    nominal, truth = _disturbed(seed, std)
    ident = identify(nominal)
    assert 0.05 * 0.058 * std**2 < ident.process_noise < 20 * 0.058 * std**2, ident.process_noise
    z = {n: (ident.params[n] - truth[n]) / ident.std[n] for n in ident.names}
    assert max(map(abs, z.values())) < 3.0, z
    assert ident.problems == ()
    if std == 1.0:
        with pytest.warns(IdentificationWarning, match="process noise is too small"):
            tight = identify(nominal, process_noise=1e-4)
        assert tight.process_noise == pytest.approx(1e-4) and tight.tie_chi2 > 5.0


def _noise_frames(rec, seed: int = 0) -> np.ndarray:
    """Frames of the recording's camera with no spot: its dark level and noise."""
    cam = rec.camera
    base = np.broadcast_to(np.asarray(cam.baseline, dtype=float), rec.frames.shape)
    var = pixel_variance(base, read_noise=cam.read_noise, gain=cam.gain, bits=cam.bits)
    return np.round(base + np.sqrt(var) * np.random.default_rng(seed).normal(size=base.shape))


@pytest.mark.slow
def test_frames_without_a_spot_are_flagged_not_confident():
    """Before: "converged" with damping 1e-16 +- 6e-4 and brightness 0.002. Now every
    problem is said (a warning each, and in the TOML header)."""
    _, nominal, _ = off_recording(0, ISSUE_OFFSETS, frames=8)
    blank = dataclasses.replace(nominal, frames=_noise_frames(nominal))
    with pytest.warns(IdentificationWarning) as caught:
        ident = identify(blank)
    assert ident.problems and len(caught) == len(ident.problems)
    text = " ".join(ident.problems)
    assert "not determined" in text or "sits at its bound" in text
    assert all(f"# WARNING: {p}" in ident.dumps() for p in ident.problems)


@pytest.mark.slow
def test_a_spot_that_never_moves_is_refused_or_flagged():
    """One frame repeated: the inputs move a mirror the frames say is still. Before: a
    "converged" fit with nothing said. Now it is refused (a degenerate Fisher information)
    or every problem is said (the residual far above the noise)."""
    _, nominal, _ = off_recording(0, ISSUE_OFFSETS, frames=20)
    still = dataclasses.replace(nominal, frames=np.repeat(nominal.frames[:1], 20, axis=0))
    try:
        with pytest.warns(IdentificationWarning):
            ident = identify(still)
    except IdentificationError as exc:
        assert "Fisher information" in str(exc)
    else:
        assert ident.chi2_dof > CHI2_LIMIT and ident.problems


def test_a_degenerate_fisher_information_is_refused():
    names = ["a", "b", "c"]
    good = np.diag([1.0, 4.0, 9.0])
    _degenerate(names, good)  # no error
    v = np.array([1.0, 1.0, 1e-7])
    nearly = np.outer(v, v) + np.diag([0.0, 0.0, 1e-30]) + 1e-16 * np.eye(3)  # a and b are one parameter
    with pytest.raises(IdentificationError, match="degenerate"):
        _degenerate(names, nearly)
    with pytest.raises(IdentificationError, match="singular"):
        _degenerate(names, np.diag([1.0, 0.0, 1.0]))
    assert issubclass(IdentificationError, ValueError) and issubclass(IdentificationWarning, Warning)


def test_the_goodness_of_fit_and_an_unconverged_fit():
    _, nominal, _ = off_recording(0, ISSUE_OFFSETS, frames=4)
    ident = identify(nominal, process_noise=1e-4)
    H, W = nominal.camera.shape
    assert ident.dof == 4 * H * W + 3 * 2 - (4 * 2 + 5)  # pixels and ties less the unknowns
    assert abs(ident.chi2_dof - 1.0) < 0.1 and ident.problems == ()
    assert ident.Q.shape == (2, 2) and ident.process_noise == pytest.approx(1e-4)
    assert "chi2 per degree of freedom" in ident.dumps()
    with pytest.warns(IdentificationWarning, match="did not converge"):
        short = identify(nominal, process_noise=1.0, max_iter=1)
    assert not short.converged and any("did not converge" in p for p in short.problems)


@pytest.mark.parametrize("axes", [1, 2])
def test_the_jacobians_are_central_differences_of_the_model(axes):
    """The image and continuity derivatives by every frame's state and every parameter (the
    plant's sensitivities through the renderer's tangents, the kernel's Jacobian) equal
    central differences of the predicted frames and of the continuity residuals."""
    from estimators.sysid.identify import _Problem
    from estimators.sysid.model import AxisModel

    _, nominal, _ = off_recording(0, ISSUE_OFFSETS, frames=3, axes=axes)
    models = [AxisModel.from_plant(p) for p in nominal.plants]
    prob = _Problem(nominal, 3, models, "scale", np.eye(2 * axes))
    rng = np.random.default_rng(1)
    theta = np.concatenate([m.theta0 for m in models] + [np.zeros(len(prob.kernel_names))])
    theta = theta * (1 + 0.02 * rng.normal(size=theta.size)) + 0.01 * (np.arange(theta.size) >= prob.n_plant)
    X = nominal.states[:: nominal.timing.frame_steps][:3] * 0.9
    img, e, Jimg, D, F = prob.evaluate(theta, X, True)
    nx = prob.nx
    for k in range(theta.size):
        h = 1e-6 * max(abs(theta[k]), 1e-3)
        step = np.zeros(theta.size)
        step[k] = h
        hi, ehi, *_ = prob.evaluate(theta + step, X, False)
        lo, elo, *_ = prob.evaluate(theta - step, X, False)
        fd = (hi - lo) / (2 * h)
        assert np.abs(fd - Jimg[:, nx + k]).max() <= 1e-5 * np.abs(Jimg[:, nx + k]).max() + 1e-9, k
        if k < prob.n_plant:  # e_j = x_{j+1} - As x_j - Bs u_j: d e / d theta = -D_j
            assert np.allclose((ehi - elo) / (2 * h), -D[:, :, k], rtol=1e-5, atol=1e-9 * np.abs(D).max()), k
    for i in range(nx):
        h = 1e-6 * max(np.abs(X[:, i]).max(), 1e-3)
        step = np.zeros_like(X)
        step[:, i] = h
        hi, *_ = prob.evaluate(theta, X + step, False)
        lo, *_ = prob.evaluate(theta, X - step, False)
        fd = (hi - lo) / (2 * h)
        assert np.abs(fd - Jimg[:, i]).max() <= 1e-5 * np.abs(Jimg[:, i]).max() + 1e-9, i
    # the continuity residual, a second way: the lifted model's own next start
    lifted = lift([discretize(m.plant(t), nominal.timing.tf) for m, t in zip(models, prob.plant_theta(theta))],
                  nominal.timing, axes)
    assert np.allclose(e, X[1:] - lifted.next_start(X[:-1], prob.U[:-1]), rtol=1e-12, atol=1e-9)
    assert np.array_equal(F, lifted.As)
