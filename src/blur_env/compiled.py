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
    return _compiled("row_streak", _compile_row_streak)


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
    return _compiled("row_streak_jacobian", _compile_row_streak_jacobian)


def _compiled(name: str, compile_kernel: Callable[[], Callable]) -> Callable:
    """The kernel ``name``, compiled by ``compile_kernel`` on first use (once, whatever the
    threads asking: the check is repeated under the lock)."""
    kernel = _KERNELS.get(name)
    if kernel is None:
        with _LOCK:
            kernel = _KERNELS.get(name)
            if kernel is None:
                kernel = _KERNELS[name] = compile_kernel()
    return kernel


def _compile_window_helpers() -> tuple[Callable, ...]:
    """The row kernels' per-step pieces: a window's span on the sensor, its values and
    derivatives, and the accumulation of weighted rows into an image's slice."""
    import numba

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

    return span, window, slopes, add, add2, add_widths


def _compile_row_streak_jacobian() -> Callable:
    import numba
    import numpy as np

    span, window, slopes, add, add2, add_widths = _compile_window_helpers()

    @numba.njit(cache=True, nogil=True)
    def kernel(start, hi, lo, g, far, vfar, e, px, c, cy, use_cy, Ax, Ay, ky, widths, W):  # pragma: no cover
        S, Ne = start.shape
        w = g.shape[0]
        P = Ax.shape[2]
        image = np.zeros((S, W))
        J = np.zeros((S, P, W))
        K = np.zeros((S, 2, W))
        v, dv = np.empty(w), np.empty(w)
        for b in range(S):
            for i in range(Ne):
                s0 = start[b, i]
                j0, n = span(s0, w, W)
                if n <= 0:
                    continue
                lo_c = s0 + j0  # its first column: every sum below runs over a slice from it
                f = far[b, i]
                window(hi[b, i], lo[b, i], g, vfar[max(f, 0)], f >= 0, j0, n, v)
                slopes(j0, n, e[b, i], c, w // 2, v, dv)
                # the image's term as the numpy path's (v times a row weight of 1 is v)
                add(image[b, lo_c : lo_c + n], cy[b, i] if use_cy else 1.0, v, n)
                for k in range(P):
                    add2(J[b, k, lo_c : lo_c + n], Ax[b, i, k], dv, Ay[b, i, k], v, n)
                if widths:
                    add_widths(K[b, 0, lo_c : lo_c + n], K[b, 1, lo_c : lo_c + n], cy[b, i], ky[b, i], v, dv, lo_c,
                               px[b, i], n)
        return image, J, K

    return kernel


def _compile_row_streak() -> Callable:
    import numba
    import numpy as np

    span, window, _, add, _, _ = _compile_window_helpers()

    @numba.njit(cache=True, nogil=True)
    def kernel(start, hi, lo, g, far, vfar, cy, use_cy, W):  # pragma: no cover - compiled
        S, Ne = start.shape
        w = g.shape[0]
        out = np.zeros((S, W))
        v = np.empty(w)
        for b in range(S):
            for i in range(Ne):
                s0 = start[b, i]
                j0, n = span(s0, w, W)
                if n <= 0:
                    continue
                f = far[b, i]
                window(hi[b, i], lo[b, i], g, vfar[max(f, 0)], f >= 0, j0, n, v)
                # a slice from the first column on the sensor: its indices are known
                # non-negative (no wraparound test per pixel), so the loop vectorizes; the
                # value times a row weight of 1 is the value (the numpy path skips it)
                add(out[b, s0 + j0 : s0 + j0 + n], cy[b, i] if use_cy else 1.0, v, n)
        return out

    return kernel
