"""identify(plant="canonical") and identify(lag=True): the truth recovered from recordings of the
true plant with a nominal model a few % off (several offset sets, both signs), the IBE on the
identified model, the canonical second-order fit against the second-order one, the model's
Jacobians, the result and its TOML, and the errors."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest
from sysid_worlds import (
    ISSUE_OFFSETS,
    LAG_OFFSETS,
    lag_recording,
    mirror,
    off_recording,
    output_and_state_errors,
    output_error,
)

from blur_env.config import load_config
from blur_env.errors import InvalidValueError
from estimators import IBE, identify
from estimators.sysid import IdentificationWarning
from estimators.sysid.identify import UNDETERMINED, _checks, _derived, _no_std_problems, _Problem, _problems
from estimators.sysid.model import CanonicalModel, LagModel, parametrization

#: The mirror's nominal off in both directions (the second-order tests' sets).
OFFSETS = [
    ISSUE_OFFSETS,
    {"natural_frequency": 0.95, "damping": 0.8, "brightness": 0.9, "width": 0.95, "gain": 1.0},
    {"natural_frequency": 0.97, "damping": 1.3, "brightness": 0.92, "width": 1.04, "gain": 0.95},
]
#: The mirror behind a lag, its nominal off in both directions (the lag's rate too).
LAG_SETS = [
    LAG_OFFSETS,
    {"natural_frequency": 0.96, "damping": 0.8, "brightness": 0.9, "width": 0.96, "gain": 1.03, "rate": 1.08},
    {"natural_frequency": 1.03, "damping": 0.85, "brightness": 1.06, "width": 0.97, "gain": 0.96, "rate": 1.12},
]


def _z(ident, truth: dict) -> dict:
    """Every reported figure's error in its reported standard deviations (parameters and
    derived figures)."""
    std = ident.std | ident.derived_std
    values = ident.params | ident.derived
    return {n: (values[n] - truth[n]) / std[n] for n in truth}


def _kernel_truth(offsets: dict) -> dict:
    return {"kernel.brightness": 1.0 / offsets["brightness"], "kernel.width": 1.0 / offsets["width"]}


def _prefixed(names, values) -> dict:
    return {f"axis0.{n}": float(v) for n, v in zip(names, values)}


@pytest.mark.slow
@pytest.mark.parametrize("seed, offsets", [(0, OFFSETS[0]), (1, OFFSETS[1]), (2, OFFSETS[2])])
def test_canonical_second_order_recovers_the_truth_and_agrees_with_the_second_order_fit(seed, offsets):
    """The 4 coefficients, the kernel and the derived natural frequency, damping and gain
    within 3 reported std of the truth; the derived figures within 0.3 std of the
    second-order fit's (its own parameters), their std no smaller; the IBE on the identified
    model within 1.5x its true-model error."""
    rec, nominal, truth = off_recording(seed, offsets)
    with warnings.catch_warnings():
        warnings.simplefilter("error", IdentificationWarning)
        ident = identify(nominal, plant="canonical")
        second = identify(nominal)
    assert ident.parametrization == "canonical" and ident.problems == () and ident.converged
    assert ident.names == ("axis0.a0", "axis0.a1", "axis0.b0", "axis0.b1", "kernel.brightness", "kernel.width")
    assert ident.derived_names == ("axis0.natural_frequency", "axis0.damping", "axis0.gain")
    true = CanonicalModel.from_plant(mirror())
    z = _z(ident, _prefixed(true.names, true.theta0) | _kernel_truth(offsets) | {
        n: truth[n] for n in ("axis0.natural_frequency", "axis0.damping", "axis0.gain")})
    assert max(map(abs, z.values())) < 3.0, z
    for name in ident.derived_names:
        assert abs(ident.derived[name] - second.params[name]) < 0.3 * second.std[name], name
        assert ident.derived_std[name] >= 0.99 * second.std[name], name
    e_true = output_error(rec, IBE(**rec.model_kwargs()))
    e_ident = output_error(rec, IBE(**ident.model_kwargs()))
    assert e_ident <= 1.5 * e_true, (e_ident, e_true)


@pytest.mark.slow
@pytest.mark.parametrize("seed, offsets", [(0, LAG_SETS[0]), (1, LAG_SETS[1]), (2, LAG_SETS[2])])
def test_the_mirror_behind_a_lag_lag_true_and_canonical_third_order(seed, offsets):
    """The issue's scene "the mirror behind a 50 /s actuator lag", 20 frames: lag=True's
    (omega, zeta, gain, p) and the canonical form's 6 coefficients (with the derived natural
    frequency, damping, lag rate and gain) within 3 reported std of the truth; the IBE's
    output error on either identified model within 1.5x its true-model error, while on the
    nominal it is far off. The states: lag=True keeps them (the mirror's within 2x of the true
    model's, measured 1.05-1.53x; the actuator within 20x, see below); the canonical model's output is right
    but its other states are ``T_nom^-1 z``, not the physical ones (the true plant's ``T``
    is another): its mirror-rate and actuator errors far above lag=True's (measured on seed 0:
    actuator 35.8 against 0.0275, mirror rate 0.70 against 0.0018)."""
    rec, nominal, plant = lag_recording(seed, offsets)
    e_true, s_true = output_and_state_errors(rec, IBE(**rec.model_kwargs()))
    assert output_error(rec, IBE(**nominal.model_kwargs())) > 10 * e_true
    lag = LagModel.from_plant(plant)
    canonical = CanonicalModel.from_plant(plant)
    states = {}
    physical = {"axis0.natural_frequency": 20.0, "axis0.damping": 0.015, "axis0.gain": 2.25}
    for options, truth in (
        ({"lag": True}, _prefixed(lag.names, lag.theta0) | _kernel_truth(offsets)),
        ({"plant": "canonical"}, _prefixed(canonical.names, canonical.theta0) | _kernel_truth(offsets)
         | physical | {"axis0.rate": 50.0}),
    ):
        with warnings.catch_warnings():
            warnings.simplefilter("error", IdentificationWarning)
            ident = identify(nominal, **options)
        assert ident.problems == () and ident.x0.shape == (20, 3), options
        z = _z(ident, truth)
        assert set(truth) <= set(ident.names) | set(ident.derived_names)
        assert max(map(abs, z.values())) < 3.0, (options, z)
        e_ident, states[ident.parametrization] = output_and_state_errors(rec, IBE(**ident.model_kwargs()))
        assert e_ident <= 1.5 * e_true, (options, e_ident, e_true)
    # the mirror's states within 2x of the true model's (measured 1.05-1.53x); the actuator,
    # which a frame 0.4 s long nearly forgets, within 20x: the true model's IBE keeps it at its
    # prior (the frame informs it less than ten times the prior does), the identified model's
    # IBE not on every seed (seeds 1 and 2: 0.017 and 0.038 against 0.0019 and 0.0038; the
    # true model's own error before that rule was of the former's size, 0.0275 on seed 0;
    # why the rule's test comes out otherwise on the identified model is open)
    assert np.all(states["lag"][:2] <= 2.0 * s_true[:2]), (states, s_true)
    assert states["lag"][2] <= 20.0 * s_true[2], (states, s_true)
    # the mirror's rate, the actuator: the canonical model's states are not the physical ones
    assert states["canonical"][0] > 30 * states["lag"][0] and states["canonical"][2] > 100 * states["lag"][2], states


@pytest.mark.parametrize("kind, lag", [("canonical", False), ("second_order", True)])
def test_the_jacobians_are_central_differences_of_the_model(kind, lag):
    """The image and continuity derivatives by every canonical coefficient or lag parameter
    (through the renderer's tangents) equal central differences of the model."""
    _, nominal, _ = lag_recording(0, LAG_OFFSETS, frames=3)
    models = [parametrization(p, kind, lag) for p in nominal.plants]
    prob = _Problem(nominal, 3, models, "scale", np.eye(3))
    rng = np.random.default_rng(2)
    theta = np.concatenate([m.theta0 for m in models] + [np.zeros(len(prob.kernel_names))])
    theta = theta * (1 + 0.01 * rng.normal(size=theta.size)) + 0.01 * (np.arange(theta.size) >= prob.n_plant)
    X = nominal.states[:: nominal.timing.frame_steps][:3]
    img, e, Jimg, D, _ = prob.evaluate(theta, X, True)
    nx = prob.nx
    scales = np.concatenate([models[0].scales(theta[:prob.n_plant]), np.ones(len(prob.kernel_names))])
    for k in range(theta.size):
        h = 1e-6 * scales[k]
        step = np.zeros(theta.size)
        step[k] = h
        hi, ehi, *_ = prob.evaluate(theta + step, X, False)
        lo, elo, *_ = prob.evaluate(theta - step, X, False)
        fd = (hi - lo) / (2 * h)
        assert np.abs(fd - Jimg[:, nx + k]).max() <= 2e-5 * np.abs(Jimg[:, nx + k]).max() + 1e-9, k
        if k < prob.n_plant:
            assert np.allclose((ehi - elo) / (2 * h), -D[:, :, k], rtol=2e-5, atol=1e-8 * np.abs(D[:, :, k]).max()), k


def test_the_result_and_its_toml_reload_bit_for_bit(tmp_path):
    """A canonical fit's header lists the coefficients and the derived figures; a lag fit's
    TOML reloads as the identified third-order plant exactly."""
    _, nominal, _ = lag_recording(1, LAG_OFFSETS, frames=4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", IdentificationWarning)  # 4 frames: a parameter may be loose
        canonical = identify(nominal, frames=4, plant="canonical", process_noise=1e-2)
        lag = identify(nominal, frames=4, lag=True, process_noise=1e-2)
    text = canonical.dumps()
    assert "plant 'canonical'" in text and "# derived from them" in text
    assert "axis0.b2" in text and "axis0.rate" in text
    assert canonical.derived_cov.shape == (4, 4) and np.all(np.diag(canonical.derived_cov) > 0)
    assert lag.names[:4] == ("axis0.natural_frequency", "axis0.damping", "axis0.gain", "axis0.lag_rate")
    assert lag.derived_names == () and lag.parametrization == "lag" and "plant 'lag'" in lag.dumps()
    for field, value in (("derived_values", None), ("derived_cov", None), ("derived_values", np.zeros(3)),
                         ("derived_cov", np.zeros((4, 3)))):
        with pytest.raises(InvalidValueError, match=f"Identification.{field} must have shape") as exc:
            dataclasses.replace(canonical, **{field: value})
        assert exc.value.field == f"Identification.{field}"
    for ident in (canonical, lag):
        path = tmp_path / f"{ident.parametrization}.toml"
        ident.to_toml(path)
        loaded = load_config(path)
        assert loaded["plant"][0] == ident.plants[0] and loaded["camera"] == ident.camera
        assert np.array_equal(loaded["plant"][0].C, nominal.plants[0].C)  # the nominal's coordinates
        assert ident.model_kwargs()["plant"][0].n == 3


def test_an_unstable_canonical_fit_is_said():
    _, nominal, _ = lag_recording(0, LAG_OFFSETS, frames=2)
    models = [parametrization(p, "canonical") for p in nominal.plants]
    prob = _Problem(nominal, 2, models, "scale", np.eye(3))
    theta = np.concatenate([models[0].theta0, np.zeros(2)])
    theta[0] = -theta[0]  # a0 < 0: a pole in the right half plane
    values = theta.copy()
    values[-2:] = 1.0
    checks = _checks(prob, theta, values)
    problems = _problems(list(models[0].names) + ["kernel.brightness", "kernel.width"], values,
                         np.diag(np.full(8, 1e-12)), checks, 1.0, True)
    assert len(problems) == 1 and "axis 0's identified plant is unstable" in problems[0]
    assert checks["bounded"].tolist() == [False] * 8
    assert checks["limits"][3] == pytest.approx(UNDETERMINED * abs(values[3]))  # b0: its own size


def test_an_unstable_identified_plant_is_said_once(monkeypatch):
    """The fit's optimum replaced by one with a0 < 0 (a pole in the right half plane): one
    IdentificationWarning says it; the identified Plant's own ModelWarning does not repeat it."""
    import importlib

    from blur_env.validation import ModelWarning

    module = importlib.import_module("estimators.sysid.identify")  # the module (the package's name is the function)

    def optimum(prob, theta, X, max_iter, tol):
        t = np.array(theta, dtype=float)
        t[0] = -abs(t[0])  # every stage of the continuation ends there
        cov = np.diag((1e-9 * np.maximum(np.abs(t), 1.0)) ** 2)
        return t, X, {"cost": 1.0, "iterations": 1, "converged": True, "cov": cov, "chi2": float(prob.n_valid),
                      "tie": 0.0, "evidence": 0.0}

    monkeypatch.setattr(module, "_levenberg_marquardt", optimum)
    _, nominal, _ = lag_recording(0, LAG_OFFSETS, frames=2)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ident = identify(nominal, frames=2, plant="canonical", process_noise=1e-2)
    said = [str(w.message) for w in caught if issubclass(w.category, ModelWarning) and "unstable" in str(w.message)]
    assert len(said) == 1 and "identified plant is unstable" in said[0], said
    assert any("identified plant is unstable" in p for p in ident.problems)


def test_the_derived_covariance_is_the_delta_method():
    """_derived's G cov G^T against Monte-Carlo: parameters drawn from a known diagonal
    covariance (0.1 % of each coefficient) through CanonicalModel.derived give the figures'
    stds within 5 % (4000 draws: the sample std's own error about 1.1 %)."""
    _, nominal, _ = lag_recording(0, LAG_OFFSETS, frames=2)
    models = [parametrization(p, "canonical") for p in nominal.plants]
    prob = _Problem(nominal, 2, models, "scale", np.eye(3))
    theta = np.concatenate([models[0].theta0, np.zeros(2)])
    sd = np.concatenate([1e-3 * models[0].scales(models[0].theta0), [0.01, 0.01]])
    derived = _derived(prob, theta, np.diag(sd**2))
    assert derived["derived_names"] == ("axis0.natural_frequency", "axis0.damping", "axis0.rate", "axis0.gain")
    rng = np.random.default_rng(7)
    draws = np.array([models[0].derived(t)[1] for t in theta[:6] + sd[:6] * rng.standard_normal((4000, 6))])
    assert np.allclose(draws.std(axis=0, ddof=1), np.sqrt(np.diag(derived["derived_cov"])), rtol=0.05)
    assert _no_std_problems(derived) == []


def test_repeated_poles_are_said_among_the_problems():
    """A canonical third-order plant at a double pole: its repeated rates' std NaN, said as
    one problem naming them; the others' finite."""
    _, nominal, _ = lag_recording(0, LAG_OFFSETS, frames=2)
    model = parametrization(nominal.plants[0], "canonical")
    prob = _Problem(nominal, 2, [model], "scale", np.eye(3))
    theta = np.concatenate([model.theta0, np.zeros(2)])
    theta[:3] = np.poly([-5.0, -5.0, -20.0])[1:][::-1]  # (s + 5)^2 (s + 20)
    derived = _derived(prob, theta, np.diag(np.full(8, 1e-6)))
    std = np.sqrt(np.diag(derived["derived_cov"]))
    assert np.all(np.isnan(std[:2])) and np.all(np.isfinite(std[2:]))
    assert _no_std_problems(derived) == ["axis0.rate1, axis0.rate2: repeated poles: their figures have no "
                                         "delta-method std (NaN)"]


def test_an_undetermined_parameter_says_the_reason_that_applies():
    """The sentence names the one limit that applies: a damping ratio's own value, a
    parameter's magnitude, a canonical coefficient's natural size (the mirror's b1, 0 on the
    nominal), a kernel factor's value."""
    _, nominal, _ = off_recording(0, ISSUE_OFFSETS, frames=2)
    for kind, loose, want in (("second_order", 1, "a damping ratio's own value"),
                              ("second_order", 0, f"{UNDETERMINED:g} times its magnitude)"),
                              ("canonical", 3, "its natural size"),
                              ("canonical", 2, "the larger of its value and the nominal's"),
                              ("second_order", 3, f"{UNDETERMINED:g} times its value")):
        models = [parametrization(p, kind) for p in nominal.plants]
        prob = _Problem(nominal, 2, models, "scale", np.eye(2))
        theta = np.concatenate([models[0].theta0, np.zeros(2)])
        values = np.concatenate([models[0].theta0, [1.0, 1.0]])
        var = (1e-6 * np.maximum(np.abs(values), 1.0)) ** 2
        var[loose] = (10.0 * max(abs(values[loose]), models[0].scales(models[0].theta0).max())) ** 2
        names = [f"axis0.{n}" for n in models[0].names] + ["kernel.brightness", "kernel.width"]
        problems = _problems(names, values, np.diag(var), _checks(prob, theta, values), 1.0, True)
        assert len(problems) == 1 and names[loose] in problems[0] and want in problems[0], (kind, loose, problems)
        assert ("damping ratio" in problems[0]) == ("damping ratio" in want), problems  # one reason, not all


def test_bad_plant_and_lag_arguments_are_refused_naming_the_field():
    _, second, _ = off_recording(0, ISSUE_OFFSETS, frames=3)
    with pytest.raises(InvalidValueError, match="got order 2") as exc:
        identify(second, lag=True)
    assert exc.value.field == "recording.plants[0]" and "mirror behind a first-order lag" in str(exc.value)
    _, third, _ = lag_recording(0, LAG_OFFSETS, frames=3)
    with pytest.raises(InvalidValueError, match="second-order plants, got order 3") as exc:
        identify(third)
    assert exc.value.field == "recording.plants[0]"
    for kwargs, field in [({"plant": "canonical", "lag": True}, "identify: lag"), ({"plant": "state_space"},
                                                                                    "identify: plant")]:
        with pytest.raises(InvalidValueError) as exc:
            identify(third, **kwargs)
        assert exc.value.field == field
    p = third.plants[0]
    blind = dataclasses.replace(third, plants=(dataclasses.replace(p, C=np.array([[0.0, 0.0, 1.0]])),))
    with pytest.raises(InvalidValueError, match="not observable") as exc:  # the actuator alone: blind to the mirror
        identify(blind, plant="canonical")
    assert exc.value.field == "recording.plants[0]"


@pytest.mark.slow
def test_two_axes_on_a_2d_sensor_canonical():
    """Each axis's coefficients and derived figures, both widths: within 3 std (measured max
    |z| 1.12 over the derived figures and kernel)."""
    offsets = dict(ISSUE_OFFSETS, width=(1.05, 0.97))
    _, nominal, truth = off_recording(0, offsets, frames=8, axes=2)
    ident = identify(nominal, plant="canonical")
    assert ident.names[:8] == tuple(f"axis{a}.{c}{k}" for a in range(2) for c in "ab" for k in range(2))
    assert len(ident.derived_names) == 6 and ident.problems == () and ident.x0.shape == (8, 4)
    true = CanonicalModel.from_plant(mirror())
    z = _z(ident, truth | {f"axis{a}.{n}": v for a in range(2) for n, v in zip(true.names, true.theta0)})
    assert max(map(abs, z.values())) < 3.0, z
