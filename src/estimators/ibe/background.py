"""Unknown background (stray light of any shape) as a smooth tensor-product spline.

The background image is ``b(eta) = sum_ab C[a, b] By_a(eta_y) Bx_b(eta_x)``: uniform cubic
B-splines along each sensor axis (one constant function along an axis of one pixel, so a
row sensor has a 1-D spline), with knot spacing ``spacing`` pixels, i.e.
``b = By C Bx^T`` for the (H, W) image and ``c = vec(C)`` row-major. A cubic B-spline
basis reproduces constants, ramps and parabolas exactly and anything smooth on the scale
of the spacing closely; it cannot follow features much sharper than the spacing, so with a
spacing of several kernel widths it cannot mimic the spot. It is a P-spline prior (Eilers
and Marx): the prior information on ``c`` is

    Lambda_c = lam_r (I (x) D_x^T D_x + D_y^T D_y (x) I) + lam_0 I      (c = vec(C), row-major)

with ``D`` second differences of the coefficient grid (roughness) and a weak ridge
``lam_0`` on the level. A single frame identifies the background only where the streak is
not; the streak moves from frame to frame while stray light stays, so an estimator that
carries the posterior of ``c`` across frames identifies it everywhere.

Light may also change while the camera runs (a reflection that drifts, a lamp switched on):
:func:`light_change` tests a carried background against a new frame's far pixels (the
background's normalized innovation) and, where the frame says the light changed, says by
how much to widen each coefficient's prior; :func:`predict_light` carries a light that
drifts or ramps on with its motion (the shift between frames' backgrounds, and a trend).

The products an estimator needs keep the separable structure (no (H W) x nb dense basis):
:meth:`SplineBackground.image`, :meth:`project` (``Phi^T X`` = ``By^T X Bx``) and
:meth:`gram` (``Phi^T diag(w) Phi``). A row sensor's basis is applied through its nonzeros
(each pixel lies under four B-splines: ``4 W`` work per product, ``10 W`` per Gram, where the
dense products take ``nb W`` and ``4 nb W``): by a compiled kernel where numba is installed
(:mod:`blur_env.compiled`; ``BLUR_ENV_COMPILED=0`` switches it off), and on the numpy path
from :data:`LOCAL_MIN_FUNCTIONS` functions on (the static-light map's long basis).
"""

from __future__ import annotations

import functools
import importlib
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, stats
from scipy.linalg.lapack import dpbtrf, dpbtrs, dtrtri

from blur_env import compiled

__all__ = [
    "BlockCholesky", "BlockTridiagonal", "LightChange", "LightForecast", "SplineBackground", "block_size",
    "bspline_basis", "light_change", "light_shift", "predict_light", "robust_baseline",
]


def _cubic_bspline(t: np.ndarray) -> np.ndarray:
    """The centred uniform cubic B-spline of unit knot spacing (support |t| < 2)."""
    a = np.abs(t)
    return np.where(a < 1.0, 2.0 / 3.0 - a * a + 0.5 * a**3, np.where(a < 2.0, (2.0 - a) ** 3 / 6.0, 0.0))


def bspline_basis(size: int, spacing: float) -> np.ndarray:
    """Uniform cubic B-splines over pixel centres 0..size-1: (size, nb), rows summing to 1.

    The knots span the sensor's edges [-1/2, size - 1/2] in ``m = ceil(size / spacing)``
    equal intervals (so the spacing is at most ``spacing``); ``nb = m + 3``. An axis of one
    pixel gets the single constant function.
    """
    if size <= 1:
        return np.ones((max(size, 1), 1))
    m = max(1, math.ceil(size / float(spacing)))
    h = size / m
    centres = -0.5 + h * (np.arange(m + 3) - 1.0)
    t = (np.arange(size, dtype=float)[:, None] - centres[None, :]) / h
    return _cubic_bspline(t)


def _second_difference(n: int) -> np.ndarray:
    """(n, n) roughness D^T D of the second differences of n coefficients (zero if n < 3)."""
    if n < 3:
        return np.zeros((n, n))
    D = np.diff(np.eye(n), n=2, axis=0)
    return D.T @ D


#: The number of blocks :func:`block_size` aims at: a handful of dense block operations (each
#: a BLAS call on an s x s block) cost less than one dense solve of the whole system, and
#: fewer, larger blocks keep the Python overhead of the block recurrences small.
BLOCKS = 8
#: The largest matrix :func:`block_size` keeps as one block.
ONE_BLOCK = 160


def block_size(n: int, band: int) -> int:
    """The block size of a symmetric (n, n) matrix whose nonzeros lie within ``band`` of the
    diagonal: at least ``band`` (then the matrix is block tridiagonal), and about
    ``n / BLOCKS``; the whole matrix, one block, up to ``ONE_BLOCK`` (a dense factorization
    of so few unknowns costs less than the block recurrences' calls)."""
    if n <= ONE_BLOCK:
        return max(int(n), 1)
    return max(int(band), -(-int(n) // BLOCKS), 1)


@dataclass(frozen=True, eq=False)
class BlockTridiagonal:
    """A symmetric (n, n) matrix held as its block-tridiagonal part: with blocks of ``s``
    (``m = ceil(n / s)`` of them, the last padded beyond n), the diagonal blocks ``diag``
    (m, s, s) and those above them ``upper`` (m - 1, s, s), ``upper[i] = A[block i, block
    i + 1]`` (those below are their transposes). A matrix whose nonzeros lie within s of the
    diagonal (a spline's Gram, its roughness prior) is exactly this; its inverse has more,
    and :meth:`BlockCholesky.selected_inverse` gives the inverse's entries in this pattern.

    Attributes:
        diag: (m, s, s); upper: (m - 1, s, s); n: the matrix's size (``m s - n`` padding).
        band: the half bandwidth of its nonzeros, at most s (None: s): its factor's.
    """

    diag: np.ndarray
    upper: np.ndarray
    n: int
    band: int | None = None

    @property
    def s(self) -> int:
        """The block size."""
        return self.diag.shape[-1]

    @classmethod
    def zeros(cls, n: int, s: int, band: int | None = None) -> BlockTridiagonal:
        """The zero matrix (n, n) in blocks of s (of the half bandwidth ``band``)."""
        m = -(-n // s)
        return cls(np.zeros((m, s, s)), np.zeros((max(m - 1, 0), s, s)), n, band)

    @classmethod
    def from_dense(cls, A: np.ndarray, s: int, band: int | None = None) -> BlockTridiagonal:
        """The block-tridiagonal part of a dense symmetric ``A`` (n, n) in blocks of s (the
        whole of it when its nonzeros lie within s of the diagonal; ``band``: within that)."""
        n = A.shape[0]
        out = cls.zeros(n, s, band)
        m = len(out.diag)
        pad = np.zeros((m * s, m * s))
        pad[:n, :n] = A
        for i in range(m):
            out.diag[i] = pad[i * s : (i + 1) * s, i * s : (i + 1) * s]
            if i + 1 < m:
                out.upper[i] = pad[i * s : (i + 1) * s, (i + 1) * s : (i + 2) * s]
        return out

    def to_dense(self) -> np.ndarray:
        """The matrix (n, n), zero beyond the block-tridiagonal pattern."""
        m, s = self.diag.shape[:2]
        A = np.zeros((m * s, m * s))
        for i in range(m):
            A[i * s : (i + 1) * s, i * s : (i + 1) * s] = self.diag[i]
            if i + 1 < m:
                A[i * s : (i + 1) * s, (i + 1) * s : (i + 2) * s] = self.upper[i]
                A[(i + 1) * s : (i + 2) * s, i * s : (i + 1) * s] = self.upper[i].T
        return A[: self.n, : self.n]

    def _wider(self, other: BlockTridiagonal) -> int | None:
        """The half bandwidth of a sum with ``other``."""
        return None if self.band is None or other.band is None else max(self.band, other.band)

    def __add__(self, other: BlockTridiagonal) -> BlockTridiagonal:
        return BlockTridiagonal(self.diag + other.diag, self.upper + other.upper, self.n, self._wider(other))

    def __sub__(self, other: BlockTridiagonal) -> BlockTridiagonal:
        return BlockTridiagonal(self.diag - other.diag, self.upper - other.upper, self.n, self._wider(other))

    def _blocks(self, x: np.ndarray) -> np.ndarray:
        """``x`` (n,) zero padded and cut into the blocks (m, s)."""
        m, s = self.diag.shape[:2]
        xb = np.zeros(m * s)
        xb[: self.n] = x
        return xb.reshape(m, s)

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """``A x`` (n,) for x (n,)."""
        xb = self._blocks(x)
        y = np.einsum("bij,bj->bi", self.diag, xb)
        if len(self.upper):
            y[:-1] += np.einsum("bij,bj->bi", self.upper, xb[1:])
            y[1:] += np.einsum("bji,bj->bi", self.upper, xb[:-1])
        return y.reshape(-1)[: self.n]

    def diagonal(self) -> np.ndarray:
        """The diagonal (n,)."""
        return np.einsum("bii->bi", self.diag).reshape(-1)[: self.n]

    def trace_product(self, other: BlockTridiagonal) -> float:
        """``tr(A B)`` for symmetric A, B of one pattern (B's nonzeros within it): the sum of
        their entries' products over the blocks (each block above the diagonal twice)."""
        return float(np.sum(self.diag * other.diag) + 2.0 * np.sum(self.upper * other.upper))

    def restricted(self, keep: np.ndarray, fill: float = 0.0) -> BlockTridiagonal:
        """The matrix with the rows and columns outside ``keep`` (n,) bool zero, their
        diagonal ``fill``: with ``fill = 1`` it acts as ``A[keep][:, keep]`` on the kept
        entries and leaves the others alone (for x zero outside ``keep``,
        ``x^T A^-1 x`` is the restriction's)."""
        k = self._blocks(keep.astype(float))
        diag = self.diag * k[:, :, None] * k[:, None, :]
        if fill:
            idx = np.arange(self.s)
            diag[:, idx, idx] += fill * (1.0 - k)
        upper = self.upper * k[:-1, :, None] * k[1:, None, :]
        return BlockTridiagonal(diag, upper, self.n, self.band)

    def cholesky(self) -> BlockCholesky:
        """The Jacobi-scaled Cholesky factor (:class:`BlockCholesky`, of :attr:`band`).

        Raises:
            LinAlgError: the matrix is not positive definite.
        """
        return BlockCholesky(self, self.band)


def _triangular_inverse(U: np.ndarray) -> np.ndarray:
    """The inverse of an upper triangular, nonsingular ``U`` (LAPACK ``dtrtri``)."""
    inv, info = dtrtri(U, lower=0)
    if info != 0:
        raise np.linalg.LinAlgError("BlockCholesky: a singular block")
    return inv


@functools.lru_cache(maxsize=32)
def _band_layout(n: int, s: int, band: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Where LAPACK's upper band storage ``ab`` (band + 1, n), ``ab[band + i - j, j] = A[i, j]``
    for ``0 <= j - i <= band``, finds its entries in a :class:`BlockTridiagonal`'s blocks of s
    (its ``diag`` and ``upper`` raveled one after the other): (flat positions in ``ab``, flat
    positions in the blocks, and the rows ``i`` of the entries). Made once per shape."""
    j = np.repeat(np.arange(n), band + 1)
    k = np.tile(np.arange(band, -1, -1), n)  # ab's row band - k holds the diagonal k
    i = j - k
    ok = i >= 0
    i, j, k = i[ok], j[ok], k[ok]
    bi, bj = i // s, j // s
    m = -(-n // s)
    in_diag = (bi * s + i % s) * s + j % s
    in_upper = m * s * s + (bi * s + i % s) * s + j % s
    src = np.where(bi == bj, in_diag, in_upper)
    dst = (band - k) * n + j
    for v in (dst, src, i):
        v.setflags(write=False)
    return dst, src, i


class BlockCholesky:
    """The Cholesky factor of a positive definite :class:`BlockTridiagonal` ``A`` whose
    nonzeros lie within ``band`` of the diagonal (at most its block size), Jacobi scaled
    (``A_s = D^-1 A D^-1``, ``D = sqrt(diag A)``: unknowns of very different weights, e.g.
    unseen coefficients with only a weak prior's, keep their precision): ``A_s = U^T U``
    in LAPACK's band storage (``dpbtrf``: ``n band^2`` work for the dense ``n^3 / 3``),
    solved by ``dpbtrs``; the selected inverse reads ``U`` as blocks (block bidiagonal:
    diagonal blocks ``U_i``, upper triangular, and those above them ``E_i``).

    Args:
        A: the matrix; band: its half bandwidth (None: its block size).

    Raises:
        LinAlgError: ``A`` is not positive definite.
    """

    def __init__(self, A: BlockTridiagonal, band: int | None = None):
        m, s = A.diag.shape[:2]
        n = A.n
        u = min(s if band is None else int(band), max(n - 1, 0))
        self.n, self.m, self.s, self.band = n, m, s, u
        dst, src, rows = _band_layout(n, s, u)
        ab = np.zeros((u + 1, n))
        ab.reshape(-1)[dst] = np.concatenate([A.diag.reshape(-1), A.upper.reshape(-1)])[src]
        d = ab[u].copy()
        if not (np.all(d > 0) and np.all(np.isfinite(d))):
            raise np.linalg.LinAlgError("BlockCholesky: a diagonal entry is not positive")
        self.d = d = np.sqrt(d)
        ab.reshape(-1)[dst] /= d[rows] * d[dst % n]
        c, info = dpbtrf(ab, lower=0, overwrite_ab=1)
        if info != 0:
            raise np.linalg.LinAlgError("BlockCholesky: the matrix is not positive definite")
        self.ab = c  # the scaled factor U in band storage

    def min_pivot(self) -> float:
        """The smallest squared pivot of the scaled factor (at most 1; about the reciprocal
        of the scaled matrix's condition, within a factor of its size)."""
        return float(np.min(self.ab[self.band]) ** 2)

    def solve(self, b: np.ndarray) -> np.ndarray:
        """``A^-1 b`` (n,) for b (n,)."""
        x, info = dpbtrs(self.ab, np.asarray(b, dtype=float) / self.d, lower=0)
        if info != 0:
            raise np.linalg.LinAlgError(f"BlockCholesky.solve: LAPACK info {info}")
        return x / self.d

    def _blocks(self) -> tuple[np.ndarray, np.ndarray]:
        """``U`` as blocks of s: its diagonal blocks (m, s, s) (the padding an identity) and
        those above them (m - 1, s, s)."""
        m, s, n = self.m, self.s, self.n
        dst, src, _ = _band_layout(n, s, self.band)
        flat = np.zeros(m * s * s + max(m - 1, 0) * s * s)
        flat[src] = self.ab.reshape(-1)[dst]
        U = flat[: m * s * s].reshape(m, s, s)
        pad = np.arange(n - (m - 1) * s, s)
        U[-1, pad, pad] = 1.0
        return U, flat[m * s * s :].reshape(max(m - 1, 0), s, s)

    def selected_inverse(self) -> BlockTridiagonal:
        """The entries of ``A^-1`` in ``A``'s block-tridiagonal pattern (Takahashi's
        recurrence from the last block: with ``F_i = U_i^-1 E_i``::

            S_{m-1} = U^-1 U^-T,  S_{i,i+1} = -F_i S_{i+1},  S_i = U_i^-1 U_i^-T + F_i S_{i+1} F_i^T

        in the scaled unknowns, then unscaled): the diagonal of a covariance, and the traces
        with matrices of the pattern, without the dense inverse."""
        m, s = self.m, self.s
        U, E = self._blocks()
        diag, upper = np.empty((m, s, s)), np.empty((max(m - 1, 0), s, s))
        Uinv = _triangular_inverse(U[m - 1])
        diag[m - 1] = Uinv @ Uinv.T
        for i in range(m - 2, -1, -1):
            Uinv = _triangular_inverse(U[i])
            F = Uinv @ E[i]
            upper[i] = -F @ diag[i + 1]
            S = Uinv @ Uinv.T - upper[i] @ F.T
            diag[i] = 0.5 * (S + S.T)
        d = np.ones(m * s)
        d[: self.n] = self.d
        d = d.reshape(m, s)
        return BlockTridiagonal(diag / (d[:, :, None] * d[:, None, :]), upper / (d[:-1, :, None] * d[1:, None, :]),
                                self.n)


#: A row basis of at least this many functions is applied through its nonzeros
#: (:class:`_LocalBasis`): below it the dense products are one BLAS call that costs less
#: than the gather and the scatter (a 1600-pixel row's projection: 7 us dense against 17 us
#: with 40 functions, 77 us against 17 us with 400).
LOCAL_MIN_FUNCTIONS = 64


def _kernel(name: str):
    """The compiled row product ``name`` of :mod:`estimators.ibe._numba_background` (numba
    imported, and the kernel compiled or read from its cache, on first use)."""
    return compiled.lazy_kernel(f"ibe_row_{name}", lambda: getattr(
        importlib.import_module("estimators.ibe._numba_background"), name))


class _LocalBasis:
    """A row's cubic B-spline basis ``B`` (W, nb) held by its nonzeros: pixel ``p`` lies under
    the ``k = min(4, nb)`` consecutive functions ``idx[p] = first[p] + (0 .. k - 1)``, their
    values ``vals`` (W, k); the products of their pairs ``i <= j``, ``pair_vals`` (W, k (k + 1)
    / 2), sit at ``pair_pos`` in the Gram's band list ``(band_a, band_b)``. The products
    cost ``W k`` work (the dense ones' ``W nb``), summed pixel by pixel in order.

    Raises:
        ValueError: a pixel under more than ``k`` consecutive functions (beyond rounding).
    """

    def __init__(self, B: np.ndarray, band_a: np.ndarray, band_b: np.ndarray):
        W, nb = B.shape
        k = min(4, nb)
        # each pixel's k consecutive functions of the largest sum (a pixel on a knot may hold a
        # fifth function's value of 1e-48: rounding, dropped)
        cs = np.concatenate([np.zeros((W, 1)), np.cumsum(np.abs(B), axis=1)], axis=1)
        first = np.argmax(cs[:, k:] - cs[:, :-k], axis=1)
        self.idx = first[:, None] + np.arange(k)
        self.vals = np.take_along_axis(B, self.idx, axis=1)
        if np.any(np.abs(B).sum(axis=1) - np.abs(self.vals).sum(axis=1) > 1e-12 * np.abs(B).max()):
            raise ValueError(f"_LocalBasis: a pixel lies under more than {k} consecutive functions")
        i, j = np.triu_indices(k)
        self.pair_vals = self.vals[:, i] * self.vals[:, j]
        keys = band_a * nb + band_b  # ascending: the band list is row-major
        self.pair_pos = np.searchsorted(keys, self.idx[:, i] * nb + self.idx[:, j])
        self.nb, self.npairs = nb, len(keys)

    def combine(self, C: np.ndarray) -> np.ndarray:
        """``C @ B^T``: (..., W) for coefficients C (..., nb)."""
        if compiled.enabled():
            Cf = np.ascontiguousarray(C, dtype=float).reshape(-1, C.shape[-1])
            return _kernel("gather")(Cf, self.idx, self.vals).reshape(C.shape[:-1] + (len(self.idx),))
        return np.einsum("...pk,pk->...p", C[..., self.idx], self.vals)

    @staticmethod
    def _scatter(x: np.ndarray, pos: np.ndarray, vals: np.ndarray, n: int) -> np.ndarray:
        """``out[..., pos[p, j]] += x[..., p] vals[p, j]`` over every pixel p and j, in pixel
        order (the compiled kernel's sums are ``bincount``'s, bit for bit): (..., n)."""
        lead = x.shape[:-1]
        xf = np.ascontiguousarray(x, dtype=float).reshape(-1, x.shape[-1])
        if compiled.enabled():
            return _kernel("scatter")(xf, pos, vals, n).reshape(lead + (n,))
        m = len(xf)
        where = pos.reshape(-1) if m == 1 else (np.arange(m)[:, None] * n + pos.reshape(1, -1)).reshape(-1)
        out = np.bincount(where, (xf[:, :, None] * vals).reshape(-1), minlength=m * n)
        return out.reshape(lead + (n,))

    def project(self, x: np.ndarray) -> np.ndarray:
        """``x @ B``: (..., nb) for x (..., W)."""
        return self._scatter(x, self.idx, self.vals, self.nb)

    def band(self, w: np.ndarray) -> np.ndarray:
        """The band of ``B^T diag(w) B`` at the band list's pairs: (..., P) for w (..., W)."""
        return self._scatter(w, self.pair_pos, self.pair_vals, self.npairs)


class SplineBackground:
    """A smooth background on a sensor of ``shape``: basis, products and prior.

    Args:
        shape: (H, W) of the sensor.
        spacing: knot spacing in pixels (smoothness scale of what it can represent).
        max_per_axis: at most this many functions per axis (bounds the cost on large sensors).

    Attributes (read-only arrays, shared by the estimators of one sensor):
        Bx, By: the bases along x (W, nbx) and y (H, nby); BxT: ``Bx^T``, contiguous.
        nbx, nby, nb: the functions per axis and in all (``nb = nbx nby``).
        gram_unit: ``Phi^T Phi`` (nb, nb), the Gram of unit weights.
        roughness: the second differences' penalty of the coefficient grid (nb, nb).
    """

    def __init__(self, shape: tuple[int, int], spacing: float, max_per_axis: int = 40):
        H, W = shape
        self.shape = (int(H), int(W))
        sx = max(float(spacing), W / max(max_per_axis - 3, 1))
        sy = max(float(spacing), H / max(max_per_axis - 3, 1))
        self.Bx = bspline_basis(W, sx)  # (W, nbx)
        self.By = bspline_basis(H, sy)  # (H, nby)
        self.nbx, self.nby = self.Bx.shape[1], self.By.shape[1]
        self.nb = self.nbx * self.nby
        self.BxT = np.ascontiguousarray(self.Bx.T)
        # each column lies under at most four B-splines, so the Gram of a row is banded
        # (|a - b| < 4): its distinct entries a <= b are one product of the weights with the
        # basis pairs' products (W, P), BLAS at any batch size
        a, b = np.triu_indices(self.nbx)
        band = b - a < 4
        self._band_a, self._band_b = a[band], b[band]
        # a row's basis is applied through its nonzeros (:meth:`_row`): a long row's dense
        # pairs' products would be megabytes, most of each product zeros
        self._local = _LocalBasis(self.Bx, self._band_a, self._band_b) if self.nby == 1 else None
        long_row = self._local is not None and self.nbx >= LOCAL_MIN_FUNCTIONS
        self._band_pairs = None if long_row else self.Bx[:, self._band_a] * self.Bx[:, self._band_b]  # (W, P)
        # products of basis pairs along y, for the separable Gram: (H, nby * nby)
        self._yy = (self.By[:, :, None] * self.By[:, None, :]).reshape(H, -1)
        # ... and of the pairs that overlap along y (a <= a' < a + 4), for the Gram's band
        ya, yb = np.triu_indices(self.nby)
        yband = yb - ya < 4
        self._ypairs = (ya[yband], yb[yband])
        self._yband = self.By[:, self._ypairs[0]] * self.By[:, self._ypairs[1]]  # (H, Py)
        self._xx = None  # column pair products (W, nbx^2) for the 2-D Gram, made once
        self.gram_unit = self.gram(np.ones(self.shape))
        self.roughness = np.kron(np.eye(self.nby), _second_difference(self.nbx)) + np.kron(
            _second_difference(self.nby), np.eye(self.nbx)
        )

        for v in (*vars(self).values(), *(() if self._local is None else vars(self._local).values())):
            if isinstance(v, np.ndarray):  # shared by estimators (:meth:`shared`): never written
                v.setflags(write=False)

    @classmethod
    @functools.lru_cache(maxsize=16)
    def shared(cls, shape: tuple[int, int], spacing: float, max_per_axis: int = 40) -> SplineBackground:
        """The one instance of these arguments: its arrays are a few megabytes on a long row
        (the Gram's band of basis products), which a batch of hundreds of IBEs would
        otherwise hold once each."""
        return cls(shape, spacing, max_per_axis)

    def __deepcopy__(self, memo) -> SplineBackground:
        return self  # immutable: a copied estimator shares it

    def image(self, c: np.ndarray) -> np.ndarray:
        """b = By C Bx^T: (H, W)."""
        C = np.asarray(c, dtype=float).reshape(self.nby, self.nbx)
        local = self._row()
        if local is not None:
            return local.combine(C)
        return self.By @ C @ self.BxT

    def project(self, X: np.ndarray) -> np.ndarray:
        """Phi^T vec(X) = vec(By^T X Bx) for X (..., H, W): (..., nb)."""
        X = np.asarray(X, dtype=float)
        if self.nby == 1:
            row = X.sum(axis=-2) if X.shape[-2] > 1 else X[..., 0, :]
            local = self._row()
            return row @ self.Bx if local is None else local.project(row)
        out = (self.By.T @ X) @ self.Bx  # (..., nby, nbx)
        return out.reshape(X.shape[:-2] + (self.nb,))

    def gram(self, w) -> np.ndarray:
        """Phi^T diag(w) Phi (nb, nb) for pixel weights w (H, W) (or a scalar)."""
        if np.ndim(w) == 0:
            return float(w) * self.gram_unit
        w = np.asarray(w, dtype=float)
        if self.nby == 1:
            return self.row_grams(w.sum(axis=0) if w.shape[0] > 1 else w[0])
        # T[r] = Bx^T diag(w[r]) Bx = w[r] @ (Bx (x) Bx), then sum_r By[r, a] By[r, a'] T[r]
        if self._xx is None:  # two threads may both make it: the same values
            xx = (self.Bx[:, :, None] * self.Bx[:, None, :]).reshape(self.shape[1], -1)
            xx.setflags(write=False)
            self._xx = xx
        G = self._yy.T @ (w @ self._xx)  # (nby*nby, nbx*nbx)
        G = G.reshape(self.nby, self.nby, self.nbx, self.nbx).transpose(0, 2, 1, 3)
        return G.reshape(self.nb, self.nb)

    def row_grams(self, w: np.ndarray) -> np.ndarray:
        """``Bx^T diag(w) Bx`` for column weights w (..., W): (..., nbx, nbx), banded."""
        vals = self._band_values(w)
        G = np.zeros(w.shape[:-1] + (self.nbx, self.nbx))
        G[..., self._band_a, self._band_b] = vals
        G[..., self._band_b, self._band_a] = vals
        return G

    def _band_values(self, w: np.ndarray) -> np.ndarray:
        """``sum_col w[..., col] Bx[col, a] Bx[col, b]`` for the pairs ``(a, b)`` of the Gram's
        band (``_band_a``, ``_band_b``): (..., P) for w (..., W)."""
        local = self._row()
        return w @ self._band_pairs if local is None else local.band(w)

    def _row(self) -> _LocalBasis | None:
        """The row basis by its nonzeros where its products use it: compiled (faster at any
        size), or on a long row (at least :data:`LOCAL_MIN_FUNCTIONS`); None: the dense ones."""
        if self._local is None or (self._band_pairs is not None and not compiled.enabled()):
            return None
        return self._local

    @property
    def band(self) -> int:
        """The half bandwidth of the Gram and the prior over ``c = vec(C)`` (row-major): four
        B-splines overlap along each axis, so ``(a, b)`` and ``(a', b')`` couple only within
        ``|a - a'| <= 3`` and ``|b - b'| <= 3``: ``3 nbx + 3`` (3 on a row sensor)."""
        return 3 * self.nbx + 3 if self.nby > 1 else 3

    def gram_blocks(self, w: np.ndarray, s: int) -> BlockTridiagonal:
        """``Phi^T diag(w) Phi`` (:meth:`gram`) for pixel weights w (H, W) as a
        :class:`BlockTridiagonal` in blocks of ``s >= band`` (the whole of it), from its
        band alone: with the products of the basis pairs that overlap along each axis,
        ``G[(a, b), (a', b')] = sum_r By[r, a] By[r, a'] sum_col w[r, col] Bx[col, b] Bx[col, b']``
        (``w`` times the x pairs' products, then the y pairs' products: ``H W P_x + P_y H P_x``
        work for the dense Gram's ``nb^2 H``; the same sums in the same order as :meth:`gram`).

        Raises:
            ValueError: ``s`` below :attr:`band`.
        """
        if s < self.band:
            raise ValueError(f"gram_blocks: block size {s} below the band {self.band}")
        layout = self._block_layout(s)
        w = np.asarray(w, dtype=float)
        T = self._band_values(w)  # (H, Px): per row, the x pairs
        V = T[0] if self.nby == 1 else (self._yband.T @ T).reshape(-1)  # (Py Px,)
        out = BlockTridiagonal.zeros(self.nb, s, self.band)
        out.diag.reshape(-1)[layout[0]] = V[layout[1]]
        out.upper.reshape(-1)[layout[2]] = V[layout[3]]
        return out

    def _block_layout(self, s: int) -> tuple[np.ndarray, ...]:
        """Where :meth:`gram_blocks`' band values go in blocks of s: (flat positions in the
        diagonal blocks, their values' indices, the same for the blocks above), made once
        per block size."""
        cache = self.__dict__.setdefault("_layouts", {})
        if s in cache:
            return cache[s]
        nbx = self.nbx
        ay, by = ((np.zeros(1, int), np.zeros(1, int)) if self.nby == 1 else self._ypairs)
        ax, bx = self._band_a, self._band_b
        Px = len(ax)
        k = np.arange(len(ay) * Px)
        a, a2 = ay[k // Px], by[k // Px]
        b, b2 = ax[k % Px], bx[k % Px]
        # each value is four entries (both orders along each axis), some of them one
        rows = np.concatenate([a * nbx + b, a * nbx + b2, a2 * nbx + b2, a2 * nbx + b])
        cols = np.concatenate([a2 * nbx + b2, a2 * nbx + b, a * nbx + b, a * nbx + b2])
        src = np.tile(k, 4)
        _, first = np.unique(rows * self.nb + cols, return_index=True)
        rows, cols, src = rows[first], cols[first], src[first]
        bi, bj = rows // s, cols // s
        d = bi == bj
        u = bj == bi + 1
        layout = ((bi[d] * s + rows[d] % s) * s + cols[d] % s, src[d],
                  (bi[u] * s + rows[u] % s) * s + cols[u] % s, src[u])
        for v in layout:
            v.setflags(write=False)
        cache[s] = layout
        return layout

    def prior_information(self, level_std: float, roughness_std: float) -> np.ndarray:
        """Lambda_c = roughness / roughness_std^2 + I / level_std^2 (see the module docstring)."""
        return self.roughness / roughness_std**2 + np.eye(self.nb) / level_std**2


#: The ridge of :func:`robust_baseline`'s system, in units of the mean pixel weight: the
#: roughness penalty leaves a straight line free, and a line under a frame all lit (no pixel
#: below the fit) would be undetermined.
BASELINE_RIDGE = 1e-6


def robust_baseline(
    background: SplineBackground,
    S: np.ndarray,
    var: np.ndarray,
    valid: np.ndarray,
    *,
    stiffness: float = 100.0,
    iterations: int = 8,
    k: float = 2.5,
    min_std: float = 0.0,
) -> np.ndarray:
    """Background coefficients under a frame's light: asymmetric penalized least squares.

    The spot only adds light, so the background is the smooth surface the frame's signal
    ``S`` lies on where it is not lit: a weighted spline fit in which pixels more than
    ``k`` noise sigmas above the current fit get no weight (Eilers' asymmetric least
    squares, weights re-derived ``iterations`` times), with the roughness penalty
    ``stiffness * ||D c||^2`` in units of the mean pixel weight (a streak's body is smooth
    too: a flexible envelope would climb into it). The noise sigma is taken as at least
    ``min_std`` (a noise-free frame). Returns ``c`` (nb,).
    """
    sd = np.maximum(np.sqrt(var), min_std)
    w0 = np.where(valid, 1.0 / (sd * sd), 0.0)
    scale = float(w0.mean()) if np.any(w0) else 1.0
    w0 = w0 / scale
    penalty = stiffness * background.roughness + BASELINE_RIDGE * np.eye(background.nb)
    v = w0
    c = np.zeros(background.nb)
    for _ in range(iterations):
        H = background.gram(v) + penalty
        g = background.project(v * S)
        D = np.sqrt(np.diag(H))  # Jacobi scaling: unlit coefficients have only the penalty
        c = np.linalg.solve(H / np.outer(D, D), g / D) / D
        v = np.where(S - background.image(c) > k * sd, 0.0, w0)
    return c


#: The relative eigenvalue below which a direction of the background's innovation covariance
#: counts as unseen by the frame's far pixels (no degree of freedom of the test).
INNOVATION_RANK_TOL = 1e-9
#: A coefficient counts as seen by the test when its far pixels hold at least this share of
#: the weight its valid pixels do (:func:`light_change`).
SEEN_FRACTION = 0.5


@dataclass(frozen=True)
class LightChange:
    """The outcome of :func:`light_change` on one frame.

    Attributes:
        statistic: the background's normalized innovation squared ``T`` (chi-square with
            ``dof`` degrees of freedom while the light is steady).
        dof: the directions of the background the frame's far pixels see.
        threshold: the chi-square quantile ``T`` must pass for ``changed`` (the test's
            false-alarm rate).
        changed: the frame says the light changed (``T > threshold``).
        extra_variance: (nb,) the variance to add to each coefficient's prior (zeros
            unless ``changed``): the covariance matching of the frame's change.
    """

    statistic: float
    dof: int
    threshold: float
    changed: bool
    extra_variance: np.ndarray


def _extend_hidden(values: np.ndarray, seen: np.ndarray) -> np.ndarray:
    """``values`` (ny, nx) on a coefficient grid with each connected part of its unseen
    entries (8-connected) given the largest value of the seen entries within half the part's
    extent (grid steps, rounded up) of it: the change seen about a hidden region, not the
    largest seen anywhere.
    Unchanged where every entry or none is seen.

    Args:
        values: (ny, nx) the values (only the seen ones are read).
        seen: (ny, nx) bool, the entries that are known.

    Returns:
        (ny, nx) the values, the unseen ones filled.
    """
    if seen.all() or not seen.any():
        return values
    box = np.ones((3, 3), dtype=bool)
    labels, parts = ndimage.label(~seen, structure=box)
    out = values.astype(float).copy()
    for part, where in enumerate(ndimage.find_objects(labels), start=1):  # a few hidden regions
        mask = labels == part
        # the seen entries within half the region's extent of it (light as wide as the
        # region may lie under it and show only about it)
        reach = max(-(-(s.stop - s.start) // 2) for s in where)
        border = ndimage.binary_dilation(mask, structure=box, iterations=reach) & seen
        out[mask] = values[border].max()
    return out


@functools.lru_cache(maxsize=256)
def _chi2_threshold(alpha: float, dof: int) -> float:
    return float(stats.chi2.isf(alpha, dof))


#: The light test tries the Cholesky path (:func:`_full_rank_statistic`) from this many seen
#: coefficients on: below, the eigen-decomposition costs no more than the factor's calls
#: (measured on the default row's 30 coefficients: no gain; on the 128 x 128 sensor's 100:
#: the test 1.25 -> 0.99 ms).
CHOLESKY_MIN_UNKNOWNS = 50
#: How far (relative) the statistic of :func:`_full_rank_statistic` must lie from its
#: threshold for its decision to stand: the eigen-decomposition's and the Cholesky factor's
#: quadratic forms agree to rounding (``n eps`` times the condition), far below this.
DECISION_MARGIN = 1e-8


def _full_rank_statistic(S: np.ndarray, g: np.ndarray, alpha: float) -> tuple[float, int, float] | None:
    """:func:`light_change`'s ``(T, dof, threshold)`` without the eigen-decomposition, where
    ``S`` is provably of full rank under ``INNOVATION_RANK_TOL`` (a factor 2 to spare): with
    the Jacobi-scaled Cholesky factor ``D^-1 S D^-1 = L L^T``, the smallest eigenvalue is at least
    ``1 / tr(S^-1)`` (``tr(S^-1) = ||L^-1 D^-1||_F^2``) and the largest at most ``tr(S)``;
    where their ratio passes the tolerance every direction counts (``dof = n``) and
    ``T = g^T S^-1 g = ||L^-1 D^-1 g||^2``. The same decision as the eigenvalues' (``T``
    equal to rounding): None where the bounds cannot tell the rank, the factor fails, or
    ``T`` lies within ``DECISION_MARGIN`` of the threshold (the eigen-decomposition then
    decides, as it always did)."""
    n = len(g)
    if n == 0:
        return None
    d = np.sqrt(np.diag(S))
    if not (np.all(d > 0) and np.all(np.isfinite(d))):
        return None
    try:
        L = np.linalg.cholesky(S / np.outer(d, d))
    except np.linalg.LinAlgError:
        return None
    Linv, info = dtrtri(L, lower=1)
    if info != 0:
        return None
    with np.errstate(all="ignore"):
        LD = Linv / d[None, :]  # L^-1 D^-1: S^-1 = LD^T LD
        lam_min = 1.0 / float(np.sum(LD * LD))
        # twice the tolerance: far beyond the eigenvalues' rounding (n eps of the largest)
        if not (np.isfinite(lam_min) and lam_min > 2.0 * INNOVATION_RANK_TOL * float(np.sum(d * d))):
            return None
        v = LD @ g
        T = float(v @ v)
    threshold = _chi2_threshold(alpha, n)
    if not np.isfinite(T) or abs(T - threshold) <= DECISION_MARGIN * threshold:
        return None
    return T, n, threshold


def light_change(
    background: SplineBackground,
    residual: np.ndarray,
    weights: np.ndarray,
    far: np.ndarray,
    P: np.ndarray,
    info: np.ndarray,
    alpha: float,
    huber_delta: float | None = None,
) -> LightChange:
    """The innovation test of a carried background on a new frame, and how much to widen it.

    The frame's residual at its prediction (the prior's streak and background),
    ``r = Y - C_hat(theta_prior) - b(c_prior)``, is taken where the predicted streak is weak
    (``far``: most of the sensor), where it is the background's change and the noise:
    ``r = Phi d + e``, ``d = c - c_prior ~ N(0, P)`` while the light is steady (``P`` the
    carried prior covariance of ``c``, its random walk included), ``e ~ N(0, W^-1)``. Its
    projection ``g = Phi^T W r`` has covariance ``S = G + G P G`` with ``G = Phi^T W Phi``
    (the Gram of the far pixels' weights ``W``), so the background's normalized innovation

        T = g^T S^+ g  ~  chi^2(dof),      dof = rank S

    and the light changed where ``T > chi^2_{1 - alpha}(dof)``. (With ``huber_delta`` each
    pixel's standardized residual is clipped at it first: a hot pixel does not fire it.)

    On a change the prior is widened by covariance matching, per coefficient: the frame's
    own estimate of the change under the smooth prior ``info`` (the cold start's),
    ``d_hat = (G + info)^-1 g``, against its spread while steady, ``V = A S A^T`` with
    ``A = (G + info)^-1``::

        q_a = max(0, d_hat_a^2 - V_aa)

    where a coefficient is seen (its far pixels hold ``SEEN_FRACTION`` of its valid pixels'
    weight); each hidden region (the unseen ones under the streak) takes the largest ``q``
    seen within half its extent of it, :func:`_extend_hidden` (what the change seen about it implies,
    not the largest change anywhere: light switched far away does not loosen the background
    under the streak, which would then trade with the spot), and then every coefficient the
    largest of its neighbours' on the coefficient grid.

    Args:
        background: the spline basis.
        residual: (H, W) the frame's residual at the prediction (zero on left-out pixels).
        weights: (H, W) the pixels' inverse variances (zero on left-out pixels).
        far: (H, W) bool, the pixels where the predicted streak is weak.
        P: (nb, nb) the background's prior covariance.
        info: (nb, nb) the smooth prior's information of the change's estimate.
        alpha: the false-alarm rate, in (0, 1).
        huber_delta: the clip of the standardized residuals (None: none).

    Returns:
        The :class:`LightChange`.
    """
    w = np.where(far, weights, 0.0)
    sw = np.sqrt(w)
    s = residual * sw
    if huber_delta is not None:
        s = np.clip(s, -huber_delta, huber_delta)
    g = background.project(sw * s)
    G = background.gram(w)
    S = G + G @ P @ G
    S = 0.5 * (S + S.T)
    none = np.zeros(background.nb)
    # a coefficient no far pixel sees has an exactly zero row in G, S and g: an exact null
    # direction of S, which the eigenvalues' tolerance always drops; the rest is S's block
    seen = np.any(G != 0.0, axis=1)
    full = None
    n_seen = int(seen.sum())
    if n_seen >= CHOLESKY_MIN_UNKNOWNS:
        full = _full_rank_statistic(S if n_seen == len(seen) else S[np.ix_(seen, seen)],
                                    g if n_seen == len(seen) else g[seen], float(alpha))
    if full is not None:
        T, dof, threshold = full
    else:
        vals, vecs = np.linalg.eigh(S)
        top = float(vals[-1]) if len(vals) else 0.0
        keep = vals > INNOVATION_RANK_TOL * top if top > 0 else np.zeros(len(vals), dtype=bool)
        dof = int(keep.sum())
        if not dof:
            return LightChange(0.0, 0, np.inf, False, none)
        proj = vecs[:, keep].T @ g
        T = float(np.sum(proj * proj / vals[keep]))
        threshold = _chi2_threshold(float(alpha), dof)
    if not T > threshold:
        return LightChange(T, dof, threshold, False, none)
    A = np.linalg.inv(G + info)
    d = A @ g
    V = np.einsum("ij,jk,ik->i", A, S, A)
    excess = np.maximum(d * d - V, 0.0)
    # coefficients the far pixels hardly see (under the streak) changed as the seen ones
    # about them did (the streak's own pixels and the state's prior, which is not widened,
    # pin them in the refit)
    grid = (background.nby, background.nbx)
    seen = (background.project(w) >= SEEN_FRACTION * background.project(weights)).reshape(grid)
    excess = _extend_hidden(excess.reshape(grid), seen)
    q = ndimage.maximum_filter(excess, size=3, mode="nearest").ravel()
    return LightChange(T, dof, threshold, True, q)



#: The share of the carried background's change over one frame that a prediction must beat:
#: :func:`predict_light` moves the light only where its motion, fitted on the frames before,
#: predicted the latest frame's background with at most this share of the squared change.
PREDICTION_SHARE = 0.5


def _peak_offset(corr: np.ndarray, axis: int, at: tuple[int, ...]) -> float:
    """The sub-pixel offset of a correlation's peak along ``axis`` (a parabola through the
    peak and its two neighbours; 0 on an axis under three samples or a flat top)."""
    n = corr.shape[axis]
    if n < 3:
        return 0.0
    i = at[axis]
    lo, hi = list(at), list(at)
    lo[axis], hi[axis] = (i - 1) % n, (i + 1) % n
    a, b, c = corr[tuple(lo)], corr[at], corr[tuple(hi)]
    den = a - 2.0 * b + c
    return float(np.clip(0.5 * (a - c) / den, -0.5, 0.5)) if den < 0 else 0.0


def light_shift(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """The displacement (y, x) in pixels that best carries the image ``before`` onto ``after``.

    The lag of the peak of their cross-correlation (zero-padded, so nothing wraps round),
    refined to a sub-pixel by a parabola through the peak and its neighbours per axis.

    Args:
        before: (H, W) a frame's background image.
        after: (H, W) the next frame's.

    Returns:
        (2,) the shift ``s`` with ``after(p) ~ before(p - s)``.
    """
    H, W = before.shape
    size = (2 * H if H > 1 else 1, 2 * W)
    corr = np.fft.irfft2(np.fft.rfft2(after, size) * np.conj(np.fft.rfft2(before, size)), size)
    at = np.unravel_index(int(np.argmax(corr)), corr.shape)
    shift = np.array([at[0] + _peak_offset(corr, 0, at), at[1] + _peak_offset(corr, 1, at)], dtype=float)
    # a circular lag beyond half the padded length is a negative one
    return np.where(shift > np.array(size) / 2, shift - np.array(size), shift)


def _shifted(image: np.ndarray, shift: np.ndarray) -> np.ndarray:
    """``image(p - shift)``, cubic-spline interpolated, the edges held beyond the sensor."""
    s = (0.0 if image.shape[0] == 1 else float(shift[0]), float(shift[1]))
    return ndimage.shift(image, s, order=3, mode="nearest")


def _extrapolated(before: np.ndarray, after: np.ndarray, trend: bool) -> np.ndarray:
    """The next image of a light moving (and, with ``trend``, brightening) as it did from
    ``before`` to ``after``: with ``S`` the shift of :func:`light_shift`, ``S after``; with
    ``trend`` and ``r = after - S before`` what the shift leaves, ``S after + S r`` (exact
    for a shape that drifts at a constant velocity and brightens linearly,
    ``b_t(p) = (g0 + g1 t) B(p - v t)``, but doubling the images' errors)."""
    shift = light_shift(before, after)
    return _shifted(2.0 * after - _shifted(before, shift) if trend else after, shift)


@dataclass(frozen=True)
class LightForecast:
    """The outcome of :func:`predict_light`.

    Attributes:
        mean: (nb,) the next frame's predicted background coefficients.
        extra_variance: (nb,) the variance to add to each coefficient's prior: the squared
            miss of the same prediction on the latest frame, the largest of each
            coefficient's neighbours' on the coefficient grid.
        trend: whether the forecast carries a brightening (else the shift alone).
    """

    mean: np.ndarray
    extra_variance: np.ndarray
    trend: bool


def _to_coefficients(background: SplineBackground, image: np.ndarray) -> np.ndarray:
    """The least-squares spline of an image, ``(Phi^T Phi)^-1 Phi^T vec(image)``."""
    G = background.gram_unit
    ridge = BASELINE_RIDGE * float(np.trace(G)) / background.nb
    return np.linalg.solve(G + ridge * np.eye(background.nb), background.project(image))


def predict_light(background: SplineBackground, history: tuple[np.ndarray, ...]) -> LightForecast | None:
    """The next frame's background from the last three frames' (``history``, coefficients,
    oldest first), for a light that moves as one shape does steadily.

    Each model, the shift alone and the shift with a brightening (:func:`_extrapolated`),
    predicts the latest frame's background from the two frames before; the one that missed
    it least is kept where it missed by at most ``PREDICTION_SHARE`` of the squared change
    over the frame (images summed over the sensor), and carries the latest on. None
    otherwise (the light switched, stopped, or its change is noise). The forecast's
    variance is covariance matching of its miss ``m`` (coefficients): ``q_a = m_a^2``, the
    largest of the neighbours' on the grid.

    A light that drifts or ramps is then carried with its motion, and the frame's innovation
    test (:func:`light_change`) sees only what the motion did not predict.

    Args:
        background: the spline basis.
        history: three (nb,) coefficient vectors of successive frames, oldest first.

    Returns:
        The :class:`LightForecast`, or None.
    """
    b0, b1, b2 = (background.image(c) for c in history[-3:])
    change = b2 - b1
    misses = [b2 - _extrapolated(b0, b1, trend) for trend in (False, True)]
    cost = [float(np.sum(m * m)) for m in misses]
    trend = cost[1] < cost[0]
    if not min(cost) <= PREDICTION_SHARE * float(np.sum(change * change)):
        return None
    miss = _to_coefficients(background, misses[trend]).reshape(background.nby, background.nbx)
    q = ndimage.maximum_filter(miss * miss, size=3, mode="nearest").ravel()
    return LightForecast(_to_coefficients(background, _extrapolated(b1, b2, trend)), q, bool(trend))
