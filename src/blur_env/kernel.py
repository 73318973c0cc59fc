"""Gaussian image kernel (paper eq. 3) and stray light (eq. 34).

Pixel (row r, column c) has coordinate ``eta = (eta_x, eta_y) = (c, r)``; an
image array is indexed ``[row, column]``, shape ``(H, W)``::

    Psi(eta)  = a exp(-1/2 (eta - eta0)^T Sigma^-1 (eta - eta0))     spot at rest, eta0 its centre
    Y_d(eta)  = d exp(-1/2 (eta - eta_d)^T Sigma_d^-1 (eta - eta_d))  stray light, counts per frame
"""

from __future__ import annotations

from dataclasses import dataclass
from math import comb

import numpy as np

from .validation import number

__all__ = ["GaussianKernel", "StrayLight", "covariance", "gaussian_central_moment"]


def covariance(sigma, owner: str = "sigma") -> np.ndarray:
    """A 2x2 covariance from a scalar sigma, a pair (sx, sy) or a 2x2 matrix."""
    try:
        s = np.array(sigma, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{owner} must be a number, a pair or a 2x2 matrix, got {sigma!r}") from exc
    if not np.all(np.isfinite(s)):
        raise ValueError(f"{owner} must be finite, got {s.tolist()}")
    if s.ndim == 0:
        if s <= 0:
            raise ValueError(f"{owner} must be > 0, got {float(s)}")
        cov = np.diag([float(s) ** 2, float(s) ** 2])
    elif s.shape == (2,):
        if np.any(s <= 0):
            raise ValueError(f"{owner} must be > 0 on both axes, got {s.tolist()}")
        cov = np.diag(s**2)
    elif s.shape == (2, 2):
        if not np.allclose(s, s.T, rtol=1e-12, atol=0.0):
            raise ValueError(f"{owner} covariance must be symmetric, got {s.tolist()}")
        cov = 0.5 * (s + s.T)
        if np.any(np.linalg.eigvalsh(cov) <= 0):
            raise ValueError(f"{owner} covariance must be positive definite, got {s.tolist()}")
    else:
        raise ValueError(
            f"{owner} must be a scalar, a pair (sx, sy) or a 2x2 covariance, got shape {s.shape}"
        )
    cov.setflags(write=False)
    return cov


def _center(value, owner: str) -> np.ndarray:
    try:
        c = np.array(value, dtype=float).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{owner} must be a pair (eta_x, eta_y), got {value!r}") from exc
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise ValueError(f"{owner} must be a finite pair (eta_x, eta_y), got {value!r}")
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
    """

    sigma: object = 15.0
    peak: float = 30000.0
    center: object = (800.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "cov", covariance(self.sigma, "GaussianKernel.sigma"))
        object.__setattr__(self, "peak", number("GaussianKernel.peak", self.peak, positive=True))
        object.__setattr__(self, "center", _center(self.center, "GaussianKernel.center"))

    def moment(self, p: int, q: int = 0) -> float:
        """Kernel moment m^Psi_pq (eq. 15) of the continuous Gaussian about the pixel origin."""
        return gaussian_raw_moment(self.center, self.cov, p, q)


@dataclass(frozen=True, eq=False)
class StrayLight(_Gaussian):
    """Stray light added to every frame, eq. 34.

    Args:
        peak: d, the peak in counts per frame.
        center: eta_d = (eta_x, eta_y); the paper puts it at eta_x = 0 on the spot's row.
        sigma: its size: a scalar, a pair or a 2x2 covariance Sigma_d.
    """

    peak: float = 50.0
    center: object = (0.0, 0.0)
    sigma: object = 100.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "cov", covariance(self.sigma, "StrayLight.sigma"))
        object.__setattr__(self, "peak", number("StrayLight.peak", self.peak, positive=True))
        object.__setattr__(self, "center", _center(self.center, "StrayLight.center"))

    def image(self, shape: tuple[int, int]) -> np.ndarray:
        """Y_d evaluated at the pixel centres of a sensor of ``shape`` (counts)."""
        H, W = shape
        dx = np.arange(W, dtype=float) - self.center[0]
        dy = np.arange(H, dtype=float) - self.center[1]
        P = self.cov_inv
        q = P[0, 0] * dx[None, :] ** 2 + 2 * P[0, 1] * dy[:, None] * dx[None, :]
        q = q + P[1, 1] * dy[:, None] ** 2
        return self.peak * np.exp(-0.5 * q)


def gaussian_central_moment(cov: np.ndarray, r: int, s: int) -> float:
    """E[X^r Y^s] of a zero-mean bivariate normal with covariance ``cov`` (Isserlis recursion)."""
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
    """E[(mx + X)^p (my + Y)^q] of a bivariate normal, by the binomial sums of eq. 14."""
    mx, my = float(mean[0]), float(mean[1])
    total = 0.0
    for r in range(p + 1):
        for s in range(q + 1):
            total += (
                comb(p, r)
                * comb(q, s)
                * mx ** (p - r)
                * my ** (q - s)
                * gaussian_central_moment(cov, r, s)
            )
    return total
