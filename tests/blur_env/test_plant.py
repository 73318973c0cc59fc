"""Plant: the paper's FSM, zero-order-hold discretization and input validation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.signal import cont2discrete

from blur_env import DiscretePlant, Plant, discretize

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
