"""Optional compiled kernels (numba): the row sensor's streak without its temporaries.

The renderer's numpy path forms every exposed step's profile on its window of pixels as an
array and sums the windows with ``bincount``: a batch of 256 row frames of 100 steps holds
six million profile values, written once and read back once. The kernel here takes the
same small per-step factor tables (:func:`blur_env.rendering.render`'s factorized Gaussian:
a block table and an offset table per step, one window table shared by all) and forms each
value as the numpy path does, ``(hi * lo) * g`` (times the row's weight where it is not 1),
adding it into its pixel in step order: the same floating-point operations in the same
order, so the frame is bit for bit the numpy path's (no fast-math, no contraction into
fused multiply-adds, which numba does not do by default), with no array of profile values.

The kernels are used when numba is importable (``pip install blur-env[fast]``) and
:func:`enabled`; ``BLUR_ENV_COMPILED=0`` in the environment, or :func:`set_enabled`
``(False)``, forces the numpy path. numba is imported, and the kernel compiled (cached on
disk), on the first render that can use it, never at ``import blur_env``.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable

from .errors import InvalidInputError

__all__ = ["available", "enabled", "set_enabled"]

#: Block length of the factorized profile (``blur_env.rendering._BLOCK``; a constant here so
#: that the compiled division by it is a shift).
BLOCK = 16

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
    ``hi`` (S, Ne, nb), ``lo`` (S, Ne, BLOCK): the factor tables; ``g`` (w,): the window
    table; ``far`` (S, Ne) int64: the row of ``vfar`` (F, w) holding a far-off step's direct
    values, -1 for the factorized steps; ``cy`` (S, Ne): the row's weight of each step, used
    where ``use_cy``. Returns ``out`` (S, W): each frame's sum of its steps' windows, the
    columns off the sensor dropped, added in step order from 0.
    """
    kernel = _KERNELS.get("row_streak")
    if kernel is None:
        with _LOCK:
            kernel = _KERNELS.get("row_streak")
            if kernel is None:
                kernel = _KERNELS["row_streak"] = _compile_row_streak()
    return kernel


def _compile_row_streak() -> Callable:
    import numba
    import numpy as np

    @numba.njit(cache=True, nogil=True)
    def kernel(start, hi, lo, g, far, vfar, cy, use_cy, W):  # pragma: no cover - compiled
        S, Ne = start.shape
        w = g.shape[0]
        out = np.zeros((S, W))
        for b in range(S):
            for i in range(Ne):
                s0 = start[b, i]
                j0 = max(0, -s0)
                j1 = min(w, W - s0)
                f = far[b, i]
                weight = cy[b, i]
                if f >= 0:
                    for j in range(j0, j1):
                        v = vfar[f, j]
                        if use_cy:
                            v = v * weight
                        out[b, s0 + j] += v
                else:
                    for j in range(j0, j1):
                        v = hi[b, i, j // BLOCK] * lo[b, i, j % BLOCK] * g[j]
                        if use_cy:
                            v = v * weight
                        out[b, s0 + j] += v
        return out

    return kernel
