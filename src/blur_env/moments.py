"""Image moments (eq. 12), path moments (eq. 13) and their combination with kernel moments (eq. 14).

::

    m_pq      = sum eta_x^p eta_y^q Y / sum Y                                  (eq. 12)
    m^d_rs    = 1/Ne sum_i yu(i)^r yv(i)^s          moments of the path        (eq. 13)
    m^C_pq    = sum_r sum_s C(p,r) C(q,s) m^Psi_{p-r,q-s} m^d_rs               (eq. 14)

``eta_x`` is the column index and ``eta_y`` the row index. All functions accept a
leading batch shape.

Eq. 14 is linear in the path moments: :func:`moment_composition_matrix` builds the
constant matrix ``K`` with ``m^C = K vec(m^d)``, ``vec(m^d)`` from
:func:`path_moment_vector` (entry ``r (order + 1) + s`` is ``m^d_rs``). The kernel moments
``m^Psi`` are those of :func:`blur_env.kernel.sampled_moment` (about the pixel origin, the
paper's form) or, for moments taken about the kernel centre ``eta0`` (coordinates
``eta - eta0``, path moments of ``y`` unchanged), :func:`blur_env.kernel.sampled_central_moment`;
both follow the camera's sampling mode.
"""

from __future__ import annotations

from math import comb

import numpy as np

from .kernel import GaussianKernel, sampled_central_moment, sampled_moment

__all__ = [
    "combined_moment",
    "image_moment",
    "image_moments",
    "kernel_moment_function",
    "moment_composition_matrix",
    "moment_orders",
    "path_moment",
    "path_moment_vector",
]


def moment_orders(order: int, axes: int) -> list[tuple[int, int]]:
    """The (p, q) pairs with 1 <= p + q <= order (``q = 0`` only, for one axis).

    Returns:
        One axis: ``[(1, 0), ..., (order, 0)]``; two axes: by total order, ``p`` descending
        (``(1, 0), (0, 1), (2, 0), (1, 1), (0, 2), ...``).

    Raises:
        ValueError: ``order < 1``.
    """
    if order < 1:
        raise ValueError(f"order must be >= 1, got {order}")
    if axes == 1:
        return [(p, 0) for p in range(1, order + 1)]
    return [(p, t - p) for t in range(1, order + 1) for p in range(t, -1, -1)]


def image_moment(image, p: int, q: int = 0) -> np.ndarray:
    """m_pq of an image (..., H, W), eq. 12, about the pixel origin.

    Returns:
        The moment, shape ``...``: NaN where the image sums to zero.

    Raises:
        ValueError: the image has fewer than two dimensions.
    """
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
    """The moments of :func:`moment_orders` as a vector (..., M).

    Returns:
        (..., M) moments of eq. 12 about the pixel origin, NaN where the image sums to zero.

    Raises:
        ValueError: the image has fewer than two dimensions, or ``order < 1``.
    """
    Y = np.asarray(image, dtype=float)
    if Y.ndim < 2:
        raise ValueError(f"image must have shape (..., H, W), got {Y.shape}")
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

    Returns:
        The moment, shape ``...`` (``0^0 = 1``: ``m^delta_00 = 1``).
    """
    y = np.asarray(outputs, dtype=float)
    yu = y[..., 0]
    yv = y[..., 1] if y.shape[-1] > 1 else np.zeros_like(yu)
    return np.mean(yu**p * yv**q, axis=-1)


def path_moment_vector(outputs, order: int) -> np.ndarray:
    """``vec(m^delta)``: every path moment m^delta_rs with ``r, s <= order`` (eq. 13).

    ``outputs`` (..., Ne, axes) as :func:`path_moment`.

    Returns:
        (..., (order + 1)^2), entry ``r (order + 1) + s`` is ``m^delta_rs`` (row-major
        ``mdelta[r, s]``), the layout :func:`moment_composition_matrix` multiplies.

    Raises:
        ValueError: ``order < 0``, or ``outputs`` is not (..., Ne, axes) with ``Ne >= 1``.
    """
    order = _nonnegative("order", order)
    y = np.asarray(outputs, dtype=float)
    if y.ndim < 2 or y.shape[-2] < 1 or y.shape[-1] not in (1, 2):
        raise ValueError(f"outputs must have shape (..., Ne, axes), axes 1 or 2, got {y.shape}")
    k = np.arange(order + 1)
    pu = y[..., 0, None] ** k  # (..., Ne, order+1); 0^0 = 1
    pv = y[..., 1, None] ** k if y.shape[-1] > 1 else np.broadcast_to((k == 0) * 1.0, pu.shape)
    table = np.einsum("...ir,...is->...rs", pu, pv) / y.shape[-2]
    return table.reshape(table.shape[:-2] + ((order + 1) ** 2,))


def kernel_moment_function(kernel: GaussianKernel, mode: str = "point", about: str = "origin"):
    """The kernel moments ``(r, s) -> m^Psi_rs`` that eq. 14 needs, as the camera samples them.

    Args:
        kernel: the Gaussian kernel.
        mode: the camera's sampling mode, ``"point"`` or ``"integrated"``.
        about: ``"origin"`` for image moments about the pixel origin (eq. 12 as it stands;
            :func:`blur_env.kernel.sampled_moment`), ``"center"`` for image moments in
            coordinates ``eta - eta0`` (:func:`blur_env.kernel.sampled_central_moment`).

    Returns:
        A function ``f(r, s) -> float``, to pass to :func:`moment_composition_matrix`.

    Raises:
        TypeError: ``kernel`` is not a GaussianKernel.
        ValueError: ``mode`` or ``about`` is unknown.
    """
    if not isinstance(kernel, GaussianKernel):
        raise TypeError(f"kernel must be a GaussianKernel, got {kernel!r}")
    sampled_moment(kernel, 0, 0, mode)  # validates the mode
    if about == "origin":
        return lambda r, s: sampled_moment(kernel, r, s, mode)
    if about == "center":
        return lambda r, s: sampled_central_moment(kernel, r, s, mode)
    raise ValueError(f"about must be 'origin' or 'center', got {about!r}")


def moment_composition_matrix(orders, kernel_moment, order: int | None = None) -> np.ndarray:
    """Eq. 14 as a matrix: ``m^C = K vec(m^delta)`` for the moments ``orders``.

    ``K[m, r (order + 1) + s] = C(p, r) C(q, s) m^Psi_{p-r, q-s}`` for the m-th pair
    ``(p, q)`` of ``orders``, ``r <= p``, ``s <= q``; every other entry is 0.

    Args:
        orders: the (p, q) pairs, e.g. :func:`moment_orders` (p, q >= 0).
        kernel_moment: ``f(r, s) -> float``, the kernel moments m^Psi_rs, e.g.
            :func:`kernel_moment_function` (about the pixel origin or about eta0, point or
            pixel-integrated). Called once per distinct (r, s).
        order: the path-moment table's highest order per axis (default: the largest
            ``p + q``; at least the largest ``p`` and ``q``).

    Returns:
        K, (M, (order + 1)^2) float, M = ``len(orders)``; multiply
        :func:`path_moment_vector` ``(outputs, order)`` by ``K.T`` for the moments.

    Raises:
        ValueError: ``orders`` is empty or holds a negative or non-integer order, or
            ``order`` is smaller than one of its ``p`` or ``q``.
    """
    pairs = [(_nonnegative("p", p), _nonnegative("q", q)) for p, q in orders]
    if not pairs:
        raise ValueError("orders must hold at least one (p, q) pair")
    top = max(p + q for p, q in pairs) if order is None else _nonnegative("order", order)
    if any(p > top or q > top for p, q in pairs):
        raise ValueError(f"order {top} is below an order in {pairs}")
    K1 = top + 1
    K = np.zeros((len(pairs), K1 * K1))
    cache: dict[tuple[int, int], float] = {}
    for m, (p, q) in enumerate(pairs):
        for r in range(p + 1):
            for s in range(q + 1):
                key = (p - r, q - s)
                if key not in cache:
                    cache[key] = float(kernel_moment(*key))
                K[m, r * K1 + s] = comb(p, r) * comb(q, s) * cache[key]
    return K


def combined_moment(
    kernel: GaussianKernel, outputs, p: int, q: int = 0, mode: str = "point"
) -> np.ndarray:
    """m^C_pq of the streak predicted by eq. 14 from kernel moments and path moments.

    About the pixel origin, with the kernel moments of ``mode`` (the camera's sampling:
    ``"point"`` or ``"integrated"``); ``outputs`` (..., Ne, axes).

    Returns:
        The predicted image moment, shape ``...``.

    Raises:
        TypeError, ValueError: as :func:`moment_composition_matrix` and
            :func:`kernel_moment_function`.
    """
    K = moment_composition_matrix([(p, q)], kernel_moment_function(kernel, mode))
    return path_moment_vector(outputs, p + q) @ K[0]


def _nonnegative(name: str, value) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer >= 0, got {value!r}")
    if value < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {value}")
    return int(value)
