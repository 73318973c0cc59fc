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

Orders are integers in ``0 .. MAX_MOMENT_ORDER`` (16; also their total ``p + q``): beyond, a
moment loses all precision in floats. Images and outputs must be real and finite
(:class:`~blur_env.errors.InvalidInputError` for a string, bool or complex array,
``ValueError`` for NaN or inf); a moment that overflows the float range raises
``ValueError`` naming its order rather than returning inf or NaN.
"""

from __future__ import annotations

from math import comb

import numpy as np

from .errors import InvalidInputError
from .kernel import (
    MAX_MOMENT_ORDER,
    Kernel,
    row_central_moment,
    row_moment,
    sampled_central_moment,
    sampled_moment,
)
from .validation import integer, number, real_array

__all__ = [
    "MAX_MOMENT_ORDER",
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
        InvalidInputError: ``order`` or ``axes`` is not an integer.
        ValueError: ``order`` not in ``1 .. MAX_MOMENT_ORDER``, ``axes`` not 1 or 2.
    """
    order = integer("order", order, 1, MAX_MOMENT_ORDER)
    axes = integer("axes", axes, 1, 2)
    if axes == 1:
        return [(p, 0) for p in range(1, order + 1)]
    return [(p, t - p) for t in range(1, order + 1) for p in range(t, -1, -1)]


def _image(image) -> np.ndarray:
    """``image`` as a finite float array (..., H, W), or an error naming it."""
    Y = real_array("image", image, finite=False)
    if Y.ndim < 2:
        raise ValueError(f"image must have shape (..., H, W), got {Y.shape}")
    if not np.all(np.isfinite(Y)):
        raise ValueError(f"image must be finite (a NaN or inf pixel), got {_brief(Y)}")
    return Y


def _ratio(num: np.ndarray, total: np.ndarray, what: str) -> np.ndarray:
    """``num / total``, NaN where the image sums to zero, ValueError where it overflows."""
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        out = num / total
    bad = ~np.isfinite(out) & (total != 0)
    if not np.all(np.isfinite(total)) or np.any(bad):
        raise ValueError(f"{what} overflows the float range (the image is too bright or too large)")
    return out


def image_moment(image, p: int, q: int = 0) -> np.ndarray:
    """m_pq of an image (..., H, W), eq. 12, about the pixel origin.

    Returns:
        The moment, shape ``...``: NaN where the image sums to zero.

    Raises:
        InvalidInputError: the image holds something not real (a string, a bool, a
            complex number), or an order is not an integer.
        ValueError: the image has fewer than two dimensions or is not finite, an order is
            not in ``0 .. MAX_MOMENT_ORDER`` (nor ``p + q``), or the moment overflows.
    """
    p, q = _order("p", p), _order("q", q)
    _total(p, q)
    Y = _image(image)
    H, W = Y.shape[-2:]
    with np.errstate(over="ignore", invalid="ignore"):
        wx = np.arange(W, dtype=float) ** p
        wy = np.arange(H, dtype=float) ** q
        num = wy @ Y @ wx
        total = Y.sum(axis=(-2, -1))
    return _ratio(num, total, f"the image moment of order (p, q) = ({p}, {q})")


def image_moments(image, order: int, axes: int = 1) -> np.ndarray:
    """The moments of :func:`moment_orders` as a vector (..., M).

    Returns:
        (..., M) moments of eq. 12 about the pixel origin, NaN where the image sums to zero.

    Raises:
        InvalidInputError: as :func:`image_moment`, or ``axes`` not an integer.
        ValueError: as :func:`image_moment`; ``order`` not in ``1 .. MAX_MOMENT_ORDER``,
            ``axes`` not 1 or 2.
    """
    orders = moment_orders(order, axes)
    Y = _image(image)
    H, W = Y.shape[-2:]
    # marginal-free form: one (H, W) weight per moment, a single contraction
    wx = np.arange(W, dtype=float)
    wy = np.arange(H, dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):
        weights = np.stack([np.outer(wy**q, wx**p) for p, q in orders])  # (M, H, W)
        total = Y.sum(axis=(-2, -1))
        num = np.einsum("...hw,mhw->...m", Y, weights)
    return _ratio(num, total[..., None], f"an image moment of order up to {order}")


def _outputs(outputs) -> np.ndarray:
    """``outputs`` as a finite float array (..., Ne, axes), or an error naming it."""
    y = real_array("outputs", outputs, finite=False)
    if y.ndim < 2 or y.shape[-2] < 1 or y.shape[-1] not in (1, 2):
        raise ValueError(f"outputs must have shape (..., Ne, axes), Ne >= 1, axes 1 or 2, got {y.shape}")
    if not np.all(np.isfinite(y)):
        raise ValueError(f"outputs must be finite (a NaN or inf output), got {_brief(y)}")
    return y


def path_moment(outputs, p: int, q: int = 0) -> np.ndarray:
    """m^delta_pq, eq. 13: the time average of yu^p yv^q over the exposed steps.

    ``outputs`` (..., Ne, axes) spot displacements in pixels (``yv = 0`` for one axis).

    Returns:
        The moment, shape ``...`` (``0^0 = 1``: ``m^delta_00 = 1``).

    Raises:
        InvalidInputError: ``outputs`` holds something not real, or an order is not an integer.
        ValueError: ``outputs`` not (..., Ne, axes) with ``Ne >= 1`` and axes 1 or 2, or not
            finite; an order not in ``0 .. MAX_MOMENT_ORDER`` (nor ``p + q``); or the moment
            overflows the float range.
    """
    p, q = _order("p", p), _order("q", q)
    _total(p, q)
    y = _outputs(outputs)
    yu = y[..., 0]
    yv = y[..., 1] if y.shape[-1] > 1 else np.zeros_like(yu)
    with np.errstate(over="ignore", invalid="ignore"):
        out = np.mean(yu**p * yv**q, axis=-1)
    return _finite(out, f"the path moment of order (p, q) = ({p}, {q})")


def path_moment_vector(outputs, order: int) -> np.ndarray:
    """``vec(m^delta)``: every path moment m^delta_rs with ``r, s <= order`` (eq. 13).

    ``outputs`` (..., Ne, axes) as :func:`path_moment`.

    Returns:
        (..., (order + 1)^2), entry ``r (order + 1) + s`` is ``m^delta_rs`` (row-major
        ``mdelta[r, s]``), the layout :func:`moment_composition_matrix` multiplies.

    Raises:
        InvalidInputError: as :func:`path_moment`.
        ValueError: ``order`` not in ``0 .. MAX_MOMENT_ORDER``, ``outputs`` as
            :func:`path_moment`, or a moment overflows the float range.
    """
    order = _order("order", order)
    y = _outputs(outputs)
    k = np.arange(order + 1)
    with np.errstate(over="ignore", invalid="ignore"):
        pu = y[..., 0, None] ** k  # (..., Ne, order+1); 0^0 = 1
        pv = y[..., 1, None] ** k if y.shape[-1] > 1 else np.broadcast_to((k == 0) * 1.0, pu.shape)
        table = np.einsum("...ir,...is->...rs", pu, pv) / y.shape[-2]
    table = _finite(table, f"a path moment of order up to {order} per axis")
    return table.reshape(table.shape[:-2] + ((order + 1) ** 2,))


def kernel_moment_function(kernel: Kernel, mode: str = "point", about: str = "origin", row: float | None = None):
    """The kernel moments ``(r, s) -> m^Psi_rs`` that eq. 14 needs, as the camera samples them.

    Args:
        kernel: any :class:`~blur_env.kernel.Kernel`: a GaussianKernel's moments in closed
            form, a SampledKernel's the exact moments of its interpolated table (eq. 15).
        mode: the camera's sampling mode, ``"point"`` or ``"integrated"``.
        about: ``"origin"`` for image moments about the pixel origin (eq. 12 as it stands;
            :func:`blur_env.kernel.sampled_moment`), ``"center"`` for image moments in
            coordinates ``eta - eta0`` (:func:`blur_env.kernel.sampled_central_moment`).
        row: None for a 2-D sensor (the plane's moments); for a ONE-ROW sensor the y
            coordinate of its row (0 for a Camera of shape (1, W)): the moments of what
            that row sees, the PSF's cut along it (:func:`blur_env.kernel.row_moment`,
            :func:`blur_env.kernel.row_central_moment`). A non-separable PSF's cut has other
            moments than its marginal; a diagonal Gaussian's ``(r, 0)`` are the plane's, bit
            for bit.

    Returns:
        A function ``f(r, s) -> float``, to pass to :func:`moment_composition_matrix`.

    Raises:
        TypeError: ``kernel`` is not a Kernel, ``mode`` or ``about`` not a string, or
            ``row`` not a real number (:class:`~blur_env.errors.InvalidInputError`).
        ValueError: ``mode`` or ``about`` is unknown, ``row`` not finite, or (with ``row``)
            the row sees no light of the kernel.
    """
    if not isinstance(kernel, Kernel):
        raise InvalidInputError(f"kernel must be a Kernel (GaussianKernel, SampledKernel), got {kernel!r}", "kernel")
    if not isinstance(mode, str):
        raise InvalidInputError(f"mode must be 'point' or 'integrated', got {mode!r}")
    if not isinstance(about, str):
        raise InvalidInputError(f"about must be 'origin' or 'center', got {about!r}")
    sampled_moment(kernel, 0, 0, mode)  # validates the mode
    if about not in ("origin", "center"):
        raise ValueError(f"about must be 'origin' or 'center', got {about!r}")
    if row is not None:
        y = number("row", row)
        row_central_moment(kernel, 0, 0, mode, y)  # the row must see the kernel's light
        if about == "origin":
            return lambda r, s: row_moment(kernel, r, s, mode, y)
        return lambda r, s: row_central_moment(kernel, r, s, mode, y)
    if about == "origin":
        return lambda r, s: sampled_moment(kernel, r, s, mode)
    return lambda r, s: sampled_central_moment(kernel, r, s, mode)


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
        InvalidInputError: ``orders`` is not a sequence of (p, q) pairs, or holds a
            non-integer order.
        ValueError: ``orders`` is empty or holds an order outside ``0 .. MAX_MOMENT_ORDER``
            (also ``p + q``), ``order`` is smaller than one of its ``p`` or ``q`` or above
            ``MAX_MOMENT_ORDER``, or a kernel moment is not finite.
    """
    try:
        raw = [tuple(pq) for pq in orders]
    except TypeError as exc:
        raise InvalidInputError(f"orders must be a sequence of (p, q) pairs, got {orders!r}") from exc
    if any(len(pq) != 2 for pq in raw):
        raise InvalidInputError(f"orders must be a sequence of (p, q) pairs, got {orders!r}")
    pairs = [(_order("p", p), _order("q", q)) for p, q in raw]
    for p, q in pairs:
        _total(p, q)
    if not pairs:
        raise ValueError("orders must hold at least one (p, q) pair")
    top = max(p + q for p, q in pairs) if order is None else _order("order", order)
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
                    value = float(kernel_moment(*key))
                    if not np.isfinite(value):
                        raise ValueError(f"the kernel moment of order {key} is not finite, got {value!r}")
                    cache[key] = value
                K[m, r * K1 + s] = comb(p, r) * comb(q, s) * cache[key]
    return K


def combined_moment(
    kernel: Kernel, outputs, p: int, q: int = 0, mode: str = "point", row: float | None = None
) -> np.ndarray:
    """m^C_pq of the streak predicted by eq. 14 from kernel moments and path moments.

    About the pixel origin, with the kernel moments of ``mode`` (the camera's sampling:
    ``"point"`` or ``"integrated"``); ``outputs`` (..., Ne, axes). ``row``: None for a 2-D
    sensor, the row's y coordinate for a one-row sensor (its PSF cut's moments, see
    :func:`kernel_moment_function`; the path then moves along the row only).

    Returns:
        The predicted image moment, shape ``...``.

    Raises:
        TypeError, ValueError: as :func:`moment_composition_matrix`,
            :func:`kernel_moment_function` and :func:`path_moment_vector` (``outputs`` real and
            finite); ValueError also when the moment overflows the float range.
    """
    p, q = _order("p", p), _order("q", q)
    _total(p, q)
    K = moment_composition_matrix([(p, q)], kernel_moment_function(kernel, mode, row=row))
    with np.errstate(over="ignore", invalid="ignore"):
        out = path_moment_vector(outputs, p + q) @ K[0]
    return _finite(out, f"the combined moment of order (p, q) = ({p}, {q})")


def _order(name: str, value) -> int:
    return integer(name, value, 0, MAX_MOMENT_ORDER)


def _total(p: int, q: int) -> None:
    if p + q > MAX_MOMENT_ORDER:
        raise ValueError(f"the total order p + q must be <= MAX_MOMENT_ORDER = {MAX_MOMENT_ORDER}, got {p} + {q}")


def _finite(value: np.ndarray, what: str) -> np.ndarray:
    if not np.all(np.isfinite(value)):
        raise ValueError(f"{what} overflows the float range")
    return value


def _brief(arr: np.ndarray) -> str:
    """An array for a message: in full when small, else its shape and first bad element."""
    if arr.size <= 20:
        return repr(arr.tolist())
    bad = np.argwhere(~np.isfinite(arr))
    where = f", the first at {tuple(int(i) for i in bad[0])}: {float(arr[tuple(bad[0])])!r}" if len(bad) else ""
    return f"an array of shape {arr.shape}{where}"
