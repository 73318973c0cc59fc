"""Propositions 1 and 2 (eq. 26-31): local observability of MBEp with a delta kernel."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from blur_env import GaussianKernel, Plant, Timing, discretize
from blur_env.moments import (
    kernel_moment_function,
    moment_composition_matrix,
    moment_orders,
    path_moment_vector,
)
from estimators.core.lifting import lift
from estimators.core.observability import (
    distinct_count,
    extended_observability,
    is_observable,
    mbep_locally_observable,
    mbep_sequence_locally_observable,
    mbep_sequence_sufficient,
    mbep_sufficient,
    moment_jacobian,
    numerical_rank,
    scaled_singular_values,
    sequence_moment_jacobian,
)

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None)
FSM = discretize(Plant.fsm(), 1e-3)
X0 = np.array([1.2, 0.25])
NE, N = 100, 400


def _moments(A, C, x0, Ne, p):
    """m_1..m_p of the delta-kernel frame, eq. 35-36 (the reference for finite differences)."""
    y = extended_observability(A, C, Ne) @ x0
    return np.array([np.mean(y**r) for r in range(1, p + 1)])


def test_extended_observability_rows():
    O = extended_observability(FSM.A, FSM.C, 5)
    assert O.shape == (5, 2)
    for k in range(5):
        np.testing.assert_allclose(O[k], FSM.C[0] @ np.linalg.matrix_power(FSM.A, k), atol=1e-15)


def test_fsm_single_image():
    for p in (2, 3, 4):
        assert mbep_locally_observable(FSM.A, FSM.C, X0, NE, p)
        assert mbep_sufficient(FSM.A, FSM.C, X0, NE, p)
        assert numerical_rank(moment_jacobian(FSM.A, FSM.C, X0, NE, p)) == 2
    # the first moment alone: one linear output, rank 1 < n = 2
    J1 = moment_jacobian(FSM.A, FSM.C, X0, NE, 1)
    assert J1.shape == (1, 2) and numerical_rank(J1) == 1
    assert not mbep_locally_observable(FSM.A, FSM.C, X0, NE, 1)
    assert not mbep_sufficient(FSM.A, FSM.C, X0, NE, 1)


def test_first_moment_row_is_the_lifted_cs():
    lf = lift(Plant.fsm(), Timing(frame_steps=N, exposure_steps=NE))
    np.testing.assert_allclose(moment_jacobian(FSM.A, FSM.C, X0, NE, 1), lf.Cs, rtol=1e-12)
    S = sequence_moment_jacobian(FSM.A, FSM.C, X0, NE, N, 1, 3)
    np.testing.assert_allclose(S[0], lf.Cs[0], rtol=1e-12)
    np.testing.assert_allclose(S[1], lf.Cs[0] @ lf.As, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(S[2], lf.Cs[0] @ lf.As @ lf.As, rtol=1e-10, atol=1e-14)


def test_fsm_sequence_of_first_moments():
    assert not mbep_sequence_locally_observable(FSM.A, FSM.C, X0, NE, N, 1, 1)
    assert not mbep_sequence_sufficient(FSM.A, FSM.C, X0, NE, N, 1, 1)
    for J in (2, 3, 5):
        assert mbep_sequence_locally_observable(FSM.A, FSM.C, X0, NE, N, 1, J)
        assert mbep_sequence_sufficient(FSM.A, FSM.C, X0, NE, N, 1, J)
    assert mbep_sequence_locally_observable(FSM.A, FSM.C, X0, NE, N, 2, 1)


def test_repeated_outputs_fail_the_sufficient_condition():
    zero = np.zeros(2)  # x0 = 0: y == 0 on every step, one distinct value
    for p in (1, 2, 5):
        assert not mbep_sufficient(FSM.A, FSM.C, zero, NE, p)
        assert not mbep_locally_observable(FSM.A, FSM.C, zero, NE, p)
        assert not mbep_sequence_sufficient(FSM.A, FSM.C, zero, NE, N, p, 1)
    # a constant output (an integrator at rest away from zero): q = 1 in every frame
    A = np.array([[1.0, 0.0], [0.0, 0.5]])
    C = np.array([[1.0, 1.0]])
    x0 = np.array([2.0, 0.0])
    assert is_observable(A, C)
    assert distinct_count(extended_observability(A, C, 10) @ x0) == 1
    assert not mbep_sufficient(A, C, x0, 10, 4)
    assert not mbep_locally_observable(A, C, x0, 10, 4)
    assert not mbep_sequence_sufficient(A, C, x0, 10, 20, 4, 1)
    # two frames: one distinct value each, sum_j min(p, q_j) = 2 >= n
    assert mbep_sequence_sufficient(A, C, x0, 10, 20, 4, 2) is True


def test_unobservable_pair():
    A = np.diag([0.9, 0.5])
    C = np.array([[1.0, 0.0]])
    assert not is_observable(A, C)
    x0 = np.array([1.0, 1.0])
    assert not mbep_sufficient(A, C, x0, 50, 3)
    assert not mbep_locally_observable(A, C, x0, 50, 3)
    assert not mbep_sequence_locally_observable(A, C, x0, 50, 100, 3, 4)
    assert is_observable(FSM.A, FSM.C)


def test_distinct_count():
    assert distinct_count([1.0, 1.0, 2.0, 2.0 + 1e-14, 3.0]) == 3
    assert distinct_count(np.zeros(7)) == 1
    assert distinct_count([-1.0, 1.0]) == 2


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: moment_jacobian(np.eye(2), [[1.0, 0.0], [0.0, 1.0]], X0, 5, 2), "single"),
        (lambda: moment_jacobian(np.eye(2), [1.0, 0.0], [1.0], 5, 2), "x0"),
        (lambda: moment_jacobian(np.eye(2), [1.0, 0.0], X0, 5, 0), "p"),
        (lambda: moment_jacobian(np.eye(2), [1.0, 0.0], X0, 0, 2), "Ne"),
        (lambda: moment_jacobian(np.ones((2, 3)), [1.0, 0.0], X0, 5, 2), "square"),
        (lambda: sequence_moment_jacobian(np.eye(2), [1.0, 0.0], X0, 5, 10, 2, 0), "J"),
    ],
)
def test_bad_arguments_raise(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def _system(rng, n, kind):
    """Random discrete (A, C, x0); ``kind`` plants rank-deficient cases among generic ones."""
    T = rng.normal(size=(n, n)) + 2 * np.eye(n)
    lam = rng.uniform(-0.95, 0.95, size=n)
    x0 = rng.normal(size=n)
    if kind == "fixed_point":  # eigenvalue 1 and x0 its eigenvector: y constant
        lam[0] = 1.0
        x0 = T[:, 0] * rng.uniform(0.5, 2.0)
    elif kind == "alternating":  # eigenvalue -1: y alternates between two values
        lam[0] = -1.0
        x0 = T[:, 0] * rng.uniform(0.5, 2.0)
    elif kind == "zero":
        x0 = np.zeros(n)
    A = T @ np.diag(lam) @ np.linalg.inv(T)
    C = rng.normal(size=(1, n))
    return A, C, x0


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 4),
    Ne=st.integers(1, 25),
    p=st.integers(1, 5),
    kind=st.sampled_from(["generic", "generic", "fixed_point", "alternating", "zero"]),
)
def test_rank_matches_finite_differences(seed, n, Ne, p, kind):
    rng = np.random.default_rng(seed)
    A, C, x0 = _system(rng, n, kind)
    J, mag = moment_jacobian(A, C, x0, Ne, p, return_magnitude=True)
    Jfd = np.empty_like(J)
    for k in range(n):
        h = 1e-6 * max(1.0, np.abs(x0).max())
        dx = np.zeros(n)
        dx[k] = h
        Jfd[:, k] = (_moments(A, C, x0 + dx, Ne, p) - _moments(A, C, x0 - dx, Ne, p)) / (2 * h)
    # entrywise against the magnitude of the summed terms (cancellation leaves rounding only)
    err = np.abs(J - Jfd) / (mag.max(axis=1, keepdims=True) + 1e-6 * mag.max() + 1e-300)
    assert err.max() < 1e-6
    # ranks agree where the rank is well defined (no singular value in the grey zone); the
    # finite differences get the same scaling as the analytic Jacobian
    s = scaled_singular_values(J, mag)
    assume(not np.any((s > 1e-9) & (s < 1e-4)))
    rank_fd = numerical_rank(Jfd, 1e-6, mag)
    assert numerical_rank(J, 1e-6, mag) == rank_fd
    assert mbep_locally_observable(A, C, x0, Ne, p) == (rank_fd >= n)


def test_sufficient_conditions_counterexample():
    # A = -1, Ne = 2: y = (c, -c), q = 2 distinct values, (A, C) observable, min(p, q) = 1 = n:
    # the paper's S.1.1-S.1.2 hold, but m1 = 0 for every x0 and N.1.1 fails
    A, C, x0 = np.array([[-1.0]]), np.array([[1.0]]), np.array([0.7])
    assert mbep_sufficient(A, C, x0, 2, 1)
    J = moment_jacobian(A, C, x0, 2, 1)
    np.testing.assert_array_equal(J, [[0.0]])
    assert not mbep_locally_observable(A, C, x0, 2, 1)
    # the second moment (y^2 = c^2) restores it
    assert mbep_locally_observable(A, C, x0, 2, 2)


@SETTINGS
@given(
    seed=st.integers(0, 2**32 - 1),
    n=st.integers(1, 3),
    Ne=st.integers(1, 8),
    p=st.integers(1, 3),
    J=st.integers(1, 4),
)
def test_sequence_jacobian_matches_finite_differences(seed, n, Ne, p, J):
    rng = np.random.default_rng(seed)
    A, C, x0 = _system(rng, n, "generic")
    Nf = Ne + 3
    M = sequence_moment_jacobian(A, C, x0, Ne, Nf, p, J)
    assert M.shape == (J * p, n)

    def stacked(x):
        AN = np.linalg.matrix_power(A, Nf)
        out, xj = [], x
        for _ in range(J):
            out.append(_moments(A, C, xj, Ne, p))
            xj = AN @ xj
        return np.concatenate(out)

    Mfd = np.empty_like(M)
    for k in range(n):
        h = 1e-6 * max(1.0, np.abs(x0).max())
        dx = np.zeros(n)
        dx[k] = h
        Mfd[:, k] = (stacked(x0 + dx) - stacked(x0 - dx)) / (2 * h)
    scale = max(np.abs(M).max(), 1e-12)
    np.testing.assert_allclose(M / scale, Mfd / scale, rtol=0, atol=1e-6)


@pytest.mark.parametrize("mode", ["point", "integrated"])
def test_gaussian_kernel_jacobian_is_triangular_times_delta_jacobian(mode):
    """Eq. 14: the Gaussian kernel's moment Jacobian is a unit lower-triangular block of the
    composition matrix times the delta-kernel one, so Propositions 1-2 carry over."""
    p, Ne = 4, 20
    kernel = GaussianKernel(sigma=15.0, center=(800.0, 0.0))
    K = moment_composition_matrix(moment_orders(p, 1), kernel_moment_function(kernel, mode, "center"))
    cols = [r * (p + 1) for r in range(1, p + 1)]  # m^delta_r0, r = 1..p
    T = K[:, cols]
    np.testing.assert_array_equal(np.diag(T), np.ones(p))
    np.testing.assert_array_equal(np.triu(T, 1), np.zeros((p, p)))
    O = extended_observability(FSM.A, FSM.C, Ne)

    def h(x):
        return K @ path_moment_vector((O @ x)[:, None], p)

    J = T @ moment_jacobian(FSM.A, FSM.C, X0, Ne, p)
    step = 1e-6 * np.abs(X0)
    fd = np.stack([(h(X0 + e) - h(X0 - e)) / (2 * e[i]) for i, e in enumerate(np.diag(step))], axis=1)
    np.testing.assert_allclose(J, fd, rtol=1e-6, atol=1e-9 * np.abs(J).max())
    assert numerical_rank(J) == numerical_rank(moment_jacobian(FSM.A, FSM.C, X0, Ne, p)) == 2
