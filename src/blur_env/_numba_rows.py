"""The compiled row kernels themselves (numba): imported by :mod:`blur_env.compiled` on
their first use, never at ``import blur_env`` (this module imports numba).

Every kernel and helper is a module-level function, so that numba's on-disk cache
(``cache=True``) finds it again in the next process: a function nested in another one
closes over the helpers it calls, and numba keys its cache on those closure values, which
differ from process to process (each process then compiled the kernels anew and added
another entry to the cache).
"""

from __future__ import annotations

import numba
import numpy as np

#: Block length of the factorized profile (``blur_env.rendering._BLOCK``, which the tests
#: hold it to; a constant here so that the compiled division by it is a shift).
BLOCK = 16


@numba.njit(cache=True, nogil=True, inline="always")
def span(s0, w, W):  # pragma: no cover - compiled
    """A window of w pixels from column s0: its first pixel on the sensor j0 and how many
    of its pixels lie there (<= 0: none)."""
    j0 = max(0, -s0)
    return j0, min(w, W - s0) - j0


@numba.njit(cache=True, nogil=True, inline="always")
def window(hi, lo, g, vf, far, j0, n, v):  # pragma: no cover - compiled
    """One step's values ``v`` over its n pixels from j0: a far-off step's direct ones
    ``vf``, else the factor tables' ``(hi * lo) * g``."""
    if far:
        for j in range(n):
            v[j] = vf[j0 + j]
    else:
        for j in range(n):
            q = j + j0
            v[j] = hi[q // BLOCK] * lo[q % BLOCK] * g[q]


@numba.njit(cache=True, nogil=True, inline="always")
def step_window(start, hi, lo, g, far, vfar, b, i, W, v):  # pragma: no cover - compiled
    """Step i of frame b: its window's values ``v`` over its pixels on the sensor; its first
    column there, its first pixel j0 in the window and how many (<= 0: none, ``v`` untouched)."""
    s0 = start[b, i]
    j0, n = span(s0, g.shape[0], W)
    if n > 0:
        f = far[b, i]
        window(hi[b, i], lo[b, i], g, vfar[max(f, 0)], f >= 0, j0, n, v)
    return s0 + j0, j0, n


@numba.njit(cache=True, nogil=True, inline="always")
def slopes(j0, n, shift, c, half, v, dv):  # pragma: no cover - compiled
    """The values' derivatives ``dv = ((j - half + shift) c) v`` over n pixels from j0."""
    for j in range(n):
        dv[j] = (((j + j0) - half) + shift) * c * v[j]


@numba.njit(cache=True, nogil=True, inline="always")
def add(out, a, x, n):  # pragma: no cover - compiled
    """``out[j] += a x[j]`` over n pixels (slices from zero up: the loop vectorizes)."""
    for j in range(n):
        out[j] += a * x[j]


@numba.njit(cache=True, nogil=True, inline="always")
def add2(out, a, x, b, y, n):  # pragma: no cover - compiled
    """``out[j] += a x[j] + b y[j]`` over n pixels."""
    for j in range(n):
        out[j] += a * x[j] + b * y[j]


@numba.njit(cache=True, nogil=True, inline="always")
def add_widths(k0, k1, wx, wy, v, dv, first, pos, n):  # pragma: no cover - compiled
    """The width images' terms over n pixels from column ``first``: ``wx kx`` with
    ``kx = (col - pos) dv`` (d / d log sigma_x) and ``wy v`` (d / d log sigma_y)."""
    for j in range(n):
        k0[j] += wx * (((first + j) - pos) * dv[j])
        k1[j] += wy * v[j]


@numba.njit(cache=True, nogil=True)
def row_streak_jacobian(start, hi, lo, g, far, vfar, e, px, c, cy, use_cy, Ax, Ay, ky, widths, W):  # pragma: no cover
    S, Ne = start.shape
    w = g.shape[0]
    P = Ax.shape[2]
    image = np.zeros((S, W))
    J = np.zeros((S, P, W))
    K = np.zeros((S, 2, W))
    v, dv = np.empty(w), np.empty(w)
    for b in range(S):
        for i in range(Ne):
            lo_c, j0, n = step_window(start, hi, lo, g, far, vfar, b, i, W, v)
            if n <= 0:
                continue
            # every sum below runs over a slice from its first column on the sensor, lo_c
            slopes(j0, n, e[b, i], c, w // 2, v, dv)
            # the image's term as the numpy path's (v times a row weight of 1 is v)
            add(image[b, lo_c : lo_c + n], cy[b, i] if use_cy else 1.0, v, n)
            for k in range(P):
                add2(J[b, k, lo_c : lo_c + n], Ax[b, i, k], dv, Ay[b, i, k], v, n)
            if widths:
                add_widths(K[b, 0, lo_c : lo_c + n], K[b, 1, lo_c : lo_c + n], cy[b, i], ky[b, i], v, dv, lo_c,
                           px[b, i], n)
    return image, J, K


@numba.njit(cache=True, nogil=True)
def row_streak(start, hi, lo, g, far, vfar, cy, use_cy, W):  # pragma: no cover - compiled
    S, Ne = start.shape
    w = g.shape[0]
    out = np.zeros((S, W))
    v = np.empty(w)
    for b in range(S):
        for i in range(Ne):
            lo_c, _, n = step_window(start, hi, lo, g, far, vfar, b, i, W, v)
            if n <= 0:
                continue
            # a slice from the first column on the sensor: its indices are known
            # non-negative (no wraparound test per pixel), so the loop vectorizes; the
            # value times a row weight of 1 is the value (the numpy path skips it)
            add(out[b, lo_c : lo_c + n], cy[b, i] if use_cy else 1.0, v, n)
    return out
