"""Local observability of the moment-based estimators, Propositions 1 and 2 (eq. 26-31).

Ideal (delta) kernel, no input, one output per fast step, discrete ``(A, C)``. Frame ``j``
of a sequence starts at ``x(j, 0) = A^(jN) x0`` and exposes ``y(j, i) = C A^i x(j, 0)``,
``i < Ne``. Its moments are the path moments (eq. 13, 35-36)::

    m_r(j) = 1/Ne sum_i y(j, i)^r                                  r = 1..p

and their gradient with respect to ``x0`` (eq. 39-41)::

    d m_r(j) / d x0 = (r/Ne) sum_i y(j, i)^(r-1) C A^i A^(jN)
                    = (r/Ne) [y(j,0)^(r-1) ... y(j,Ne-1)^(r-1)] O_Ne A^(jN)

``O_Ne = [C; C A; ...; C A^(Ne-1)]`` (eq. 26). Stacking r = 1..p is the paper's
``bar-C bar-A^(r-1) O_Ne`` (eq. 26-28): the rows of a Vandermonde matrix in the exposed
outputs times ``O_Ne``; stacking frames is eq. 29-31. The row factors ``r/Ne`` do not
change the rank.

A Gaussian kernel changes nothing here: by eq. 14 (one axis, moments about ``eta0``) its
moments are ``m^C_p = sum_r C(p, r) mPsi_{p-r} m_r`` with ``mPsi_0 = 1``, i.e.
``m^C = K vec(m^delta)`` (:func:`blur_env.moments.moment_composition_matrix`) whose block on
``m_1..m_p`` is unit lower triangular (the ``m_0 = 1`` column is constant), so the moment
Jacobian of a Gaussian kernel, point-sampled or pixel-integrated, is that block times
:func:`moment_jacobian`, of the same rank.

Conditions:

- N.1.1 / N.2.1 (necessary, and sufficient for local observability): the stacked
  moment Jacobian has rank ``>= n``.
- S.1.1 / S.2.1: ``(A, C)`` is observable.
- S.1.2: ``min(p, q) >= n``; S.2.2: ``sum_j min(p, q_j) >= n``, with ``q_j`` the number of
  distinct values among ``y(j, 0..Ne-1)`` (the distinct eigenvalues of the paper's
  diagonal ``bar-A_j``; repeated outputs give equal Vandermonde columns).

Ranks are computed after scaling every row and column to unit norm (an invertible
scaling: the rank is unchanged, but moments of different orders and states of different
units no longer swamp one another). The norms are those of the matching sums of absolute
values, so a row that cancels exactly (e.g. ``A = -1``, ``Ne = 2``: ``m_1 = 0`` for every
``x0``) is recognised as zero rather than blown up to unit size; singular values below
``tol`` (default :data:`RANK_TOL` = 1e-10) of that scale count as zero.

Note on the sufficient conditions: they are implemented as the paper states them, but the
paper's proof multiplies a full-row-rank by a full-column-rank matrix and concludes full
rank, which does not hold in general. ``A = -1, C = 1, Ne = 2, p = 1`` (n = 1) meets S.1.1
and S.1.2 (``q = 2``) yet ``m_1 = (y0 - y0)/2 = 0`` carries no information: N.1.1 fails.
:func:`mbep_locally_observable` is the exact local test; the sufficient conditions are a
quick screen on the output's diversity, not a guarantee.
"""

from __future__ import annotations

import numbers

import numpy as np

from blur_env.plant import matrix_powers

__all__ = [
    "distinct_count",
    "extended_observability",
    "is_observable",
    "mbep_locally_observable",
    "mbep_sequence_locally_observable",
    "mbep_sequence_sufficient",
    "mbep_sufficient",
    "moment_jacobian",
    "numerical_rank",
    "scaled_singular_values",
    "sequence_moment_jacobian",
]


# validation ----------------------------------------------------------------------------------
def _square(A) -> np.ndarray:
    M = np.atleast_2d(np.asarray(A, dtype=float))
    if M.ndim != 2 or M.shape[0] != M.shape[1]:
        raise ValueError(f"A must be a square matrix, got shape {np.shape(A)}")
    if not np.all(np.isfinite(M)):
        raise ValueError("A must be finite")
    return M


def _output(C, n: int, single: bool = True) -> np.ndarray:
    M = np.asarray(C, dtype=float)
    if M.ndim == 1:
        M = M[None, :]
    if M.ndim != 2 or M.shape[1] != n:
        raise ValueError(f"C must have shape (1, {n}) (or (m, {n})), got {np.shape(C)}")
    if single and M.shape[0] != 1:
        raise ValueError(f"C must be a single output row (1, {n}) for moments, got {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError("C must be finite")
    return M


def _state(x0, n: int) -> np.ndarray:
    v = np.asarray(x0, dtype=float).reshape(-1)
    if v.shape != (n,):
        raise ValueError(f"x0 must have shape ({n},), got {np.shape(x0)}")
    if not np.all(np.isfinite(v)):
        raise ValueError("x0 must be finite")
    return v


def _count(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


# building blocks ------------------------------------------------------------------------------
def extended_observability(A, C, Ne: int) -> np.ndarray:
    """O_Ne = [C; C A; ...; C A^(Ne-1)], eq. 26: (Ne * m, n) for C of m rows.

    Returns:
        The (Ne * m, n) extended observability matrix, block ``i`` is ``C A^i``.

    Raises:
        ValueError: ``A`` is not a finite square matrix, ``C`` not finite (m, n), or
            ``Ne < 1``.
        TypeError: ``Ne`` is not an integer.
    """
    A = _square(A)
    C = _output(C, A.shape[0], single=False)
    Ne = _count("Ne", Ne, 1)
    return np.einsum("mj,kji->kmi", C, matrix_powers(A, Ne)).reshape(Ne * C.shape[0], A.shape[0])


def moment_jacobian(A, C, x0, Ne: int, p: int, *, return_magnitude: bool = False):
    """d[m_1 .. m_p]/d x0 of one frame exposing y(i) = C A^i x0, i < Ne: (p, n), eq. 39-41.

    Row r (1-based) is ``(r/Ne) [y(0)^(r-1) ... y(Ne-1)^(r-1)] O_Ne`` (eq. 41 with eq. 28).
    With ``return_magnitude``, also the same sum of absolute values,
    ``(r/Ne) |y|^(r-1) |O_Ne|``: the scale against which cancellation is judged in
    :func:`numerical_rank` (a row that sums to rounding noise is zero, not small).

    Returns:
        The (p, n) Jacobian, or ``(J, magnitude)`` with ``return_magnitude``.

    Raises:
        ValueError: ``A`` is not a finite square matrix, ``C`` not a finite single row
            (1, n), ``x0`` not a finite (n,) vector, or a count below 1.
        TypeError: a count is not an integer.
    """
    A = _square(A)
    n = A.shape[0]
    C = _output(C, n)
    x0 = _state(x0, n)
    p = _count("p", p, 1)
    O = extended_observability(A, C, Ne)
    y = O @ x0
    r = np.arange(1, p + 1)
    V = y[None, :] ** (r - 1)[:, None]  # Vandermonde rows y^(r-1); 0^0 = 1
    J = (r[:, None] / Ne) * (V @ O)
    if not return_magnitude:
        return J
    return J, (r[:, None] / Ne) * (np.abs(V) @ np.abs(O))


def sequence_moment_jacobian(
    A, C, x0, Ne: int, N: int, p: int, J: int, *, return_magnitude: bool = False
):
    """The moment Jacobians of J frames with respect to x0, stacked: (J p, n), eq. 29-31.

    Frame j starts at x(j, 0) = A^(jN) x0; its block is ``moment_jacobian(x(j, 0)) A^(jN)``.
    ``return_magnitude``: also the matching sums of absolute values (see
    :func:`moment_jacobian`).

    Returns:
        The (J p, n) stacked Jacobian, or ``(stacked, magnitude)`` with ``return_magnitude``.

    Raises:
        ValueError: ``A`` is not a finite square matrix, ``C`` not a finite single row
            (1, n), ``x0`` not a finite (n,) vector, or a count below 1.
        TypeError: a count is not an integer.
    """
    A = _square(A)
    n = A.shape[0]
    x0 = _state(x0, n)
    N = _count("N", N, 1)
    J = _count("J", J, 1)
    AN = np.linalg.matrix_power(A, N)
    blocks, mags = [], []
    T = np.eye(n)  # A^(jN)
    for _ in range(J):  # J frames: a handful of small matrix products
        Jj, Mj = moment_jacobian(A, C, T @ x0, Ne, p, return_magnitude=True)
        blocks.append(Jj @ T)
        mags.append(Mj @ np.abs(T))
        T = AN @ T
    out = np.vstack(blocks)
    return (out, np.vstack(mags)) if return_magnitude else out


#: Default rank tolerance of :func:`numerical_rank`, relative to the scaled magnitude.
RANK_TOL = 1e-10


def scaled_singular_values(M, magnitude=None) -> np.ndarray:
    """Singular values of M after equilibration, relative to the scaled magnitude's norm.

    Rows, then columns, are divided by the norms of ``magnitude`` (default ``|M|``), a
    nonnegative matrix bounding the terms that were summed into M; the result is divided by
    the largest singular value of the scaled magnitude (>= 1 unless M is all zero). A
    rank-preserving rescaling: moments of different orders and states of different units no
    longer swamp one another, and an entry that cancelled to rounding noise stays tiny.

    Returns:
        The singular values (min(rows, cols),), descending; empty for an empty M.

    Raises:
        ValueError: M is not finite, or ``magnitude`` has another shape.
    """
    M = np.atleast_2d(np.asarray(M, dtype=float))
    if M.size == 0:
        return np.zeros(0)
    if not np.all(np.isfinite(M)):
        raise ValueError("matrix must be finite to take its rank")
    G = np.abs(M) if magnitude is None else np.abs(np.asarray(magnitude, dtype=float))
    if G.shape != M.shape:
        raise ValueError(f"magnitude must have the shape of M {M.shape}, got {G.shape}")
    rn = np.linalg.norm(G, axis=1)
    rn = np.where(rn > 0, rn, 1.0)[:, None]
    M, G = M / rn, G / rn
    cn = np.linalg.norm(G, axis=0)
    cn = np.where(cn > 0, cn, 1.0)[None, :]
    M, G = M / cn, G / cn
    ref = np.linalg.norm(G, 2)
    s = np.linalg.svd(M, compute_uv=False)
    return s / ref if ref > 0 else s


def numerical_rank(M, tol: float | None = None, magnitude=None) -> int:
    """Rank of M: scaled singular values (:func:`scaled_singular_values`) above ``tol``.

    ``tol`` defaults to :data:`RANK_TOL`; ``magnitude`` to ``|M|``.

    Returns:
        The numerical rank, an int.

    Raises:
        ValueError: as :func:`scaled_singular_values`.
    """
    s = scaled_singular_values(M, magnitude)
    return int(np.sum(s > (RANK_TOL if tol is None else tol)))


def distinct_count(values, rtol: float = 1e-9) -> int:
    """Number of distinct values: sorted neighbours closer than ``rtol * max|v|`` are equal.

    Returns:
        The count, an int (0 for no values).
    """
    v = np.sort(np.asarray(values, dtype=float).reshape(-1))
    if v.size == 0:
        return 0
    scale = float(np.max(np.abs(v)))
    gap = rtol * scale if scale > 0 else 0.0
    return int(1 + np.sum(np.diff(v) > gap))


# conditions -----------------------------------------------------------------------------------
def is_observable(A, C, tol: float | None = None) -> bool:
    """Kalman rank test: rank [C; C A; ...; C A^(n-1)] = n (``tol`` as in numerical_rank).

    Returns:
        Whether (A, C) is observable.

    Raises:
        ValueError: ``A`` is not a finite square matrix or ``C`` not finite (m, n).
    """
    A = _square(A)
    n = A.shape[0]
    C = _output(C, n, single=False)
    O = extended_observability(A, C, n)
    mag = extended_observability(np.abs(A), np.abs(C), n)  # |C| |A|^k bounds C A^k
    return numerical_rank(O, 1e-9 if tol is None else tol, mag) == n


def mbep_locally_observable(A, C, x0, Ne: int, p: int, tol: float | None = None) -> bool:
    """N.1.1 of Proposition 1: rank(bar-O O_Ne) = rank(moment_jacobian) >= n (one image).

    Returns:
        Whether MBEp on one image is locally observable at ``x0``.

    Raises:
        ValueError: ``A`` is not a finite square matrix, ``C`` not a finite single row
            (1, n), ``x0`` not a finite (n,) vector, or a count below 1.
        TypeError: a count is not an integer.
    """
    J, mag = moment_jacobian(A, C, x0, Ne, p, return_magnitude=True)
    return numerical_rank(J, tol, mag) >= J.shape[1]


def mbep_sufficient(A, C, x0, Ne: int, p: int, rtol: float = 1e-9) -> bool:
    """S.1.1 and S.1.2 of Proposition 1: (A, C) observable and min(p, q) >= n.

    ``q``: the number of distinct values among the exposed outputs y(0..Ne-1).

    Returns:
        Whether both sufficient conditions hold (a screen, not a guarantee: see the module).

    Raises:
        ValueError: ``A`` is not a finite square matrix, ``C`` not a finite single row
            (1, n), ``x0`` not a finite (n,) vector, or a count below 1.
        TypeError: a count is not an integer.
    """
    A = _square(A)
    n = A.shape[0]
    p = _count("p", p, 1)
    y = extended_observability(A, C, Ne) @ _state(x0, n)
    return is_observable(A, C) and min(p, distinct_count(y, rtol)) >= n


def mbep_sequence_locally_observable(
    A, C, x0, Ne: int, N: int, p: int, J: int, tol: float | None = None
) -> bool:
    """N.2.1 of Proposition 2: the J stacked moment Jacobians (eq. 30-31) have rank >= n.

    Returns:
        Whether MBEp on the J images is locally observable at ``x0``.

    Raises:
        ValueError: ``A`` is not a finite square matrix, ``C`` not a finite single row
            (1, n), ``x0`` not a finite (n,) vector, or a count below 1.
        TypeError: a count is not an integer.
    """
    M, mag = sequence_moment_jacobian(A, C, x0, Ne, N, p, J, return_magnitude=True)
    return numerical_rank(M, tol, mag) >= M.shape[1]


def mbep_sequence_sufficient(
    A, C, x0, Ne: int, N: int, p: int, J: int, rtol: float = 1e-9
) -> bool:
    """S.2.1 and S.2.2 of Proposition 2: (A, C) observable and sum_j min(p, q_j) >= n.

    ``q_j``: the number of distinct values among y(j, 0..Ne-1), frame j starting at A^(jN) x0.

    Returns:
        Whether both sufficient conditions hold (a screen, not a guarantee: see the module).

    Raises:
        ValueError: ``A`` is not a finite square matrix, ``C`` not a finite single row
            (1, n), ``x0`` not a finite (n,) vector, or a count below 1.
        TypeError: a count is not an integer.
    """
    A = _square(A)
    n = A.shape[0]
    x0 = _state(x0, n)
    p = _count("p", p, 1)
    N = _count("N", N, 1)
    J = _count("J", J, 1)
    O = extended_observability(A, C, Ne)
    AN = np.linalg.matrix_power(A, N)
    total = 0
    x = x0
    for _ in range(J):
        total += min(p, distinct_count(O @ x, rtol))
        x = AN @ x
    return is_observable(A, C) and total >= n
