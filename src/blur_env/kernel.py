"""Gaussian image kernel (paper eq. 3), stray light (eq. 34) and the kernel's moments (eq. 15).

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

import numbers
from dataclasses import dataclass
from math import comb

import numpy as np

from .errors import InvalidInputError, InvalidValueError
from .validation import is_real, number, real_array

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
    "MAX_MOMENT_ORDER",
    "SAMPLING_MODES",
    "StrayLight",
    "covariance",
    "gaussian_central_moment",
    "gaussian_raw_moment",
    "sampled_central_moment",
    "sampled_moment",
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
class GaussianKernel(_Gaussian):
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

    def moment(self, p: int, q: int = 0, mode: str = "point") -> float:
        """Kernel moment m^Psi_pq (eq. 15) about the pixel origin, as ``mode`` samples it.

        Returns:
            ``sampled_moment(self, p, q, mode)``: the Gaussian's raw moment for ``"point"``,
            that of the Gaussian convolved with the unit pixel box for ``"integrated"``.

        Raises:
            TypeError, ValueError: see :func:`sampled_moment`.
        """
        return sampled_moment(self, p, q, mode)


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


def _kernel(kernel) -> GaussianKernel:
    if not isinstance(kernel, GaussianKernel):
        raise TypeError(f"kernel must be a GaussianKernel, got {kernel!r}")
    return kernel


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


def sampled_central_moment(kernel: GaussianKernel, r: int, s: int = 0, mode: str = "point") -> float:
    """Central moment of order (r, s) of the kernel as the camera samples it (eq. 15 about eta0).

    ``"point"`` (pixel centres): ``E[X^r Y^s]`` with ``(X, Y) ~ N(0, Sigma)``, the Gaussian's
    own central moments. ``"integrated"`` (each pixel integrates the light over its unit
    square): the kernel convolved with the pixel box, exactly::

        E[(X + U)^r (Y + V)^s] = sum_a sum_b C(r,a) C(s,b) E[X^a Y^b] E[U^(r-a)] E[V^(s-b)]

    ``U, V`` independent and uniform on ``[-1/2, 1/2]``: the variance is ``Sigma_xx + 1/12``,
    the fourth moment ``3 Sigma_xx^2 + Sigma_xx / 2 + 1/80``. The formula holds for any
    covariance, not only the diagonal one that ``Camera(mode="integrated")`` renders.

    Args:
        kernel: the Gaussian kernel (its covariance; the centre and peak do not enter).
        r: the order along ``eta_x``.
        s: the order along ``eta_y``.
        mode: ``"point"`` or ``"integrated"``, as ``Camera.mode``.

    Returns:
        The moment in pixels^(r + s): 1 for ``r = s = 0``, 0 when ``r + s`` is odd.

    Raises:
        TypeError: ``kernel`` is not a GaussianKernel, or an order is not an integer
            (:class:`~blur_env.errors.InvalidInputError`).
        ValueError: an order is negative or above ``MAX_MOMENT_ORDER`` (also ``r + s``),
            ``mode`` is unknown, or the moment overflows the float range.
    """
    cov = _kernel(kernel).cov
    r, s = _order("r", r), _order("s", s)
    _total(r, s, "r + s")
    what = f"the kernel's central moment of order (r, s) = ({r}, {s})"
    if _mode(mode) == "point":
        with np.errstate(over="ignore", invalid="ignore"):
            return _finite_moment(gaussian_central_moment(cov, r, s), what)
    total = 0.0
    for a in range(r + 1):
        ua = uniform_moment(r - a)
        if ua == 0.0:
            continue
        for b in range(s + 1):
            vb = uniform_moment(s - b)
            if vb:
                with np.errstate(over="ignore", invalid="ignore"):
                    total += comb(r, a) * comb(s, b) * gaussian_central_moment(cov, a, b) * ua * vb
    return _finite_moment(total, what)


def sampled_moment(kernel: GaussianKernel, p: int, q: int = 0, mode: str = "point") -> float:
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


def _shifted(mean, central, p: int, q: int) -> float:
    """E[(mx + X)^p (my + Y)^q] from the central moments ``central(r, s)`` (binomial sums)."""
    mx, my = float(mean[0]), float(mean[1])
    total = 0.0
    for r in range(p + 1):
        for s in range(q + 1):
            total += comb(p, r) * comb(q, s) * mx ** (p - r) * my ** (q - s) * central(r, s)
    return total
