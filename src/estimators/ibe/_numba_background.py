"""The row background's compiled products themselves (numba): imported by
:class:`~estimators.ibe.background.SplineBackground` on their first use (this module
imports numba). Module-level functions, so that numba's on-disk cache finds them again in
the next process.

Both run over a row basis held by its nonzeros (:class:`~estimators.ibe.background._LocalBasis`):
``pos`` (W, k) the functions (or band pairs) each pixel lies under, ``vals`` (W, k) their
values there. :func:`scatter` adds each product into its place in pixel order, then ``j``
order: the sums of the numpy path's ``bincount`` in its order, bit for bit.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, nogil=True)
def scatter(x, pos, vals, n):  # pragma: no cover - compiled
    """``out[r, pos[p, j]] += x[r, p] vals[p, j]`` for every row r, pixel p and j: (m, n)
    for x (m, W)."""
    m, W = x.shape
    k = pos.shape[1]
    out = np.zeros((m, n))
    for r in range(m):
        for p in range(W):
            xp = x[r, p]
            for j in range(k):
                out[r, pos[p, j]] += xp * vals[p, j]
    return out


@numba.njit(cache=True, nogil=True)
def gather(C, pos, vals):  # pragma: no cover - compiled
    """``out[r, p] = sum_j C[r, pos[p, j]] vals[p, j]``: (m, W) for C (m, nb)."""
    m = C.shape[0]
    W, k = pos.shape
    out = np.empty((m, W))
    for r in range(m):
        for p in range(W):
            s = 0.0
            for j in range(k):
                s += C[r, pos[p, j]] * vals[p, j]
            out[r, p] = s
    return out
