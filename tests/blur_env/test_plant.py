"""Plant: the paper's FSM, zero-order-hold discretization and input validation."""

from __future__ import annotations

import re
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import cont2discrete

from blur_env import DiscretePlant, InvalidInputError, Plant, Timing, TipTiltMirrorEnv, discretize
from blur_env.plant import StackedPlant, controllability_gramian, stack_axes
from blur_env.validation import ModelWarning

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None)


@pytest.fixture(scope="module")
def vectors(paper_vector):
    """The test vector of tests/data/README.md (one frame of the paper's scene)."""
    return paper_vector


def _zoh(plant: Plant, tf: float):
    Ad, Bd, Cd, Dd, _ = cont2discrete((plant.A, plant.B, plant.C, plant.D), tf, method="zoh")
    return Ad, Bd, Cd, Dd


def _random_stable(rng: np.random.Generator, n: int) -> Plant:
    M = rng.normal(size=(n, n)) * rng.uniform(0.1, 50.0)
    shift = np.max(np.linalg.eigvals(M).real) + rng.uniform(0.1, 10.0)
    A = M - shift * np.eye(n)  # every eigenvalue strictly in the left half-plane
    return Plant(
        A=A,
        B=rng.normal(size=(n, 1)),
        C=rng.normal(size=(1, n)),
        D=rng.normal(size=(1, 1)),
        Bw=rng.normal(size=(n, 1)),
    )


def test_fsm_matrices():
    p = Plant.fsm()
    np.testing.assert_array_equal(p.A, [[0.0, -400.0], [1.0, -0.6]])
    np.testing.assert_array_equal(p.B, [[1.0], [0.0]])
    np.testing.assert_array_equal(p.C, [[0.0, 900.0]])
    np.testing.assert_array_equal(p.D, [[0.0]])
    np.testing.assert_array_equal(p.Bw, p.B)  # default: disturbance at the input
    assert p.n == 2
    assert p.A.shape == (2, 2) and p.B.shape == (2, 1) and p.C.shape == (1, 2)
    # natural frequency 20 rad/s, damping 0.015: s^2 + 0.6 s + 400
    np.testing.assert_allclose(np.poly(p.A), [1.0, 0.6, 400.0], rtol=1e-12)
    # DC gain D - C A^-1 B = 900 / 400
    assert p.dc_gain() == pytest.approx(900.0 / 400.0, rel=1e-12)


def test_fsm_matrices_are_read_only():
    p = Plant.fsm()
    with pytest.raises(ValueError):
        p.A[0, 0] = 1.0
    d = p.discretize(1e-3)
    with pytest.raises(ValueError):
        d.A[0, 0] = 1.0


def test_one_dimensional_b_and_c_read_as_column_and_row():
    p = Plant(A=[[0.0, -400.0], [1.0, -0.6]], B=[1.0, 0.0], C=[0.0, 900.0], D=0.0)
    assert p.B.shape == (2, 1)
    assert p.C.shape == (1, 2)
    assert p.D.shape == (1, 1)


@pytest.mark.parametrize("tf", [1e-4, 1e-3, 1e-2, 0.1])
def test_discretize_fsm_matches_scipy(tf):
    p = Plant.fsm()
    d = discretize(p, tf)
    Ad, Bd, Cd, Dd = _zoh(p, tf)
    assert isinstance(d, DiscretePlant)
    assert d.tf == tf and d.n == 2
    np.testing.assert_allclose(d.A, Ad, rtol=1e-11, atol=1e-14)
    np.testing.assert_allclose(d.B, Bd, rtol=1e-11, atol=1e-16)
    np.testing.assert_array_equal(d.C, Cd)
    np.testing.assert_array_equal(d.D, Dd)
    np.testing.assert_allclose(d.Bw, Bd, rtol=1e-11, atol=1e-16)  # Bw = B by default


@SETTINGS
@given(
    n=st.integers(1, 4),
    seed=st.integers(0, 2**32 - 1),
    tf=st.floats(1e-4, 5e-2),
)
def test_discretize_random_stable_matches_scipy(n, seed, tf):
    rng = np.random.default_rng(seed)
    p = _random_stable(rng, n)
    d = p.discretize(tf)
    Ad, Bd, Cd, Dd = _zoh(p, tf)
    scale_a = max(1.0, np.abs(Ad).max())
    np.testing.assert_allclose(d.A, Ad, rtol=1e-9, atol=1e-12 * scale_a)
    np.testing.assert_allclose(d.B, Bd, rtol=1e-9, atol=1e-12 * max(np.abs(Bd).max(), 1e-300))
    np.testing.assert_array_equal(d.C, Cd)
    np.testing.assert_array_equal(d.D, Dd)
    # Bw is discretized like another input column
    _, Bwd, _, _ = _zoh(Plant(A=p.A, B=p.Bw, C=p.C, D=p.D), tf)
    np.testing.assert_allclose(d.Bw, Bwd, rtol=1e-9, atol=1e-12 * max(np.abs(Bwd).max(), 1e-300))


def test_discretize_reproduces_test_vector(vectors):
    v = vectors
    p = Plant(A=v["Ac"], B=v["Bc"], C=v["C"])
    d = discretize(p, float(v["tf"]))
    np.testing.assert_allclose(d.A, v["Ad"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(d.B, v["Bd"], rtol=0, atol=1e-12)
    # and the test vector's plant is the paper's FSM
    np.testing.assert_array_equal(p.A, Plant.fsm().A)
    np.testing.assert_array_equal(p.C, Plant.fsm().C)


def test_discretized_states_reproduce_test_vector(vectors):
    v = vectors
    d = Plant.fsm().discretize(float(v["tf"]))
    x = v["x0"].astype(float)
    states = [x]
    for u in v["inputs"]:
        x = d.A @ x + d.B[:, 0] * u
        states.append(x)
    states = np.array(states)
    scale = np.abs(v["states"]).max()
    np.testing.assert_allclose(states, v["states"], rtol=0, atol=1e-10 * scale)
    y = states[:-1] @ d.C[0]
    np.testing.assert_allclose(y, v["outputs"], rtol=0, atol=1e-10 * np.abs(v["outputs"]).max())


@pytest.mark.parametrize("bad", [0.0, -1e-3, float("nan"), float("inf")])
def test_discretize_bad_tf(bad):
    with pytest.raises(ValueError, match="tf"):
        discretize(Plant.fsm(), bad)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_a_raises(bad):
    with pytest.raises(ValueError, match=r"Plant\.A"):
        Plant(A=[[0.0, bad], [1.0, -0.6]], B=[[1.0], [0.0]], C=[[0.0, 900.0]])


@pytest.mark.parametrize(
    "A", [[[0.0, -400.0, 1.0], [1.0, -0.6, 0.0]], [[1.0, 2.0]], np.zeros((2, 2, 2))]
)
def test_non_square_a_raises(A):
    with pytest.raises(ValueError, match=r"Plant\.A"):
        Plant(A=A, B=[[1.0], [0.0]], C=[[0.0, 900.0]])


@pytest.mark.parametrize(
    ("field", "kwargs"),
    [
        ("B", {"B": [[1.0], [0.0], [0.0]]}),
        ("B", {"B": [[1.0, 0.0]]}),
        ("B", {"B": np.ones((2, 2))}),
        ("C", {"C": [[0.0, 900.0, 1.0]]}),
        ("C", {"C": [[0.0], [900.0]]}),
        ("D", {"D": [[0.0, 0.0]]}),
        ("Bw", {"Bw": [[1.0], [0.0], [0.0]]}),
    ],
)
def test_mismatched_shapes_raise(field, kwargs):
    base = {"A": [[0.0, -400.0], [1.0, -0.6]], "B": [[1.0], [0.0]], "C": [[0.0, 900.0]]}
    base.update(kwargs)
    with pytest.raises(ValueError, match=rf"Plant\.{field}\b"):
        Plant(**base)


@pytest.mark.parametrize("field", ["B", "C", "D", "Bw"])
def test_non_finite_other_matrices_raise(field):
    base = {
        "A": [[0.0, -400.0], [1.0, -0.6]],
        "B": [[1.0], [0.0]],
        "C": [[0.0, 900.0]],
        "D": [[0.0]],
        "Bw": [[1.0], [0.0]],
    }
    arr = np.array(base[field], dtype=float)
    arr.flat[0] = np.nan
    base[field] = arr
    with pytest.raises(ValueError, match=rf"Plant\.{field}\b"):
        Plant(**base)


def test_non_numeric_matrix_raises_type_error():
    with pytest.raises(TypeError, match=r"Plant\.A"):
        Plant(A=[["a", "b"], ["c", "d"]], B=[[1.0], [0.0]], C=[[0.0, 900.0]])


def test_dc_gain_singular_a_is_infinite():
    p = Plant(A=[[0.0, 1.0], [0.0, 0.0]], B=[[0.0], [1.0]], C=[[1.0, 0.0]])
    assert p.dc_gain() == float("inf")


def test_plants_compare_by_value():
    assert Plant.fsm() == Plant.fsm()
    assert Plant.fsm() != Plant(A=[[0, -100], [1, -5]], B=[1, 0], C=[0, 50])
    assert discretize(Plant.fsm(), 1e-3) == discretize(Plant.fsm(), 1e-3)
    assert discretize(Plant.fsm(), 1e-3) != discretize(Plant.fsm(), 2e-3)


# --- the exception rule, overflow -----------------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("A", "abc"),
        ("A", [[True]]),
        ("A", np.array([[1j]])),
        ("A", np.array([[1.0 + 0j]])),  # complex even with a zero imaginary part: never cast quietly
        ("A", [[1, 2], [3]]),
        ("B", [["1"]]),
        ("C", [[None]]),
        ("D", [[False]]),
        ("Bw", "x"),
    ],
)
def test_matrix_of_the_wrong_kind_raises_invalid_input(field, value):
    base = {"A": [[-1.0]], "B": [[1.0]], "C": [[1.0]]}
    base[field] = value
    with pytest.raises(InvalidInputError, match=rf"Plant\.{field}\b"):
        Plant(**base)


def test_empty_plant_raises():
    with pytest.raises(ValueError, match=r"Plant\.A"):
        Plant(A=np.zeros((0, 0)), B=np.zeros((0, 1)), C=np.zeros((1, 0)))


@pytest.mark.parametrize(("plant", "tf"), [("a", 1e-3), (None, 1e-3), (Plant.fsm(), "a"), (Plant.fsm(), True)])
def test_discretize_wrong_kind_raises_invalid_input(plant, tf):
    with pytest.raises(InvalidInputError, match=r"discretize: (plant|tf)"):
        discretize(plant, tf)


@pytest.mark.filterwarnings("ignore::blur_env.validation.ModelWarning")  # unstable on purpose
@pytest.mark.parametrize(
    ("kwargs", "tf"),
    [
        ({"A": [[1e6]], "B": [[1.0]], "C": [[1.0]]}, 1e-3),
        ({"A": [[0.0, -1e300], [1.0, 0.0]], "B": [[1.0], [0.0]], "C": [[0.0, 1.0]]}, 1e-3),
        ({"A": [[-1.0]], "B": [[1e308]], "C": [[1.0]], "Bw": [[1.0]]}, 1e3),
    ],
)
def test_discretization_that_overflows_raises_naming_plant_and_tf(kwargs, tf):
    with pytest.raises(ValueError, match=rf"plant \(A=.*overflows at Tf={tf!r}: .* not finite") as info:
        discretize(Plant(**kwargs), tf)
    assert not isinstance(info.value, InvalidInputError)
    # and so does the env that would step it
    with pytest.raises(ValueError, match="overflows at Tf"):
        TipTiltMirrorEnv(plant=Plant(**kwargs), timing=Timing(tf=tf))


# --- controllability_gramian, stack_axes -----------------------------------------------------------


@pytest.mark.parametrize("steps", [0, 1, 2, 3, 7, 8, 100, 401])
def test_controllability_gramian_is_the_sum(steps):
    d = discretize(Plant.fsm(), 1e-3)
    powers = [np.linalg.matrix_power(d.A, k) for k in range(steps)]
    want = sum((P @ d.B @ d.B.T @ P.T for P in powers), np.zeros((2, 2)))
    got = controllability_gramian(d.A, d.B, steps)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-300)
    np.testing.assert_array_equal(got, got.T)


def test_controllability_gramian_several_inputs_and_1d_b():
    rng = np.random.default_rng(1)
    A = 0.5 * rng.normal(size=(3, 3))
    B = rng.normal(size=(3, 2))
    want = sum(np.linalg.matrix_power(A, k) @ B @ B.T @ np.linalg.matrix_power(A, k).T for k in range(9))
    np.testing.assert_allclose(controllability_gramian(A, B, 9), want, rtol=1e-12)
    np.testing.assert_allclose(
        controllability_gramian(A, B[:, 0], 9), controllability_gramian(A, B[:, :1], 9), rtol=0
    )


def test_controllability_gramian_is_fast_for_long_horizons():
    d = discretize(Plant.fsm(), 1e-3)
    W = controllability_gramian(d.A, d.B, 10**6)  # log2 products, not a million
    assert np.all(np.isfinite(W))


@pytest.mark.parametrize(
    ("args", "exc", "match"),
    [
        (([[1.0]], [[1.0]], -1), ValueError, "steps"),
        (([[1.0]], [[1.0]], 2.0), InvalidInputError, "steps"),
        (([[1.0, 0.0]], [[1.0]], 2), ValueError, "A must be"),
        (([[1.0]], [[1.0], [2.0]], 2), ValueError, "B"),
        (([["a"]], [[1.0]], 2), InvalidInputError, "A"),
        (([[np.nan]], [[1.0]], 2), ValueError, "A"),
    ],
)
def test_controllability_gramian_bad_input(args, exc, match):
    with pytest.raises(exc, match=match):
        controllability_gramian(*args)


def test_stack_axes_is_block_diagonal():
    a = discretize(Plant.fsm(), 1e-3)
    b = discretize(Plant(A=[[0.0, -100.0], [1.0, -5.0]], B=[1.0, 0.0], C=[0.0, 50.0], D=[[0.5]],
                         Bw=[0.0, 2.0]), 1e-3)
    s = stack_axes([a, b])
    assert isinstance(s, StackedPlant)
    assert s.axes == 2 and s.nx == 4 and s.orders == (2, 2) and s.tf == 1e-3
    np.testing.assert_array_equal(s.A[:2, :2], a.A)
    np.testing.assert_array_equal(s.A[2:, 2:], b.A)
    np.testing.assert_array_equal(s.A[:2, 2:], 0.0)
    np.testing.assert_array_equal(s.B, [[a.B[0, 0], 0], [a.B[1, 0], 0], [0, b.B[0, 0]], [0, b.B[1, 0]]])
    np.testing.assert_array_equal(s.Bw[2:, 1], b.Bw[:, 0])
    np.testing.assert_array_equal(s.C, [[0.0, 900.0, 0.0, 0.0], [0.0, 0.0, 0.0, 50.0]])
    np.testing.assert_array_equal(s.D, [0.0, 0.5])
    for arr in (s.A, s.B, s.Bw, s.C, s.D):
        assert not arr.flags.writeable
    one = stack_axes(a)
    np.testing.assert_array_equal(one.A, a.A)
    assert one.D.shape == (1,)


def test_stack_axes_bad_input():
    d = discretize(Plant.fsm(), 1e-3)
    with pytest.raises(InvalidInputError, match="stack_axes"):
        stack_axes([d, Plant.fsm()])
    with pytest.raises(InvalidInputError, match="stack_axes"):
        stack_axes(3)
    with pytest.raises(ValueError, match="empty"):
        stack_axes([])
    with pytest.raises(ValueError, match="same period"):
        stack_axes([d, discretize(Plant.fsm(), 2e-3)])


@pytest.mark.parametrize(
    ("A", "steps"),
    [(2 * np.eye(2), 2000), (np.diag([2.0, 0.5]), 2000), ([[1e200]], 3), (np.array([[3.0, 1.0], [0.0, -3.0]]), 1000)],
)
def test_controllability_gramian_overflow_is_inf_never_nan(A, steps):
    n = np.shape(A)[0]
    with np.errstate(over="raise", invalid="raise"):  # no overflow warning escapes either
        W = controllability_gramian(A, np.ones((n, 1)), steps)
    assert not np.any(np.isnan(W))
    assert np.any(np.isposinf(W))
    assert np.all(np.isfinite(W) | np.isposinf(W))  # +inf where out of range, never -inf
    np.testing.assert_array_equal(W, W.T)


def test_controllability_gramian_near_the_float_limit_stays_exact():
    W = controllability_gramian([[2.0]], [[1.0]], 510)  # sum 4^k = (4^510 - 1) / 3 ~ 1.5e307
    np.testing.assert_allclose(W, [[(4.0**510 - 1) / 3]], rtol=1e-12)
    assert np.isposinf(controllability_gramian([[2.0]], [[1.0]], 513)[0, 0])


@pytest.mark.filterwarnings("ignore::blur_env.validation.ModelWarning")  # unstable on purpose
def test_env_halves_the_gramian_horizon_of_a_plant_that_overflows_in_one_frame():
    # 400 steps of e^1 growth: the one-frame Gramian overflows, the env draws x(0) anyway
    plant = Plant(A=[[1000.0, 0.0], [0.0, -5.0]], B=[[1.0], [1.0]], C=[[1e-300, 1.0]])
    d = discretize(plant, 1e-3)
    assert not np.all(np.isfinite(controllability_gramian(d.A, d.B, 400)))
    env = TipTiltMirrorEnv(plant=plant, max_frames=2)
    _, info = env.reset(seed=0)
    assert np.all(np.isfinite(info["state"]))
    assert all(np.all(np.isfinite(c)) for c in env._init_cov)


@pytest.mark.parametrize(("args", "field"), [(("a", 1e-3), "plant"), ((Plant.fsm(), "a"), "tf")])
def test_discretize_names_a_bad_argument(args, field):
    with pytest.raises(InvalidInputError, match=field):
        discretize(*args)


# legal but useless plants: a ModelWarning naming the matrix --------------------------------


def _no_model_warning(make):
    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelWarning)
        return make()


def test_the_paper_mirror_and_marginal_modes_are_not_warned_about():
    """Integrators and undamped oscillators (a disturbance model's) sit on the imaginary axis:
    rounding must not make them 'unstable'."""
    w = 2 * np.pi * 50.0
    lag = [[0.0, -400.0, 0.0, 0.0], [1.0, -0.6, 0.0, 0.0], [0.0, 0.0, 0.0, w], [0.0, 0.0, -w, 0.0]]
    for make in (Plant.fsm, lambda: Plant(A=[[0.0, 1.0], [0.0, 0.0]], B=[0.0, 1.0], C=[1.0, 0.0]),
                 lambda: Plant(A=lag, B=[1.0, 0, 0, 0], C=[0, 900.0, 0, 0]),
                 lambda: Plant(A=[[0.0]], B=[1.0], C=[1.0]), lambda: Plant(A=[[-1e-12]], B=[1.0], C=[1.0])):
        _no_model_warning(make)


@pytest.mark.parametrize(
    ("A", "shown"),
    [([[0.0, -400.0], [1.0, 5.0]], "2.5+19.8431j"), ([[100.0]], "100"), ([[1e-3]], "0.001"),
     ([[1e200, 0.0], [0.0, -1.0]], "1e+200")],
)
def test_an_unstable_plant_is_warned_about_naming_the_eigenvalue(A, shown):
    n = len(A)
    with pytest.warns(ModelWarning, match=rf"^Plant.A is unstable: its eigenvalue {re.escape(shown)} has a positive "
                                          r"real part \(a mode that grows e-fold every [\d.e+-]+ s\)") as record:
        p = Plant(A=A, B=[1.0] + [0.0] * (n - 1), C=[0.0] * (n - 1) + [1.0])
    assert p.A.tolist() == A  # legal: built
    assert [w.message.field for w in record] == ["Plant.A"]


def test_a_zero_output_matrix_is_warned_about():
    with pytest.warns(ModelWarning, match=r"^Plant.C is zero, got C=\[\[0.0, 0.0\]\]: the state never reaches the "
                                          r"output, so the spot never moves with the mirror \(every frame shows"):
        Plant(A=[[0.0, -400.0], [1.0, -0.6]], B=[1.0, 0.0], C=[0.0, 0.0])
    with pytest.warns(ModelWarning, match=r"only the feedthrough D u moves it"):
        Plant(A=[[-1.0]], B=[1.0], C=[0.0], D=[[2.0]])


def test_a_zero_input_matrix_is_warned_about():
    with pytest.warns(ModelWarning, match=r"^Plant.B is zero, got B=\[\[0.0\], \[0.0\]\]: the inputs \(the actions\) "
                                          r"never move the mirror's state \(they do nothing at all\)"):
        Plant(A=[[0.0, -400.0], [1.0, -0.6]], B=[0.0, 0.0], C=[0.0, 900.0])


def test_the_warning_points_at_the_code_that_built_the_plant():
    with pytest.warns(ModelWarning) as record:
        Plant(A=[[1.0]], B=[1.0], C=[1.0])
    assert record[0].filename == __file__


def test_each_model_warning_carries_the_matrix_it_names():
    with pytest.warns(ModelWarning) as record:
        Plant(A=[[1.0]], B=[0.0], C=[0.0])
    assert [w.message.field for w in record] == ["Plant.C", "Plant.B", "Plant.A"]
    assert all(str(w.message).startswith(w.message.field + " ") for w in record)


def test_model_warnings_can_be_silenced_as_one_category():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        warnings.simplefilter("ignore", ModelWarning)
        Plant(A=[[1.0]], B=[0.0], C=[0.0])
    assert issubclass(ModelWarning, RuntimeWarning)


def test_an_unstable_plant_still_runs_in_the_env():
    """Legal (a controller may be meant to stabilize it): the env is built, with the warning."""
    with pytest.warns(ModelWarning, match="unstable"):
        env = TipTiltMirrorEnv(plant=Plant(A=[[0.0, -400.0], [1.0, 0.5]], B=[1.0, 0.0], C=[0.0, 900.0]), max_frames=1)
    env.reset(seed=0)
    env.step(np.zeros(1, np.float32))
