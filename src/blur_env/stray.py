"""Stray-light patterns that are not one Gaussian (eq. 34 generalized).

Two forms of the same patterns, in counts per frame, the unit of
:attr:`StrayLight.peak <blur_env.kernel.StrayLight>`:

- :class:`Ramp` and :class:`Ring`, value objects: frozen, compared and hashed by their
  parameters, with :meth:`~StrayPattern.image` building the ``(H, W)`` array for a sensor on
  demand and :meth:`~StrayPattern.to_dict` / :meth:`StrayPattern.from_dict` giving the
  plain dict a config's ``[camera.stray_light_pattern]`` holds (docs/config.md). Like a
  :class:`~blur_env.kernel.StrayLight`, a pattern knows no sensor: the camera it is given
  to renders it on its own shape.
- :func:`ramp` and :func:`ring`, functions that return the array for a given shape at once
  (``Ramp(low, high).image(shape)`` is ``ramp(shape, low, high)``, bit for bit).

Pixel (row r, column c) has coordinate ``eta = (eta_x, eta_y) = (c, r)``, the convention of
:mod:`blur_env.kernel`::

    ramp:  Y_d(eta) = low + (high - low) t / (n - 1)                  t the pixel index along axis
    ring:  Y_d(eta) = d exp(-1/2 ((|eta - eta_c| - R) / w)^2)          R radius, w width, d peak

Two or more Gaussian blobs need no pattern: ``Camera(stray_light=[StrayLight(...), ...])``
adds their images.
"""

from __future__ import annotations

import dataclasses
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import ClassVar

import numpy as np

from .errors import InvalidInputError, InvalidValueError
from .validation import MAX_PIXELS, number, real_array

__all__ = ["PATTERNS", "Ramp", "Ring", "StrayPattern", "ramp", "ring"]


def _shape(owner: str, shape) -> tuple[int, int]:
    """``shape`` as a pair (H, W) of positive integers, or an error naming ``owner``."""
    name = f"{owner}: shape"
    try:
        H, W = shape
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a pair (H, W), got {shape!r}", name) from exc
    if not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in (H, W)):
        raise InvalidInputError(f"{name} must be a pair of integers (H, W), got {shape!r}", name)
    if H < 1 or W < 1:
        raise InvalidValueError(f"{name} must be a non-empty sensor (H, W >= 1), got {shape!r}", name)
    if H * W > MAX_PIXELS:
        raise InvalidValueError(f"{name} must have at most 2^26 = {MAX_PIXELS} pixels, got {shape!r}", name)
    return int(H), int(W)


def _axis(name: str, axis) -> int:
    """A ramp's axis: the int 0 or 1."""
    what = f"{name} must be 0 (rows, eta_y) or 1 (columns, eta_x), got {axis!r}"
    if isinstance(axis, bool) or not isinstance(axis, numbers.Integral):
        raise InvalidInputError(what, name)
    if axis not in (0, 1):
        raise InvalidValueError(what, name)
    return int(axis)


def _pair(name: str, value) -> tuple[float, float]:
    """A ring's centre: a finite pair (eta_x, eta_y) of floats (-0.0 read as 0.0)."""
    c = real_array(name, value, finite=False).reshape(-1)
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise InvalidValueError(f"{name} must be a finite pair (eta_x, eta_y), got {value!r}", name)
    return float(c[0]) + 0.0, float(c[1]) + 0.0


def _ramp_image(H: int, W: int, low: float, high: float, axis: int) -> np.ndarray:
    n = (H, W)[axis]
    t = np.arange(n, dtype=float) / (n - 1) if n > 1 else np.zeros(1)
    profile = low + (high - low) * t
    line = profile[:, None] if axis == 0 else profile[None, :]
    return np.broadcast_to(line, (H, W)).astype(float)  # a fresh, writable copy


def _ring_image(H: int, W: int, center: tuple[float, float], radius: float, width: float,
                peak: float) -> np.ndarray:
    dx = np.arange(W, dtype=float) - center[0]
    dy = np.arange(H, dtype=float) - center[1]
    dist = np.hypot(dx[None, :], dy[:, None])
    with np.errstate(over="ignore", under="ignore"):  # a pixel far off the crest is exactly 0
        return peak * np.exp(-0.5 * ((dist - radius) / width) ** 2)


def ramp(shape: tuple[int, int], low: float, high: float, axis: int = 1) -> np.ndarray:
    """A linear ramp across the sensor, in counts per frame.

    ``Y_d[r, c] = low + (high - low) * t / (n - 1)`` with ``t`` the pixel index along
    ``axis`` (``t = c`` for ``axis=1``, ``t = r`` for ``axis=0``) and ``n = shape[axis]``:
    ``low`` at the first pixel centre, ``high`` at the last, constant across the other axis.
    With a single pixel along ``axis`` (``n = 1``) the ramp is ``low`` everywhere.

    Args:
        shape: sensor (H, W) in pixels.
        low: counts per frame at the first pixel along ``axis`` (>= 0).
        high: counts per frame at the last pixel along ``axis`` (>= 0; below ``low`` for a
            falling ramp).
        axis: 1 along eta_x (columns: the row sensor's direction), 0 along eta_y (rows).

    Returns:
        (H, W) float array.

    Raises:
        InvalidInputError: an argument of the wrong kind (a string, a bool, a float axis).
        ValueError: an empty or too large shape (at most 2^26 pixels), a negative or
            non-finite level, an axis other than 0 or 1.
    """
    H, W = _shape("ramp", shape)
    lo = number("ramp: low", low, nonnegative=True)
    hi = number("ramp: high", high, nonnegative=True)
    return _ramp_image(H, W, lo, hi, _axis("ramp: axis", axis))


def ring(shape: tuple[int, int], center, radius: float, width: float, peak: float) -> np.ndarray:
    """A Gaussian ring (a halo, a ghost reflection), in counts per frame.

    ``Y_d(eta) = peak * exp(-1/2 ((|eta - center| - radius) / width)^2)``, evaluated at the
    pixel centres ``eta = (c, r)``. On a row sensor (H = 1) through the ring's centre it is
    two bumps at ``eta_x = center_x -+ radius``; ``radius = 0`` is a round Gaussian blob.

    Args:
        shape: sensor (H, W) in pixels.
        center: (eta_x, eta_y) of the ring's centre in pixel coordinates (may lie off the sensor).
        radius: R, the ring's radius in pixels (>= 0).
        width: w, the Gaussian standard deviation of the ring's cross-section in pixels (> 0).
        peak: d, the counts per frame on the ring's crest (> 0).

    Returns:
        (H, W) float array.

    Raises:
        InvalidInputError: an argument of the wrong kind (a string, a bool, a complex number).
        ValueError: an empty or too large shape (at most 2^26 pixels), a non-finite centre,
            a negative radius, a width or peak that is not positive and finite.
    """
    H, W = _shape("ring", shape)
    c = _pair("ring: center", center)
    R = number("ring: radius", radius, nonnegative=True)
    w = number("ring: width", width, positive=True)
    d = number("ring: peak", peak, positive=True)
    return _ring_image(H, W, c, R, w, d)


class StrayPattern:
    """A stray-light pattern by its parameters: :class:`Ramp` or :class:`Ring`.

    A pattern is a value: two built from equal parameters are equal (and hash alike), and
    the dict of :meth:`to_dict` builds an equal one with :meth:`from_dict`. It holds no
    array: :meth:`image` renders it on a sensor's shape when asked, the same bits each time.

    Attributes:
        kind: the pattern's name in a config (``"ramp"``, ``"ring"``), a class attribute.
    """

    kind: ClassVar[str]

    def image(self, shape: tuple[int, int]) -> np.ndarray:  # pragma: no cover - each pattern has its own
        """The pattern on a sensor of ``shape`` (H, W): a fresh (H, W) float array of counts
        per frame."""
        raise NotImplementedError

    def to_dict(self) -> dict:
        """The pattern as plain values, ``kind`` first: what a config's
        ``[camera.stray_light_pattern]`` table holds (floats, ints and lists of floats).

        Returns:
            ``{"kind": ..., <parameter>: <value>, ...}`` with every parameter, in the
            class's order.
        """
        out: dict = {"kind": self.kind}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]  (every pattern is a dataclass)
            value = getattr(self, f.name)
            out[f.name] = list(value) if isinstance(value, tuple) else value
        return out

    @staticmethod
    def from_dict(data: Mapping) -> StrayPattern:
        """The pattern a dict describes (the inverse of :meth:`to_dict`).

        Args:
            data: ``kind`` (a key of :data:`PATTERNS`) and the pattern's parameters; those
                with defaults (a ramp's ``axis``) may be left out.

        Returns:
            The :class:`Ramp` or :class:`Ring`.

        Raises:
            InvalidInputError: ``data`` is not a mapping, or ``kind`` or a parameter is of
                the wrong kind.
            InvalidValueError: ``kind`` missing or unknown, a parameter unknown, missing or
                out of range; the error's ``field`` names the key (``kind``, ``radius``) or
                the parameter (``Ramp.low``).
        """
        if not isinstance(data, Mapping):
            raise InvalidInputError(f"a stray-light pattern must be a dict with a 'kind', got {data!r}")
        cls = _pattern_class(data.get("kind"), "kind" in data)
        names = [f.name for f in dataclasses.fields(cls)]
        for key in data:
            if key != "kind" and key not in names:
                raise InvalidValueError(
                    f"{key} is no parameter of a {cls.kind}; known: kind, {', '.join(names)}", str(key)
                )
        missing = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING and f.name not in data]
        if missing:
            raise InvalidValueError(f"{missing[0]} is required for a {cls.kind}; missing {', '.join(missing)}",
                                    missing[0])
        return cls(**{k: v for k, v in data.items() if k != "kind"})


def _pattern_class(kind, given: bool) -> type[StrayPattern]:
    """The class of a pattern's ``kind``, or an error with the field ``kind``."""
    known = sorted(PATTERNS)
    if not given:
        raise InvalidValueError(f"kind is required, one of {known}", "kind")
    if not isinstance(kind, str):
        raise InvalidInputError(f"kind must be one of {known}, got {kind!r}", "kind")
    if kind not in PATTERNS:
        raise InvalidValueError(f"kind must be one of {known}, got {kind!r}", "kind")
    return PATTERNS[kind]


@dataclass(frozen=True)
class Ramp(StrayPattern):
    """A linear ramp across the sensor (:func:`ramp`), as a value.

    Args:
        low: counts per frame at the first pixel along ``axis`` (>= 0).
        high: counts per frame at the last pixel along ``axis`` (>= 0; below ``low`` for a
            falling ramp).
        axis: 1 along eta_x (columns: the row sensor's direction), 0 along eta_y (rows).

    Raises:
        InvalidInputError: a parameter of the wrong kind (a string, a bool, a float axis).
        InvalidValueError: a negative or non-finite level, an axis other than 0 or 1.
    """

    kind: ClassVar[str] = "ramp"

    low: float
    high: float
    axis: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "low", number("Ramp.low", self.low, nonnegative=True))
        object.__setattr__(self, "high", number("Ramp.high", self.high, nonnegative=True))
        object.__setattr__(self, "axis", _axis("Ramp.axis", self.axis))

    def image(self, shape: tuple[int, int]) -> np.ndarray:
        """The ramp on a sensor of ``shape`` (H, W): ``ramp(shape, low, high, axis)``.

        Raises:
            InvalidInputError, ValueError: ``shape`` not a pair of positive integers of at
                most 2^26 pixels.
        """
        H, W = _shape("Ramp.image", shape)
        return _ramp_image(H, W, self.low, self.high, self.axis)


@dataclass(frozen=True)
class Ring(StrayPattern):
    """A Gaussian ring (:func:`ring`: a halo, a ghost reflection), as a value.

    Args:
        center: (eta_x, eta_y) of the ring's centre in pixel coordinates (may lie off any
            sensor); stored as a pair of floats.
        radius: R, the ring's radius in pixels (>= 0).
        width: w, the Gaussian standard deviation of the ring's cross-section in pixels (> 0).
        peak: d, the counts per frame on the ring's crest (> 0).

    Raises:
        InvalidInputError: a parameter of the wrong kind (a string, a bool, a complex number).
        InvalidValueError: a centre that is not a finite pair, a negative radius, a width or
            peak that is not positive and finite.
    """

    kind: ClassVar[str] = "ring"

    center: tuple[float, float]
    radius: float
    width: float
    peak: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "center", _pair("Ring.center", self.center))
        object.__setattr__(self, "radius", number("Ring.radius", self.radius, nonnegative=True))
        object.__setattr__(self, "width", number("Ring.width", self.width, positive=True))
        object.__setattr__(self, "peak", number("Ring.peak", self.peak, positive=True))

    def image(self, shape: tuple[int, int]) -> np.ndarray:
        """The ring on a sensor of ``shape`` (H, W): ``ring(shape, center, radius, width, peak)``.

        Raises:
            InvalidInputError, ValueError: ``shape`` not a pair of positive integers of at
                most 2^26 pixels.
        """
        H, W = _shape("Ring.image", shape)
        return _ring_image(H, W, self.center, self.radius, self.width, self.peak)


#: The patterns by their config ``kind``.
PATTERNS: Mapping[str, type[StrayPattern]] = MappingProxyType({"ramp": Ramp, "ring": Ring})
