"""The moment EKF's correction on a row sensor as one compiled kernel (numba, optional).

:meth:`MomentEKF._correct_stacked <estimators.moments.ekf.MomentEKF>` runs filterpy's update
as about a hundred numpy calls on matrices of 2 x 2 to 2 x 100: each call costs 1-3 us, the
floating-point work a few thousand operations. :func:`row_correction` does the same
equations in one compiled pass per filter, for the filters of one axis on a one-row sensor
(the paper's camera) whose frames go through the one-pass moments (no masked or negative
pixel, a variance affine in the frame):

- the power sums ``T_k = sum_eta (eta - eta0)^k (Y - baseline)`` (k <= 2p), the moments
  ``m_a = T_a / T_0`` and, with the camera's noise model, their covariance ``R``
  (:mod:`estimators.moments.ekf`'s module docstring);
- the prediction ``h``, its Jacobian ``H`` and Hessians (eq. 13-14 with the powers of the
  exposed outputs) and the second-order term ``1/2 tr(Hess_a P Hess_b P)`` added to ``R``;
- the inputs' part of the exposed outputs ``G vec(us)`` and, after the update, the next
  frame's prior ``As x + Bs vec(us)``;
- filterpy's update in its order of operations: ``S = H P H^T + R``, ``K = P H^T S^-1``,
  ``x = x + K (z - h)``, Joseph ``P = (I - K H) P (I - K H)^T + K R K^T``, in the filter's
  scaled moment units, and the innovation's ``y^T S^-1 y``.

Its results equal the numpy path's to rounding (its sums run in loop order, the numpy
path's in BLAS's). The numpy path stays the reference and serves every other case:
``BLUR_ENV_COMPILED=0`` or :func:`blur_env.compiled.set_enabled` ``(False)`` forces it, and
a singular or non-finite ``S`` is handed back to it, which raises as filterpy would. The
kernel lives in :mod:`estimators.moments._numba_ekf`, imported on its first use.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from blur_env import compiled

from ._row_status import DIVERGED, NO_LIGHT, NOT_FINITE, OFF_PATH, OFF_SENSOR, ON_SENSOR

__all__ = ["DIVERGED", "NO_LIGHT", "NOT_FINITE", "OFF_PATH", "OFF_SENSOR", "ON_SENSOR", "row_correction", "row_layout"]


def row_correction() -> Callable:
    """The compiled row correction (compiled on first use; check
    :func:`blur_env.compiled.enabled` first)::

        row_correction()(Y, wx2, base, c1, var0, ia, iab, measured, R_fixed, X, P, U, Gc, As, Bs,
                         O0, W1, K1h, K1d, K1dd, second_order, scale, lo, hi, out)

    ``Y`` (B, 1, W) the frames; ``wx2`` (2p+1, W) the powers of ``eta - eta0``; ``base``,
    ``var0`` (2p+1,) the power sums of the baseline and of the variance's constant part;
    ``c1`` the variance's slope in the frame; ``ia`` (M,), ``iab`` (M, M) the power-sum
    index of each moment and of each product of two; ``measured``: R from the noise model
    (else ``R_fixed`` (M, M)); ``X`` (B, nx), ``P`` (B, nx, nx) the priors; ``U`` (B, N, 1) the
    periods' inputs, ``Gc`` (Ne, Ne) their exposed outputs' Toeplitz matrix, ``As``, ``Bs``
    the frame-rate transition; ``O0`` (Ne, nx), ``W1`` (Ne, 1 + nx + nx^2)
    and ``K1h``, ``K1d``, ``K1dd`` :class:`~estimators.moments.ekf.MomentEKF`'s one-axis
    prediction tables; ``scale`` (M,) the moments' scales; ``lo``, ``hi`` the outputs the
    sensor holds.

    Writes each frame's results into its row of ``out`` (B, the length :func:`row_layout`
    gives), so that nothing but that one array crosses back into Python: its status
    (:data:`NO_LIGHT` .. :data:`OFF_PATH`; the rest zeros where the frame holds no light, is
    off the path or has an S not finite) and, in the scaled units, the measured moments
    ``z``, the posterior ``x``, ``P_post``, the innovation ``y``, ``S``, ``SI``, the gain
    ``K`` and ``y^T S^-1 y``; the innovation and ``S`` in pixel units; the next frame's
    prior ``As x + Bs vec(us)`` (where the posterior is finite).
    """
    return compiled.lazy_kernel("moment_ekf_row_correction", _load)


def row_layout(M: int, nx: int) -> tuple[dict[str, tuple[int, int, tuple[int, ...]]], int]:
    """Where :func:`row_correction` writes each result in a row of ``out``: name ->
    ``(start, stop, shape)`` in the kernel's order, and the row's length."""
    fields = [("status", ()), ("z", (M,)), ("x", (nx,)), ("P_post", (nx, nx)), ("y", (M,)), ("S", (M, M)),
              ("SI", (M, M)), ("K", (nx, M)), ("nis", ()), ("residual", (M,)), ("S_px", (M, M)), ("x_next", (nx,))]
    out, o = {}, 0
    for name, shape in fields:
        n = int(np.prod(shape, dtype=int))
        out[name] = (o, o + n, shape)
        o += n
    return out, o


def _load() -> Callable:
    """The kernel, from its numba module (imported here: it imports numba)."""
    from . import _numba_ekf

    return _numba_ekf.row_correction
