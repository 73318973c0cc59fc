"""Optional compiled kernels (numba): the row sensor's streak, and its Jacobians, without
their temporaries.

The renderer's numpy path forms every exposed step's profile on its window of pixels as an
array and sums the windows with ``bincount``: a batch of 256 row frames of 100 steps holds
six million profile values, written once and read back once. The kernels here take the
same small per-step factor tables (:func:`blur_env.rendering.render`'s factorized Gaussian:
a block table and an offset table per step, one window table shared by all) and form each
value as the numpy path does, ``(hi * lo) * g`` (times the row's weight where it is not 1),
adding it into its pixel in step order: the same floating-point operations in the same
order, so the frame is bit for bit the numpy path's (no fast-math, no contraction into
fused multiply-adds, which numba does not do by default), with no array of profile values.
Each step's window is summed through a slice that starts on the sensor, so the pixel loops
index from zero up and vectorize.

:func:`row_streak_jacobian` does the same for a frame with its Jacobians (the Gauss-Newton
iteration's render: the state's tangents and the kernel's brightness and widths), forming
each value's derivatives from it as the numpy path does and adding every image in one pass
over the windows; the frame is bit for bit the numpy path's, the Jacobians equal to it to
rounding (the numpy path sums their steps in a BLAS product's order).

The kernels are used when numba is importable (``pip install blur-env[fast]``) and
:func:`enabled`; ``BLUR_ENV_COMPILED=0`` in the environment, or :func:`set_enabled`
``(False)``, forces the numpy path, here and in the other layers' kernels that
:func:`lazy_kernel` keeps (:mod:`estimators.moments.compiled`, the moment EKF's
correction; the IBE's row background products, :mod:`estimators.ibe.background`). numba is
imported, and a kernel compiled (cached on disk), on its first use, never at
``import blur_env``.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable

from .errors import InvalidInputError

__all__ = ["available", "enabled", "lazy_kernel", "set_enabled"]


_STATE = {"enabled": os.environ.get("BLUR_ENV_COMPILED", "1") != "0", "available": None}
_LOCK = threading.Lock()
_KERNELS: dict[str, Callable] = {}


def available() -> bool:
    """Whether numba can be imported (checked once; the import is deferred to this call)."""
    if _STATE["available"] is None:
        try:
            import numba  # noqa: F401
        except ImportError:  # the optional extra is not installed: the numpy path
            _STATE["available"] = False
        else:
            _STATE["available"] = True
    return bool(_STATE["available"])


def enabled() -> bool:
    """Whether the renderer uses the compiled kernels: numba is importable and they are not
    switched off (:func:`set_enabled`, ``BLUR_ENV_COMPILED=0``)."""
    return bool(_STATE["enabled"]) and available()


def set_enabled(flag: bool) -> bool:
    """Switch the compiled kernels on (where numba is importable) or off (the numpy path).

    Args:
        flag: True to use them when available, False to force the numpy path.

    Returns:
        The previous setting (to restore it).

    Raises:
        InvalidInputError: ``flag`` is not a bool.
    """
    if not isinstance(flag, bool):
        raise InvalidInputError(f"set_enabled: flag must be True or False, got {flag!r}", "flag")
    previous = bool(_STATE["enabled"])
    _STATE["enabled"] = flag
    return previous


def row_streak() -> Callable:
    """The compiled row-streak kernel (compiled on first use)::

        out = row_streak(start, hi, lo, g, far, vfar, cy, use_cy, W)

    ``start`` (S, Ne) int64: each step's first window column (may lie off the sensor);
    ``hi`` (S, Ne, nb), ``lo`` (S, Ne, 16): the factor tables; ``g`` (w,): the window
    table; ``far`` (S, Ne) int64: the row of ``vfar`` (F, w) holding a far-off step's direct
    values, -1 for the factorized steps; ``cy`` (S, Ne): the row's weight of each step, used
    where ``use_cy``. Returns ``out`` (S, W): each frame's sum of its steps' windows, the
    columns off the sensor dropped, added in step order from 0.
    """
    return lazy_kernel("row_streak", lambda: _numba_module("blur_env._numba_rows").row_streak)


def row_streak_jacobian() -> Callable:
    """The compiled row streak with its Jacobians (compiled on first use)::

        image, J, K = row_streak_jacobian(start, hi, lo, g, far, vfar, e, px, c, cy, use_cy,
                                          Ax, Ay, ky, widths, W)

    The tables and ``cy`` as :func:`row_streak`'s (the image is its frame bit for bit); ``e``
    (S, Ne) each step's shift (the window's middle less the position), ``px`` (S, Ne) the
    positions along the row and ``c = 1 / sigma_x^2``, from which each window value's
    derivative ``dv = ((j - w // 2 + e) c) v`` and log-width derivative ``kx = (col - px) dv``
    are formed as :func:`blur_env.rendering._gaussian_window` and
    ``_log_width_profile`` form them. ``Ax``, ``Ay`` (S, Ne, P): the per-step weights of
    ``dv`` and ``v`` in the P Jacobian images; ``ky`` (S, Ne): the weight of ``v`` in the
    log-sigma_y image (the log-sigma_x one weighs ``kx`` by ``cy``); the width images only
    where ``widths``. Returns ``image`` (S, W), ``J`` (S, P, W), ``K`` (S, 2, W) (zeros
    without ``widths``), unscaled, each column's terms added in step order from 0 (the
    Jacobians equal the numpy path's to rounding: it sums the steps in BLAS's order).
    """
    return lazy_kernel("row_streak_jacobian", lambda: _numba_module("blur_env._numba_rows").row_streak_jacobian)


def lazy_kernel(name: str, compile_kernel: Callable[[], Callable]) -> Callable:
    """The kernel ``name``, compiled by ``compile_kernel`` on first use (once, whatever the
    threads asking: the check is repeated under the lock). Other layers' kernels
    (:mod:`estimators.moments.compiled`) are kept here too, under their own names; the
    caller checks :func:`enabled` first (this imports numba through ``compile_kernel``)."""
    kernel = _KERNELS.get(name)
    if kernel is None:
        with _LOCK:
            kernel = _KERNELS.get(name)
            if kernel is None:
                kernel = _KERNELS[name] = compile_kernel()
    return kernel


def _numba_module(name: str):
    """The module of numba kernels ``name``, imported on first use (it imports numba)."""
    import importlib

    return importlib.import_module(name)
