"""Spot kernels: the Gaussian (paper eq. 3) and sampled PSF tables; stray light (eq. 34); moments (eq. 15).

Every spot kernel is a :class:`Kernel` (centre, peak, flux, cov, moments, ``scaled``):
:class:`GaussianKernel` in closed form, :class:`SampledKernel` a PSF table on a sub-pixel
grid (truncated SVD, each factor a cubic B-spline; see its docstring).

Pixel (row r, column c) has coordinate ``eta = (eta_x, eta_y) = (c, r)``; an
image array is indexed ``[row, column]``, shape ``(H, W)``::

    Psi(eta)  = a exp(-1/2 (eta - eta0)^T Sigma^-1 (eta - eta0))     spot at rest, eta0 its centre
    Y_d(eta)  = d exp(-1/2 (eta - eta_d)^T Sigma_d^-1 (eta - eta_d))  stray light, counts per frame

Kernel moments as the camera samples them (the ``mPsi`` of eq. 14-15). With
``(X, Y) ~ N(0, Sigma)`` and, for a pixel-integrating camera, ``(U, V)`` independent and
uniform on ``[-1/2, 1/2]^2`` (the unit pixel box the kernel is convolved with)::

    point:       E[X^r Y^s]                    sampled_central_moment(kernel, r, s, "point")
    integrated:  E[(X + U)^r (Y + V)^s]        sampled_central_moment(kernel, r, s, "integrated")
    about the pixel origin: the same with eta0 added, sampled_moment / GaussianKernel.moment

A rendered frame's pixel sums ``sum_c c^k Y(c)`` equal these continuous moments up to
aliasing, which falls as ``exp(-2 pi^2 sigma^2)``: for orders up to 4, a relative error of
about 2e-6 at sigma = 1 px, 1e-9 at 1.2 px, rounding from 1.5 px on.
"""

from __future__ import annotations

import abc
import math
import numbers
from dataclasses import dataclass
from math import comb

import numpy as np
from scipy.linalg import solve_banded
from scipy.sparse.linalg import svds

from .errors import InvalidInputError, InvalidValueError
from .validation import integer, is_real, number, real_array

#: The spot sizes (pixels, per axis) a kernel or stray light may have: beyond them the
#: covariance cannot be squared and inverted safely in floats (a Camera images a narrower
#: range, 1e-3 to 1e6 pixels).
SIGMA_LIMITS = (1e-9, 1e9)

#: The highest moment order: every order ``p``, ``q`` (and their total ``p + q``) of a kernel,
#: image or path moment lies in ``0 .. MAX_MOMENT_ORDER``. Moments beyond lose all precision
#: in floats (and pixel coordinates of 10^3 raised to them leave the float range).
MAX_MOMENT_ORDER = 16

__all__ = [
    "GaussianKernel",
    "Kernel",
    "SampledKernel",
    "MAX_MOMENT_ORDER",
    "SAMPLING_MODES",
    "StrayLight",
    "covariance",
    "gaussian_central_moment",
    "gaussian_raw_moment",
    "row_central_moment",
    "row_moment",
    "sampled_central_moment",
    "sampled_moment",
    "spline_integrals",
    "spline_operator",
    "uniform_moment",
]

#: The camera's sampling modes (``Camera.mode``): pixel centres, or integrals over pixels.
SAMPLING_MODES = ("point", "integrated")


def covariance(sigma, owner: str = "sigma") -> np.ndarray:
    """A 2x2 covariance from a scalar sigma, a pair (sx, sy) or a 2x2 matrix.

    Args:
        sigma: a standard deviation (pixels) for both axes, a pair (sx, sy) for a diagonal
            covariance, or a symmetric positive definite 2x2 covariance.
        owner: the name used in error messages.

    Returns:
        The read-only (2, 2) covariance Sigma in pixels^2.

    Raises:
        TypeError: ``sigma`` is not numeric.
        ValueError: it is not finite, not positive, not symmetric positive definite, or of
            another shape.
    """
    if not is_real(sigma):
        raise InvalidInputError(f"{owner} must be a number, a pair or a 2x2 matrix, got {sigma!r}", owner)
    s = real_array(owner, sigma, finite=False)
    if not np.all(np.isfinite(s)):
        raise InvalidValueError(f"{owner} must be finite, got {s.tolist()}", owner)
    # a spot size beyond these cannot be squared and inverted in floats (nor imaged)
    scale = np.sqrt(np.abs(np.diagonal(s))) if s.shape == (2, 2) else np.abs(s)
    if np.any(scale > SIGMA_LIMITS[1]) or np.any((scale < SIGMA_LIMITS[0]) & (scale > 0)):
        raise InvalidValueError(
            f"{owner} must be between {SIGMA_LIMITS[0]:g} and {SIGMA_LIMITS[1]:g} pixels, got {s.tolist()}",
            owner,
        )
    if s.ndim == 0:
        if s <= 0:
            raise InvalidValueError(f"{owner} must be > 0, got {float(s)}", owner)
        cov = np.diag([float(s) ** 2, float(s) ** 2])
    elif s.shape == (2,):
        if np.any(s <= 0):
            raise InvalidValueError(f"{owner} must be > 0 on both axes, got {s.tolist()}", owner)
        cov = np.diag(s**2)
    elif s.shape == (2, 2):
        if not np.allclose(s, s.T, rtol=1e-12, atol=0.0):
            raise InvalidValueError(f"{owner} covariance must be symmetric, got {s.tolist()}", owner)
        cov = 0.5 * (s + s.T)
        if np.any(np.linalg.eigvalsh(cov) <= 0):
            raise InvalidValueError(f"{owner} covariance must be positive definite, got {s.tolist()}", owner)
    else:
        raise InvalidValueError(
            f"{owner} must be a scalar, a pair (sx, sy) or a 2x2 covariance, got shape {s.shape}",
            owner,
        )
    cov.setflags(write=False)
    return cov


def _center(value, owner: str) -> np.ndarray:
    if not is_real(value):
        raise InvalidInputError(f"{owner} must be a pair (eta_x, eta_y) of real numbers, got {value!r}", owner)
    c = real_array(owner, value, finite=False).reshape(-1)
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise InvalidValueError(f"{owner} must be a finite pair (eta_x, eta_y), got {value!r}", owner)
    c.setflags(write=False)
    return c


class Kernel(abc.ABC):
    """The image of the spot at rest, ``Psi(eta)``: the base class of every spot kernel.

    Every kernel has ``center`` (eta0, read-only (2,) pixels), ``peak`` (the maximum of
    Psi, counts/s), ``flux`` (the integral of Psi over the plane, counts/s), ``cov`` (the
    PSF's second moments about its centre eta0, (2, 2) pixels^2), ``std`` (sx, sy),
    ``is_diagonal``, the moments of eq. 15 (:meth:`moment`) and :meth:`scaled`, a copy of
    another brightness and width. ``isinstance(k, Kernel)`` is the check wherever a kernel
    is required: :class:`GaussianKernel` (eq. 3) and :class:`SampledKernel` (a PSF table).
    """

    center: np.ndarray
    peak: float
    cov: np.ndarray

    @property
    @abc.abstractmethod
    def flux(self) -> float:
        """The integral of Psi over the plane, counts per second of exposure."""

    @property
    def std(self) -> np.ndarray:
        """Marginal standard deviations (sx, sy) in pixels: ``sqrt(diag(cov))``."""
        return np.sqrt(np.diag(self.cov))

    @property
    def is_diagonal(self) -> bool:
        """Whether the second moments' cross term ``cov[0, 1]`` is exactly zero."""
        return self.cov[0, 1] == 0.0

    @abc.abstractmethod
    def moment(self, p: int, q: int = 0, mode: str = "point") -> float:
        """Kernel moment m^Psi_pq (eq. 15) about the pixel origin, as ``mode`` samples it."""

    @abc.abstractmethod
    def scaled(self, flux: float = 1.0, width=1.0) -> Kernel:
        """A copy with brightness factor ``f`` and width factor ``s`` (see the subclasses)."""


#: The width factors :meth:`Kernel.scaled` accepts (per axis): a stretch beyond them is no
#: calibration error but another kernel.
WIDTH_LIMITS = (1e-6, 1e6)


def _scale_factors(flux, width, owner: str) -> tuple[float, float, float]:
    """``(f, sx, sy)`` of :meth:`Kernel.scaled`, checked: f > 0, each s in WIDTH_LIMITS."""
    f = number(f"{owner}: flux", flux, positive=True)
    s = _pair(width, f"{owner}: width", WIDTH_LIMITS)
    return f, float(s[0]), float(s[1])


def _pair(value, owner: str, limits: tuple[float, float]) -> np.ndarray:
    """A positive scalar (both axes) or pair (x, y) within ``limits``, as a read-only (2,)."""
    kind = type(value)
    if kind is float or kind is int:  # the fast path (scaled() in every Gauss-Newton iteration)
        s = np.array((value, value), dtype=float)
    elif kind is tuple and len(value) == 2 and all(type(v) is float or type(v) is int for v in value):
        s = np.array(value, dtype=float)
    else:
        s = _general_pair(value, owner)
    lo, hi = limits
    if not (lo <= s[0] <= hi and lo <= s[1] <= hi):
        raise InvalidValueError(f"{owner} must lie in [{lo:g}, {hi:g}] on both axes, got {s.tolist()}", owner)
    s += 0.0
    s.setflags(write=False)
    return s


def _general_pair(value, owner: str) -> np.ndarray:
    if not is_real(value):
        raise InvalidInputError(f"{owner} must be a positive number or a pair (x, y), got {value!r}", owner)
    s = real_array(owner, value, finite=False)
    if s.ndim == 0:
        s = np.array([float(s), float(s)])
    if s.shape != (2,):
        raise InvalidValueError(f"{owner} must be a number or a pair (x, y), got shape {s.shape}", owner)
    return s


class _Gaussian:
    """Shared covariance helpers of the two Gaussian intensity profiles."""

    cov: np.ndarray

    @property
    def cov_inv(self) -> np.ndarray:
        return np.linalg.inv(self.cov)

    @property
    def is_diagonal(self) -> bool:
        return self.cov[0, 1] == 0.0

    @property
    def std(self) -> np.ndarray:
        """Marginal standard deviations (sx, sy) in pixels."""
        return np.sqrt(np.diag(self.cov))


@dataclass(frozen=True, eq=False)
class GaussianKernel(_Gaussian, Kernel):
    """The image of the spot at rest, eq. 3.

    Args:
        sigma: spot size in pixels: a scalar, a pair (sx, sy) or a 2x2 covariance Sigma.
        peak: a, the intensity at the spot centre in counts per second of exposure
            (a frame of a spot at rest has peak ``a * Ne * Tf``).
        center: eta0 = (eta_x0, eta_y0), the rest position in pixel coordinates.

    Raises:
        TypeError: ``sigma`` or ``center`` is not numeric.
        ValueError: ``sigma`` is not a valid size (see :func:`covariance`), ``peak`` is not
            finite and positive, or ``center`` is not a finite pair.
    """

    sigma: object = 15.0
    peak: float = 30000.0
    center: object = (800.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "cov", covariance(self.sigma, "GaussianKernel.sigma"))
        object.__setattr__(self, "peak", number("GaussianKernel.peak", self.peak, positive=True))
        object.__setattr__(self, "center", _center(self.center, "GaussianKernel.center"))

    @property
    def flux(self) -> float:
        """The integral of Psi: ``2 pi a sqrt(det Sigma)`` counts/s."""
        return 2.0 * math.pi * self.peak * math.sqrt(float(np.linalg.det(self.cov)))

    def moment(self, p: int, q: int = 0, mode: str = "point") -> float:
        """Kernel moment m^Psi_pq (eq. 15) about the pixel origin, as ``mode`` samples it.

        Returns:
            ``sampled_moment(self, p, q, mode)``: the Gaussian's raw moment for ``"point"``,
            that of the Gaussian convolved with the unit pixel box for ``"integrated"``.

        Raises:
            TypeError, ValueError: see :func:`sampled_moment`.
        """
        return sampled_moment(self, p, q, mode)

    def scaled(self, flux: float = 1.0, width=1.0) -> GaussianKernel:
        """The kernel ``f Psi(eta0 + (eta - eta0) / s)``: peak ``f a``, Sigma ``D Sigma D``.

        Args:
            flux: the brightness factor f (> 0): the peak and the flux scale by it.
            width: the width factor s, a scalar or a pair (sx, sy) in [1e-6, 1e6]: each
                standard deviation scales by its factor (``D = diag(sx, sy)``), the flux
                by ``f sx sy``.

        Returns:
            A new GaussianKernel at the same centre; sigma keeps its form (a scalar stays
            a scalar when ``sx = sy``, a pair a pair, a matrix ``D Sigma D``).

        Raises:
            InvalidInputError: a factor is not a real number.
            InvalidValueError: a factor is not positive or out of range.
        """
        f, sx, sy = _scale_factors(flux, width, "GaussianKernel.scaled")
        sigma = np.asarray(self.sigma, dtype=float)
        peak = self.peak * f
        if sigma.ndim == 0 and sx == sy:
            new = float(sigma) * sx
            cov = [new**2, new**2]  # covariance()'s squares of a scalar
        elif sigma.ndim == 0 or (sigma.shape == (2,) and self.is_diagonal):
            base = np.broadcast_to(sigma, (2,))
            new = (float(base[0]) * sx, float(base[1]) * sy)
            cov = np.array(new) ** 2  # covariance()'s squares of a pair
        else:
            D = np.diag([sx, sy])
            new = D @ self.cov @ D
            return GaussianKernel(sigma=new, peak=peak, center=self.center)
        lo, hi = SIGMA_LIMITS
        if not (math.isfinite(peak) and peak > 0 and all(lo <= v <= hi for v in np.broadcast_to(new, (2,)).tolist())):
            return GaussianKernel(sigma=new, peak=peak, center=self.center)  # it raises, naming the field
        # the constructor's fields from factors already checked (the IBE scales its kernel in
        # every Gauss-Newton iteration that moves the nuisance: its checks were 60 % of a call)
        out = object.__new__(GaussianKernel)
        cov = np.diag(cov)
        cov.setflags(write=False)
        for name, value in (("sigma", new), ("peak", peak + 0.0), ("center", self.center), ("cov", cov)):
            object.__setattr__(out, name, value)
        return out


@dataclass(frozen=True, eq=False)
class StrayLight(_Gaussian):
    """Stray light added to every frame, eq. 34.

    Args:
        peak: d, the peak in counts per frame.
        center: eta_d = (eta_x, eta_y); the paper puts it at eta_x = 0 on the spot's row.
        sigma: its size: a scalar, a pair or a 2x2 covariance Sigma_d.

    Raises:
        TypeError: ``sigma`` or ``center`` is not numeric.
        ValueError: as :class:`GaussianKernel`.
    """

    peak: float = 50.0
    center: object = (0.0, 0.0)
    sigma: object = 100.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "cov", covariance(self.sigma, "StrayLight.sigma"))
        object.__setattr__(self, "peak", number("StrayLight.peak", self.peak, positive=True))
        object.__setattr__(self, "center", _center(self.center, "StrayLight.center"))

    def image(self, shape: tuple[int, int]) -> np.ndarray:
        """Y_d evaluated at the pixel centres of a sensor of ``shape`` (H, W).

        Returns:
            The (H, W) stray-light image in counts per frame.
        """
        H, W = shape
        dx = np.arange(W, dtype=float) - self.center[0]
        dy = np.arange(H, dtype=float) - self.center[1]
        P = self.cov_inv
        q = P[0, 0] * dx[None, :] ** 2 + 2 * P[0, 1] * dy[:, None] * dx[None, :]
        q = q + P[1, 1] * dy[:, None] ** 2
        return self.peak * np.exp(-0.5 * q)


def _order(name: str, value) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise InvalidInputError(f"{name} must be an integer moment order, got {value!r}", name)
    if value < 0:
        raise InvalidValueError(f"{name} must be >= 0, got {value}", name)
    if value > MAX_MOMENT_ORDER:
        raise InvalidValueError(f"{name} must be <= MAX_MOMENT_ORDER = {MAX_MOMENT_ORDER}, got {value}", name)
    return int(value)


def _total(p: int, q: int, names: str) -> None:
    if p + q > MAX_MOMENT_ORDER:
        raise ValueError(
            f"the total moment order {names} must be <= MAX_MOMENT_ORDER = {MAX_MOMENT_ORDER}, got {p} + {q}"
        )


def _finite_moment(value: float, what: str) -> float:
    if not np.isfinite(value):
        raise ValueError(f"{what} overflows the float range")
    return value


def _mode(mode) -> str:
    if mode not in SAMPLING_MODES:
        raise InvalidValueError(f"mode must be 'point' or 'integrated', got {mode!r}", "mode")
    return mode


def _kernel(kernel) -> Kernel:
    if not isinstance(kernel, Kernel):
        raise InvalidInputError(f"kernel must be a Kernel (GaussianKernel, SampledKernel), got {kernel!r}", "kernel")
    return kernel


def _point_central(kernel: Kernel):
    """``(a, b) -> E[X^a Y^b]``: the optical PSF's central moments about eta0 (point-sampled)."""
    if isinstance(kernel, GaussianKernel):
        cov = kernel.cov
        return lambda a, b: gaussian_central_moment(cov, a, b)
    return kernel.central_point_moment


def gaussian_central_moment(cov: np.ndarray, r: int, s: int) -> float:
    """E[X^r Y^s] of a zero-mean bivariate normal with covariance ``cov`` (Isserlis recursion).

    Returns:
        The moment (0 when ``r + s`` is odd); 1 for ``r = s = 0``, 0 for a negative order.
    """
    memo: dict[tuple[int, int], float] = {}

    def m(r: int, s: int) -> float:
        if r < 0 or s < 0:
            return 0.0
        if r == 0 and s == 0:
            return 1.0
        if (r, s) in memo:
            return memo[(r, s)]
        # E[X f] = sum of covariances of X with each factor times E of the rest
        if r > 0:
            v = (r - 1) * cov[0, 0] * m(r - 2, s) + s * cov[0, 1] * m(r - 1, s - 1)
        else:
            v = (s - 1) * cov[1, 1] * m(0, s - 2)
        memo[(r, s)] = v
        return v

    return m(r, s)


def gaussian_raw_moment(mean, cov: np.ndarray, p: int, q: int) -> float:
    """E[(mx + X)^p (my + Y)^q] of a bivariate normal, by the binomial sums of eq. 14.

    Returns:
        The raw moment of N(mean, cov) of order (p, q).
    """
    return _shifted(mean, lambda r, s: gaussian_central_moment(cov, r, s), p, q)


def uniform_moment(k: int) -> float:
    """E[U^k] of U uniform on [-1/2, 1/2], the unit pixel box.

    Returns:
        ``1 / ((k + 1) 2^k)`` for even ``k`` (1, 1/12, 1/80, ...), 0 for odd ``k``.

    Raises:
        InvalidInputError: ``k`` is not an integer (a TypeError too).
        ValueError: ``k < 0`` or ``k > MAX_MOMENT_ORDER``.
    """
    k = _order("k", k)
    return 0.0 if k % 2 else 1.0 / ((k + 1) * 2.0**k)


def sampled_central_moment(kernel: Kernel, r: int, s: int = 0, mode: str = "point") -> float:
    """Central moment of order (r, s) of the kernel as the camera samples it (eq. 15 about eta0).

    ``"point"`` (pixel centres): ``E[X^r Y^s]`` with ``(X, Y)`` distributed as the optical PSF
    about eta0: ``N(0, Sigma)`` for a GaussianKernel (its own central moments), the
    interpolant's exact moments for a SampledKernel. ``"integrated"`` (each pixel integrates the light over its unit
    square): the kernel convolved with the pixel box, exactly::

        E[(X + U)^r (Y + V)^s] = sum_a sum_b C(r,a) C(s,b) E[X^a Y^b] E[U^(r-a)] E[V^(s-b)]

    ``U, V`` independent and uniform on ``[-1/2, 1/2]``: the variance is ``Sigma_xx + 1/12``,
    the fourth moment ``3 Sigma_xx^2 + Sigma_xx / 2 + 1/80``. The formula holds for any
    covariance, not only the diagonal one that ``Camera(mode="integrated")`` renders.

    Args:
        kernel: any :class:`Kernel` (its shape about eta0; the centre and peak do not enter).
        r: the order along ``eta_x``.
        s: the order along ``eta_y``.
        mode: ``"point"`` or ``"integrated"``, as ``Camera.mode``.

    Returns:
        The moment in pixels^(r + s): 1 for ``r = s = 0``, 0 when ``r + s`` is odd.

    Raises:
        TypeError: ``kernel`` is not a Kernel, or an order is not an integer
            (:class:`~blur_env.errors.InvalidInputError`).
        ValueError: an order is negative or above ``MAX_MOMENT_ORDER`` (also ``r + s``),
            ``mode`` is unknown, or the moment overflows the float range.
    """
    central = _point_central(_kernel(kernel))
    r, s = _order("r", r), _order("s", s)
    _total(r, s, "r + s")
    what = f"the kernel's central moment of order (r, s) = ({r}, {s})"
    if _mode(mode) == "point":
        with np.errstate(over="ignore", invalid="ignore"):
            return _finite_moment(central(r, s), what)
    total = 0.0
    for a in range(r + 1):
        ua = uniform_moment(r - a)
        if ua == 0.0:
            continue
        for b in range(s + 1):
            vb = uniform_moment(s - b)
            if vb:
                with np.errstate(over="ignore", invalid="ignore"):
                    total += comb(r, a) * comb(s, b) * central(a, b) * ua * vb
    return _finite_moment(total, what)


def sampled_moment(kernel: Kernel, p: int, q: int = 0, mode: str = "point") -> float:
    """Moment m^Psi_pq of the kernel about the pixel origin as the camera samples it (eq. 15).

    The central moments of :func:`sampled_central_moment` shifted to the kernel centre
    ``eta0 = (mx, my)``: ``sum_r sum_s C(p,r) C(q,s) mx^(p-r) my^(q-s) m_rs``.

    Returns:
        The moment in pixels^(p + q) (1 for ``p = q = 0``).

    Raises:
        TypeError, ValueError: as :func:`sampled_central_moment`; ValueError also when the
            moment overflows the float range (a far-off centre raised to the order).
    """
    kernel = _kernel(kernel)
    p, q = _order("p", p), _order("q", q)
    _total(p, q, "p + q")
    _mode(mode)
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            m = _shifted(kernel.center, lambda r, s: sampled_central_moment(kernel, r, s, mode), p, q)
    except OverflowError:  # a float power beyond the range
        m = float("inf")
    return _finite_moment(m, f"the kernel's moment of order (p, q) = ({p}, {q}) about the pixel origin")


def _row_x_moments(kernel: Kernel, dy: float, mode: str):
    """``a -> E[X^a]``: the x moments about eta0_x of a one-row sensor's image of the kernel
    at rest, its row ``dy`` from eta0_y, the pixel box included when integrated."""
    if isinstance(kernel, GaussianKernel):
        if kernel.is_diagonal:  # separable: every cut has the plane's x moments (bit for bit)
            return lambda a: sampled_central_moment(kernel, a, 0, mode)
        if mode == "integrated":
            raise InvalidValueError(
                "mode='integrated' needs a diagonal kernel covariance (the camera integrates only a separable "
                "Gaussian over its pixels)", "mode"
            )
        # the cut of a correlated Gaussian at y = dy: N(Sxy / Syy dy, Sxx - Sxy^2 / Syy)
        c = kernel.cov
        mean = (float(c[0, 1] / c[1, 1] * dy), 0.0)
        cond = np.diag([float(c[0, 0] - c[0, 1] ** 2 / c[1, 1]), 1.0])
        return lambda a: gaussian_raw_moment(mean, cond, a, 0)
    mu = kernel.cut_moments(dy, mode)
    if mode == "point":
        return lambda a: float(mu[a])
    # the pixel box along x: E[(X + U)^a] = sum_b C(a, b) mu_b E[U^(a - b)]
    return lambda a: float(sum(comb(a, b) * mu[b] * uniform_moment(a - b) for b in range(a + 1)))


def row_central_moment(kernel: Kernel, r: int, s: int = 0, mode: str = "point", row: float = 0.0) -> float:
    """Central moment (r, s) about eta0 of the kernel as a ONE-ROW sensor at ``y = row`` samples it.

    A row sensor does not see the plane's marginal of a PSF but its cut along the row (at
    ``dy = row - eta0_y``; integrated over the row's height in ``"integrated"`` mode), and
    every pixel's ``y`` is ``row``::

        m_rs = E_cut[X^r] dy^s        X along the row about eta0_x (+ the pixel box U, integrated)

    For a separable kernel (a diagonal GaussianKernel) ``E_cut[X^r]`` is the plane's
    ``sampled_central_moment(kernel, r, 0, mode)``, bit for bit; for a correlated Gaussian
    the cut is ``N(Sxy dy / Syy, Sxx - Sxy^2 / Syy)`` (point mode only); for a
    :class:`SampledKernel` :meth:`SampledKernel.cut_moments`. Eq. 14 composes these with the
    path moments of a one-axis path (the spot moving along the row).

    Args:
        kernel: any :class:`Kernel`.
        r: the order along ``eta_x``.
        s: the order along ``eta_y`` (``dy^s``).
        mode: ``"point"`` or ``"integrated"``, as ``Camera.mode``.
        row: the sensor row's y coordinate (0 for a Camera of shape (1, W)).

    Returns:
        The moment in pixels^(r + s), 1 for ``r = s = 0``.

    Raises:
        TypeError: ``kernel`` is not a Kernel, an order is not an integer or ``row`` not a
            real number (:class:`~blur_env.errors.InvalidInputError`).
        ValueError: an order is negative or above ``MAX_MOMENT_ORDER`` (also ``r + s``),
            ``mode`` is unknown (or integrated with a correlated Gaussian), ``row`` is not
            finite, the row sees no light of the kernel, or the moment overflows.
    """
    kernel = _kernel(kernel)
    r, s = _order("r", r), _order("s", s)
    _total(r, s, "r + s")
    dy = number("row", row) - float(kernel.center[1])
    x = _row_x_moments(kernel, dy, _mode(mode))(r)
    what = f"the kernel's row moment of order (r, s) = ({r}, {s})"
    if s == 0:
        return _finite_moment(x, what)
    with np.errstate(over="ignore", invalid="ignore"):
        return _finite_moment(x * dy**s, what)


def row_moment(kernel: Kernel, p: int, q: int = 0, mode: str = "point", row: float = 0.0) -> float:
    """Moment m^Psi_pq about the pixel origin as a one-row sensor at ``y = row`` samples it.

    :func:`row_central_moment` shifted to ``(eta0_x, row)`` (every pixel's y is ``row``)::

        m_pq = row^q sum_r C(p, r) eta0_x^(p - r) E_cut[X^r]

    Returns:
        The moment in pixels^(p + q) (1 for ``p = q = 0``).

    Raises:
        TypeError, ValueError: as :func:`row_central_moment`.
    """
    kernel = _kernel(kernel)
    p, q = _order("p", p), _order("q", q)
    _total(p, q, "p + q")
    y = number("row", row)
    x = _row_x_moments(kernel, y - float(kernel.center[1]), _mode(mode))
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            m = _shifted((kernel.center[0], y), lambda r, s: x(r) if s == 0 else 0.0, p, q)
    except OverflowError:  # a float power beyond the range
        m = float("inf")
    return _finite_moment(m, f"the kernel's row moment of order (p, q) = ({p}, {q}) about the pixel origin")


def _shifted(mean, central, p: int, q: int) -> float:
    """E[(mx + X)^p (my + Y)^q] from the central moments ``central(r, s)`` (binomial sums)."""
    mx, my = float(mean[0]), float(mean[1])
    total = 0.0
    for r in range(p + 1):
        for s in range(q + 1):
            total += comb(p, r) * comb(q, s) * mx ** (p - r) * my ** (q - s) * central(r, s)
    return total


# --- sampled PSF kernels ---------------------------------------------------------------

#: GaussianKernel()'s flux, the default of SampledKernel.flux: 2 pi a sigma^2 (counts/s).
DEFAULT_FLUX = 2.0 * math.pi * 30000.0 * 15.0**2

#: The largest PSF table (samples) and oversampling a SampledKernel takes: the SVD of a
#: larger table costs seconds, and a finer grid resolves nothing a pixel can see.
MAX_PSF_SAMPLES = 2**22
MAX_OVERSAMPLING = 64

# Left and right padding of the coefficient arrays (in samples): a B-spline coefficient k
# covers t in (k - 2, k + 2); positions are clipped to [-3, n + 2], where every basis
# function that reaches them is one of the zero pads.
_LPAD, _RPAD = 5, 5

#: Each kind of :meth:`_Axis.evaluate_many` as its power-basis tables (:meth:`_Axis.table`),
#: highest power first (Horner's scheme in u), and the tables that are multiples of others.
_HORNER = {"value": ("p3", "p2", "p1", "p0"), "slope": ("s2", "s1", "p1"),
           "integral": ("h3", "h2", "h1", "p0", "i0")}
_DERIVED = {"s1": ("p2", 2.0), "s2": ("p3", 3.0), "h1": ("p1", 0.5), "h2": ("p2", 1.0 / 3.0), "h3": ("p3", 0.25)}


def _bspline_weights(u: np.ndarray, kind: str) -> tuple[np.ndarray, ...]:
    """The four weights of the coefficients ``k = i - 1 .. i + 2`` at ``t = i + u``, ``u`` in [0, 1).

    ``kind``: ``"value"`` (the uniform cubic B-spline), ``"slope"`` (its derivative in t)
    or ``"integral"`` (its antiderivative from -inf, without the fully covered coefficients).
    """
    v = 1.0 - u
    if kind == "value":  # the third from the others: the weights sum to 1 (fewer temporaries)
        w3 = u * u
        w1 = w3 * (0.5 * u - 1.0)
        w1 += 2.0 / 3.0
        w3 *= u * (1.0 / 6.0)
        w0 = v * v
        w0 *= v * (1.0 / 6.0)
        w2 = 1.0 - w0
        w2 -= w1
        w2 -= w3
        return w0, w1, w2, w3
    if kind == "slope":  # the slopes sum to 0
        d3 = u * u
        d3 *= 0.5
        d0 = v * v
        d0 *= -0.5
        d1 = u * (1.5 * u - 2.0)
        d2 = -d0
        d2 -= d1
        d2 -= d3
        return d0, d1, d2, d3
    # integral: int_{-inf}^{t} B3(x - k) dx for k = i - 1 .. i + 2 (products, not powers:
    # a float power costs ten multiplications)
    u2, v2 = u * u, v * v
    a1 = u * (2.0 / 3.0 + u2 * (u * (1.0 / 8.0) - 1.0 / 3.0))  # 2u/3 - u^3/3 + u^4/8
    a2 = v * (2.0 / 3.0 + v2 * (v * (1.0 / 8.0) - 1.0 / 3.0))
    return 1.0 - v2 * v2 * (1.0 / 24.0), 0.5 + a1, 0.5 - a2, u2 * u2 * (1.0 / 24.0)


def _interpolating_coefficients(samples: np.ndarray) -> np.ndarray:
    """Cubic B-spline coefficients c (n, R) through the columns of ``samples`` (n, R).

    ``sum_k c_k B3(j - k) = (c_{j-1} + 4 c_j + c_{j+1}) / 6 = samples_j`` for j = 0 .. n-1,
    with ``c_k = 0`` beyond the table (the PSF is zero outside it): a tridiagonal solve.
    """
    n = samples.shape[0]
    if n == 1:
        return samples * 1.5  # B3(0) = 2/3
    ab = np.empty((3, n))
    ab[0], ab[1], ab[2] = 1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0
    return solve_banded((1, 1), ab, samples)


def _bspline_moments(order: int) -> np.ndarray:
    """E[Z^j], j = 0 .. order, of Z with the cubic B-spline density (a sum of four uniforms)."""
    mu = np.array([0.0 if j % 2 else 1.0 / ((j + 1) * 2.0**j) for j in range(order + 1)])
    out = mu.copy()
    for _ in range(3):  # the moments of a sum of independent variables: binomial convolution
        out = np.array([sum(comb(j, i) * out[i] * mu[j - i] for i in range(j + 1)) for j in range(order + 1)])
    return out


class _Axis:
    """The factors of one axis of a rank-R PSF table: R cubic B-splines in sample units t.

    ``coef`` (R, n + pads): the coefficients padded with zeros, ``cum`` their running sums
    (the antiderivative's fully covered part). All factors at once (:meth:`evaluate_many`)
    evaluate each knot interval's polynomial in ``u`` from power-basis tables
    (:meth:`table`); one spline per row (:meth:`evaluate_rows`, the row sensor's mixed
    factors, whose tables would be made anew for every call) weights its 4 coefficients
    with the B-spline's weights at ``u``: the same cubic, to rounding.
    """

    def __init__(self, coef: np.ndarray) -> None:
        R, n = coef.shape
        self.R, self.n = R, n
        L = n + _LPAD + _RPAD
        pad = np.zeros((R, L))
        pad[:, _LPAD : _LPAD + n] = coef
        self.L = L
        self.flat = pad.reshape(-1)
        self.cum = np.cumsum(pad, axis=1).reshape(-1)
        self.offsets = (np.arange(R) * L).reshape(R, 1)

    def table(self, name: str) -> np.ndarray:
        """A power-basis coefficient of every factor on every knot interval, flat (R J,):
        at ``r J + q`` factor r's polynomial in ``u`` on ``t = i + u`` (``u`` in [0, 1), ``q``
        the padded index of coefficient ``i - 1``, J = L - 3 intervals). From the four
        coefficients ``c_0 .. c_3`` there (``c_q .. c_{q+3}``) and the running sum ``S_q``
        before them::

            X(i + u) = p0 + p1 u + p2 u^2 + p3 u^3             X'(i + u) = p1 + s1 u + s2 u^2
            int_{-inf}^{i + u} X = i0 + p0 u + h1 u^2 + h2 u^3 + h3 u^4

            p0 = (c0 + 4 c1 + c2) / 6    p1 = (c2 - c0) / 2    p2 = (c0 - 2 c1 + c2) / 2
            p3 = (c3 - c0) / 6 + (c1 - c2) / 2    s1 = 2 p2    s2 = 3 p3
            h1 = p1 / 2    h2 = p2 / 3    h3 = p3 / 4    i0 = S_q + (23 c0 + 12 c1 + c2) / 24

        (the uniform cubic B-spline's weights expanded in ``u``; made on first use and kept).
        """
        tables = self.__dict__.setdefault("_tables", {})
        tab = tables.get(name)
        if tab is not None:
            return tab
        c = self.flat.reshape(self.R, self.L)
        J = self.L - 3
        c0, c1, c2, c3 = (c[:, m : m + J] for m in range(4))
        if name == "p0":
            tab = (c0 + 4.0 * c1 + c2) / 6.0
        elif name == "p1":
            tab = 0.5 * (c2 - c0)
        elif name == "p2":
            tab = 0.5 * (c0 - 2.0 * c1 + c2)
        elif name == "p3":
            tab = (c3 - c0) / 6.0 + 0.5 * (c1 - c2)
        elif name in _DERIVED:
            base, factor = _DERIVED[name]
            tab = factor * self.table(base).reshape(self.R, J)
        elif name == "i0":
            before = np.zeros((self.R, J))
            before[:, 1:] = self.cum.reshape(self.R, self.L)[:, : J - 1]
            tab = before + (23.0 * c0 + 12.0 * c1 + c2) / 24.0
        else:
            raise ValueError(f"no spline table {name!r}")
        tab = tables[name] = np.ascontiguousarray(tab).reshape(-1)
        return tab

    def evaluate(self, t: np.ndarray, kind: str = "value") -> np.ndarray:
        """The R factors (..., R, w) at positions ``t`` (..., w): values, slopes (d/dt) or
        antiderivatives (``"integral"``, from -inf)."""
        return self.evaluate_many(t, kind)[0]

    def evaluate_many(self, t: np.ndarray, *kinds: str) -> list[np.ndarray]:
        """:meth:`evaluate` for several kinds at once: each point's interval found once, each
        power-basis coefficient (:meth:`table`) gathered once for all kinds and factors
        (R-major, the output's own layout), and Horner's scheme in ``u``."""
        tc = np.clip(t, -3.0, self.n + 2.0)
        i = np.floor(tc)
        u = (tc - i)[..., None, :]  # (..., 1, w): the same for every factor
        q = i.astype(np.int64)
        q += _LPAD - 1  # the padded index of coefficient i - 1
        J = self.L - 3
        idx = q[..., None, :] + (np.arange(self.R) * J).reshape(self.R, 1)  # (..., R, w)
        gathered: dict[str, np.ndarray] = {}
        out = []
        for kind in kinds:
            names = _HORNER[kind]
            v = self.table(names[0])[idx]
            for name in names[1:]:
                v *= u
                c = gathered.get(name)
                if c is None:
                    c = gathered[name] = self.table(name)[idx]
                v += c
            out.append(v)
        return out

    def evaluate_rows(self, t: np.ndarray, *kinds: str) -> list[np.ndarray]:
        """Row ``r`` of ``t`` (R, w) with factor ``r`` alone: one (R, w) array per kind of
        :meth:`evaluate` (default ``"value"``), sharing the index."""
        tc = np.clip(t, -3.0, self.n + 2.0)
        i = np.floor(tc)
        base = i.astype(np.int64)
        base += (_LPAD - 1) + self.offsets
        u = tc - i
        c = self.flat
        gathered = [c[base], c[base + 1], c[base + 2], c[base + 3]]  # once for every kind
        out = []
        for kind in kinds or ("value",):
            w = _bspline_weights(u, kind)
            v = gathered[0] * w[0]
            for m in (1, 2, 3):
                v += gathered[m] * w[m]
            if kind == "integral":
                v += self.cum[base - 1]
            out.append(v)
        return out

    def combined(self, weights: np.ndarray, integral: bool = False) -> _Axis:
        """The factors mixed per row: ``weights`` (S, R) -> S splines ``sum_r weights[s, r] X_r``
        (a spline's coefficients are linear in it: one product, then evaluate each row once);
        ``integral``: with the running sums an antiderivative needs."""
        out = object.__new__(_Axis)
        out.R, out.n, out.L = weights.shape[0], self.n, self.L
        if integral:  # the running sums are linear in the coefficients too: one product for both
            both = self.__dict__.get("_flat_cum")
            if both is None:
                both = self._flat_cum = np.concatenate([self.flat.reshape(self.R, self.L),
                                                        self.cum.reshape(self.R, self.L)], axis=1)
            mixed = weights @ both
            out.flat = np.ascontiguousarray(mixed[:, : self.L]).reshape(-1)
            out.cum = np.ascontiguousarray(mixed[:, self.L :]).reshape(-1)
        else:
            out.flat = (weights @ self.flat.reshape(self.R, self.L)).reshape(-1)
            out.cum = None
        out.offsets = (np.arange(out.R) * self.L).reshape(out.R, 1)
        return out


def _truncated_svd(table: np.ndarray, rtol: float):
    """``(U, S, Vt, R)``: the leading singular triplets of ``table`` and the smallest rank R
    whose largest sample error is within ``rtol`` of the table's max.

    A large table is factorized by ARPACK for 1, 4, 16, ... triplets (a diffraction PSF
    needs about ten; the full SVD of a 721 x 721 table costs seconds), a small one fully.
    """
    top = float(np.max(np.abs(table)))
    n = min(table.shape)
    k = 1
    while True:
        full = n <= 48 or 2 * k >= n
        if full:
            U, S, Vt = np.linalg.svd(table, full_matrices=False)
        else:
            v0 = np.ones(n)  # a fixed start: the factorization is deterministic
            U, S, Vt = svds(table, k=k, v0=v0, tol=0.0)
            order = np.argsort(S)[::-1]
            U, S, Vt = U[:, order], S[order], Vt[order]
        approx = np.zeros_like(table)
        for r in range(len(S)):  # ranks, not pixels; stops at the first that fits
            approx += S[r] * np.outer(U[:, r], Vt[r])
            if float(np.max(np.abs(table - approx))) <= rtol * top:
                return U, S, Vt, r + 1
        if full:
            return U, S, Vt, len(S)
        k *= 4


class _SplineTables:
    """The factorized, interpolated PSF of a SampledKernel (shared by its ``scaled`` copies).

    With the table ``T`` (h, w) normalized to unit integral and its SVD truncated to
    ``T ~ sum_r s_r u_r v_r^T``, the density in pixel offsets ``(x, y)`` from the centre is::

        phi(x, y) = sum_r X_r(ox + o x) Y_r(oy + o y)

    ``X_r``, ``Y_r`` cubic B-splines through ``s_r v_r`` and ``u_r`` (sample units, o samples
    per pixel, (ox, oy) the origin), scaled so that ``phi`` integrates to 1 over the plane.
    """

    def __init__(self, psf: np.ndarray, oversampling: int, rtol: float, origin) -> None:
        o = float(oversampling)
        self.o = o
        total = float(psf.sum())
        table = psf * (o * o / total)  # unit integral in pixel units (as a Riemann sum)
        U, S, Vt, rank = _truncated_svd(table, rtol)
        self.rank = rank
        cy = _interpolating_coefficients(U[:, :rank]).T  # (R, h)
        cx = _interpolating_coefficients(Vt[:rank].T * S[:rank]).T  # (R, w)
        # the spline's own integral: int B3 = 1 per coefficient, 1/o per pixel per axis
        integral = float(np.sum(cx.sum(axis=1) * cy.sum(axis=1))) / (o * o)
        if not integral > 0:
            raise InvalidValueError(
                f"SampledKernel.psf: its rank-{rank} interpolant does not integrate to a positive flux",
                "SampledKernel.psf",
            )
        cx /= integral
        if origin is None:  # the interpolant's centroid: int t B3(t - k) dt = k
            k_x, k_y = np.arange(cx.shape[1]), np.arange(cy.shape[1])
            sx0, sy0 = cx.sum(axis=1), cy.sum(axis=1)
            norm = float(np.sum(sx0 * sy0))
            origin = (float(np.sum((cx @ k_x) * sy0)) / norm, float(np.sum(sx0 * (cy @ k_y))) / norm)
        self.origin = np.array(origin, dtype=float)
        self.origin.setflags(write=False)
        self.x, self.y = _Axis(cx), _Axis(cy)
        self.moments = self._moment_table(cx, cy, MAX_MOMENT_ORDER)
        self.peak_density, self.slope, self.low_density = self._extremes()
        self._check_shape(self.low_density)

    def _moment_table(self, cx: np.ndarray, cy: np.ndarray, order: int) -> np.ndarray:
        """M[a, b] = int x^a y^b phi(x, y) dx dy (pixels, about the centre), a, b <= order.

        Exact for the spline: ``int t^a B3(t - k) dt = E[(k + Z)^a]``, Z with the B-spline
        density, by the binomial sum over Z's moments.
        """
        z = _bspline_moments(order)

        def factor(c: np.ndarray, origin: float) -> np.ndarray:
            # int ((t - origin) / o)^a B3(t - k) dt / o = E[(k - origin + Z)^a] / o^(a + 1)
            m = np.arange(c.shape[1]) - origin
            with np.errstate(over="ignore", invalid="ignore"):
                powers = m[:, None] ** np.arange(order + 1)[None, :]  # (n, order + 1)
                E = np.stack(
                    [sum(comb(a, i) * z[i] * powers[:, a - i] for i in range(0, a + 1, 2)) for a in range(order + 1)],
                    axis=1,
                )
            return (c @ E) / self.o ** (np.arange(order + 1) + 1.0)

        mx, my = factor(cx, self.origin[0]), factor(cy, self.origin[1])
        # each rank's x moments, kept for a one-row sensor's cut (SampledKernel.cut_moments)
        self.x_moments = mx
        self.x_moments.setflags(write=False)
        M = mx.T @ my  # (order + 1, order + 1): summed over the ranks
        M /= M[0, 0]
        M.setflags(write=False)
        return M

    def _check_shape(self, low: float) -> None:
        """Refuse an interpolant whose second moments are not positive definite: it has no
        spot size (``std``) and no camera can image it. A table too spiky for the cubic
        spline gives one (a PSF narrower than about a sample: the spline through it rings
        into negative lobes that cancel its spread; ``low`` the deepest, for the message)."""
        M = self.moments
        var = (float(M[2, 0]), float(M[0, 2]))
        if var[0] > 0 and var[1] > 0 and var[0] * var[1] - float(M[1, 1]) ** 2 > 0:
            return
        raise InvalidValueError(
            f"SampledKernel.psf is too spiky for its cubic B-spline interpolation: the spline through it "
            f"rings into negative lobes (down to {-low / self.peak_density:.1%} of its peak) that leave its "
            f"second moments (var_x {var[0]:.3g}, var_y {var[1]:.3g}, cov {float(M[1, 1]):.3g} pixels^2 about "
            f"its origin) not positive definite, so the kernel has no spot size. The table undersamples its "
            f"PSF (a spot narrower than about a sample, e.g. one bright sample among zeros): sample it finer "
            f"(a larger oversampling, 2 samples or more per FWHM) or smooth it (e.g. convolve it with a "
            f"Gaussian of one sample) before building the kernel",
            "SampledKernel.psf",
        )

    def _extremes(self) -> tuple[float, float, float]:
        """The density's max and min (on a grid of quarter samples, or coarser for a large
        table) and a bound on its slope per pixel (a B-spline's slope is at most its largest
        coefficient difference; its value at most its largest coefficient)."""

        def grid(axis: _Axis) -> np.ndarray:
            step = max(0.25, (axis.n + 3) / 1024.0)
            return np.arange(-2.0, axis.n + 1.0 + step / 2, step)

        X = self.x.evaluate(grid(self.x))  # (R, gx)
        Y = self.y.evaluate(grid(self.y))
        density = Y.T @ X
        peak, low = float(np.max(density)), float(np.min(density))
        cx = self.x.flat.reshape(self.x.R, -1)
        cy = self.y.flat.reshape(self.y.R, -1)
        slope_x = np.sum(np.max(np.abs(np.diff(cx, axis=1)), axis=1) * np.max(np.abs(cy), axis=1)) * self.o
        slope_y = np.sum(np.max(np.abs(cx), axis=1) * np.max(np.abs(np.diff(cy, axis=1)), axis=1)) * self.o
        return peak, float(max(slope_x, slope_y)), low


def _psf_table(value) -> np.ndarray:
    """``SampledKernel.psf`` as a read-only float copy: 2-D, finite, >= 0, not all zero."""
    owner = "SampledKernel.psf"
    if isinstance(value, (str, bytes)) or not is_real(value):
        raise InvalidInputError(f"{owner} must be a 2-D array of real numbers, got {value!r}", owner)
    psf = real_array(owner, value, finite=False)
    if psf.ndim != 2 or min(psf.shape) < 1:
        raise InvalidValueError(f"{owner} must be a non-empty 2-D array (h, w), got shape {psf.shape}", owner)
    if psf.size > MAX_PSF_SAMPLES:
        raise InvalidValueError(
            f"{owner} must have at most 2^22 = {MAX_PSF_SAMPLES} samples, got shape {psf.shape}", owner
        )
    for bad, what in ((~np.isfinite(psf), "finite"), (psf < 0, "non-negative")):
        if bad.any():
            r, c = np.argwhere(bad)[0]
            raise InvalidValueError(
                f"{owner} must be {what}: {int(bad.sum())} sample(s) are not, the first {psf[r, c]} "
                f"at [row {r}, column {c}]",
                owner,
            )
    top = float(psf.max())
    if not top > 0:
        raise InvalidValueError(f"{owner} must not be all zero (shape {psf.shape})", owner)
    if not np.isfinite(float(np.sum(psf / top))) or not np.isfinite(top * psf.size):
        raise InvalidValueError(f"{owner} overflows the float range when summed (max {top:g})", owner)
    psf = psf + 0.0
    psf.setflags(write=False)
    return psf


def _origin(value, shape: tuple[int, int]) -> np.ndarray | None:
    """``SampledKernel.origin``: None, or a finite (x, y) within the table's extent (samples)."""
    if value is None:
        return None
    owner = "SampledKernel.origin"
    if not is_real(value):
        raise InvalidInputError(f"{owner} must be None or a pair (x, y) of real numbers, got {value!r}", owner)
    c = real_array(owner, value, finite=False).reshape(-1)
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise InvalidValueError(f"{owner} must be None or a finite pair (x, y), got {value!r}", owner)
    h, w = shape
    if not (-0.5 <= c[0] <= w - 0.5 and -0.5 <= c[1] <= h - 0.5):
        raise InvalidValueError(
            f"{owner} must lie on the table (x in [-0.5, {w - 0.5}], y in [-0.5, {h - 0.5}] samples), got {c.tolist()}",
            owner,
        )
    c = c + 0.0
    c.setflags(write=False)
    return c


@dataclass(frozen=True, eq=False)
class SampledKernel(Kernel):
    """A measured or computed PSF: a table of samples on a sub-pixel grid, interpolated.

    The table's sample ``psf[i, j]`` sits at the pixel offset ``((j - ox) s_x / o,
    (i - oy) s_y / o)`` from the centre eta0 (``x`` = column, ``y`` = row; ``(ox, oy)`` the
    ``origin``, ``o`` the ``oversampling``, ``s`` the ``width``). Interpolation (documented,
    exact for what it computes)::

        T / sum(T) o^2 ~ sum_{r<R} s_r u_r v_r^T         truncated SVD: the smallest R whose
                                                         largest sample error <= rtol max T
        Psi(eta0 + (x, y)) = A sum_r X_r(ox + o x / s_x) Y_r(oy + o y / s_y)

    ``X_r``, ``Y_r`` the cubic B-splines (uniform knots at the samples) that interpolate
    ``s_r v_r`` and ``u_r`` with zero coefficients beyond the table, so the support is the
    table's extent plus 1.5 samples per side (a spot off it renders 0); ``A`` makes the
    integral of Psi equal ``flux``. A rank-R kernel renders as R separable profiles per
    axis; ``mode="integrated"`` integrates each 1-D factor over the unit pixel exactly (the
    spline's antiderivative). Its moments (eq. 15, :meth:`moment`), ``cov`` and ``std`` are
    the interpolant's, exactly.

    Spiky tables: a cubic spline through non-negative samples undershoots between them, by
    about 1 % of its peak or less for a well-sampled PSF (a Gaussian of 0.6 samples or wider:
    0.05 %; an Airy pattern at 2 samples per lambda/D: 0.9 %, at 4: 0.01 %), by 4-13 % for
    an undersampled one (a Gaussian of 0.4-0.5 samples, an Airy pattern at 1 sample per
    lambda/D: 10 %, one bright sample among zeros: 13 %): :attr:`undershoot`. The lobes render as they are (a
    camera's noise clips a frame at 0). A table whose interpolant's second moments are not
    positive definite (a spike on a small table: no spot size, no ``std``) is refused.

    Args:
        psf: (h, w) finite, non-negative samples, not all zero, at most 2^22; any scale
            (normalized internally); stored as a read-only copy.
        oversampling: samples per pixel, an integer in 1 .. 64.
        flux: the integral of Psi over the plane, counts per second (> 0); the default is
            that of the default GaussianKernel, ``2 pi 30000 15^2``.
        center: eta0, the rest position (pixels) where the table's ``origin`` lies.
        origin: the (x, y) = (column, row) position in sample units that sits at ``center``,
            on the table; None: the interpolant's centroid.
        rtol: the factorization's accuracy relative to the table's max, in (0, 1).
        width: the stretch (s_x, s_y) of the table (a scalar for both axes, in [1e-6, 1e6]):
            :meth:`scaled` sets it; 1 for a table at its native scale.

    Raises:
        InvalidInputError: a field of the wrong kind (its ``field`` names it,
            ``SampledKernel.psf`` ...).
        InvalidValueError: a field out of range, or a ``psf`` too spiky for the spline (its
            interpolant's second moments not positive definite; the message says what to do).

    SampledKernels compare by value (``psf`` elementwise) and are unhashable.
    """

    psf: object
    oversampling: int = 1
    flux: float = DEFAULT_FLUX
    center: object = (800.0, 0.0)
    origin: object = None
    rtol: float = 1e-3
    width: object = 1.0

    def __post_init__(self) -> None:
        psf = _psf_table(self.psf)
        o = integer("SampledKernel.oversampling", self.oversampling, 1, MAX_OVERSAMPLING)
        flux = number("SampledKernel.flux", self.flux, positive=True)
        center = _center(self.center, "SampledKernel.center")
        origin = _origin(self.origin, psf.shape)
        rtol = number("SampledKernel.rtol", self.rtol)
        if not 0.0 < rtol < 1.0:
            raise InvalidValueError(f"SampledKernel.rtol must be in (0, 1), got {self.rtol!r}", "SampledKernel.rtol")
        width = _pair(self.width, "SampledKernel.width", WIDTH_LIMITS)
        for name, value in (("psf", psf), ("oversampling", o), ("flux", flux), ("center", center),
                            ("origin", origin), ("rtol", rtol), ("width", width)):
            object.__setattr__(self, name, value)
        self._finish(_SplineTables(psf, o, rtol, origin))

    def _finish(self, tables: _SplineTables) -> None:
        """Set the derived attributes from the (shared) tables and this copy's flux and width."""
        sx, sy = float(self.width[0]), float(self.width[1])
        amplitude = self.flux / (sx * sy)  # the stretched density keeps its peak, integrates to s_x s_y
        if not math.isfinite(amplitude * tables.peak_density):
            raise InvalidValueError(f"SampledKernel.flux {self.flux:g} overflows the peak", "SampledKernel.flux")
        object.__setattr__(self, "_tables", tables)
        object.__setattr__(self, "_amplitude", amplitude)
        M = tables.moments
        cov = np.array([[M[2, 0] * sx * sx, M[1, 1] * sx * sy], [M[1, 1] * sx * sy, M[0, 2] * sy * sy]])
        cov.setflags(write=False)
        object.__setattr__(self, "cov", cov)

    @property
    def peak(self) -> float:
        """The maximum of Psi (counts/s), on a grid of a quarter sample (or finer than 1/1024 of the table)."""
        return self._amplitude * self._tables.peak_density

    @property
    def undershoot(self) -> float:
        """The interpolant's deepest negative lobe relative to its peak (0 when it is
        non-negative), on the grid :attr:`peak` is found on: about 0.01 or less for a
        well-sampled table, 0.04-0.13 for a spiky, undersampled one."""
        return max(0.0, -self._tables.low_density / self._tables.peak_density)

    @property
    def rank(self) -> int:
        """R, the number of separable terms the renderer sums."""
        return self._tables.rank

    @property
    def resolved_origin(self) -> np.ndarray:
        """The origin (x, y) in sample units: ``origin``, or the interpolant's centroid."""
        return self._tables.origin

    def __eq__(self, other) -> bool:
        if not isinstance(other, SampledKernel):
            return NotImplemented
        same_origin = (self.origin is None and other.origin is None) or (
            self.origin is not None and other.origin is not None and np.array_equal(self.origin, other.origin)
        )
        return (
            self.psf.shape == other.psf.shape
            and np.array_equal(self.psf, other.psf)
            and (self.oversampling, self.flux, self.rtol) == (other.oversampling, other.flux, other.rtol)
            and np.array_equal(self.center, other.center)
            and np.array_equal(self.width, other.width)
            and same_origin
        )

    __hash__ = None  # compared by value, and it holds arrays

    def central_point_moment(self, a: int, b: int = 0) -> float:
        """``int x^a y^b Psi / flux`` about the centre (pixels^(a + b)), the optical PSF's.

        Raises:
            InvalidInputError: an order is not an integer.
            ValueError: an order is negative or above ``MAX_MOMENT_ORDER``.
        """
        a, b = _order("a", a), _order("b", b)
        return float(self._tables.moments[a, b] * self.width[0] ** a * self.width[1] ** b)

    def cut_moments(self, dy: float, mode: str = "point") -> np.ndarray:
        """The normalized moments along x of the PSF's cut at the row offset ``dy`` from eta0.

        What a one-row sensor sees of a non-separable PSF: not the plane's marginal but the
        profile along its row, at ``y = eta0_y + dy`` (``"point"``), or integrated over the
        row's height ``y - eta0_y in [dy - 1/2, dy + 1/2]`` (``"integrated"``; the pixel box
        along x is :func:`row_central_moment`'s)::

            g(x)  = sum_r w_r X_r(ox + o x / s_x)        w_r = Y_r(oy + o dy / s_y)  (point)
            mu_a  = int x^a g / int g = s_x^a sum_r w_r m_ra / sum_r w_r m_r0

        ``m_ra`` the rank-r factor's exact x moments (the spline's, as :meth:`moment`'s).

        Args:
            dy: the row's offset from the centre, ``row - eta0_y`` (pixels).
            mode: ``"point"`` or ``"integrated"``.

        Returns:
            (MAX_MOMENT_ORDER + 1,) ``mu_a`` about the centre (pixels^a), ``mu_0 = 1``.

        Raises:
            InvalidInputError: ``dy`` is not a real number.
            InvalidValueError: ``dy`` is not finite, or the row sees no light of the kernel
                (its cut integrates to <= 0; ``field`` "row"); ValueError: a moment overflows.
        """
        dy = number("dy", dy)
        tab = self._tables
        st = tab.o / float(self.width[1])
        t0 = tab.origin[1] + dy * st
        if _mode(mode) == "point":
            w = tab.y.evaluate(np.array([t0]))[:, 0]
        else:
            S = tab.y.evaluate(np.array([t0 + 0.5 * st, t0 - 0.5 * st]), "integral")
            w = S[:, 0] - S[:, 1]
        with np.errstate(over="ignore", invalid="ignore"):
            g = w @ tab.x_moments  # (order + 1,)
            mu = (g / g[0]) * float(self.width[0]) ** np.arange(g.size) if g[0] > 0 else None
        if mu is None:
            raise InvalidValueError(
                f"row: the sensor row at dy = {dy:g} px from the kernel's centre sees no light of it (its cut "
                f"integrates to {float(g[0]):g}): its moments along the row are undefined", "row"
            )
        if not np.all(np.isfinite(mu)):
            raise ValueError(f"the moments of the kernel's cut at dy = {dy:g} px overflow the float range")
        mu.setflags(write=False)
        return mu

    def moment(self, p: int, q: int = 0, mode: str = "point") -> float:
        """Kernel moment m^Psi_pq (eq. 15) about the pixel origin, as ``mode`` samples it.

        Returns:
            ``sampled_moment(self, p, q, mode)``: the interpolant's exact moments, those of
            it convolved with the unit pixel box for ``"integrated"``.

        Raises:
            TypeError, ValueError: see :func:`sampled_moment`.
        """
        return sampled_moment(self, p, q, mode)

    def scaled(self, flux: float = 1.0, width=1.0) -> SampledKernel:
        """``f Psi(eta0 + (eta - eta0) / s)``: the table stretched by ``s``, brighter by ``f``.

        Cheap (no new factorization: the copy shares this kernel's tables).

        Args:
            flux: the brightness factor f (> 0): ``peak' = f peak``, ``flux' = f s_x s_y flux``.
            width: s, a scalar or a pair (s_x, s_y), each in [1e-6, 1e6] (with this
                kernel's own width, the product too).

        Returns:
            A SampledKernel with the same table, origin, centre and rtol, ``width`` times s
            and ``flux`` times ``f s_x s_y``.

        Raises:
            InvalidInputError: a factor is not a real number.
            InvalidValueError: a factor is not positive or out of range.
        """
        f, sx, sy = _scale_factors(flux, width, "SampledKernel.scaled")
        new_width = _pair((float(self.width[0]) * sx, float(self.width[1]) * sy), "SampledKernel.scaled: width",
                          WIDTH_LIMITS)
        new = object.__new__(SampledKernel)
        for name in ("psf", "oversampling", "center", "origin", "rtol"):
            object.__setattr__(new, name, getattr(self, name))
        new_flux = number("SampledKernel.scaled: flux", self.flux * f * sx * sy, positive=True)
        object.__setattr__(new, "flux", new_flux)
        object.__setattr__(new, "width", new_width)
        new._finish(self._tables)
        return new

    def intensity(self, eta) -> np.ndarray:
        """Psi at points ``eta`` (..., 2) = (eta_x, eta_y), counts/s (the point-sampled PSF).

        Raises:
            InvalidInputError: ``eta`` is not real numbers.
            InvalidValueError: ``eta`` is not (..., 2) or not finite.
        """
        e = real_array("eta", eta)
        if e.ndim < 1 or e.shape[-1] != 2:
            raise InvalidValueError(f"eta must have shape (..., 2), got {e.shape}", "eta")
        tab = self._tables
        tx = tab.origin[0] + (e[..., 0] - self.center[0]) * (tab.o / self.width[0])
        ty = tab.origin[1] + (e[..., 1] - self.center[1]) * (tab.o / self.width[1])
        X = tab.x.evaluate(tx.reshape(-1, 1))[..., 0]  # (n, R)
        Y = tab.y.evaluate(ty.reshape(-1, 1))[..., 0]
        return self._amplitude * np.sum(X * Y, axis=-1).reshape(e.shape[:-1])

    @classmethod
    def from_gaussian(cls, kernel: GaussianKernel, oversampling: int = 4, radius: float = 6.0,
                      rtol: float = 1e-3) -> SampledKernel:
        """A table of a Gaussian kernel: ``exp(-d^T Sigma^-1 d / 2)`` out to ``radius`` std per axis.

        Args:
            kernel: the GaussianKernel (its covariance, flux and centre are kept).
            oversampling: samples per pixel.
            radius: the table's half-extent in standard deviations per axis (in [1, 40]).
            rtol: as the field.

        Returns:
            The SampledKernel with ``origin`` at the table's middle sample.

        Raises:
            InvalidInputError: ``kernel`` not a GaussianKernel, or a number of the wrong kind.
            InvalidValueError: ``oversampling``, ``radius`` or ``rtol`` out of range, or a
                table of more than 2^22 samples.
        """
        if not isinstance(kernel, GaussianKernel):
            raise InvalidInputError(f"kernel must be a GaussianKernel, got {kernel!r}", "kernel")
        o = integer("SampledKernel.oversampling", oversampling, 1, MAX_OVERSAMPLING)
        radius = number("radius", radius, positive=True)
        if not 1.0 <= radius <= 40.0:
            raise InvalidValueError(f"radius must be in [1, 40] standard deviations, got {radius!r}", "radius")
        half = [int(math.ceil(radius * float(s) * o)) for s in kernel.std]
        if (2 * half[0] + 1) * (2 * half[1] + 1) > MAX_PSF_SAMPLES:
            raise InvalidValueError(
                f"the table of {2 * half[1] + 1} x {2 * half[0] + 1} samples is larger than 2^22: lower "
                f"oversampling ({o}) or radius ({radius:g})",
                "SampledKernel.psf",
            )
        dx = (np.arange(2 * half[0] + 1) - half[0]) / o
        dy = (np.arange(2 * half[1] + 1) - half[1]) / o
        P = kernel.cov_inv
        q = P[0, 0] * dx[None, :] ** 2 + 2.0 * P[0, 1] * dy[:, None] * dx[None, :] + P[1, 1] * dy[:, None] ** 2
        return cls(np.exp(-0.5 * q), oversampling=o, flux=kernel.flux, center=tuple(kernel.center.tolist()),
                   origin=(float(half[0]), float(half[1])), rtol=rtol)


def spline_operator(n: int, t, oversampling: int = 1, mode: str = "point") -> np.ndarray:
    """The linear map from a table axis's ``n`` samples to :class:`SampledKernel`'s interpolant.

    The renderer's own cubic B-spline through the samples (coefficients ``c = P^-1 T``, zero
    beyond the table), applied to the identity, so that ``spline(T)(t) = A @ T`` for any
    samples ``T``: what a fit of a table to frames (``calibrate_psf``) needs to use exactly the
    model the renderer renders. ``"integrated"``: the mean over the unit pixel centred at ``t``,
    ``(F(t + o/2) - F(t - o/2)) / o`` with the spline's antiderivative ``F`` and ``o`` the
    oversampling (samples per pixel).

    Args:
        n: the number of samples on the axis (>= 1).
        t: (..., P) points in sample units (0 is the first sample).
        oversampling: samples per pixel (>= 1).
        mode: ``"point"`` or ``"integrated"``.

    Returns:
        ``A`` (..., P, n).
    """
    n = integer("spline_operator: n", n, minimum=1)
    oversampling = integer("spline_operator: oversampling", oversampling, minimum=1)
    _mode(mode)
    t = real_array("spline_operator: t", t).astype(float)
    axis = _Axis(_interpolating_coefficients(np.eye(n)).T)  # row b: the coefficients of sample b alone
    if mode == "point":
        A = axis.evaluate(t, "value")
    else:
        h = 0.5 * oversampling
        A = (axis.evaluate(t + h, "integral") - axis.evaluate(t - h, "integral")) / oversampling
    return np.swapaxes(A, -1, -2)


def spline_integrals(n: int, oversampling: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``(i0, i1)`` (n,): the integral over the line (pixels) of each sample's cardinal spline
    (:func:`spline_operator` at one sample), and of its position in sample units: with
    ``int B3(t - k) dt = 1`` and ``int t B3(t - k) dt = k``, the flux and first moment of a
    table axis are ``i0 @ T`` and ``i1 @ T``."""
    n = integer("spline_integrals: n", n, minimum=1)
    oversampling = integer("spline_integrals: oversampling", oversampling, minimum=1)
    coef = _interpolating_coefficients(np.eye(n)).T
    return coef.sum(axis=1) / oversampling, coef @ np.arange(n, dtype=float) / oversampling
