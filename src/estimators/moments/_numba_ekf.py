"""The moment EKF's compiled row correction itself (numba): imported by
:mod:`estimators.moments.compiled` on its first use (this module imports numba).

Every kernel and helper is a module-level function, so that numba's on-disk cache
(``cache=True``) finds it again in the next process (a nested function closes over the
helpers it calls, and numba keys its cache on those closure values, which differ from
process to process).
"""

from __future__ import annotations

import numba
import numpy as np

from ._row_status import DIVERGED, NO_LIGHT, NOT_FINITE, OFF_PATH, OFF_SENSOR, ON_SENSOR


@numba.njit(cache=True, nogil=True)
def small_mm(A, B):  # pragma: no cover - compiled
    """A @ B of small matrices, in loop order (no BLAS call)."""
    n, k = A.shape
    out = np.zeros((n, B.shape[1]))
    for i in range(n):
        for j in range(k):
            a = A[i, j]
            for q in range(B.shape[1]):
                out[i, q] += a * B[j, q]
    return out


# the sums may be reassociated (vectorized): they are equal to the numpy path's to
# rounding, which sums in BLAS's order; no other fast-math flag (NaN and inf keep their
# meaning)
@numba.njit(cache=True, nogil=True, fastmath={"reassoc"})
def row_power_sums(row, wx2):  # pragma: no cover - compiled
    """PY[k] = sum_w wx2[k, w] row[w]."""
    n2, W = wx2.shape
    PY = np.zeros(n2)
    for k in range(n2):
        s = 0.0
        for w in range(W):
            s += row[w] * wx2[k, w]
        PY[k] = s
    return PY


@numba.njit(cache=True, nogil=True)
def moments(Yb, wx2, base, c1, var0, ia, iab, measured, R_fixed, m, R):  # pragma: no cover - compiled
    """The power sums of one frame, its moments m (M,) and their R (M, M) (the fixed
    one unless ``measured``); returns the total light (m, R untouched where <= 0)."""
    PY = row_power_sums(Yb, wx2)
    total = PY[0] - base[0]
    if not total > 0.0:
        return total
    M = ia.shape[0]
    for a in range(M):
        m[a] = (PY[ia[a]] - base[ia[a]]) / total
    if not measured:
        R[:, :] = R_fixed
        return total
    t2 = total**2
    V0 = c1 * PY[0] + var0[0]
    for a in range(M):
        Va_a = c1 * PY[ia[a]] + var0[ia[a]]
        for b in range(M):
            Va_b = c1 * PY[ia[b]] + var0[ia[b]]
            Vab = c1 * PY[iab[a, b]] + var0[iab[a, b]]
            R[a, b] = (Vab - m[a] * Va_b - Va_a * m[b] + (m[a] * m[b]) * V0) / t2
    return total


@numba.njit(cache=True, nogil=True)
def power_sums(x, cb, O0, W1, K1, ncol):  # pragma: no cover - compiled
    """Q[r, k] = sum_i y_i^r W1[i, k] over the exposed outputs y = O0 x + cb."""
    Ne, nx = O0.shape
    Q = np.zeros((K1, ncol))
    for i in range(Ne):
        yi = cb[i]
        for n in range(nx):
            yi += O0[i, n] * x[n]
        pw = 1.0
        for r in range(K1):
            for k in range(ncol):
                Q[r, k] += pw * W1[i, k]
            pw *= yi
    return Q


@numba.njit(cache=True, nogil=True)
def combine(T, Q, col, rows, out):  # pragma: no cover - compiled
    """out[a] = sum_{r < rows} T[a, r] Q[r, col]."""
    for a in range(T.shape[0]):
        s = 0.0
        for r in range(rows):
            s += T[a, r] * Q[r, col]
        out[a] = s


@numba.njit(cache=True, nogil=True)
def predict(x, cb, O0, W1, K1h, K1d, K1dd, second, h, H, Hs):  # pragma: no cover - compiled
    """h (M,), H (M, nx) and, with ``second``, the Hessians Hs (M, nx, nx) at x."""
    nx = O0.shape[1]
    K1 = K1h.shape[1]
    Q = power_sums(x, cb, O0, W1, K1, 1 + nx + nx * nx if second else 1 + nx)
    combine(K1h, Q, 0, K1, h)
    for n in range(nx):
        combine(K1d, Q, 1 + n, K1 - 1, H[:, n])
    if second:
        for n in range(nx * nx):
            combine(K1dd, Q, 1 + nx + n, K1 - 2, Hs[:, n // nx, n % nx])


@numba.njit(cache=True, nogil=True)
def inverse(S):  # pragma: no cover - compiled
    """S^-1 by Gauss-Jordan elimination with partial pivoting (LAPACK's getrf/getri,
    which SciPy's inverse calls, to rounding), without LAPACK's call and workspace on a
    matrix this small; whether S is invertible (a zero pivot: singular)."""
    M = S.shape[0]
    A = S.copy()
    out = np.eye(M)
    for col in range(M):
        piv = col
        for r in range(col + 1, M):
            if abs(A[r, col]) > abs(A[piv, col]):
                piv = r
        if A[piv, col] == 0.0:
            return False, out
        if piv != col:
            for j in range(M):
                A[col, j], A[piv, j] = A[piv, j], A[col, j]
                out[col, j], out[piv, j] = out[piv, j], out[col, j]
        d = A[col, col]
        for j in range(M):
            A[col, j] /= d
            out[col, j] /= d
        for r in range(M):
            if r != col:
                f = A[r, col]
                if f != 0.0:
                    for j in range(M):
                        A[r, j] -= f * A[col, j]
                        out[r, j] -= f * out[col, j]
    return True, out


@numba.njit(cache=True, nogil=True)
def quadratic_term(Hs, P, R):  # pragma: no cover - compiled
    """R += 1/2 tr(Hess_a P Hess_b P)."""
    M, nx, _ = Hs.shape
    HP = np.zeros((M, nx, nx))
    for a in range(M):
        HP[a] = small_mm(Hs[a], P)
    for a in range(M):
        for b in range(M):
            s = 0.0
            for i in range(nx):
                for j in range(nx):
                    s += HP[a, i, j] * HP[b, j, i]
            R[a, b] += 0.5 * s


@numba.njit(cache=True, nogil=True)
def kalman(x, P, y, Hn, Rn):  # pragma: no cover - compiled
    """filterpy's update of x, P on the innovation y, Jacobian Hn and noise Rn (all
    scaled): whether ``S`` is finite, ``S``, ``SI``, ``K``, the posterior x, P and
    ``y^T SI y`` (``S`` not finite: the prior's x, P and ``S`` in the rest's place)."""
    nx, M = x.shape[0], y.shape[0]
    PHT = small_mm(P, Hn.T.copy())  # (nx, M)
    S = small_mm(Hn, PHT) + Rn
    if not np.isfinite(S).all():  # the numpy path raises
        return False, S, S, PHT, x.copy(), P.copy(), np.nan
    invertible, SI = inverse(S)
    if not invertible:  # singular: the numpy path raises filterpy's LinAlgError
        return False, S, S, PHT, x.copy(), P.copy(), np.nan
    K = small_mm(PHT, SI)
    xp = x + small_mm(K, y.reshape(M, 1))[:, 0]
    I_KH = -small_mm(K, Hn)
    for n in range(nx):
        I_KH[n, n] += 1.0
    Pp = small_mm(small_mm(I_KH, P), I_KH.T.copy()) + small_mm(small_mm(K, Rn), K.T.copy())
    nis = small_mm(small_mm(y.reshape(1, M), SI), y.reshape(M, 1))[0, 0]
    return True, S, SI, K, xp, Pp, nis


@numba.njit(cache=True, nogil=True, fastmath={"reassoc"})
def matvec(A, v):  # pragma: no cover - compiled
    """A @ v (its sums may be reassociated: equal to BLAS's to rounding)."""
    out = np.zeros(A.shape[0])
    for i in range(A.shape[0]):
        s = 0.0
        for j in range(A.shape[1]):
            s += A[i, j] * v[j]
        out[i] = s
    return out


@numba.njit(cache=True, nogil=True)
def nonnegative(row):  # pragma: no cover - compiled
    """Whether every pixel is >= 0 (False for NaN, a masked pixel)."""
    for v in row:
        if not v >= 0.0:
            return False
    return True


@numba.njit(cache=True, nogil=True)
def inside(x, cb, O0, lo, hi):  # pragma: no cover - compiled
    """Whether the exposed path O0 x + cb stays in [lo, hi] (the base's _path_on_sensor)."""
    for i in range(O0.shape[0]):
        yi = cb[i]
        for n in range(O0.shape[1]):
            yi += O0[i, n] * x[n]
        if not (lo <= yi <= hi):
            return False
    return True


@numba.njit(cache=True, nogil=True, inline="always")
def put(row, o, a):  # pragma: no cover - compiled
    """Write the contiguous array ``a`` flat into ``row`` from ``o``; the next offset."""
    f = a.ravel()
    row[o : o + f.shape[0]] = f
    return o + f.shape[0]


@numba.njit(cache=True, nogil=True)
def row_correction(Y, wx2, base, c1, var0, ia, iab, measured, R_fixed, X, P, U, Gc, As, Bs, O0, W1, K1h, K1d, K1dd,
           second, scale, lo, hi, out):  # pragma: no cover - compiled
    B, M, nx = Y.shape[0], ia.shape[0], O0.shape[1]
    m, R, h = np.zeros(M), np.zeros((M, M)), np.zeros(M)
    H, Hs = np.zeros((M, nx)), np.zeros((M, nx, nx))
    scale2 = scale.reshape(M, 1) * scale.reshape(1, M)
    out[:, :] = 0.0
    for b in range(B):
        row = out[b]
        if not nonnegative(Y[b, 0]):  # off the one-pass path
            row[0] = OFF_PATH
            continue
        total = moments(Y[b, 0], wx2, base, c1, var0, ia, iab, measured, R_fixed, m, R)
        if not total > 0.0:  # no net light: the moments are undefined
            row[0] = NO_LIGHT
            continue
        u = U[b, :, 0]
        cb = matvec(Gc, u[: Gc.shape[1]])  # the inputs' part of the exposed outputs
        predict(X[b], cb, O0, W1, K1h, K1d, K1dd, second, h, H, Hs)
        if second:
            quadratic_term(Hs, P[b], R)
        # the scaled units the filter runs in
        z = m / scale
        y = z - h / scale
        finite, S, SI, K, x, Pp, q = kalman(X[b], P[b], y, H / scale.reshape(M, 1), R / scale2)
        if not finite:
            row[0] = NOT_FINITE
            continue
        if not (np.isfinite(q) and np.isfinite(x).all()):
            row[0] = DIVERGED
        else:
            row[0] = ON_SENSOR if inside(x, cb, O0, lo, hi) else OFF_SENSOR
        o = put(row, 1, z)
        o = put(row, o, x)
        o = put(row, o, Pp)
        o = put(row, o, y)
        o = put(row, o, S)
        o = put(row, o, SI)
        o = put(row, o, K)
        row[o] = q
        o = put(row, o + 1, y * scale)
        o = put(row, o, S * scale2)
        if row[0] != DIVERGED:
            put(row, o, matvec(As, x) + matvec(Bs, u))  # As x_post + Bs vec(us)
