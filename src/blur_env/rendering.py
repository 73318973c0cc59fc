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

Every function takes a leading batch shape ``...`` on ``positions``.
"""

from __future__ import annotations

import math
import numbers
import threading

import numpy as np
from scipy.special import ndtr

from .errors import InvalidInputError
from .kernel import GaussianKernel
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


def _check_kernel(kernel) -> GaussianKernel:
    if not isinstance(kernel, GaussianKernel):
        raise InvalidInputError(f"kernel must be a GaussianKernel, got {kernel!r}")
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


def _check_scale(kernel: GaussianKernel, tf, steps: int) -> float:
    """``peak * tf``, with ``tf`` positive and a frame (at most ``steps`` times it) finite."""
    tf = _scalar("tf", tf)
    if not tf > 0:
        raise ValueError(f"tf must be > 0 and finite, got {tf!r}")
    scale = kernel.peak * tf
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
    half = int(math.ceil(radius * s)) + 1
    width = 2 * half + 1
    if width >= size:
        return np.broadcast_to(np.arange(size), p.shape + (size,)), 0
    # clip before the cast: a finite but huge position must not overflow int64
    start = np.floor(np.clip(p, -2.0 * width, size + 2.0 * width)).astype(np.int64) - half
    np.clip(start, -width, size, out=start)
    idx = _scratch(key and key + "idx", p.shape + (width,), np.int64)
    return np.add(start[..., None], np.arange(width), out=idx), width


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
    half = width // 2
    c = 1.0 / (s * s)
    e = idx[..., 0] + half - p  # (..., Ne)
    far = np.abs(e) > 1.0
    any_far = bool(far.any())
    n_hi = -(-width // _BLOCK)
    m = np.arange(width) - half
    t = -c * (np.clip(e, -1.0, 1.0) if any_far else e)  # far steps are redone below
    hi = np.multiply.outer(t, _BLOCK * np.arange(n_hi) - half)
    hi -= (0.5 * c) * (e * e)[..., None]
    np.exp(hi, out=hi)
    lo = np.exp(np.multiply.outer(t, np.arange(_BLOCK)))
    name = key and key + "v"
    full = np.multiply(hi[..., :, None], lo[..., None, :], out=_scratch(name and name + "4", e.shape + (n_hi, _BLOCK)))
    v = np.multiply(full.reshape(e.shape + (n_hi * _BLOCK,))[..., :width], np.exp((-0.5 * c) * (m * m)),
                    out=_scratch(name, e.shape + (width,)))
    if any_far:
        v[far] = np.exp((-0.5 * c) * (idx[far] - p[far][:, None]) ** 2)
    if not grad:
        return v, None
    dv = np.add(m, e[..., None], out=_scratch(name and name + "d", e.shape + (width,)))
    dv *= c
    dv *= v
    return v, dv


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
    kernel: GaussianKernel,
    shape: tuple[int, int],
    tf: float = 1.0,
    *,
    tangents=None,
    path_jacobian: bool = False,
    mode: str = "point",
    tol: float = 1e-11,
):
    """Render the streak of a path, eq. 10, optionally with its Jacobian.

    Args:
        positions: (..., Ne, 2) spot centres (eta_x, eta_y) at the exposed fast steps.
        kernel: the Gaussian kernel; its ``peak`` and covariance are used (not its centre:
            ``positions`` are absolute).
        shape: sensor (H, W).
        tf: the fast period Tf that weights each step.
        tangents: optional (..., Ne, 2, P) derivatives of the positions with respect to P
            parameters; returns ``(image, J)`` with ``J`` (..., P, H, W) = d image / d theta.
        path_jacobian: return ``(image, J)`` with ``J`` (..., Ne, 2, H, W), the derivative with
            respect to every position (large: prefer ``tangents``).
        mode: ``"point"`` (sample at pixel centres) or ``"integrated"`` (over each pixel).
        tol: dropped kernel tail per pixel, relative to ``peak * tf``; in (0, 1).

    Returns:
        image (..., H, W), or ``(image, J)`` when ``tangents`` or ``path_jacobian`` is given.

    Raises:
        InvalidInputError: an argument of the wrong kind (``positions`` or ``tangents`` not
            real numbers, ``kernel`` not a GaussianKernel, ``shape`` not a pair of integers,
            ``tf`` or ``tol`` not a real number, ``mode`` not a string, ``path_jacobian``
            not a bool).
        ValueError: an argument out of range: ``positions`` or ``tangents`` of the wrong
            shape or not finite, an empty ``shape`` or one of more than 2^26 pixels, ``tf``
            not positive, ``tol`` not in (0, 1), an unknown ``mode``, or a frame (or its
            Jacobian) that would overflow the float range.
    """
    p = _check_positions(positions)
    kernel = _check_kernel(kernel)
    H, W = _check_shape(shape)
    _check_options(kernel, mode, tangents, path_jacobian)
    scale = _check_scale(kernel, tf, p.shape[-2])
    radius = truncation_radius(p.shape[-2], tol)
    T = _check_tangents(tangents, p, kernel, scale, path_jacobian, tf)
    grad = T is not None or path_jacobian
    sx, sy = kernel.std
    # the windows and profiles are temporaries of this call (scratch buffers "x", "y"):
    # nothing returned below is a view of them
    cols, padx = _axis_window(p[..., 0], sx, W, radius, "x")
    rows, pady = _axis_window(p[..., 1], sy, H, radius, "y")
    if kernel.is_diagonal:
        ex, dex = _axis_profile(cols, padx, p[..., 0], sx, mode, grad, "x")
        ey, dey = _axis_profile(rows, pady, p[..., 1], sy, mode, grad, "y")
        if H == 1 and not path_jacobian:
            return _render_row(ex, dex, ey, dey, cols, padx, W, scale, T)
        # a dense product Ey^T Ex (BLAS) beats scattering patches once patches cover the sensor
        if not path_jacobian and H > 1 and cols.shape[-1] * rows.shape[-1] * 32 > H * W:
            return _assemble_dense(ex, dex, ey, dey, cols, rows, padx, pady, (H, W), scale, T)
        profiles, gx, gy = (ex, dex, ey, dey), None, None
    else:
        profiles = None
        vals, gx, gy = _full_patches(kernel.cov_inv, p, cols, rows, grad)
    scatter = _Scatter(cols, rows, padx, pady, (H, W))
    if kernel.is_diagonal:
        vals = _outer(ey, ex)
    image = scale * scatter(vals)
    if not grad:
        return image
    if path_jacobian:
        if kernel.is_diagonal:
            gx, gy = _outer(ey, dex), _outer(dey, ex)
        jx = scatter(gx, per_step=True)
        jy = scatter(gy, per_step=True)
        return image, scale * np.stack([jx, jy], axis=-3)
    return image, scale * scatter.many(_tangent_patches(T, profiles, gx, gy))


def _check_options(kernel: GaussianKernel, mode, tangents, path_jacobian) -> None:
    """``render``'s ``mode`` and ``path_jacobian``, checked (with the kernel they need)."""
    if not isinstance(mode, str):
        raise InvalidInputError(f"mode must be 'point' or 'integrated', got {mode!r}")
    if mode not in ("point", "integrated"):
        raise ValueError(f"mode must be 'point' or 'integrated', got {mode!r}")
    if mode == "integrated" and not kernel.is_diagonal:
        raise ValueError(
            "mode='integrated' needs a diagonal kernel covariance (pixel integrals of a "
            "correlated Gaussian do not separate)"
        )
    if not isinstance(path_jacobian, (bool, np.bool_)):
        raise InvalidInputError(f"path_jacobian must be True or False, got {path_jacobian!r}")
    if tangents is not None and path_jacobian:
        raise ValueError("give either tangents or path_jacobian, not both")


def _check_tangents(tangents, p: np.ndarray, kernel: GaussianKernel, scale: float, path_jacobian, tf):
    """``tangents`` as a float array (None stays None), with a Jacobian (or, for
    ``path_jacobian``, the path Jacobian) that stays within the float range."""
    sx, sy = kernel.std
    if tangents is None:
        if path_jacobian and not math.isfinite(scale * 2.0 * max(1.0, 1.0 / min(sx, sy))):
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
        bound = scale * p.shape[-2] * 2.0 * top * max(1.0, 1.0 / min(sx, sy))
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


def _render_row(ex, dex, ey, dey, cols, pad, W, scale, T):
    """Row sensor (H = 1): each step lights a run of columns, its row profile is one weight.

    The separable patches reduce to ``bincount`` over the column windows; the Jacobian's
    P images are one product per frame with the band of columns the path covers
    (:func:`_banded_sum`). Few large temporaries: they dominate at this size.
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
    if T is None:
        return image
    nP = T.shape[-1]
    Ne, w = ex.shape[-2:]
    Ty = T[..., 1, :]
    terms = [(T[..., 0, :] * cy[..., None], dex)]  # d/d theta_k = sum_i T_ik d profile_i / d p_i
    if bool(np.any(Ty)):
        terms.append((Ty * dey[..., 0][..., None], ex))
    J = np.empty(batch + (nP, 1, W))
    _banded_sum(J.reshape(B, nP, W), [(a.reshape(B, Ne, nP), v.reshape(B, Ne, w)) for a, v in terms],
                starts.reshape(B, Ne), pad)
    J *= scale
    return image, J


def _banded_sum(out: np.ndarray, terms, starts: np.ndarray, pad: int) -> None:
    """``out[b] (P, W) = sum over terms and steps i of A[b, i]^T V[b, i]``, each step's row
    ``V[b, i]`` (w,) lying at padded columns ``starts[b, i] ..`` (``pad`` of them left of the
    sensor): per frame, the windows written into the dense band of columns the path covers
    and one product ``A^T D`` (BLAS) in place of a scatter per parameter."""
    B, Ne = starts.shape
    W = out.shape[-1]
    w = terms[0][1].shape[-1]
    steps, cols = np.arange(Ne)[:, None], np.arange(w)
    for b in range(B):  # frames, not steps or pixels
        s = starts[b]
        lo = int(s.min())
        span = int(s.max()) - lo + w
        where = np.add(steps * span + (s - lo)[:, None], cols, out=_scratch("bandidx", (Ne, w), np.int64)).reshape(-1)
        # flat (a 2-D index costs 5x); the terms fill the same entries, so one zeroing serves all
        D = _scratch("band", (Ne * span,))
        D.fill(0.0)
        band = None
        for A, V in terms:
            D[where] = V[b].reshape(-1)
            band = A[b].T @ D.reshape(Ne, span) if band is None else band + A[b].T @ D.reshape(Ne, span)
        a, z = max(lo, pad), min(lo + span, pad + W)  # the band's part on the sensor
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


def _assemble_dense(ex, dex, ey, dey, cols, rows, padx, pady, shape, scale, T):
    """Separable frame ``Tf a Ey^T Ex`` and ``J_k = Ey^T (dEx Tx_k) + (dEy Ty_k)^T Ex``."""
    H, W = shape
    Ex = _dense_profile(ex, cols, padx, W)
    EyT = np.swapaxes(_dense_profile(ey, rows, pady, H), -1, -2)
    image = scale * (EyT @ Ex)
    if T is None:
        return image
    dEx = _dense_profile(dex, cols, padx, W)
    dEy = _dense_profile(dey, rows, pady, H)
    Tx = np.moveaxis(T[..., 0, :], -1, -2)[..., :, :, None]  # (..., P, Ne, 1)
    Ty = np.moveaxis(T[..., 1, :], -1, -2)[..., :, :, None]
    J = EyT[..., None, :, :] @ (dEx[..., None, :, :] * Tx)
    J += np.swapaxes(dEy[..., None, :, :] * Ty, -1, -2) @ Ex[..., None, :, :]
    return image, scale * J


def render_dense(positions, kernel: GaussianKernel, shape: tuple[int, int], tf: float = 1.0):
    """Reference eq. 10: every kernel at every pixel (Ne H W exponentials). For tests and baselines.

    Raises:
        InvalidInputError, ValueError: as :func:`render`.
    """
    p = _check_positions(positions)
    kernel = _check_kernel(kernel)
    H, W = _check_shape(shape)
    scale = _check_scale(kernel, tf, p.shape[-2])
    rr, cc = np.meshgrid(np.arange(H, dtype=float), np.arange(W, dtype=float), indexing="ij")
    eta = np.stack([cc, rr], axis=-1)  # (H, W, 2)
    d = eta[None, :, :, :] - p.reshape(-1, 2)[:, None, None, :]
    q = np.einsum("...i,ij,...j->...", d, kernel.cov_inv, d)
    vals = np.exp(-0.5 * q)
    img = scale * vals.reshape(p.shape[:-2] + (p.shape[-2], H, W)).sum(axis=-3)
    return img
