"""Image moments (eq. 12), path moments (eq. 13) and their combination with kernel moments (eq. 14).

::

    m_pq      = sum eta_x^p eta_y^q Y / sum Y                                  (eq. 12)
    m^d_rs    = 1/Ne sum_i yu(i)^r yv(i)^s          moments of the path        (eq. 13)
    m^C_pq    = sum_r sum_s C(p,r) C(q,s) m^Psi_{p-r,q-s} m^d_rs               (eq. 14)

``eta_x`` is the column index and ``eta_y`` the row index. All functions accept a
leading batch shape.
"""

from __future__ import annotations

from math import comb

import numpy as np

from .kernel import GaussianKernel

__all__ = ["image_moment", "image_moments", "path_moment", "combined_moment", "moment_orders"]


def moment_orders(order: int, axes: int) -> list[tuple[int, int]]:
    """The (p, q) pairs with 1 <= p + q <= order (``q = 0`` only, for one axis)."""
    if order < 1:
        raise ValueError(f"order must be >= 1, got {order}")
    if axes == 1:
        return [(p, 0) for p in range(1, order + 1)]
    return [(p, t - p) for t in range(1, order + 1) for p in range(t, -1, -1)]


def image_moment(image, p: int, q: int = 0) -> np.ndarray:
    """m_pq of an image (..., H, W), eq. 12. NaN where the image sums to zero."""
    Y = np.asarray(image, dtype=float)
    if Y.ndim < 2:
        raise ValueError(f"image must have shape (..., H, W), got {Y.shape}")
    H, W = Y.shape[-2:]
    wx = np.arange(W, dtype=float) ** p
    wy = np.arange(H, dtype=float) ** q
    total = Y.sum(axis=(-2, -1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return (wy @ Y @ wx) / total


def image_moments(image, order: int, axes: int = 1) -> np.ndarray:
    """The moments of :func:`moment_orders` as a vector (..., M)."""
    Y = np.asarray(image, dtype=float)
    H, W = Y.shape[-2:]
    orders = moment_orders(order, axes)
    total = Y.sum(axis=(-2, -1))
    # marginal-free form: one (H, W) weight per moment, a single contraction
    wx = np.arange(W, dtype=float)
    wy = np.arange(H, dtype=float)
    weights = np.stack([np.outer(wy**q, wx**p) for p, q in orders])  # (M, H, W)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.einsum("...hw,mhw->...m", Y, weights) / total[..., None]


def path_moment(outputs, p: int, q: int = 0) -> np.ndarray:
    """m^delta_pq, eq. 13: the time average of yu^p yv^q over the exposed steps.

    ``outputs`` (..., Ne, axes) spot displacements in pixels (``yv = 0`` for one axis).
    """
    y = np.asarray(outputs, dtype=float)
    yu = y[..., 0]
    yv = y[..., 1] if y.shape[-1] > 1 else np.zeros_like(yu)
    return np.mean(yu**p * yv**q, axis=-1)


def combined_moment(kernel: GaussianKernel, outputs, p: int, q: int = 0) -> np.ndarray:
    """m^C_pq of the streak predicted by eq. 14 from kernel moments and path moments."""
    total = 0.0
    for r in range(p + 1):
        for s in range(q + 1):
            total = total + comb(p, r) * comb(q, s) * kernel.moment(p - r, q - s) * path_moment(
                outputs, r, s
            )
    return total
