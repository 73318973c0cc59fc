"""The discretized camera, eq. 10: the streak of a path, and its Jacobian.

::

    Y(eta) = Tf * sum_{i=0}^{Ne-1} Psi(eta - y_i)

point-sampled at pixel centres (``mode="point"``), or integrated over each unit
pixel (``mode="integrated"``, erf differences; diagonal covariance only).
``positions`` are the spot centres ``eta0 + y_i`` in pixel coordinates
``(eta_x, eta_y)`` (column, row).

Exact but cheap: the kernel is evaluated only within ``radius`` standard
deviations of each spot, where ``radius`` makes the dropped tail smaller than
``tol * a * Tf`` per pixel; a diagonal covariance is separable, so a frame is
``Tf a Ey^T Ex`` with ``Ex`` (Ne, W) and ``Ey`` (Ne, H) one-dimensional profiles
(Ne (H + W) exponentials instead of Ne H W). A full covariance is evaluated on
one small patch per step and scattered with ``bincount``.

A :class:`~blur_env.kernel.SampledKernel` (a PSF table: R separable terms, each a cubic
B-spline per axis) renders on the same assemblies with each step's R terms as R steps,
over its finite support (no truncation radius); on a row sensor its R terms collapse into
one spline per step (the row's y factors mix the x factors' coefficients). Pixel integrals
take the spline's antiderivative at each pixel edge, shared by the two pixels it separates. With
``kernel_jacobian`` the renderer also returns d image / d (log f, log sx, log sy) of
:meth:`~blur_env.kernel.Kernel.scaled`, for both kernels.

A row frame's image alone (a Gaussian of diagonal covariance on an H = 1 sensor: the env's
capture) takes a batch of frames a block at a time, so a batch of hundreds keeps its
temporaries in the cache; where numba is installed, :mod:`blur_env.compiled` forms and
adds the point-sampled profiles without them, with the same operations in the same order
(the same frames, bit for bit).

Every function takes a leading batch shape ``...`` on ``positions``.
"""

from __future__ import annotations

import math
import numbers
import threading

import numpy as np
from scipy.special import ndtr

from . import compiled
from .errors import InvalidInputError
from .kernel import GaussianKernel, Kernel, SampledKernel
from .validation import MAX_PIXELS, is_real, number

__all__ = ["render", "render_dense", "truncation_radius"]

_SQRT_2PI = math.sqrt(2.0 * math.pi)
_INV_SQRT_2PI = 1.0 / _SQRT_2PI


def truncation_radius(exposure_steps: int, tol: float) -> float:
    """Radius r (in standard deviations) with ``Ne exp(-r^2 / 2) <= tol``: the dropped tail per pixel.

    Raises:
        InvalidInputError: ``tol`` is not a real number.
        ValueError: ``tol`` is not in (0, 1).
    """
    tol = _check_tol(tol)
    return math.sqrt(2.0 * math.log(max(exposure_steps, 1) / tol))


def _scalar(name: str, value) -> float:
    """A finite float; Python floats take a fast path (the hot path passes them)."""
    if type(value) is float and math.isfinite(value):
        return value + 0.0
    return number(name, value)


def _check_tol(tol) -> float:
    t = _scalar("tol", tol)
    if not 0.0 < t < 1.0:
        raise ValueError(f"tol must be in (0, 1) (the dropped kernel tail per pixel), got {tol!r}")
    return t


def _real_array(name: str, value) -> np.ndarray:
    """``value`` as a float array (a view where it already is one), or InvalidInputError naming it."""
    if isinstance(value, np.ndarray) and value.dtype.kind in "iuf":  # the fast path: no copy
        return value.astype(float, copy=False)
    if not is_real(value):
        raise InvalidInputError(f"{name} must hold real numbers only, got {value!r}")
    try:
        return np.asarray(value, dtype=float)
    except OverflowError:  # ints beyond the float range
        raise ValueError(f"{name} must be finite, got {value!r}") from None
    except (TypeError, ValueError) as exc:  # ragged nesting
        raise InvalidInputError(f"{name} must be a regular array of real numbers, got {value!r}") from exc


def _check_positions(positions) -> np.ndarray:
    p = _real_array("positions", positions)
    if p.ndim < 2 or p.shape[-1] != 2:
        raise ValueError(f"positions must have shape (..., Ne, 2), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("positions must be finite (a NaN or inf spot position was given)")
    return p


def _check_kernel(kernel) -> Kernel:
    if not isinstance(kernel, (GaussianKernel, SampledKernel)):
        what = "a Kernel this renderer knows" if isinstance(kernel, Kernel) else "a Kernel"
        raise InvalidInputError(f"kernel must be {what} (GaussianKernel or SampledKernel), got {kernel!r}")
    return kernel


def _check_shape(shape) -> tuple[int, int]:
    if type(shape) is tuple and len(shape) == 2 and type(shape[0]) is int and type(shape[1]) is int:
        H, W = shape  # the fast path: a Camera's shape
        if 1 <= H and 1 <= W and H * W <= MAX_PIXELS:
            return H, W
    if isinstance(shape, (str, bytes)) or not isinstance(shape, (tuple, list, np.ndarray)):
        raise InvalidInputError(f"shape must be a pair (H, W) of integers, got {shape!r}")
    if len(shape) != 2:
        raise ValueError(f"shape must be a pair (H, W), got {shape!r}")
    if not all(isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_)) for v in shape):
        raise InvalidInputError(f"shape must be a pair (H, W) of integers, got {shape!r}")
    H, W = int(shape[0]), int(shape[1])
    if H < 1 or W < 1:
        raise ValueError(f"shape must be a non-empty sensor (H, W >= 1), got {shape!r}")
    if H * W > MAX_PIXELS:
        raise ValueError(f"shape must have at most 2^26 = {MAX_PIXELS} pixels, got {shape!r}")
    return H, W


def _check_scale(kernel: Kernel, tf, steps: int) -> float:
    """The profiles' factor: ``peak * tf`` (a Gaussian's profiles peak at 1; a sampled
    kernel's ``amplitude * tf``), with ``tf`` positive and a frame (at most ``steps`` times
    ``peak * tf``) finite."""
    tf = _scalar("tf", tf)
    if not tf > 0:
        raise ValueError(f"tf must be > 0 and finite, got {tf!r}")
    scale = kernel.peak * tf
    if isinstance(kernel, SampledKernel):
        if not math.isfinite(scale * max(steps, 1)):
            raise ValueError(
                f"tf={tf!r} overflows the frame: kernel.peak * tf * Ne = {kernel.peak:g} * {tf:g} * "
                f"{steps} is beyond the float range"
            )
        return kernel._amplitude * tf
    if not math.isfinite(scale * max(steps, 1)):
        raise ValueError(
            f"tf={tf!r} overflows the frame: kernel.peak * tf * Ne = {kernel.peak:g} * {tf:g} * "
            f"{steps} is beyond the float range"
        )
    return scale


#: Largest temporary (elements) kept in a per-thread scratch buffer (:func:`_scratch`).
_SCRATCH_MAX = 1 << 20
_SCRATCH = threading.local()


def _scratch(name: str | None, shape: tuple, dtype=float) -> np.ndarray:
    """An uninitialized (shape) array for a temporary that lives within one call.

    With a ``name``, the memory is kept per thread and reused by the next call: a frame's
    temporaries are hundreds of kilobytes, which the C allocator maps afresh from the system
    on every call (page faults cost more than the arithmetic, up to 3x a chunk's render).
    Callers write every element before reading and never return the buffer.
    """
    n = math.prod(shape)
    if name is None or n > _SCRATCH_MAX:
        return np.empty(shape, dtype)
    buf = _SCRATCH.__dict__.get(name)
    if buf is None or buf.dtype != dtype or buf.size < n:
        buf = _SCRATCH.__dict__[name] = np.empty(n, dtype)
    return buf[:n].reshape(shape)


def _axis_window(p: np.ndarray, s: float, size: int, radius: float, key: str | None = None):
    """Pixel indices (..., Ne, w) of each step's window along one axis, and the buffer padding.

    Windows start inside the padded range [-w, size + w) so that far-off spots stay
    representable (their values are ~0 there); a window wider than the sensor is the sensor.
    ``key`` names the scratch buffer the indices go to (:func:`_scratch`; None: a new array).
    """
    start, width = _window_start(p, s, size, radius)
    if start is None:
        return np.broadcast_to(np.arange(size), p.shape + (size,)), 0
    idx = _scratch(key and key + "idx", p.shape + (width,), np.int64)
    return np.add(start[..., None], np.arange(width), out=idx), width


def _window_start(p: np.ndarray, s: float, size: int, radius: float):
    """Each step's first window pixel (..., Ne) and the window's width (:func:`_axis_window`);
    ``(None, size)`` where the window is the whole sensor."""
    half = int(math.ceil(radius * s)) + 1
    width = 2 * half + 1
    if width >= size:
        return None, size
    # clip before the cast: a finite but huge position must not overflow int64
    start = np.floor(np.clip(p, -2.0 * width, size + 2.0 * width)).astype(np.int64) - half
    np.clip(start, -width, size, out=start)
    return start, width


#: Block length of the factorized Gaussian profile (:func:`_gaussian_window`), and the
#: shortest window it factorizes (sigma of about 4 pixels and more).
_BLOCK = 16
_FACTORIZED_MIN = 4 * _BLOCK


def _axis_profile(idx: np.ndarray, pad: int, p: np.ndarray, s: float, mode: str, grad: bool,
                  key: str | None = None):
    """The 1-D profile (and its derivative) of each step on its window ``idx`` along one axis
    (:func:`_axis_window`): point-sampled windows by :func:`_gaussian_window` (into the
    scratch buffers ``key`` names), the rest (a window that is the whole sensor, pixel
    integrals) from the offsets directly."""
    if mode == "point" and pad:
        return _gaussian_window(idx, p, s, grad, key)
    return _profile_values(idx - p[..., None], s, mode, grad, inplace=True)


def _gaussian_window(idx: np.ndarray, p: np.ndarray, s: float, grad: bool, key: str | None = None):
    """``exp(-d^2 / 2 s^2)`` at ``d = idx - p`` on windows of consecutive pixels, with few
    exponentials.

    With ``d = m + e`` (``m`` the offset from the window's middle, ``e`` the step's own
    shift, within a pixel unless a far-off spot was clipped)::

        exp(-d^2 / 2 s^2) = exp(-m^2 / 2 s^2) exp(-m e / s^2) exp(-e^2 / 2 s^2)

    and ``exp(-m e / s^2)`` over ``m = B a + b - half`` is a product of two short tables,
    so a step costs about ``w / B + B`` exponentials instead of ``w``. Each factor keeps its
    relative precision (each exponent is formed alone), and the product's error is within a
    few ulps of ``exp(-d^2 / 2 s^2)``'s own while the factors' exponents stay small beside
    ``d^2 / 2 s^2``: windows of :data:`_FACTORIZED_MIN` pixels and more. Narrower windows
    and steps whose ``e`` is more than a pixel (far-off spots) are evaluated directly.
    """
    width = idx.shape[-1]
    if width < _FACTORIZED_MIN:  # a narrow kernel: few exponentials to save, and the factors'
        # exponents (up to half / s^2 per pixel of shift) would cost precision
        return _profile_values(idx - p[..., None], s, "point", grad, inplace=True)
    hi, lo, g, far, e = _gaussian_factors(idx[..., 0], width, p, s)
    n_hi = hi.shape[-1]
    name = key and key + "v"
    full = np.multiply(hi[..., :, None], lo[..., None, :], out=_scratch(name and name + "4", e.shape + (n_hi, _BLOCK)))
    v = np.multiply(full.reshape(e.shape + (n_hi * _BLOCK,))[..., :width], g, out=_scratch(name, e.shape + (width,)))
    if far is not None:
        v[far] = _far_values(idx[far], p[far], s)
    if not grad:
        return v, None
    dv = np.add(np.arange(width) - width // 2, e[..., None], out=_scratch(name and name + "d", e.shape + (width,)))
    dv *= 1.0 / (s * s)
    dv *= v
    return v, dv


def _gaussian_factors(start: np.ndarray, width: int, p: np.ndarray, s: float):
    """The factor tables of :func:`_gaussian_window` for windows of ``width`` pixels starting
    at ``start`` (..., Ne): ``(hi, lo, g, far, e)`` with the step's value at window pixel
    ``j = B a + b`` equal to ``(hi[..., a] * lo[..., b]) * g[j]``, except the far-off steps
    (``far``, a mask, None if there are none; their ``e`` more than a pixel), which
    :func:`_far_values` evaluates directly; ``e`` the steps' shifts."""
    half = width // 2
    c = 1.0 / (s * s)
    e = start + half - p  # (..., Ne)
    far = np.abs(e) > 1.0
    any_far = bool(far.any())
    n_hi = -(-width // _BLOCK)
    m = np.arange(width) - half
    t = -c * (np.clip(e, -1.0, 1.0) if any_far else e)  # far steps are redone directly
    hi = np.multiply.outer(t, _BLOCK * np.arange(n_hi) - half)
    hi -= (0.5 * c) * (e * e)[..., None]
    np.exp(hi, out=hi)
    lo = np.exp(np.multiply.outer(t, np.arange(_BLOCK)))
    return hi, lo, np.exp((-0.5 * c) * (m * m)), (far if any_far else None), e


def _far_values(idx: np.ndarray, p: np.ndarray, s: float) -> np.ndarray:
    """``exp(-d^2 / 2 s^2)`` at ``d = idx - p`` of the far-off steps' windows (F, w), directly."""
    c = 1.0 / (s * s)
    return np.exp((-0.5 * c) * (idx - p[:, None]) ** 2)


def _profile_values(d: np.ndarray, s: float, mode: str, grad: bool, inplace: bool = False):
    """1-D profile at offsets ``d = c - p`` from the spot, and its derivative with respect to ``p``.

    ``inplace`` lets the derivative overwrite ``d`` (one large temporary fewer).
    """
    if mode == "point":
        v = d * d
        v *= -0.5 / (s * s)
        np.exp(v, out=v)
        if not grad:
            return v, None
        dv = d if inplace else d.copy()
        dv *= 1.0 / (s * s)
        dv *= v
        return v, dv
    # integrated over [c - 1/2, c + 1/2] and scaled so that a wide kernel keeps peak a;
    # mirrored to the negative side, where ndtr differences keep their precision
    a = np.abs(d) * (1.0 / s)
    h = 0.5 / s
    v = (s * _SQRT_2PI) * (ndtr(h - a) - ndtr(-h - a))
    if not grad:
        return v, None
    k = -0.5 / (s * s)
    return v, np.exp((d - 0.5) ** 2 * k) - np.exp((d + 0.5) ** 2 * k)


def render(
    positions,
    kernel: Kernel,
    shape: tuple[int, int],
    tf: float = 1.0,
    *,
    tangents=None,
    path_jacobian: bool = False,
    mode: str = "point",
    tol: float = 1e-11,
    kernel_jacobian: bool = False,
):
    """Render the streak of a path, eq. 10, optionally with its Jacobians.

    Args:
        positions: (..., Ne, 2) spot centres (eta_x, eta_y) at the exposed fast steps.
        kernel: a :class:`~blur_env.kernel.GaussianKernel` (its ``peak`` and covariance are
            used) or a :class:`~blur_env.kernel.SampledKernel` (its table, flux and width);
            not its centre: ``positions`` are absolute.
        shape: sensor (H, W).
        tf: the fast period Tf that weights each step.
        tangents: optional (..., Ne, 2, P) derivatives of the positions with respect to P
            parameters; returns ``(image, J)`` with ``J`` (..., P, H, W) = d image / d theta.
        path_jacobian: return ``(image, J)`` with ``J`` (..., Ne, 2, H, W), the derivative with
            respect to every position (large: prefer ``tangents``).
        mode: ``"point"`` (sample at pixel centres) or ``"integrated"`` (over each pixel).
        tol: a Gaussian's dropped kernel tail per pixel, relative to ``peak * tf``; in
            (0, 1) (a sampled kernel is evaluated on its whole finite support).
        kernel_jacobian: also return ``K`` (..., 3, H, W), the derivatives of the image with
            respect to ``(log f, log sx, log sy)`` of ``kernel.scaled(f, (sx, sy))`` at
            ``f = sx = sy = 1``: the image itself, then the width derivatives of the
            optical PSF before pixel integration (exact in both modes: for a Gaussian
            profile ``e``, ``x e'``-type terms in closed form; for a sampled one the
            spline's derivative and, integrated, its values at the pixel edges).

    Returns:
        image (..., H, W); ``(image, J)`` with ``tangents`` or ``path_jacobian``;
        ``(image, K)`` with ``kernel_jacobian`` alone; ``(image, J, K)`` with both.

    Raises:
        InvalidInputError: an argument of the wrong kind (``positions`` or ``tangents`` not
            real numbers, ``kernel`` not a GaussianKernel or SampledKernel, ``shape`` not a
            pair of integers, ``tf`` or ``tol`` not a real number, ``mode`` not a string,
            ``path_jacobian`` or ``kernel_jacobian`` not a bool).
        ValueError: an argument out of range: ``positions`` or ``tangents`` of the wrong
            shape or not finite, an empty ``shape`` or one of more than 2^26 pixels, ``tf``
            not positive, ``tol`` not in (0, 1), an unknown ``mode``, or a frame (or its
            Jacobian) that would overflow the float range.
    """
    p = _check_positions(positions)
    kernel = _check_kernel(kernel)
    H, W = _check_shape(shape)
    _check_options(kernel, mode, tangents, path_jacobian, kernel_jacobian)
    scale = _check_scale(kernel, tf, p.shape[-2])
    radius = truncation_radius(p.shape[-2], tol)
    T = _check_tangents(tangents, p, kernel, scale, path_jacobian, tf)
    kjac = bool(kernel_jacobian)
    if isinstance(kernel, SampledKernel):
        return _render_sampled(p, kernel, (H, W), scale, T, bool(path_jacobian), mode, kjac)
    grad = T is not None or path_jacobian
    sx, sy = kernel.std
    if H == 1 and kernel.is_diagonal and not (grad or kjac):  # a row frame alone: the env's capture
        return _row_image(p, sx, sy, W, radius, mode, scale)
    if H == 1 and kernel.is_diagonal and not path_jacobian and _row_fast(sx, W, radius, mode):
        # a row frame with its Jacobians: the compiled kernel forms the profiles' values and
        # derivatives and sums every image in one pass over the windows
        return _row_jacobian_compiled(p, sx, sy, W, radius, mode, scale, T, kjac)
    # the windows and profiles are temporaries of this call (scratch buffers "x", "y"):
    # nothing returned below is a view of them
    cols, padx = _axis_window(p[..., 0], sx, W, radius, "x")
    rows, pady = _axis_window(p[..., 1], sy, H, radius, "y")
    K = None
    if kernel.is_diagonal:
        ex, dex = _axis_profile(cols, padx, p[..., 0], sx, mode, grad or kjac, "x")
        ey, dey = _axis_profile(rows, pady, p[..., 1], sy, mode, grad or kjac, "y")
        widths = None
        if kjac:  # the width columns share the image's profiles and its assembly
            widths = (_log_width_profile(cols, p[..., 0], sx, mode, ex, dex, "xk"),
                      _log_width_profile(rows, p[..., 1], sy, mode, ey, dey, "yk"))
        if H == 1 and not path_jacobian:
            out = _render_row(ex, dex, ey, dey, cols, padx, W, scale, T, widths)
            return _with_k(out[:2] if T is not None else out[0], out[2]) if kjac else out
        # a dense product Ey^T Ex (BLAS) beats scattering patches once patches cover the sensor
        if not path_jacobian and H > 1 and cols.shape[-1] * rows.shape[-1] * 32 > H * W:
            out = _assemble_dense(ex, dex, ey, dey, cols, rows, padx, pady, (H, W), scale, T, widths)
            return _with_k(out[:2] if T is not None else out[0], out[2]) if kjac else out
        if kjac:
            K = _width_images(ex, ey, widths, cols, rows, padx, pady, (H, W), scale)
        profiles, gx, gy = (ex, dex, ey, dey), None, None
    else:
        profiles = None
        vals, gx, gy = _full_patches(kernel.cov_inv, p, cols, rows, grad or kjac)
    scatter = _Scatter(cols, rows, padx, pady, (H, W))
    if kernel.is_diagonal:
        vals = _outer(ey, ex)
    elif kjac:  # d exp(-q / 2) / d log s_x = exp(-q / 2) dx (P d)_x, and so for y
        ddx = (cols - p[..., 0:1])[..., None, :]
        ddy = (rows - p[..., 1:2])[..., :, None]
        K = scale * scatter.many(np.stack([ddx * gx, ddy * gy], axis=-4))
    image = scale * scatter(vals)
    if not grad:
        return _with_k(image, K)
    if path_jacobian:
        if kernel.is_diagonal:
            gx, gy = _outer(ey, dex), _outer(dey, ex)
        jx = scatter(gx, per_step=True)
        jy = scatter(gy, per_step=True)
        return _with_k((image, scale * np.stack([jx, jy], axis=-3)), K)
    return _with_k((image, scale * scatter.many(_tangent_patches(T, profiles, gx, gy))), K)


#: Profile values (or factor-table entries) a row render forms per block of frames: a batch
#: is rendered a block at a time, so its temporaries stay within the cache (and the scratch
#: buffers) whatever its size (one block of 256 frames of 100 steps takes 1.4x the time).
_ROW_BLOCK_ELEMENTS = 1 << 17


def _row_image(p: np.ndarray, sx: float, sy: float, W: int, radius: float, mode: str, scale: float) -> np.ndarray:
    """The image alone of a diagonal Gaussian on a row sensor (H = 1), (..., 1, W): the
    frames a block at a time (:data:`_ROW_BLOCK_ELEMENTS`), each block by the compiled
    kernel where it applies (:mod:`blur_env.compiled`: point sampling of a factorized
    window) or by :func:`_render_row`; every frame's values are its own, whatever the block."""
    batch, Ne = p.shape[:-2], p.shape[-2]
    width = 2 * (int(math.ceil(radius * sx)) + 1) + 1  # :func:`_window_start`'s
    fast = _row_fast(sx, W, radius, mode)
    per = max(1, _ROW_BLOCK_ELEMENTS // max(1, Ne * (2 * _BLOCK if fast else min(width, W))))
    B = math.prod(batch)
    if B <= per:
        return _row_block(p, sx, sy, W, radius, mode, scale, fast)
    flat = p.reshape((B,) + p.shape[-2:])
    out = np.empty((B, 1, W))
    for a in range(0, B, per):
        out[a : a + per] = _row_block(flat[a : a + per], sx, sy, W, radius, mode, scale, fast)
    return out.reshape(batch + (1, W))


def _row_fast(sx: float, W: int, radius: float, mode: str) -> bool:
    """Whether a row frame's windows go to the compiled kernels (:mod:`blur_env.compiled`):
    point sampling of windows the factorized profile covers (:func:`_gaussian_window`),
    narrower than the row, and the kernels on."""
    width = 2 * (int(math.ceil(radius * sx)) + 1) + 1  # :func:`_window_start`'s
    return mode == "point" and _FACTORIZED_MIN <= width < W and compiled.enabled()


def _far_table(start: np.ndarray, width: int, px: np.ndarray, sx: float, far: np.ndarray | None):
    """The compiled kernels' far-off steps (:func:`_gaussian_factors`' ``far``): each step's
    row of the direct values (-1 for a factorized step) and those rows (F, width)."""
    rows = np.full(start.shape, -1, dtype=np.int64)
    if far is None:
        return rows, np.zeros((1, width))
    rows[far] = np.arange(int(far.sum()))
    return rows, _far_values(start[far][:, None] + np.arange(width), px[far], sx)


def _row_jacobian_compiled(p: np.ndarray, sx: float, sy: float, W: int, radius: float, mode: str, scale: float,
                           T: np.ndarray | None, kjac: bool):
    """:func:`render`'s row frame with its Jacobians by the compiled kernel
    (:func:`blur_env.compiled.row_streak_jacobian`): the image bit for bit the numpy path's
    (:func:`_render_row`), the state's Jacobian ``J`` (from the tangents ``T``) and the kernel
    Jacobian's width images equal to it to rounding. The same returns as :func:`render`'s."""
    batch, Ne = p.shape[:-2], p.shape[-2]
    S = math.prod(batch)
    px = p[..., 0]
    start, width = _window_start(px, sx, W, radius)
    hi, lo, g, far, e = _gaussian_factors(start, width, px, sx)
    rows, vfar = _far_table(start, width, px, sx, far)
    # the row's one pixel: the y profile, its derivative and log-width derivative per step
    ridx, pady = _axis_window(p[..., 1], sy, 1, radius)
    ey, dey = _axis_profile(ridx, pady, p[..., 1], sy, mode, True)
    cy, dy = ey[..., 0], dey[..., 0]
    ky = _log_width_profile(ridx, p[..., 1], sy, mode, ey, dey)[..., 0] if kjac else np.zeros(start.shape)
    nP = 0 if T is None else T.shape[-1]
    Ax = np.zeros(start.shape + (0,)) if T is None else T[..., 0, :] * cy[..., None]
    Ay = np.zeros(start.shape + (0,)) if T is None else T[..., 1, :] * dy[..., None]

    def flat(a, *tail):  # (S, Ne, ...) contiguous, as the kernel takes it
        return np.ascontiguousarray(a).reshape((S, Ne) + tail)

    image, J, K = compiled.row_streak_jacobian()(
        flat(start), flat(hi, hi.shape[-1]), flat(lo, _BLOCK), g, flat(rows), vfar, flat(e), flat(px), 1.0 / (sx * sx),
        flat(cy), not bool(np.all(cy == 1.0)), flat(Ax, nP), flat(Ay, nP), flat(ky), kjac, W)
    image *= scale
    image = image.reshape(batch + (1, W))
    out = image
    if T is not None:
        J *= scale
        out = (image, J.reshape(batch + (nP, 1, W)))
    if not kjac:
        return out
    K *= scale
    return _with_k(out, K.reshape(batch + (2, 1, W)))


def _row_block(p: np.ndarray, sx: float, sy: float, W: int, radius: float, mode: str, scale: float,
               fast: bool) -> np.ndarray:
    """:func:`_row_image` of one block of frames (..., Ne, 2)."""
    rows, pady = _axis_window(p[..., 1], sy, 1, radius, "y")
    ey, _ = _axis_profile(rows, pady, p[..., 1], sy, mode, False, "y")
    if fast:
        return _row_compiled(p[..., 0], ey[..., 0], sx, W, radius, scale)
    cols, padx = _axis_window(p[..., 0], sx, W, radius, "x")
    ex, _ = _axis_profile(cols, padx, p[..., 0], sx, mode, False, "x")
    return _render_row(ex, None, ey, None, cols, padx, W, scale, None)


def _row_compiled(px: np.ndarray, cy: np.ndarray, sx: float, W: int, radius: float, scale: float) -> np.ndarray:
    """The compiled row streak (:func:`blur_env.compiled.row_streak`) from the factor tables
    of :func:`_gaussian_factors`: :func:`_render_row`'s image bit for bit, without the
    profile values (their products are formed and added in the kernel, in the same order)."""
    start, width = _window_start(px, sx, W, radius)
    hi, lo, g, far, _ = _gaussian_factors(start, width, px, sx)
    lead = start.shape
    rows, vfar = _far_table(start, width, px, sx, far)
    Ne = lead[-1]
    S = math.prod(lead[:-1])
    out = compiled.row_streak()(
        start.reshape(S, Ne), hi.reshape(S, Ne, hi.shape[-1]), lo.reshape(S, Ne, _BLOCK), g, rows.reshape(S, Ne), vfar,
        np.ascontiguousarray(cy).reshape(S, Ne), not bool(np.all(cy == 1.0)), W)
    out *= scale
    return out.reshape(lead[:-1] + (1, W))


def _with_k(out, K):
    """``render``'s result with the kernel Jacobian ``K`` (..., 2, H, W) (None: without):
    ``K`` gains the image as its d / d log f."""
    if K is None:
        return out
    image = out[0] if isinstance(out, tuple) else out
    K = np.concatenate([image[..., None, :, :], K], axis=-3)
    return (out[0], out[1], K) if isinstance(out, tuple) else (out, K)


def _unit_tangents(ex: np.ndarray) -> np.ndarray:
    """Per-step tangents (..., Ne, 2, 2) = identity: the profiles' own derivatives, one image
    per axis (the kernel Jacobian's width parameters)."""
    return np.broadcast_to(np.eye(2), ex.shape[:-1] + (2, 2))


def _log_width_profile(idx: np.ndarray, p: np.ndarray, s: float, mode: str, v: np.ndarray, dv: np.ndarray,
                       key: str | None = None):
    """d profile / d log s of the Gaussian profile ``v`` (derivative ``dv`` with respect to
    ``p``) at offsets ``d = idx - p``: ``d dv = (d / s)^2 v`` point-sampled; integrated over
    ``[d - 1/2, d + 1/2]``, ``v - [u exp(-u^2 / 2 s^2)]`` between the pixel's edges
    (``int (u/s)^2 e = [-u e] + int e``). ``key``: the scratch buffer of the point-sampled
    result (:func:`_scratch`; a temporary of the call, summed into the width images)."""
    d = np.subtract(idx, p[..., None], out=_scratch(key, idx.shape))
    if mode == "point":
        return np.multiply(d, dv, out=d)
    k = -0.5 / (s * s)
    a, b = d - 0.5, d + 0.5
    return v - (b * np.exp(b * b * k) - a * np.exp(a * a * k))


def _width_images(ex, ey, widths, cols, rows, padx, pady, shape, scale) -> np.ndarray:
    """The kernel Jacobian's width images (..., 2, H, W) of separable per-step profiles
    ``ex``, ``ey`` and their log-width derivatives ``widths = (kx, ky)``::

        K_sx = sum_i ey_i (x) kx_i,     K_sy = sum_i ky_i (x) ex_i

    by the frame's fastest assembly (the image's own when it renders too: :func:`_render_row`,
    :func:`_assemble_dense`); ``cols`` is kept."""
    H, W = shape
    if H == 1:
        return _render_row(ex, None, ey, None, cols.copy() if padx else cols, padx, W, scale, None, widths)[2]
    if cols.shape[-1] * rows.shape[-1] * 32 > H * W:
        return _assemble_dense(ex, None, ey, None, cols, rows, padx, pady, shape, scale, None, widths)[2]
    kx, ky = widths
    scatter = _Scatter(cols, rows, padx, pady, shape)
    return scale * scatter.many(np.stack([_outer(ey, kx), _outer(ky, ex)], axis=-4))


def _table_window(p: np.ndarray, axis, origin: float, st: float, mode: str, size: int):
    """Pixel indices (..., Ne, w) that cover a sampled factor's support around each step,
    and the buffer padding (as :func:`_axis_window`). The support is ``t = origin + st x``
    in (-2, n + 1) samples (x the pixel offset; half a pixel more integrated)."""
    half = 0.5 if mode == "integrated" else 0.0
    left = (origin + 2.0) / st + half
    right = (axis.n + 1.0 - origin) / st + half
    width = int(math.ceil(left + right)) + 2
    if width >= size:
        return np.broadcast_to(np.arange(size), p.shape + (size,)), 0
    # clip before the cast: a finite but huge position must not overflow int64
    start = np.floor(np.clip(p, -2.0 * width, size + 2.0 * width) - left).astype(np.int64)
    np.clip(start, -width, size, out=start)
    return start[..., None] + np.arange(width), width


def _table_profiles(axis, idx: np.ndarray, p: np.ndarray, origin: float, st: float, mode: str,
                    grad: bool, kgrad: bool):
    """The R factors of each step on its window, (..., Ne R, w) (step-major, rank-minor),
    with their derivatives with respect to the position (``grad``) and to the log width
    (``kgrad``); None where not asked.

    With ``x = idx - p`` and ``t = origin + st x`` (``st = o / s`` samples per pixel)::

        point:       v = X(t)                      dv/dp = -st X'(t)       k = x dv/dp
        integrated:  v = (S(t+) - S(t-)) / st      dv/dp = X(t-) - X(t+)
                     k = v - ((x + 1/2) X(t+) - (x - 1/2) X(t-))         t+- = t +- st / 2

    ``S`` the spline's antiderivative (exact), ``k`` = d v / d log s at s = 1; a pixel's
    ``t+`` is the next one's ``t-``, so integrated windows evaluate their w + 1 edges once
    (:func:`_edge_profiles`).
    """
    x = idx - p[..., None]
    lead = x.shape[:-2] + (x.shape[-2] * axis.R, x.shape[-1])
    dv = k = None
    if mode == "point":
        t = origin + x * st
        if grad or kgrad:
            v, dv = axis.evaluate_many(t, "value", "slope")
            dv *= -st
            if kgrad:
                k = x[..., None, :] * dv
        else:
            v = axis.evaluate(t)
    else:
        v, dv, k = _edge_profiles(axis, x, origin, st, grad or kgrad, kgrad, axis.evaluate_many)
    return tuple(None if a is None else a.reshape(lead) for a in (v, dv if grad else None, k))


def _edge_profiles(axis, x: np.ndarray, origin: float, st: float, slope: bool, log_width: bool, evaluate):
    """Integrated profiles (..., R, w) of windows of CONSECUTIVE pixels at offsets ``x``
    (..., w): pixel c's right edge is pixel c + 1's left one, so the spline (antiderivative
    and value) is evaluated at the w + 1 edges once, not at 2 w points::

        v = (S(t_{c+1}) - S(t_c)) / st     dv/dp = X(t_c) - X(t_{c+1})
        k = v - (x_{c+1} X(t_{c+1}) - x_c X(t_c))            t_c = origin + st x_c

    at the edges ``x_c`` (left) and ``x_{c+1}`` (right); ``evaluate`` is the axis' gather
    (``evaluate_many`` per rank, ``evaluate_rows`` one spline per row)."""
    w = x.shape[-1]
    xe = np.empty(x.shape[:-1] + (w + 1,))
    xe[..., :w] = x
    xe[..., :w] -= 0.5
    xe[..., w] = x[..., -1] + 0.5
    te = xe * st
    te += origin
    if not slope:
        (S,) = evaluate(te, "integral")
        v = S[..., 1:] - S[..., :-1]
        v *= 1.0 / st
        return v, None, None
    S, g = evaluate(te, "integral", "value")
    v = S[..., 1:] - S[..., :-1]
    v *= 1.0 / st
    dv = g[..., :-1] - g[..., 1:]
    k = None
    if log_width:
        xg = g * (xe[..., None, :] if g.ndim > xe.ndim else xe)
        k = xg[..., :-1] - xg[..., 1:]
        k += v
    return v, dv, k


def _row_factor(axis, x: np.ndarray, origin: float, st: float, mode: str, slope: bool, log_width: bool):
    """One spline per row of ``axis`` (S rows) at offsets ``x`` (S, w): its profile, and its
    derivatives in the position and the log width (None where not asked), as
    :func:`_table_profiles` computes them per rank."""
    dv = k = None
    if mode == "point":
        t = origin + x * st
        if not (slope or log_width):
            return axis.evaluate_rows(t)[0], None, None
        v, dv = axis.evaluate_rows(t, "value", "slope")
        dv *= -st
        if log_width:
            k = x * dv
        return v, dv, k
    return _edge_profiles(axis, x, origin, st, slope or log_width, log_width, axis.evaluate_rows)


def _sampled_row(p: np.ndarray, tab, st: tuple[float, float], mode: str, W: int, scale: float, T, kjac: bool):
    """Row sensor (H = 1) of a sampled kernel: the sensor's one row weights each rank's x
    factor by its y factor there, so a step is ONE spline, ``sum_r Y_r(row) X_r`` (its
    coefficients mixed by one product), whatever the rank; then a Gaussian row's assembly
    (``bincount``, and :func:`_banded_sum` for the derivatives)."""
    batch, Ne, R = p.shape[:-2], p.shape[-2], tab.rank
    B = int(np.prod(batch, dtype=np.int64))
    S = B * Ne
    ox, oy = float(tab.origin[0]), float(tab.origin[1])
    moving_y = T is not None and bool(np.any(T[..., 1, :]))
    zero = np.zeros(p.shape[:-1] + (1,), dtype=np.int64)
    ey, dey, ky = _table_profiles(tab.y, zero, p[..., 1], oy, st[1], mode, moving_y, kjac)
    cols, pad = _table_window(p[..., 0], tab.x, ox, st[0], mode, W)
    x = (cols - p[..., 0][..., None]).reshape(S, -1)
    integral = mode == "integrated"
    ex, dex, kx = _row_factor(tab.x.combined(ey.reshape(S, R), integral), x, ox, st[0], mode, T is not None, kjac)
    size = W + 2 * pad
    idx = cols + pad
    starts = idx[..., 0].reshape(B, Ne)
    flat_idx = (idx.reshape(B, Ne, -1) + (np.arange(B) * size)[:, None, None]).reshape(-1)
    flat = np.bincount(flat_idx, ex.reshape(-1), minlength=B * size)
    image = scale * flat.reshape(batch + (1, size))[..., pad : pad + W]
    w = x.shape[-1]
    out, groups, K = image, [], None
    if T is not None:
        nP = T.shape[-1]
        terms = [(T[..., 0, :].reshape(B, Ne, nP), dex.reshape(B, Ne, w))]
        if moving_y:
            exy = _row_factor(tab.x.combined(dey.reshape(S, R), integral), x, ox, st[0], mode, False, False)[0]
            terms.append((T[..., 1, :].reshape(B, Ne, nP), exy.reshape(B, Ne, w)))
        J = np.empty(batch + (nP, 1, W))
        groups.append((J.reshape(B, nP, W), terms))
        out = (image, J)
    if kjac:
        unit = np.broadcast_to(np.eye(2), (B, Ne, 2, 2))
        kterms = [(unit[..., 0], kx.reshape(B, Ne, w))]
        if bool(np.any(ky)):  # zero on a row through the PSF's centre: no y width image to add
            eky = _row_factor(tab.x.combined(ky.reshape(S, R), integral), x, ox, st[0], mode, False, False)[0]
            kterms.append((unit[..., 1], eky.reshape(B, Ne, w)))
        K = np.empty(batch + (2, 1, W))
        groups.append((K.reshape(B, 2, W), kterms))
    if groups:  # one band per frame for the Jacobian and the width images
        _banded_sum(groups, starts, pad)
    for G, _ in groups:
        G *= scale
    return _with_k(out, K) if kjac else out


def _sampled_dense(ex, dex, ey, dey, cols, rows, padx, pady, shape, scale, T, kx=None, ky=None):
    """:func:`_assemble_dense` for a sampled kernel's R terms per step, skipping the
    parameters a tangent axis never moves (with two axes, each state moves one: half the
    products); with the log-width profiles ``kx``, ``ky`` also the kernel Jacobian's width
    images ``Ey^T Kx`` and ``Ky^T Ex`` from the same dense profiles (no second image).

    Returns:
        ``(image, J, K)``, J None without ``T``, K (..., 2, H, W) None without ``kx``.
    """
    H, W = shape
    Ex = _dense_profile(ex, cols, padx, W)
    EyT = np.swapaxes(_dense_profile(ey, rows, pady, H), -1, -2)
    image = EyT @ Ex
    image *= scale
    J = K = None
    if kx is not None:
        K = np.empty(image.shape[:-2] + (2, H, W))
        np.matmul(EyT, _dense_profile(kx, cols, padx, W), out=K[..., 0, :, :])
        np.matmul(np.swapaxes(_dense_profile(ky, rows, pady, H), -1, -2), Ex, out=K[..., 1, :, :])
        K *= scale
    if T is None:
        return image, J, K
    lead = tuple(range(T.ndim - 2))
    nP = T.shape[-1]
    ax = np.flatnonzero(np.any(T[..., 0, :], axis=lead))
    ay = np.flatnonzero(np.any(T[..., 1, :], axis=lead))
    # the x parameters, then the y ones (each moves one axis): two blocks of J, each the
    # products written in place (no zeros, no sum); else the parameters scattered and summed
    blocks = bool(np.array_equal(np.concatenate([ax, ay]), np.arange(nP)))
    J = (np.empty if blocks else np.zeros)(image.shape[:-2] + (nP, H, W))
    if ax.size:
        Tx = np.swapaxes(T[..., 0, :][..., ax], -1, -2)[..., :, :, None]  # (..., Px, Ne R, 1)
        rhs = _dense_profile(dex, cols, padx, W)[..., None, :, :] * Tx
        if blocks:
            np.matmul(EyT[..., None, :, :], rhs, out=J[..., : ax.size, :, :])
        else:
            J[..., ax, :, :] = EyT[..., None, :, :] @ rhs
    if ay.size:
        Ty = np.swapaxes(T[..., 1, :][..., ay], -1, -2)[..., :, :, None]
        lhs = np.swapaxes(_dense_profile(dey, rows, pady, H)[..., None, :, :] * Ty, -1, -2)
        if blocks:
            np.matmul(lhs, Ex[..., None, :, :], out=J[..., ax.size :, :, :])
        else:
            J[..., ay, :, :] += lhs @ Ex[..., None, :, :]
    J *= scale
    return image, J, K


def _render_sampled(p: np.ndarray, kernel: SampledKernel, shape: tuple[int, int], scale: float, T,
                    path_jacobian: bool, mode: str, kjac: bool):
    """:func:`render` of a SampledKernel: its R separable terms per step rendered as R steps
    of Gaussian-like profiles (the row sensor's bincount, the dense BLAS product or the
    patches), ``scale`` the amplitude times Tf."""
    H, W = shape
    tab = kernel._tables
    R = tab.rank
    grad = T is not None or path_jacobian
    st_x, st_y = tab.o / float(kernel.width[0]), tab.o / float(kernel.width[1])
    if H == 1 and not path_jacobian:
        return _sampled_row(p, tab, (st_x, st_y), mode, W, scale, T, kjac)
    ox, oy = float(tab.origin[0]), float(tab.origin[1])
    cols, padx = _table_window(p[..., 0], tab.x, ox, st_x, mode, W)
    rows, pady = _table_window(p[..., 1], tab.y, oy, st_y, mode, H)
    dense = not path_jacobian and cols.shape[-1] * rows.shape[-1] * 32 > H * W
    if dense:  # a window of half the sensor or more: the whole axis (no scatter into a dense profile)
        if 2 * cols.shape[-1] >= W:
            cols, padx = np.broadcast_to(np.arange(W), cols.shape[:-1] + (W,)), 0
        if 2 * rows.shape[-1] >= H:
            rows, pady = np.broadcast_to(np.arange(H), rows.shape[:-1] + (H,)), 0
    ex, dex, kx = _table_profiles(tab.x, cols, p[..., 0], ox, st_x, mode, grad, kjac)
    ey, dey, ky = _table_profiles(tab.y, rows, p[..., 1], oy, st_y, mode, grad, kjac)
    if R > 1:  # each rank of a step is a step of its own (same window, same tangents)
        if padx or not dense:  # a whole axis (no padding) needs no index per rank
            cols = np.repeat(cols, R, axis=-2)
        if pady or not dense:
            rows = np.repeat(rows, R, axis=-2)
        if T is not None:
            T = np.repeat(T, R, axis=-3)
    if dense:
        image, J, K = _sampled_dense(ex, dex, ey, dey, cols, rows, padx, pady, shape, scale, T,
                                     *((kx, ky) if kjac else ()))
        return _with_k(image if J is None else (image, J), K)
    K = None
    if kjac:
        K = _width_images(ex, ey, (kx, ky), cols, rows, padx, pady, shape, scale)
    if path_jacobian:
        scatter = _Scatter(cols, rows, padx, pady, shape)
        image = scale * scatter(_outer(ey, ex))
        J = scale * np.stack([scatter(_outer(ey, dex), per_step=True), scatter(_outer(dey, ex), per_step=True)],
                             axis=-3)
        if R > 1:  # (..., Ne R, 2, H, W): sum each step's ranks
            J = J.reshape(p.shape[:-1] + (R, 2, H, W)).sum(axis=-4)
        return _with_k((image, J), K)
    scatter = _Scatter(cols, rows, padx, pady, shape)
    image = scale * scatter(_outer(ey, ex))
    if T is None:
        return _with_k(image, K)
    return _with_k((image, scale * scatter.many(_tangent_patches(T, (ex, dex, ey, dey), None, None))), K)


def _check_options(kernel: Kernel, mode, tangents, path_jacobian, kernel_jacobian=False) -> None:
    """``render``'s ``mode``, ``path_jacobian`` and ``kernel_jacobian``, checked (with the
    kernel they need)."""
    if not isinstance(mode, str):
        raise InvalidInputError(f"mode must be 'point' or 'integrated', got {mode!r}")
    if mode not in ("point", "integrated"):
        raise ValueError(f"mode must be 'point' or 'integrated', got {mode!r}")
    if not isinstance(kernel_jacobian, (bool, np.bool_)):
        raise InvalidInputError(f"kernel_jacobian must be True or False, got {kernel_jacobian!r}")
    if mode == "integrated" and isinstance(kernel, GaussianKernel) and not kernel.is_diagonal:
        raise ValueError(
            "mode='integrated' needs a diagonal kernel covariance (pixel integrals of a "
            "correlated Gaussian do not separate)"
        )
    if not isinstance(path_jacobian, (bool, np.bool_)):
        raise InvalidInputError(f"path_jacobian must be True or False, got {path_jacobian!r}")
    if tangents is not None and path_jacobian:
        raise ValueError("give either tangents or path_jacobian, not both")


def _slope(kernel: Kernel) -> float:
    """A bound on a step's profile and its slope per pixel, relative to the profiles' factor:
    ``max(1, 1 / sigma)`` for a Gaussian (its profiles peak at 1)."""
    if isinstance(kernel, SampledKernel):
        tab = kernel._tables
        return max(tab.peak_density, tab.slope / float(np.min(kernel.width)))
    sx, sy = kernel.std
    return max(1.0, 1.0 / min(sx, sy))


def _check_tangents(tangents, p: np.ndarray, kernel: Kernel, scale: float, path_jacobian, tf):
    """``tangents`` as a float array (None stays None), with a Jacobian (or, for
    ``path_jacobian``, the path Jacobian) that stays within the float range."""
    if tangents is None:
        if path_jacobian and not math.isfinite(scale * 2.0 * _slope(kernel)):
            raise ValueError(f"tf={tf!r} overflows the path Jacobian (kernel.peak * tf = {scale:g})")
        return None
    T = _real_array("tangents", tangents)
    if T.ndim != p.ndim + 1 or T.shape[:-1] != p.shape:
        raise ValueError(
            f"tangents must have shape positions.shape + (P,) = {p.shape + ('P',)}, "
            f"got {T.shape}"
        )
    if T.size:
        top = float(np.max(np.abs(T)))
        if not math.isfinite(top):
            raise ValueError("tangents must be finite (a NaN or inf derivative was given)")
        # |d Psi / d p| <= 1 / sigma per step (<= 1 integrated): J's entries stay below this
        bound = scale * p.shape[-2] * 2.0 * top * _slope(kernel)
        if not math.isfinite(bound):
            raise ValueError(
                f"tangents up to {top:g} in magnitude overflow the Jacobian (with "
                f"kernel.peak * tf = {scale:g} over Ne = {p.shape[-2]} steps)"
            )
    return T


def _full_patches(P: np.ndarray, p: np.ndarray, cols, rows, grad: bool):
    """A full covariance's patches (..., Ne, wy, wx) around each step, and (``grad``) their
    derivatives with respect to the step's position (None, None without)."""
    ddx = (cols - p[..., 0:1])[..., None, :]
    ddy = (rows - p[..., 1:2])[..., :, None]
    q = P[0, 0] * ddx * ddx + 2.0 * P[0, 1] * ddx * ddy + P[1, 1] * ddy * ddy
    vals = np.exp(-0.5 * q)
    if not grad:
        return vals, None, None
    gx = vals * (P[0, 0] * ddx + P[0, 1] * ddy)  # d Psi / d p_x
    gy = vals * (P[0, 1] * ddx + P[1, 1] * ddy)
    return vals, gx, gy


def _tangent_patches(T: np.ndarray, profiles, gx, gy) -> np.ndarray:
    """Per-step patches (..., P, Ne, wy, wx) of ``d image / d theta_k``: the separable
    ``profiles`` (ex, dex, ey, dey) of a diagonal kernel, or a full one's ``gx, gy``."""
    Tx = np.moveaxis(T[..., 0, :], -1, -2)[..., :, :, None]  # (..., P, Ne, 1)
    Ty = np.moveaxis(T[..., 1, :], -1, -2)[..., :, :, None]
    moving_y = bool(np.any(Ty))  # with one axis the spot never moves along eta_y
    if profiles is not None:
        ex, dex, ey, dey = profiles
        # J_k = sum_i ey_i (x) (dex_i Tx_ik) + dey_i (x) (ex_i Ty_ik): outer products per step
        w = _outer(ey[..., None, :, :], dex[..., None, :, :] * Tx)
        if moving_y:
            w += _outer(dey[..., None, :, :] * Ty, ex[..., None, :, :])
        return w
    w = gx[..., None, :, :, :] * Tx[..., None]
    if moving_y:
        w += gy[..., None, :, :, :] * Ty[..., None]
    return w


def _render_row(ex, dex, ey, dey, cols, pad, W, scale, T, widths=None):
    """Row sensor (H = 1): each step lights a run of columns, its row profile is one weight.

    The separable patches reduce to ``bincount`` over the column windows; the Jacobian's
    P images are one product per frame with the band of columns the path covers
    (:func:`_banded_sum`). Few large temporaries: they dominate at this size. ``widths``:
    the log-width profiles ``(kx, ky)`` of :func:`_log_width_profile`, whose two images
    (the kernel Jacobian's width columns) share the Jacobian's bands.

    Returns:
        image; ``(image, J)`` with ``T``; ``(image, J, K)`` with ``widths`` (J None without
        ``T``; K (..., 2, 1, W), d image / d (log sx, log sy)).
    """
    batch = ex.shape[:-2]
    B = int(np.prod(batch, dtype=np.int64))
    size = W + 2 * pad
    idx = cols + pad if pad == 0 else np.add(cols, pad, out=cols)
    starts = idx[..., 0].copy()  # each step's first padded column
    if B > 1:
        idx = np.add(idx, (np.arange(B) * size).reshape(batch + (1, 1)), out=_scratch("rowidx", idx.shape, np.int64))
    idx = idx.reshape(-1)
    cy = ey[..., 0]  # (..., Ne): the row profile at the sensor's one row

    def accumulate(weights):
        flat = np.bincount(idx, weights.reshape(-1), minlength=B * size)
        return flat.reshape(batch + (1, size))[..., pad : pad + W]

    # a spot centred on the row (the usual row sensor) has cy = 1: skip the product
    weighted = ex if bool(np.all(cy == 1.0)) else np.multiply(ex, cy[..., None], out=_scratch("rowbuf", ex.shape))
    image = scale * accumulate(weighted)
    if T is None and widths is None:
        return image
    Ne, w = ex.shape[-2:]
    groups, out = [], [image]

    def group(nP, terms):  # the P images of per-step weights (..., Ne, P) of profiles
        J = np.empty(batch + (nP, 1, W))
        groups.append((J.reshape(B, nP, W), [(a.reshape(B, Ne, nP), v.reshape(B, Ne, w)) for a, v in terms]))
        out.append(J)

    if T is not None:
        Ty = T[..., 1, :]
        terms = [(T[..., 0, :] * cy[..., None], dex)]  # d/d theta_k = sum_i T_ik d profile_i / d p_i
        if bool(np.any(Ty)):
            terms.append((Ty * dey[..., 0][..., None], ex))
        group(T.shape[-1], terms)
    if widths is not None:  # d / d (log sx, log sy): unit tangents on the log-width profiles
        kx, ky = widths
        unit = _unit_tangents(ex)
        terms = [(unit[..., 0, :] * cy[..., None], kx)]
        a_y = unit[..., 1, :] * ky[..., 0][..., None]
        if bool(np.any(a_y)):  # zero on a row through the spot's centre: nothing to add
            terms.append((a_y, ex))
        group(2, terms)
    _banded_sum(groups, starts.reshape(B, Ne), pad)  # one band per frame for all
    for J in out[1:]:
        J *= scale
    return tuple(out) if widths is None else (image, out[1] if T is not None else None, out[-1])


def _banded_sum(groups, starts: np.ndarray, pad: int) -> None:
    """For each ``(out, terms)`` of ``groups``: ``out[b] (P, W) = sum over terms and steps i
    of A[b, i]^T V[b, i]``, each step's row ``V[b, i]`` (w,) lying at padded columns
    ``starts[b, i] ..`` (``pad`` of them left of the sensor): per frame, the windows written
    into the dense band of columns the path covers and one product ``A^T D`` (BLAS) in place
    of a scatter per parameter. Every term's windows lie at the same columns, so the
    groups share a frame's band index and its zeroing."""
    B, Ne = starts.shape
    if Ne == 0:  # no exposed step: nothing lit, nothing moves
        for out, _ in groups:
            out[...] = 0.0
        return
    W = groups[0][0].shape[-1]
    w = groups[0][1][0][1].shape[-1]
    steps, cols = np.arange(Ne)[:, None], np.arange(w)
    for b in range(B):  # frames, not steps or pixels
        s = starts[b]
        lo = int(s.min())
        span = int(s.max()) - lo + w
        where = np.add(steps * span + (s - lo)[:, None], cols, out=_scratch("bandidx", (Ne, w), np.int64)).reshape(-1)
        # flat (a 2-D index costs 5x); the terms fill the same entries, so one zeroing serves all
        D = _scratch("band", (Ne * span,))
        D.fill(0.0)
        a, z = max(lo, pad), min(lo + span, pad + W)  # the band's part on the sensor
        for out, terms in groups:
            band = None
            for A, V in terms:
                D[where] = V[b].reshape(-1)
                band = A[b].T @ D.reshape(Ne, span) if band is None else band + A[b].T @ D.reshape(Ne, span)
            out[b] = 0.0
            if z > a:
                out[b, :, a - pad : z - pad] = band[:, a - lo : z - lo]


def _outer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-step outer product of a row profile (..., Ne, wy) and a column one (..., Ne, wx)."""
    return a[..., :, None] * b[..., None, :]


class _Scatter:
    """Sums per-step patches (..., Ne, wy, wx) into images with one ``bincount``."""

    def __init__(self, cols, rows, padx, pady, shape):
        H, W = shape
        self.batch = cols.shape[:-2]
        self.Ne = cols.shape[-2]
        self.B = int(np.prod(self.batch, dtype=np.int64))
        self.Hp, self.Wp = H + 2 * pady, W + 2 * padx
        self.crop = (slice(pady, pady + H), slice(padx, padx + W))
        if H == 1:  # row sensor: the pixel index is the column index
            pix = cols + padx
        else:
            pix = (rows + pady)[..., :, None] * self.Wp + (cols + padx)[..., None, :]
        self.pix = pix.reshape(self.B, self.Ne, -1)
        self.shape = shape

    def __call__(self, weights: np.ndarray, per_step: bool = False) -> np.ndarray:
        groups = self.B * self.Ne if per_step else self.B
        size = self.Hp * self.Wp
        if groups == 1:
            index = self.pix
        else:
            offset = np.arange(groups) * size
            shape = (self.B, self.Ne, 1) if per_step else (self.B, 1, 1)
            index = self.pix + offset.reshape(shape)
        flat = np.bincount(index.ravel(), weights.reshape(-1), minlength=groups * size)
        out = flat.reshape(groups, self.Hp, self.Wp)[(slice(None),) + self.crop]
        tail = (self.Ne,) if per_step else ()
        return out.reshape(self.batch + tail + self.shape)

    def many(self, weights: np.ndarray) -> np.ndarray:
        """P images at once from weights (..., P, Ne, wy, wx): one ``bincount`` for all."""
        nP = weights.shape[-4]
        size = self.Hp * self.Wp
        offset = (np.arange(self.B * nP) * size).reshape(self.B, nP, 1, 1)
        index = self.pix[:, None, :, :] + offset
        flat = np.bincount(index.ravel(), weights.reshape(-1), minlength=self.B * nP * size)
        out = flat.reshape(self.B * nP, self.Hp, self.Wp)[(slice(None),) + self.crop]
        return out.reshape(self.batch + (nP,) + self.shape)


def _dense_profile(v, idx, pad, size):
    if pad == 0:
        return v
    out = np.zeros(v.shape[:-1] + (size + 2 * pad,))
    np.put_along_axis(out, idx + pad, v, axis=-1)
    return out[..., pad : pad + size]


def _assemble_dense(ex, dex, ey, dey, cols, rows, padx, pady, shape, scale, T, widths=None):
    """Separable frame ``Tf a Ey^T Ex`` and ``J_k = Ey^T (dEx Tx_k) + (dEy Ty_k)^T Ex``; with
    the log-width profiles ``widths = (kx, ky)`` also the width images ``Ey^T Kx`` and
    ``Ky^T Ex`` from the same dense profiles.

    Returns:
        image; ``(image, J)`` with ``T``; ``(image, J, K)`` with ``widths`` (J None without
        ``T``).
    """
    H, W = shape
    Ex = _dense_profile(ex, cols, padx, W)
    EyT = np.swapaxes(_dense_profile(ey, rows, pady, H), -1, -2)
    image = scale * (EyT @ Ex)
    K = None
    if widths is not None:
        kx, ky = widths
        K = np.empty(image.shape[:-2] + (2, H, W))
        np.matmul(EyT, _dense_profile(kx, cols, padx, W), out=K[..., 0, :, :])
        np.matmul(np.swapaxes(_dense_profile(ky, rows, pady, H), -1, -2), Ex, out=K[..., 1, :, :])
        K *= scale
    if T is None:
        return image if widths is None else (image, None, K)
    dEx = _dense_profile(dex, cols, padx, W)
    dEy = _dense_profile(dey, rows, pady, H)
    Tx = np.moveaxis(T[..., 0, :], -1, -2)[..., :, :, None]  # (..., P, Ne, 1)
    Ty = np.moveaxis(T[..., 1, :], -1, -2)[..., :, :, None]
    J = EyT[..., None, :, :] @ (dEx[..., None, :, :] * Tx)
    J += np.swapaxes(dEy[..., None, :, :] * Ty, -1, -2) @ Ex[..., None, :, :]
    return (image, scale * J) if widths is None else (image, scale * J, K)


def render_dense(positions, kernel: GaussianKernel, shape: tuple[int, int], tf: float = 1.0):
    """Reference eq. 10: every kernel at every pixel (Ne H W exponentials). For tests and baselines.

    Raises:
        InvalidInputError, ValueError: as :func:`render`; the kernel must be a
            GaussianKernel (a SampledKernel's reference is :meth:`SampledKernel.intensity`).
    """
    p = _check_positions(positions)
    if not isinstance(kernel, GaussianKernel):
        raise InvalidInputError(f"render_dense: kernel must be a GaussianKernel, got {kernel!r}")
    H, W = _check_shape(shape)
    scale = _check_scale(kernel, tf, p.shape[-2])
    rr, cc = np.meshgrid(np.arange(H, dtype=float), np.arange(W, dtype=float), indexing="ij")
    eta = np.stack([cc, rr], axis=-1)  # (H, W, 2)
    d = eta[None, :, :, :] - p.reshape(-1, 2)[:, None, None, :]
    q = np.einsum("...i,ij,...j->...", d, kernel.cov_inv, d)
    vals = np.exp(-0.5 * q)
    img = scale * vals.reshape(p.shape[:-2] + (p.shape[-2], H, W)).sum(axis=-3)
    return img
