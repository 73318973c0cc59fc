"""The canonical and lag parametrizations (estimators.sysid.model): the nominal back bit for bit
for random plants, the coefficients are what they say, exact sensitivities (central differences
of the lifted matrices), derived figures and their derivatives, and bad nominals refused naming
the field."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st
from sysid_worlds import assert_sensitivities, lag_plant

from blur_env import Plant, Timing
from blur_env.errors import InvalidInputError, InvalidValueError
from blur_env.plant import is_unstable
from blur_env.validation import ModelWarning
from estimators.sysid.model import (
    AxisModel,
    CanonicalModel,
    LagModel,
    Parametrization,
    parametrization,
)

TIMING = Timing(frame_steps=40, exposure_steps=10)
#: A perturbed plant may be unstable (a lightly damped random pole): legal here.
pytestmark = pytest.mark.filterwarnings("ignore::blur_env.validation.ModelWarning")


def random_plant(n: int, seed: int, scale: float = 1.0) -> Plant:
    """A random stable SISO plant of order ``n`` in random coordinates: poles of real part in
    [-3, -0.05] scale (complex pairs and real poles), a random state basis, random B and C."""
    rng = np.random.default_rng(seed)
    blocks, k = [], 0
    while k < n:
        if n - k >= 2 and rng.random() < 0.6:
            re, im = -scale * rng.uniform(0.05, 3.0), scale * rng.uniform(0.5, 30.0)
            blocks.append(np.array([[re, im], [-im, re]]))
            k += 2
        else:
            blocks.append(np.array([[-scale * rng.uniform(0.05, 30.0)]]))
            k += 1
    A = np.zeros((n, n))
    i = 0
    for b in blocks:
        m = len(b)
        A[i:i + m, i:i + m] = b
        i += m
    T = rng.normal(size=(n, n)) + 2.0 * np.eye(n)
    Ti = np.linalg.inv(T)
    return Plant(A=Ti @ A @ T, B=Ti @ rng.normal(size=(n, 1)), C=rng.normal(size=(1, n)) @ T)


def _transfer(plant: Plant, s: complex) -> complex:
    n = plant.n
    return complex((plant.C @ np.linalg.solve(s * np.eye(n) - plant.A, plant.B))[0, 0] + plant.D[0, 0])


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 4), st.integers(0, 2**32 - 1), st.sampled_from([0.1, 1.0, 30.0]))
def test_the_nominal_coefficients_give_the_nominal_plant_bit_for_bit(n, seed, scale):
    plant = random_plant(n, seed, scale)
    model = CanonicalModel.from_plant(plant)
    assert isinstance(model, Parametrization) and model.names == (*(f"a{k}" for k in range(n)),
                                                                   *(f"b{k}" for k in range(n)))
    assert model.plant(model.theta0) == plant  # A, B, C, D and Bw exactly
    if n == 2 and np.all(np.linalg.eigvals(plant.A).imag != 0):  # resonant: the second-order model too
        second = AxisModel.from_plant(plant)
        assert second.plant(second.theta0) == plant
    A, B = model.matrices(model.theta0)
    assert np.array_equal(A, plant.A) and np.array_equal(B, plant.B)
    # the coefficients are the plant's transfer function's
    a, b = model.theta0[:n], model.theta0[n:]
    assert np.allclose(np.poly(plant.A)[1:][::-1], a, rtol=1e-7, atol=1e-9 * np.abs(a).max())
    for s in (0.3j * scale, (1.0 + 2.0j) * scale):
        want = np.polyval(b[::-1], s) / np.polyval(np.concatenate([[1.0], a[::-1]]), s)
        assert abs(_transfer(plant, s) - want) <= 1e-7 * abs(want) + 1e-12


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(0.5, 2.0), st.floats(0.3, 3.0), st.floats(0.5, 2.0),
       st.floats(0.2, 5.0))
def test_a_mirror_behind_a_lag_gives_its_nominal_and_its_parameters(seed, fw, fz, fg, fp):
    """For random lag plants (random mirror, gain and rate, a lag of any DC gain k): the nominal
    back bit for bit; any (omega, zeta, gain, p) gives that characteristic polynomial, DC gain
    and lag pole, C the nominal's."""
    rng = np.random.default_rng(seed)
    w, z, g, p = rng.uniform(5, 100), rng.uniform(0.005, 0.5), rng.uniform(0.5, 5.0), rng.uniform(10, 500)
    base = lag_plant(w, z, g, p)
    k = rng.uniform(0.5, 2.0)
    plant = Plant(A=base.A, B=base.B * k, C=base.C)
    model = LagModel.from_plant(plant)
    assert model.plant(model.theta0) == plant
    assert np.allclose(model.theta0, [w, z, g * k, p], rtol=1e-12)
    theta = [w * fw, z * fz, g * fg, p * fp]
    q = model.plant(theta)
    wn, zn = theta[0], theta[1]
    want = np.polymul([1.0, 2 * zn * wn, wn * wn], [1.0, theta[3]])
    assert np.allclose(np.poly(q.A), want, rtol=1e-9)
    assert np.isclose(q.dc_gain(), theta[2], rtol=1e-9) and np.array_equal(q.C, plant.C)
    assert np.array_equal(q.A[2, :2], [0.0, 0.0]) and q.A[2, 2] == -theta[3]  # the structure stays


def _resonant_elsewhere() -> Plant:
    """A resonant plant with a zero in coordinates that are not the canonical ones."""
    T = np.array([[2.0, 0.5], [-0.3, 1.5]])
    Ti = np.linalg.inv(T)
    return Plant(A=Ti @ np.array([[0.0, -300.0], [1.0, -0.9]]) @ T, B=Ti @ np.array([[1.0], [0.2]]),
                 C=np.array([[0.0, 700.0]]) @ T)


@pytest.mark.parametrize("plant", [Plant.fsm(), _resonant_elsewhere()])
def test_a_second_order_nominal_gives_the_second_order_model_bit_for_bit(plant):
    model = AxisModel.from_plant(plant)
    assert model.plant(model.theta0) == plant
    canonical = CanonicalModel.from_plant(plant)
    names, values, _ = canonical.derived(canonical.theta0)
    assert names == ("natural_frequency", "damping", "gain")
    assert np.allclose(values, model.theta0, rtol=1e-10)


@pytest.mark.parametrize("n, seed", [(1, 0), (2, 1), (3, 2), (3, 3), (4, 4)])
def test_the_canonical_sensitivities_are_central_differences(n, seed):
    model = CanonicalModel.from_plant(random_plant(n, seed, 3.0))
    rng = np.random.default_rng(seed)
    assert_sensitivities(model, model.theta0 * (1 + 0.03 * rng.normal(size=2 * n)), TIMING)


def test_the_lag_sensitivities_are_central_differences():
    model = LagModel.from_plant(lag_plant(20.0, 0.015, 2.25, 50.0))
    assert_sensitivities(model, model.theta0 * np.array([1.03, 1.4, 0.9, 1.1]), TIMING)


def _assert_derived_derivatives(model: CanonicalModel, theta: np.ndarray, jac: np.ndarray) -> None:
    for p in range(model.size):
        h = 1e-6 * model.scales(theta)[p]
        step = np.zeros(model.size)
        step[p] = h
        _, hi, _ = model.derived(theta + step)
        _, lo, _ = model.derived(theta - step)
        fd = (hi - lo) / (2 * h)
        assert np.allclose(fd, jac[:, p], rtol=1e-5, atol=1e-7 * np.abs(jac).max()), p


@pytest.mark.parametrize("plant, want", [
    (lag_plant(), (("natural_frequency", "damping", "rate", "gain"), [20.0, 0.015, 50.0, 2.25])),
    (random_plant(4, 11, 3.0), None),
    (random_plant(3, 5), None),
])
def test_the_derived_figures_and_their_derivatives(plant, want):
    model = CanonicalModel.from_plant(plant)
    names, values, jac = model.derived(model.theta0)
    poles = np.linalg.eigvals(plant.A)
    assert values[names.index("gain")] == pytest.approx(plant.dc_gain(), rel=1e-9)
    for name, v in zip(names, values):
        if name.startswith("natural_frequency"):
            assert np.min(np.abs(np.abs(poles[poles.imag > 0]) - v)) < 1e-8 * v, name
        if name.startswith("rate"):
            assert np.min(np.abs(-poles.real - v)) < 1e-8 * v, name
    _assert_derived_derivatives(model, model.theta0, jac)
    if want is not None:
        assert names == want[0]
        assert np.allclose(values, want[1], rtol=1e-9)


def test_the_gain_is_the_dc_gain_without_the_feedthrough():
    """D = 0.5 on the paper's mirror: gain = b0 / a0 = -C A^-1 B = 2.25 (as AxisModel's), the
    plant's DC gain D plus it, 2.75."""
    fsm = Plant.fsm()
    plant = Plant(A=fsm.A, B=fsm.B, C=fsm.C, D=[[0.5]])
    canonical, second = CanonicalModel.from_plant(plant), AxisModel.from_plant(plant)
    names, values, _ = canonical.derived(canonical.theta0)
    gain = values[names.index("gain")]
    assert plant.dc_gain() == pytest.approx(2.75, rel=1e-12)
    assert gain == pytest.approx(2.25, rel=1e-12) and second.theta0[2] == pytest.approx(2.25, rel=1e-12)
    assert gain == pytest.approx(float(-(plant.C @ np.linalg.solve(plant.A, plant.B))[0, 0]), rel=1e-12)
    assert canonical.plant(canonical.theta0) == plant and second.plant(second.theta0) == plant  # D kept


@pytest.mark.parametrize("zeta", [1.0, 1.0 - 1e-9, 1.0 + 1e-9, 0.999, 1.5, 0.015])
def test_second_order_figures_at_any_damping(zeta):
    """n = 2: natural_frequency = sqrt(a0), damping = a1 / (2 sqrt(a0)) whatever zeta (a
    critically damped nominal once gave rate1 = rate2 = 20 with a NaN Jacobian, and near
    zeta = 1 the names flipped with np.roots' rounding); finite derivatives equal to
    central differences; the AxisModel's parameters."""
    w = 20.0
    plant = Plant(A=[[0.0, -w * w], [1.0, -2 * zeta * w]], B=[[1.0], [0.0]], C=[[0.0, 900.0]])
    model = CanonicalModel.from_plant(plant)
    names, values, jac = model.derived(model.theta0)
    assert names == ("natural_frequency", "damping", "gain")
    assert np.allclose(values, AxisModel.from_plant(plant).theta0, rtol=1e-12)
    assert np.all(np.isfinite(jac))
    _assert_derived_derivatives(model, model.theta0, jac)


@settings(max_examples=50, deadline=None)
@given(st.floats(0.1, 1000.0), st.floats(1e-3, 5.0), st.integers(0, 2**32 - 1))
@example(264.0, 3.0, 279)  # a stiff overdamped plant in coordinates of condition number 1825
@example(1000.0, 5.0, 279)
def test_second_order_figures_are_the_axis_models_for_any_plant(w, zeta, seed):
    """Any resonant or overdamped second-order plant in random coordinates: the canonical
    model's derived figures are the AxisModel's parameters, their Jacobian finite."""
    rng = np.random.default_rng(seed)
    T = rng.normal(size=(2, 2)) + 2.0 * np.eye(2)
    Ti = np.linalg.inv(T)
    plant = Plant(A=Ti @ np.array([[0.0, -w * w], [1.0, -2 * zeta * w]]) @ T, B=Ti @ np.array([[w * w], [0.0]]),
                  C=np.array([[0.0, 1.0]]) @ T)
    model = CanonicalModel.from_plant(plant)
    names, values, jac = model.derived(model.theta0)
    assert names == ("natural_frequency", "damping", "gain") and np.all(np.isfinite(jac))
    # the random coordinates cost digits: A formed in them carries rounding of eps cond(T)^2 ||A||,
    # which moves the slowest pole |lambda_min| (w, or w (zeta - sqrt(zeta^2 - 1)) overdamped) by
    # that over it (a stiff plant in cond(T) = 1825 lost 7.6e-5 at w = 264, zeta = 3; 3000 random
    # plants came within 0.35 of 1e-12 times this bound)
    slowest = w * (zeta - np.sqrt(zeta * zeta - 1.0)) if zeta > 1.0 else w
    bound = np.linalg.cond(T) ** 2 * max(w * w, 2.0 * zeta * w, 1.0) / slowest
    assert np.allclose(values, [w, zeta, 1.0], rtol=max(1e-10, 1e-11 * bound))
    assert np.allclose(values, AxisModel.from_plant(plant).theta0, rtol=1e-12)


def test_repeated_poles_have_no_delta_method_std():
    """n = 3 with a double real pole (s + 5)^2 (s + 20): the two repeated rates have NaN
    Jacobian rows (no delta method where p'(s) = 0), the third rate and the gain finite."""
    a = np.poly([-5.0, -5.0, -20.0])[1:][::-1]  # (a0, a1, a2)
    A = np.zeros((3, 3))
    A[1:, :-1] = np.eye(2)
    A[:, -1] = -a
    plant = Plant(A=A, B=[[100.0], [0.0], [0.0]], C=[[0.0, 0.0, 1.0]])
    model = CanonicalModel.from_plant(plant)
    names, values, jac = model.derived(model.theta0)
    assert names == ("rate1", "rate2", "rate3", "gain")
    assert np.allclose(values, [5.0, 5.0, 20.0, 100.0 / 500.0], rtol=1e-6)
    assert np.all(np.isnan(jac[:2, :3])) and np.all(jac[:2, 3:] == 0.0)  # the rates do not depend on b
    assert np.all(np.isfinite(jac[2:]))


def test_the_canonical_and_second_order_maps_are_one_algorithm():
    """For n = 2 the second-order model's T and the canonical model's are the same map, and
    both refuse the same unobservable nominal naming the field."""
    for plant in (Plant.fsm(), _resonant_elsewhere()):
        second, canonical = AxisModel.from_plant(plant), CanonicalModel.from_plant(plant)
        assert np.array_equal(second.T, canonical.T) and np.array_equal(second.T_inv, canonical.T_inv)
    blind = Plant(A=[[-1.0, 0.0], [0.0, -1.0]], B=[[1.0], [1.0]], C=[[1.0, 1.0]])
    for cls in (AxisModel, CanonicalModel):
        with pytest.raises(InvalidValueError, match="not observable") as exc:
            cls.from_plant(blind, "recording.plants[2]")
        assert exc.value.field == "recording.plants[2]"


def test_is_unstable_is_the_plants_own_warning_threshold():
    """blur_env.plant.is_unstable: what Plant warns about (not a marginal mode); the
    parametrizations' unstable() uses it."""
    cases = [([[0.0, -400.0], [1.0, 0.3]], True), ([[0.0, -400.0], [1.0, 0.0]], False),
             ([[0.0, 0.0], [1.0, 0.0]], False), ([[0.0, -400.0], [1.0, -0.6]], False), ([[1e-3]], True)]
    for A, unstable in cases:
        assert is_unstable(A) is unstable, A
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ModelWarning)
            Plant(A=A, B=np.ones((len(A), 1)), C=np.ones((1, len(A))))
        assert any("is unstable" in str(w.message) for w in caught) is unstable, A


def test_a_double_integrator_gets_the_frame_rate_as_its_scale():
    """Every a_k = 0: the coefficients' natural sizes at r = 1 / frame_period (not 1e-300,
    which flagged a0 undetermined in every fit): a_k = C(2, k) r^(2 - k)."""
    plant = Plant(A=[[0.0, 0.0], [1.0, 0.0]], B=[[1.0], [0.0]], C=[[0.0, 1.0]])
    model = CanonicalModel.from_plant(plant, frame_period=0.01)
    assert np.array_equal(model.theta0[:2], [0.0, 0.0])
    assert np.allclose(model.scale[:2], [1e4, 200.0], rtol=1e-12)
    assert np.allclose(model.std_limits(model.theta0, 0.1)[:2], [1e3, 20.0], rtol=1e-12)


@pytest.mark.parametrize("value, error", [(0.0, InvalidValueError), (-0.01, InvalidValueError),
                                          (float("inf"), InvalidValueError), ("0.01", InvalidInputError)])
def test_a_bad_frame_period_is_refused_naming_it(value, error):
    for build in (lambda: CanonicalModel.from_plant(Plant.fsm(), frame_period=value),
                  lambda: parametrization(Plant.fsm(), "canonical", frame_period=value)):
        with pytest.raises(error, match="frame_period") as exc:
            build()
        assert exc.value.field == "frame_period"


@pytest.mark.parametrize("lag", ["yes", 1, None])
def test_a_lag_that_is_not_a_bool_is_refused(lag):
    with pytest.raises(InvalidInputError, match="lag must be True or False") as exc:
        parametrization(lag_plant(), "second_order", lag=lag)
    assert exc.value.field == "lag"


def test_the_checks_a_parametrization_gives():
    model = CanonicalModel.from_plant(lag_plant())
    assert model.bounded == () and model.kind == "canonical"
    # a numerator coefficient the nominal has 0 is judged by its natural size, not by 0
    limits = model.std_limits(model.theta0, 0.1)
    assert np.all(limits > 0) and limits[4] == pytest.approx(0.1 * 45000.0 / 20000.0 ** (1 / 3), rel=1e-9)
    unstable = model.theta0.copy()
    unstable[0] = -unstable[0]  # a0 < 0: a real pole in the right half plane
    assert model.unstable(unstable) and not model.unstable(model.theta0)
    assert model.admissible(unstable) and not model.admissible(model.theta0 * np.array([1, 1, -1e3, 1, 1, 1]))
    assert not model.admissible(np.full(6, np.nan))
    lag = LagModel.from_plant(lag_plant())
    assert lag.bounded == (0, 1, 3) and not lag.admissible([20.0, 0.015, 2.25, -1.0]) and lag.kind == "lag"
    assert lag.std_limits(lag.theta0, 0.1)[1] == pytest.approx(0.015)  # the damping ratio: its own value
    second = AxisModel.from_plant(Plant.fsm())
    assert second.std_limits(second.theta0, 0.1).tolist() == pytest.approx([2.0, 0.015, 0.225])
    assert "own value" in lag.limit_reason(1, 0.1) and lag.limit_reason(0, 0.1) == "0.1 times its magnitude"
    assert "natural size" in model.limit_reason(4, 0.1) and "nominal's" in model.limit_reason(3, 0.1)
    assert AxisModel.from_plant(Plant.fsm()).derived(np.array([20.0, 0.015, 2.25]))[0] == ()


def test_bad_nominals_are_refused_naming_the_field():
    with pytest.raises(InvalidInputError, match="must be a blur_env.Plant") as exc:
        CanonicalModel.from_plant("fsm", "recording.plants[0]")
    assert exc.value.field == "recording.plants[0]"
    blind = Plant(A=[[-1.0, 0.0, 0.0], [0.0, -2.0, 0.0], [0.0, 0.0, -3.0]], B=[[1.0], [1.0], [1.0]],
                  C=[[1.0, 1.0, 0.0]])
    with pytest.raises(InvalidValueError, match="not observable") as exc:
        CanonicalModel.from_plant(blind, "recording.plants[1]")
    assert exc.value.field == "recording.plants[1]"
    good = lag_plant()
    A, B, C = good.A.copy(), good.B.copy(), good.C.copy()
    cases = [
        (Plant.fsm(), "got order 2"),
        (Plant(A=A + np.array([[0, 0, 0], [0, 0, 0], [1.0, 0, 0]]), B=B, C=C), r"A\[2, :2\]"),
        (Plant(A=A * np.array([[1, 1, 1], [1, 1, 1], [1, 1, -1.0]]), B=B, C=C), "no lag rate"),
        (Plant(A=A, B=B + np.array([[1.0], [0], [0]]), C=C), r"B\[:2\]"),
        (Plant(A=A, B=B, C=C + np.array([[0, 0, 1.0]])), r"C\[0, 2\]"),
        (Plant(A=A * np.array([[1, 1, 0], [1, 1, 0], [1, 1, 1.0]]), B=B, C=C), "does not drive the mirror"),
        (Plant(A=A * np.array([[1, -1, 1], [1, 1, 1], [1, 1, 1.0]]), B=B, C=C), "no positive natural frequency"),
    ]
    for plant, message in cases:
        with pytest.raises(InvalidValueError, match=message) as exc:
            LagModel.from_plant(plant, "recording.plants[0]")
        assert exc.value.field == "recording.plants[0]", message  # the field; "(its mirror)" in the message
        assert "mirror behind a" in str(exc.value) or "recording.plants[0] (its mirror):" in str(exc.value)
    with pytest.raises(InvalidValueError, match="plant must be one of") as exc:
        parametrization(Plant.fsm(), "cubic")
    assert exc.value.field == "plant"
    with pytest.raises(InvalidValueError, match="holds a lag already") as exc:
        parametrization(good, "canonical", lag=True)
    assert exc.value.field == "lag"
    assert isinstance(parametrization(good, "canonical"), CanonicalModel)
    assert isinstance(parametrization(good, "second_order", lag=True), LagModel)
    assert isinstance(parametrization(Plant.fsm()), AxisModel)
