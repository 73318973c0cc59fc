"""Compact static stray light, told from the spot by what stays still across frames.

The IBE's unknown background (:mod:`estimators.ibe.background`) is a smooth spline with knots
every four kernel sigmas: it cannot hold a blob of light one to four kernel sigmas wide, and
one frame cannot tell such a blob on the path from the spot dwelling there. The frames can: the
light stays while the streak moves. This module keeps a second, fine-scale estimate of the
static light, the *static map*

    m(eta) = sum_ab M[a, b] By_a(eta_y) Bx_b(eta_x)      (cubic B-splines, knots a kernel sigma apart)

identified only from the pixels the predicted streak leaves dark. On frame ``j`` the IBE's
fit leaves the residual light ``o_j = Y_j - C_hat_j - b(c_j)`` (the frame less the fitted
streak, the camera's known background and the coarse background). Each pixel gets the weight

    w_j(eta) = [S_j(eta) < STREAK_FREE_SIGMAS sigma_j(eta)] / sigma_j(eta)^2

(``S_j`` the fitted streak's expected counts, ``sigma_j^2`` the pixel variance, zero for an
invalid pixel, :func:`streak_free_weights`): pixels under the predicted streak never inform
the map, so a spot cannot become background, however long it dwells. The frames'
information is accumulated (the information-weighted mean of every frame's light, with its
covariance, :func:`map_solve`)::

    G = sum_j Phi^T W_j Phi,   g = sum_j Phi^T W_j o_j,
    M = (G + Lambda)^-1 g,     P_M = (G + Lambda)^-1

with the P-spline prior ``Lambda = R / r^2 + I / l^2`` of :class:`SplineBackground` (``R``
the second differences: where no frame saw a pixel, the map is interpolated smoothly from its
neighbours, never shaped like a spot). A frame whose light disagrees with the map of the
frames before (:func:`inconsistency`: light that moved or went, e.g. a spot the fit missed)
starts it again.

The map *engages* only once the residuals show compact light, on at least ``MIN_FRAMES``
frames: the chi-square it explains beyond the noise's (:func:`explained_sigmas` above
``DETECT_Z``) and in one place (the scan statistic :func:`compact_sigmas` above
``COMPACT_Z``), :func:`detects`. Until then it changes nothing: a scene without compact light
keeps its results bit for bit. On engaging, the IBE *merges* it: its background becomes the
map's fine spline, carried in the joint state as the coarse one was, started at the coarse
estimate refined (:func:`refinement`) plus the map, with the two covariances
(``IBE._merge_static``), and the frame that merged it is fitted again under it from its own
prior (``IBE._refit_static``: the coarse fit blamed the light on the path) where the track has
settled (:func:`settled`): from then on the frames' pixels under the streak inform the light
too, through the joint fit, as the coarse background's always did. A reset goes back to the
coarse background.

The functions are pure; :class:`StaticLight` holds one estimator's accumulated information.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy import ndimage
from scipy.stats import chi2

from .background import BlockCholesky, BlockTridiagonal, SplineBackground, block_size

__all__ = ["StaticLight", "streak_free_weights", "map_solve", "detects", "explained_sigmas", "compact_sigmas",
           "inconsistency", "inverse_diagonal_floor",
           "refinement", "settled", "spacing_of", "STREAK_FREE_SIGMAS", "DETECT_Z", "COMPACT_Z",
           "CONSISTENT_Z", "MIN_FRAMES", "SPACING_FRACTION", "MARGIN_SIGMAS", "SETTLED_ALPHA"]

#: A pixel informs the map only where the fitted streak's expected counts are below this many
#: noise sigmas (about 3.3 kernel sigmas from the path of a streak 30 sigmas bright) ...
STREAK_FREE_SIGMAS = 0.3
#: ... and no pixel within this many kernel sigmas has them above it (none: a margin of one
#: sigma cost the blobs' detection more than it kept out).
MARGIN_SIGMAS = 0.0
#: The map engages on light seen on at least this many frames in a row ...
MIN_FRAMES = 2
#: ... when the chi-square it explains passes what noise explains by this many of its
#: standard deviations ...
DETECT_Z = 6.0
#: ... and the light is in one place: the scan statistic over windows of
#: ``2 COMPACT_RADIUS + 1`` coefficients per axis above this. Measured on scenes without
#: compact light (the fingerprint's, the stray-overlap sweep, the mismatch and noise sweeps'
#: quick grids, 4 seeds), where one statistic is high the other is low: the explained at
#: most 2.8 where the scan passes 2, the scan at most 4.1 where the explained passes 2 (the
#: explained alone reaches 13.7, the scan alone 10.8). 8 and 5.5 engaged a blob of 3 kernel
#: sigmas on a read-noise camera 1-3 frames later (1.6-2x the light-known error from frame 6).
COMPACT_Z = 4.5
COMPACT_RADIUS = 2
#: A frame whose light disagrees with the map by this many (:func:`inconsistency`) starts it
#: again.
CONSISTENT_Z = 6.0
#: A merge's frame is fitted again under the fine background only where its state passes
#: the chi-square test of its prior at this false-alarm probability (:func:`settled`).
SETTLED_ALPHA = 1e-6
#: The smallest squared pivot of the Jacobi-scaled Gram of a frame's seen coefficients for
#: :func:`banded_inconsistency` (about the reciprocal of its condition number): below it
#: the frame barely tells some of them apart, and the dense :func:`inconsistency` is used.
BANDED_MIN_PIVOT = 1e-8
#: The ridge (relative to the diagonal) that makes a nearly singular Gram's Cholesky
#: factor give its pseudo-inverse's quadratic form (:func:`banded_inconsistency`): above
#: the rounding of a Cholesky factorization of a few hundred unknowns (``n eps``).
PSEUDO_RIDGE = 1e-12
#: The map's knot spacing as a fraction of the coarse background's (4 kernel sigmas by
#: default: the map's knots are one kernel sigma apart; a cubic B-spline then follows a
#: Gaussian blob of 1.5 kernel sigmas to about 1 % of its peak).
SPACING_FRACTION = 0.25
#: Most functions per axis: a row sensor's map is a banded 1-D spline (cheap at hundreds); a
#: 2-D sensor's has the square of it in its dense solve.
MAX_PER_AXIS_1D = 400
MAX_PER_AXIS_2D = 24
#: The prior of the map's coefficients: the std of their level and second differences, in
#: units of one fast step's peak (weak: a pixel seen on one frame outweighs it many times).
LEVEL_STD = 10.0
ROUGHNESS_STD = 1.0


def streak_free_weights(streak: np.ndarray, var: np.ndarray, valid: np.ndarray, margin: tuple[float, float],
                        threshold: float = STREAK_FREE_SIGMAS) -> np.ndarray:
    """The pixels' weights in the map: ``1 / sigma^2`` where the streak is negligible, else 0.

    ``w = [valid] [no pixel within the margin has S >= threshold sigma] / sigma^2`` (``S`` the
    streak's expected counts, the background excluded; ``sigma^2 = var``): the streak's
    pixels and a margin about them (a path a little off, or a spot's tails a little unlike
    the kernel's, leave light there that moves with the streak).

    Args:
        streak: the fitted streak's expected counts (H, W), without any background.
        var: the pixel variance (H, W), positive.
        valid: the pixels in the cost (H, W) bool.
        margin: the margin (pixels) along y and x.
        threshold: the streak's counts, in noise sigmas, below which a pixel counts.

    Returns:
        (H, W) weights, zero under the streak, within its margin and on invalid pixels.
    """
    lit = streak >= threshold * np.sqrt(var)
    H, W = lit.shape
    size = tuple(1 if n == 1 else 2 * int(np.ceil(m)) + 1 for n, m in zip((H, W), margin, strict=True))
    near = ndimage.maximum_filter(lit, size=size, mode="constant", cval=False)
    return np.where(valid & ~near, 1.0 / var, 0.0)


def map_solve(G: np.ndarray, g: np.ndarray, prior: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The map's coefficients and their covariance from accumulated information.

    ``M = (G + Lambda)^-1 g``, ``P = (G + Lambda)^-1`` (Cholesky of the Jacobi-scaled system:
    unseen coefficients have only the prior's information, orders below the seen ones').

    Args:
        G: the accumulated information ``sum_j Phi^T W_j Phi`` (nb, nb).
        g: ``sum_j Phi^T W_j o_j`` (nb,).
        prior: ``Lambda`` (nb, nb), positive definite.

    Returns:
        ``(M, P)``: (nb,) and (nb, nb).
    """
    H = G + prior
    d = np.sqrt(np.diag(H))
    Hs = H / np.outer(d, d)
    L = np.linalg.cholesky(Hs)
    Linv = np.linalg.solve(L, np.eye(len(d)))
    Ps = Linv.T @ Linv
    P = Ps / np.outer(d, d)
    return P @ g, 0.5 * (P + P.T)


def detects(M: np.ndarray, P: np.ndarray, G: np.ndarray, grid: tuple[int, int], threshold: float = DETECT_Z,
            compact: float = COMPACT_Z) -> bool:
    """Whether the residuals show compact light: the map explains more than noise does, and
    it does so in one place (:func:`explained_sigmas` above ``threshold`` and
    :func:`compact_sigmas` above ``compact``).

    Args:
        M: the map's coefficients (nb,).
        P: their covariance ``(G + Lambda)^-1`` (nb, nb).
        G: the accumulated information (nb, nb).
        grid: the coefficients' grid ``(nby, nbx)``.
        threshold: the threshold of :func:`explained_sigmas`.
        compact: the threshold of :func:`compact_sigmas`.

    Returns:
        True when both pass.
    """
    return bool(compact_sigmas(M, P, grid) > compact and explained_sigmas(M, P, G) > threshold)


def compact_sigmas(M: np.ndarray, P: np.ndarray, grid: tuple[int, int], radius: int = COMPACT_RADIUS) -> float:
    """A scan statistic of light in one place: with ``z_k = M_k / sqrt(P_kk)`` and its
    positive part ``z_k^+`` (light only adds), the sum ``S`` of ``(z_k^+)^2`` over each
    window of ``(2 radius + 1)`` coefficients per axis (``n`` of them within the grid),
    standardized by its mean ``n / 2`` and variance ``5 n / 4`` under noise alone, the
    largest over the windows::

        max_windows (S - n / 2) / sqrt(5 n / 4)

    (a faint excess spread over the whole sensor, e.g. a pixel variance a little off, adds
    to :func:`explained_sigmas` but not here). Only the positive part: both signs (a coarse
    spline that took a blob overshoots about it) engaged a blob of 3 kernel sigmas on the
    stiff mirror three frames earlier, but also one scene of the mismatch sweep without any
    stray light.

    Args:
        M: the map's coefficients (nb,).
        P: their covariance (nb, nb).
        grid: the coefficients' grid ``(nby, nbx)``.
        radius: the window's half width in coefficients.

    Returns:
        The statistic.
    """
    return _scan(M / np.sqrt(np.maximum(np.diag(P), 1e-300)), grid, radius)


def _scan(z: np.ndarray, grid: tuple[int, int], radius: int = COMPACT_RADIUS) -> float:
    """:func:`compact_sigmas` of the standardized coefficients ``z = M / sqrt(diag P)``."""
    nby, nbx = grid
    zp = np.maximum(z, 0.0).reshape(nby, nbx) ** 2
    size = (1 if nby == 1 else 2 * radius + 1, 2 * radius + 1)
    k = np.ones(size)
    S = ndimage.correlate(zp, k, mode="constant")
    n = ndimage.correlate(np.ones_like(zp), k, mode="constant")
    return float(np.max((S - 0.5 * n) / np.sqrt(1.25 * n)))


#: The neighbourhood (coefficients per side, per axis) of :func:`inverse_diagonal_floor`'s
#: windows: on a row 3 (7 unknowns per window), on a 2-D grid 1 (3 x 3). The inverse of a
#: banded information decays fast off its diagonal, so these already give the variances to
#: a few percent (measured on the default row and 128 x 128 sensors: the scan statistic of
#: the floors within 0.01 of the exact one on the row, within a factor 1.5 on the square).
FLOOR_RADIUS_1D = 3
FLOOR_RADIUS_2D = 1
#: How far (relative) below its threshold an upper bound must stay to decide a test without
#: the exact statistic: the scan of :func:`inverse_diagonal_floor`'s floors below
#: ``COMPACT_Z`` (no selected inverse), the first term of :func:`banded_inconsistency` below
#: ``CONSISTENT_Z`` (no second factorization). Far above the rounding of either.
SCAN_BOUND_MARGIN = 1e-6


@functools.lru_cache(maxsize=32)
def _window_layout(grid: tuple[int, int], radius: int, s: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Where each coefficient's window (the ``(2 radius + 1)`` coefficients per axis about it
    on the grid, shifted inward at the edges so that every window has one size ``k``) finds
    its entries in a :class:`~estimators.ibe.background.BlockTridiagonal` of blocks ``s``
    (``diag`` and ``upper`` raveled one after the other): the flat positions (n, k, k) and
    each coefficient's place in its window (n,). None where a window's pair lies beyond the
    block-tridiagonal pattern (a block size below the windows' reach). Made once per shape."""
    nby, nbx = grid
    n = nby * nbx
    m = -(-n // s)

    def axis(size: int, r: int) -> np.ndarray:
        width = min(size, 2 * r + 1)
        start = np.clip(np.arange(size) - r, 0, size - width)
        return start[:, None] + np.arange(width)[None, :]  # (size, width)

    ry = 0 if nby == 1 else radius
    ys, xs = axis(nby, ry), axis(nbx, radius)
    a, b = np.divmod(np.arange(n), nbx)
    win = (ys[a][:, :, None] * nbx + xs[b][:, None, :]).reshape(n, -1)  # (n, k) flat indices
    pos = np.argmax(win == np.arange(n)[:, None], axis=1)
    i, j = win[:, :, None], win[:, None, :]
    bi, bj = i // s, j // s
    if np.any(np.abs(bi - bj) > 1):
        return None
    lo_i, lo_j = np.minimum(i, j), np.maximum(i, j)  # symmetric: read the entry above the diagonal
    bl, bh = lo_i // s, lo_j // s
    flat = np.where(bl == bh, (bl * s + lo_i % s) * s + lo_j % s, m * s * s + (bl * s + lo_i % s) * s + lo_j % s)
    for v in (flat, pos):
        v.setflags(write=False)
    return flat, pos


def inverse_diagonal_floor(H: BlockTridiagonal, grid: tuple[int, int], which: np.ndarray | None = None
                           ) -> np.ndarray | None:
    """A lower bound of each diagonal entry of ``H^-1`` for a positive definite ``H`` (a
    :class:`~estimators.ibe.background.BlockTridiagonal` over the coefficient ``grid``),
    without the selected inverse: for any principal submatrix ``H_SS`` with ``i`` in ``S``,
    ``(H^-1)_ii >= ((H_SS)^-1)_ii`` (the inverse's ``S`` block is the inverse of a Schur
    complement, ``H_SS`` less a positive semi-definite matrix). ``S`` is the coefficient's
    neighbourhood on the grid (``FLOOR_RADIUS_1D`` / ``FLOOR_RADIUS_2D`` per side); the
    small systems are solved at once, Jacobi scaled.

    Args:
        H: the information, block tridiagonal.
        grid: the coefficients' grid ``(nby, nbx)`` (row-major, as ``H``'s unknowns).
        which: the coefficients (indices) whose floors are wanted (None: all).

    Returns:
        The floors ((n,), or of ``which``), or None where the windows do not fit the block
        pattern or a window's solve fails (then the selected inverse is the one to use).
    """
    layout = _window_layout(grid, FLOOR_RADIUS_1D if grid[0] == 1 else FLOOR_RADIUS_2D, H.s)
    if layout is None:
        return None
    flat, pos = layout
    if which is not None:
        flat, pos = flat[which], pos[which]
    n = len(pos)
    if n == 0:
        return np.zeros(0)
    Hw = np.concatenate([H.diag.reshape(-1), H.upper.reshape(-1)])[flat]  # (n, k, k)
    k = Hw.shape[-1]
    d = np.sqrt(Hw.reshape(n, -1)[:, :: k + 1])  # each window's diagonal
    with np.errstate(all="ignore"):
        Hs = Hw / (d[:, :, None] * d[:, None, :])
        e = np.zeros((n, k, 1))
        e[np.arange(n), pos, 0] = 1.0
        try:
            x = np.linalg.solve(Hs, e)[:, :, 0]
        except np.linalg.LinAlgError:
            return None
        floor = x[np.arange(n), pos] / d[np.arange(n), pos] ** 2
    if not np.all(np.isfinite(floor)) or np.any(floor <= 0.0):
        return None
    return floor


def _cannot_engage(M: np.ndarray, H: BlockTridiagonal, grid: tuple[int, int]) -> bool:
    """Whether :func:`detects` is False whatever the exact variances: the scan statistic
    (:func:`compact_sigmas`) grows with each ``z_k^+ = max(M_k, 0) / sqrt(P_kk)``, so with
    the floors of :func:`inverse_diagonal_floor` in place of ``P_kk`` it bounds the exact one
    from above; where the bound stays ``SCAN_BOUND_MARGIN`` below ``COMPACT_Z`` the scan, and
    with it the detection, fails (the same decision as the selected inverse's, without it).
    Only the positive coefficients' floors are needed: the others' ``z_k^+`` is zero."""
    up = np.flatnonzero(M > 0.0)
    floor = inverse_diagonal_floor(H, grid, up)
    if floor is None:
        return False
    z = np.zeros(len(M))
    z[up] = M[up] / np.sqrt(np.maximum(floor, 1e-300))
    return _scan(z, grid) <= COMPACT_Z - SCAN_BOUND_MARGIN * (1.0 + COMPACT_Z)


def inconsistency(Gj: np.ndarray, gj: np.ndarray, M: np.ndarray, P: np.ndarray) -> float:
    """How far a frame's light disagrees with the map of the frames before, in standard
    deviations of a chi-square: with the frame's information ``G_j`` and projection ``g_j``,
    its innovation ``d = g_j - G_j M`` has the covariance ``S = G_j + G_j P G_j`` (the
    frame's noise and the map's error), so over the ``n`` coefficients the frame sees::

        (d^T S^-1 d - n) / sqrt(2 n)

    (about 0 for light that stayed, large for light that moved or went).

    Args:
        Gj: the frame's information (nb, nb).
        gj: the frame's projection (nb,).
        M: the map of the frames before.
        P: its covariance.

    Returns:
        The statistic (0.0 when the frame sees no coefficient).
    """
    seen = np.flatnonzero(_seen(np.diag(Gj)))
    n = len(seen)
    if n == 0:
        return 0.0
    G = Gj[np.ix_(seen, seen)]
    d = gj[seen] - Gj[seen] @ M
    S = G + G @ P[np.ix_(seen, seen)] @ G
    s = np.sqrt(np.diag(S))
    chi = float(d / s @ np.linalg.lstsq(S / np.outer(s, s), d / s, rcond=None)[0])
    return (chi - n) / np.sqrt(2.0 * n)


def _seen(diag: np.ndarray) -> np.ndarray:
    """The coefficients a frame sees: its Gram's diagonal above ``1e-9`` of its largest."""
    return diag > 1e-9 * np.max(diag, initial=0.0)


def banded_inconsistency(Gj: BlockTridiagonal, gj: np.ndarray, M: np.ndarray, H: BlockTridiagonal,
                         below: float | None = None) -> tuple[float | None, BlockCholesky | None]:
    """:func:`inconsistency` from the map's information ``H = G + Lambda`` (the inverse of
    its covariance ``P``), both Grams banded (:class:`~estimators.ibe.background.BlockTridiagonal`).
    With ``G_s`` the frame's Gram on the ``n`` coefficients it sees (zero elsewhere, as the
    innovation ``d``), ``S = G_s + G_s P G_s = G_s P (H + G_s)``, so (Woodbury)::

        d^T S^-1 d = d^T G_s^-1 d - d^T (H + G_s)^-1 d

    two block Cholesky solves (``n s^2`` work, where forming ``S`` and its least-squares
    solve take ``n^3``; equal to rounding while ``G_s`` is well conditioned).
    ``d`` lies in the range of ``G_s`` (the frame's light and the map's seen through the
    same pixels), so ``G_s^-1`` may be its pseudo-inverse.

    The second term is never negative, so the first alone bounds the statistic from above:
    with ``below`` (a threshold, e.g. ``CONSISTENT_Z``) a frame whose bound stays
    ``SCAN_BOUND_MARGIN`` below it is consistent whatever the second term, and the bound is
    returned without the second factorization (a frame of steady light, the usual one).

    Args:
        Gj: the frame's information; gj: its projection (nb,).
        M: the map of the frames before; H: its information ``G + Lambda``.
        below: the threshold under which the statistic need not be exact (None: always exact).

    Returns:
        ``(statistic, factor)``: the statistic (with ``below``: an upper bound of it where
        that is below ``below``; a nearly singular ``G_s``'s pseudo-inverse:
        :func:`_pseudo_factor`), None where no factor is found (then :func:`inconsistency`,
        whose least squares takes a pseudo-inverse, is the one to use); ``factor`` the Cholesky
        factor of ``H + Gj`` (the map's information with the frame) where ``G_s`` is all of
        ``Gj``, else None.
    """
    seen = _seen(Gj.diagonal())
    n = int(seen.sum())
    if n == 0:
        return 0.0, None
    d = np.where(seen, gj - Gj.matvec(M), 0.0)
    within = _pseudo_factor(Gj.restricted(seen, fill=1.0))  # the unseen decoupled (d is zero there)
    if within is None:
        return None, None
    first = float(d @ within.solve(d))
    if below is not None:
        bound = (first - n) / np.sqrt(2.0 * n)
        if bound <= below - SCAN_BOUND_MARGIN * (1.0 + abs(below)):
            return bound, None
    Gs = Gj.restricted(seen)
    whole = np.array_equal(Gs.diag, Gj.diag) and np.array_equal(Gs.upper, Gj.upper)
    both = (H + Gs).cholesky()
    chi = first - float(d @ both.solve(d))
    return (chi - n) / np.sqrt(2.0 * n), both if whole else None


def _pseudo_factor(G: BlockTridiagonal) -> BlockCholesky | None:
    """A factor whose solves give ``d^T G^+ d`` for ``d`` in the range of the positive
    semi-definite ``G``: ``G``'s own Cholesky where ``G`` is well conditioned (its smallest
    scaled pivot at least ``BANDED_MIN_PIVOT``), else that of ``G + eps diag(G)`` with
    ``eps = PSEUDO_RIDGE`` (a frame that leaves a corner's coefficients more than its pixels
    there: ``d^T (G + eps D)^-1 d`` is ``d^T G^+ d`` to ``eps`` over its smallest nonzero
    scaled eigenvalue, as the least squares' pseudo-inverse); None where even that fails."""
    try:
        factor = G.cholesky()
        if factor.min_pivot() >= BANDED_MIN_PIVOT:
            return factor
    except np.linalg.LinAlgError:
        pass
    idx = np.arange(G.s)
    diag = G.diag.copy()
    diag[:, idx, idx] *= 1.0 + PSEUDO_RIDGE
    try:
        return BlockTridiagonal(diag, G.upper, G.n, G.band).cholesky()
    except np.linalg.LinAlgError:
        return None


def settled(dx: np.ndarray, P: np.ndarray | None, alpha: float = SETTLED_ALPHA) -> bool:
    """Whether a fit's state agrees with its prior: ``dx = x_fit - x_prior`` passes the
    chi-square test of the prior covariance ``P``::

        dx^T P^-1 dx <= chi2_n.isf(alpha)      (n = len(dx))

    (a track still settling after a cold start disagrees by hundreds of sigmas; measured at
    the merges of compact blobs on settled tracks: at most 5 of a bound of 27.6 for n = 2).

    Args:
        dx: the fit's state less the prior mean (n,).
        P: the prior covariance (n, n), or None (no state prior: nothing to disagree with).
        alpha: the test's false-alarm probability, in (0, 1).

    Returns:
        True when the test passes (or ``P`` is None).
    """
    if P is None:
        return True
    dx = np.asarray(dx, dtype=float)
    d2 = float(dx @ np.linalg.lstsq(P, dx, rcond=None)[0])
    return d2 <= float(chi2.isf(alpha, len(dx)))


def explained_sigmas(M: np.ndarray, P: np.ndarray, G: np.ndarray) -> float:
    """``t`` of :func:`detects`: the map's explained chi-square less its effective degrees of
    freedom, in standard deviations of a chi-square of that many."""
    H_M = np.linalg.solve(P, M)  # g = (G + Lambda) M
    return _explained(float(M @ H_M), float(np.sum(P * G.T)))  # tr(P G)


def _explained(chi: float, dof: float) -> float:
    """:func:`explained_sigmas` of the map's explained chi-square ``chi = M^T (G + Lambda) M``
    and its degrees of freedom ``dof = tr(P G)``."""
    if dof <= 0.0:
        return 0.0
    return (chi - dof) / np.sqrt(2.0 * dof)


def refinement(coarse: SplineBackground, fine: SplineBackground) -> np.ndarray:
    """The fine basis's coefficients of each coarse function, least squares over the pixels.

    ``T = T_y (x) T_x`` (row-major ``vec``, as the bases' coefficients), with per axis
    ``T_x = (Bxf^T Bxf)^-1 Bxf^T Bxc``: ``Phi_f T c ~ Phi_c c`` for every coarse ``c``
    (a cubic spline of spacing ``h`` on knots ``h / 4`` apart: to rounding where the knots
    nest, to a small fraction of its curvature elsewhere).

    Args:
        coarse: one basis of the sensor.
        fine: another basis of the same sensor.

    Returns:
        ``T`` (fine.nb, coarse.nb).

    Raises:
        ValueError: the bases are of different sensors.
    """
    if coarse.shape != fine.shape:
        raise ValueError(f"refinement: the bases' sensors differ: {coarse.shape} and {fine.shape}")
    Tx = np.linalg.lstsq(fine.Bx, coarse.Bx, rcond=None)[0]
    Ty = np.linalg.lstsq(fine.By, coarse.By, rcond=None)[0]
    return np.kron(Ty, Tx)


def spacing_of(basis: SplineBackground) -> float:
    """The knot spacing (pixels) of a basis: the larger of its axes' (an axis of one function
    has none; a sensor of one pixel has 1)."""
    h = [size / (n - 3) for size, n in zip(basis.shape, (basis.nby, basis.nbx), strict=True) if n > 3]
    return max(h) if h else 1.0


class StaticLight:
    """One estimator's static map: its basis, prior and accumulated information.

    Args:
        coarse: the IBE's (coarse) unknown background basis; the map's knots are
            ``SPACING_FRACTION`` of its spacing apart (:func:`spacing_of`).
        step_peak: one fast step's peak ``a Tf`` (counts): the prior's unit.
        noise_std: the noise sigma at the background level (the detection's unit).

    Attributes:
        basis: the map's fine :class:`~estimators.ibe.background.SplineBackground` (shared).
        coarse: the coarse basis; refinement: ``T`` of :func:`refinement` (made at the merge).
        roughness_scale: ``(h_fine / h_coarse)^2``: a fine prior on the second differences
            this many times the coarse one's is the same curvature.
        G, g: the accumulated information and projection; frames: the frames it holds.
        coefficients: the map's current ``M`` (nb,); covariance: ``P_M`` (None before the
            first frame); engaged: the residuals showed compact light; merged: the IBE now
            carries the light in its joint (fine) background.

    The Grams and the map's information ``G + Lambda`` are banded (a coefficient couples
    only with those whose B-splines overlap its own), so they are held block tridiagonal
    (:class:`~estimators.ibe.background.BlockTridiagonal`) and each frame costs block
    Cholesky solves (``nb s^2`` work, ``s`` about the band) instead of the dense ``nb^3``:
    the map from one factorization, the test of the next frame
    (:func:`banded_inconsistency`) reusing it for the frame's (and deciding a steady frame
    from its first factor alone, an upper bound), the detection's variances and trace from
    its selected inverse where the variances' floors (:func:`inverse_diagonal_floor`) leave
    the detection possible; the dense covariance is made only when read (the merge's).
    """

    def __init__(self, coarse: SplineBackground, step_peak: float, noise_std: float):
        per_axis = MAX_PER_AXIS_1D if min(coarse.shape) == 1 else MAX_PER_AXIS_2D
        spacing = SPACING_FRACTION * spacing_of(coarse)
        self.coarse = coarse
        self.basis = SplineBackground.shared(coarse.shape, float(spacing), per_axis)
        self.roughness_scale = (spacing_of(self.basis) / spacing_of(coarse)) ** 2
        self.prior = self.basis.prior_information(LEVEL_STD * step_peak, ROUGHNESS_STD * step_peak)
        self.noise_std = float(noise_std)
        nb = self.basis.nb
        self._s = block_size(nb, self.basis.band)
        self._prior = BlockTridiagonal.from_dense(self.prior, self._s, self.basis.band)
        self._G = BlockTridiagonal.zeros(nb, self._s, self.basis.band)  # the frames' information
        self._H = self._prior  # ... with the prior's: the map's information
        self.g = np.zeros(nb)
        self.frames = 0
        self.coefficients = np.zeros(nb)
        self._solved = False  # a frame was taken in: the map has a covariance
        self._covariance: np.ndarray | None = None  # the dense one, made when read
        self.engaged = False
        self.merged = False
        self._last: tuple[BlockTridiagonal, np.ndarray] | None = None

    @property
    def G(self) -> np.ndarray:
        """The accumulated information ``sum_j Phi^T W_j Phi`` (nb, nb)."""
        return self._G.to_dense()

    @property
    def covariance(self) -> np.ndarray | None:
        """The map's covariance ``P_M = (G + Lambda)^-1`` (:func:`map_solve`), None before the
        first frame."""
        if not self._solved:
            return None
        if self._covariance is None:
            self._covariance = map_solve(self.G, self.g, self.prior)[1]
        return self._covariance

    def observe(self, light: np.ndarray, weights: np.ndarray) -> None:
        """Take in one frame: its residual light ``o`` (H, W) and weights ``w`` (H, W)
        (:func:`streak_free_weights`); re-solve the map and test it (:func:`detects`).

        A frame whose light disagrees with the map of the frames before
        (:func:`inconsistency` above ``CONSISTENT_Z``) starts the map again from it alone:
        light that did not stay is no static light (a spot the fit missed moves with the
        mirror). The map engages once it holds at least ``MIN_FRAMES`` frames.

        Raises:
            ValueError: ``light`` or ``weights`` not of the sensor's shape.
        """
        if np.shape(light) != self.basis.shape or np.shape(weights) != self.basis.shape:
            raise ValueError(f"StaticLight.observe: light {np.shape(light)} and weights {np.shape(weights)} "
                             f"must be the sensor's {self.basis.shape}")
        if not np.any(weights > 0):
            return
        light = np.where(weights > 0, light, 0.0)  # a masked pixel's NaN never reaches the sums
        Gj, gj = self.basis.gram_blocks(weights, self._s), self.basis.project(weights * light)
        factor = None  # of the map's information with this frame's
        if self._solved:
            z, factor = banded_inconsistency(Gj, gj, self.coefficients, self._H, below=CONSISTENT_Z)
            if z is None:  # the frame barely tells some coefficients apart: the least squares
                z = inconsistency(Gj.to_dense(), gj, self.coefficients, self.covariance)
            if z > CONSISTENT_Z:  # light that did not stay: the map starts again
                self._G, self._H = BlockTridiagonal.zeros(self.basis.nb, self._s, self.basis.band), self._prior
                self.g, self.frames, factor = np.zeros_like(self.g), 0, None
        self._G = self._G + Gj
        self._H = self._H + Gj
        self.g = self.g + gj
        self.frames += 1
        self._last = (Gj, gj)
        factor = self._H.cholesky() if factor is None else factor
        self.coefficients = factor.solve(self.g)
        self._solved, self._covariance = True, None
        grid = (self.basis.nby, self.basis.nbx)
        if not self.engaged and self.frames >= MIN_FRAMES and not _cannot_engage(self.coefficients, self._H, grid):
            # :func:`detects` on the selected inverse: diag P and tr(P G), and M^T H M (only
            # where the variances' floors leave the scan able to pass: the usual frame's map
            # is noise, and its floors decide it)
            P = factor.selected_inverse()
            M = self.coefficients
            z = M / np.sqrt(np.maximum(P.diagonal(), 1e-300))
            self.engaged = bool(_scan(z, grid) > COMPACT_Z
                                and _explained(float(M @ self._H.matvec(M)), self._G.trace_product(P)) > DETECT_Z)

    def before_last(self) -> tuple[np.ndarray, np.ndarray]:
        """The map of the frames before the last one taken in, ``(M, P_M)`` of
        :func:`map_solve` on ``G - G_j``, ``g - g_j``: the prior of a refit of that frame
        (which must not count its own pixels twice); the prior's alone when it is the
        only one."""
        if self._last is None:
            return map_solve(self.G, self.g, self.prior)
        Gj, gj = self._last
        return map_solve((self._G - Gj).to_dense(), self.g - gj, self.prior)

    @property
    def refinement(self) -> np.ndarray:
        """``T`` (nb_fine, nb_coarse) of :func:`refinement` (made on first use)."""
        if getattr(self, "_T", None) is None:
            self._T = refinement(self.coarse, self.basis)
        return self._T

    def compact(self, fine_c: np.ndarray) -> np.ndarray:
        """The compact part of a fine background ``Phi_f c``: the image less its least-squares
        fit by the coarse basis (H, W), counts."""
        X = self.basis.image(fine_c)
        B = self.coarse
        if getattr(self, "_pinv", None) is None:
            self._pinv = (np.linalg.pinv(B.By), np.linalg.pinv(B.Bx))
        Py, Px = self._pinv
        return X - B.By @ (Py @ X @ Px.T) @ B.BxT

    def norm(self, fine_c: np.ndarray | None = None) -> float:
        """The compact static light's norm ``||m||_2`` over the pixels (counts): the engaged
        map's, or once merged the compact part of the IBE's fine background ``fine_c``
        (:meth:`compact`); 0.0 when none is held."""
        if self.merged and fine_c is not None:
            return float(np.sqrt(np.sum(self.compact(fine_c) ** 2)))
        if not (self.engaged and self._solved):
            return 0.0
        return float(np.sqrt(np.sum(self.basis.image(self.coefficients) ** 2)))
