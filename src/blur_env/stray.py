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

Light that changes while the camera runs is a :class:`Changing`: any of these static forms
but an array (a StrayLight, a tuple of them, a Ramp, a Ring) with a velocity that moves its
centre(s) and a gain profile -- :class:`Switching` (on and off), :class:`Linear` (brightening
or dimming), :class:`Table` (a gain per frame or step) -- over frames or fast steps::

    Y_d(eta, t) = g(t) * light(eta - v t)       frame j: Y_d(eta, j), or its mean over the
                                                exposure's fast steps (unit "step")

``Camera(stray_light=Changing(...))`` renders each frame's light (docs/config.md,
``[camera.stray_light_changing]``).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import ClassVar

import numpy as np

from .errors import InvalidInputError, InvalidValueError
from .kernel import StrayLight
from .validation import MAX_PIXELS, integer, is_real, number, real_array

__all__ = [
    "PATTERNS",
    "PROFILES",
    "Changing",
    "Linear",
    "Profile",
    "Ramp",
    "Ring",
    "StrayPattern",
    "Switching",
    "Table",
    "ramp",
    "ring",
]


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


def _fields_dict(value) -> dict:
    """``{"kind": value.kind, <field>: <value>, ...}`` of a pattern or profile (a dataclass),
    in its fields' order, tuples as lists: the plain form a config's TOML table holds."""
    out: dict = {"kind": value.kind}
    for f in dataclasses.fields(value):
        field = getattr(value, f.name)
        out[f.name] = list(field) if isinstance(field, tuple) else field
    return out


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
        return _fields_dict(self)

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


# time-varying stray light ------------------------------------------------------------------
#
# A light that changes while the camera runs: the static light at t = 0, a velocity that moves
# its centre(s) and a profile g(t) >= 0 that multiplies it. t counts frames (unit "frame") or
# fast steps (unit "step"); a frame of unit "step" sees the mean over its exposure's steps.

#: Elements of the (steps, H, W) stack one chunk of an exposure's mean renders at most
#: (2^22 float64: 32 MiB), so a large sensor's mean costs bounded memory.
_CHUNK_ELEMENTS = 2**22
#: A Gaussian whose centre lies farther than this many of its largest standard deviations
#: from every pixel centre is exactly 0 there (exp(-64^2 / 2) underflows): it is not rendered,
#: so that no offset is ever squared into an overflow (no warning, no NaN).
_FAR_SIGMAS = 64.0
_UNITS = ("frame", "step")


class Profile:
    """A time profile ``g(t) >= 0`` multiplying a :class:`Changing` light: :class:`Switching`,
    :class:`Linear` or :class:`Table`.

    A profile is a value (frozen, compared and hashed by its parameters); :meth:`to_dict`
    gives the plain dict a config holds and :meth:`from_dict` builds an equal one from it.
    ``t`` is in the light's unit (frames or fast steps).

    Attributes:
        kind: the profile's name in a config (``"switching"``, ``"linear"``, ``"table"``).
    """

    kind: ClassVar[str]

    def gain(self, t) -> np.ndarray:  # pragma: no cover - each profile has its own
        """``g(t)`` at the times ``t`` (an array or a scalar): a float array of ``t``'s shape."""
        raise NotImplementedError

    @property
    def max_gain(self) -> float:  # pragma: no cover - each profile has its own
        """The largest ``g(t)`` over all ``t`` (the count limits use it)."""
        raise NotImplementedError

    def to_dict(self) -> dict:
        """The profile as plain values, ``kind`` first: what a config's
        ``[camera.stray_light_changing.profile]`` table holds.

        Returns:
            ``{"kind": ..., <parameter>: <value>, ...}`` with every parameter (tuples as lists).
        """
        return _fields_dict(self)

    @staticmethod
    def from_dict(data: Mapping) -> Profile:
        """The profile a dict describes (the inverse of :meth:`to_dict`).

        Args:
            data: ``kind`` (a key of :data:`PROFILES`) and the profile's parameters; those
                with defaults may be left out.

        Returns:
            The :class:`Switching`, :class:`Linear` or :class:`Table`.

        Raises:
            InvalidInputError: ``data`` is not a mapping, or ``kind`` or a parameter is of
                the wrong kind.
            InvalidValueError: ``kind`` missing or unknown, a parameter unknown, missing or
                out of range; the error's ``field`` names the key or the parameter
                (``Switching.period``).
        """
        if not isinstance(data, Mapping):
            raise InvalidInputError(f"a stray-light profile must be a dict with a 'kind', got {data!r}", "profile")
        known = sorted(PROFILES)
        if "kind" not in data:
            raise InvalidValueError(f"kind is required, one of {known}", "kind")
        kind = data["kind"]
        if not isinstance(kind, str):
            raise InvalidInputError(f"kind must be one of {known}, got {kind!r}", "kind")
        if kind not in PROFILES:
            raise InvalidValueError(f"kind must be one of {known}, got {kind!r}", "kind")
        cls = PROFILES[kind]
        return cls(**_parameters(cls, data))


def _parameters(cls, data: Mapping) -> dict:
    """``data`` less ``kind`` as ``cls``'s keyword arguments: every key a parameter of
    ``cls``, every parameter without a default given (else an error naming the key)."""
    names = [f.name for f in dataclasses.fields(cls)]
    for key in data:
        if key != "kind" and key not in names:
            raise InvalidValueError(f"{key} is no parameter of a {cls.kind}; known: kind, {', '.join(names)}",
                                    str(key))
    missing = [f.name for f in dataclasses.fields(cls) if f.default is dataclasses.MISSING and f.name not in data]
    if missing:
        raise InvalidValueError(f"{missing[0]} is required for a {cls.kind}; missing {', '.join(missing)}", missing[0])
    return {k: v for k, v in data.items() if k != "kind"}


def _times(t) -> np.ndarray:
    """Profile times as a float array (ints of frames or steps, or floats)."""
    return np.asarray(t, dtype=float)


@dataclass(frozen=True)
class Switching(Profile):
    """A light that switches on and off: ``g(t) = 1`` for ``on`` units of every ``period``,
    else ``low``::

        g(t) = 1    if (t - phase) mod period < on
               low  otherwise

    Its mean over a whole period is ``(on + low (period - on)) / period`` (``on / period``
    for ``low = 0``).

    Args:
        period: the cycle's length, in the light's unit (> 0).
        on: how long of each cycle the light is on (0 <= on <= period; None: half the period).
        phase: the time of the first cycle's start (any finite number).
        low: the gain while off (>= 0; 0: dark).

    Raises:
        InvalidInputError: a parameter of the wrong kind.
        InvalidValueError: a period that is not positive and finite, an ``on`` outside
            ``[0, period]``, a non-finite phase, a negative or non-finite ``low``.
    """

    kind: ClassVar[str] = "switching"

    period: float
    on: float | None = None
    phase: float = 0.0
    low: float = 0.0

    def __post_init__(self) -> None:
        period = number("Switching.period", self.period, positive=True)
        on = period / 2 if self.on is None else number("Switching.on", self.on, nonnegative=True)
        if on > period:
            raise InvalidValueError(f"Switching.on must be at most Switching.period = {period!r}, got {self.on!r}",
                                    "Switching.on")
        object.__setattr__(self, "period", period)
        object.__setattr__(self, "on", on)
        object.__setattr__(self, "phase", number("Switching.phase", self.phase))
        object.__setattr__(self, "low", number("Switching.low", self.low, nonnegative=True))

    def gain(self, t) -> np.ndarray:
        """``g(t)``: 1 where ``(t - phase) mod period < on``, else ``low``.

        Args:
            t: times in the light's unit (a scalar or an array).

        Returns:
            A float array of ``t``'s shape.
        """
        lit = np.mod(_times(t) - self.phase, self.period) < self.on
        return np.where(lit, 1.0, self.low)

    @property
    def max_gain(self) -> float:
        """1 if the light is ever on, ``low`` if it is ever off: the larger."""
        values = ([1.0] if self.on > 0 else []) + ([self.low] if self.on < self.period else [])
        return max(values)


@dataclass(frozen=True)
class Linear(Profile):
    """A light that brightens or dims along a straight ramp::

        g(t) = low                                         t < start
               low + (high - low) (t - start) / duration   start <= t < start + duration
               high                                        t >= start + duration

    Args:
        duration: the ramp's length, in the light's unit (> 0).
        low: the gain before ``start`` (>= 0).
        high: the gain after ``start + duration`` (>= 0; below ``low`` for a dimming light).
        start: when the ramp begins (any finite number).

    Raises:
        InvalidInputError: a parameter of the wrong kind.
        InvalidValueError: a duration that is not positive and finite, a negative or
            non-finite level, a non-finite start.
    """

    kind: ClassVar[str] = "linear"

    duration: float
    low: float = 0.0
    high: float = 1.0
    start: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "duration", number("Linear.duration", self.duration, positive=True))
        object.__setattr__(self, "low", number("Linear.low", self.low, nonnegative=True))
        object.__setattr__(self, "high", number("Linear.high", self.high, nonnegative=True))
        object.__setattr__(self, "start", number("Linear.start", self.start))

    def gain(self, t) -> np.ndarray:
        """``g(t)``: the ramp of the class docstring.

        Args:
            t: times in the light's unit (a scalar or an array).

        Returns:
            A float array of ``t``'s shape.
        """
        s = np.clip((_times(t) - self.start) / self.duration, 0.0, 1.0)
        return self.low + (self.high - self.low) * s

    @property
    def max_gain(self) -> float:
        """``max(low, high)``."""
        return max(self.low, self.high)


@dataclass(frozen=True)
class Table(Profile):
    """A light whose gain is given per whole unit: ``g(t) = values[floor(t)]``, the first
    value before ``t = 0`` and the last held after the end (``floor(t)`` clipped to
    ``[0, len(values) - 1]``).

    Args:
        values: the gains ``g(0), g(1), ...`` (a non-empty sequence of finite numbers >= 0);
            stored as a tuple of floats.

    Raises:
        InvalidInputError: values that are not real numbers (a string, a bool, nesting).
        InvalidValueError: no values, a value that is negative or not finite (the message
            gives its index).
    """

    kind: ClassVar[str] = "table"

    values: tuple[float, ...]

    def __post_init__(self) -> None:
        name = "Table.values"
        if isinstance(self.values, (str, bytes, Mapping)):
            raise InvalidInputError(f"{name} must be a sequence of numbers, got {self.values!r}", name)
        v = real_array(name, self.values, finite=False)
        if v.ndim != 1:
            raise InvalidValueError(f"{name} must be a flat sequence of numbers, got shape {v.shape}", name)
        if v.size == 0:
            raise InvalidValueError(f"{name} must not be empty (a gain per unit from t = 0 on)", name)
        bad = ~np.isfinite(v) | (v < 0)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InvalidValueError(f"{name} must be finite and >= 0: {int(bad.sum())} are not, the first "
                                    f"{float(v[i])!r} at index {i}", name)
        object.__setattr__(self, "values", tuple(float(x) + 0.0 for x in v))

    def gain(self, t) -> np.ndarray:
        """``g(t) = values[clip(floor(t), 0, n - 1)]``.

        Args:
            t: times in the light's unit (a scalar or an array).

        Returns:
            A float array of ``t``'s shape.
        """
        i = np.clip(np.floor(_times(t)), 0, len(self.values) - 1).astype(np.int64)
        return np.asarray(self.values)[i]

    @property
    def max_gain(self) -> float:
        """The largest value."""
        return max(self.values)


#: The profiles by their config ``kind``.
PROFILES: Mapping[str, type[Profile]] = MappingProxyType({"switching": Switching, "linear": Linear, "table": Table})


def _static_light(value):
    """A :class:`Changing` light: a StrayLight, a Ramp or a Ring as given, a non-empty
    sequence of StrayLights as a tuple; anything else an error naming ``Changing.light``."""
    name = "Changing.light"
    if isinstance(value, Changing):
        raise InvalidInputError(f"{name} must be a static light, not a Changing (give one Changing both the "
                                f"velocity and the profile), got {value!r}", name)
    if isinstance(value, (StrayLight, Ramp, Ring)):
        return value
    if isinstance(value, (list, tuple)) and value and all(isinstance(v, StrayLight) for v in value):
        return tuple(value)
    if isinstance(value, (list, tuple)) and not value:
        raise InvalidValueError(f"{name} must not be an empty sequence, got {value!r}", name)
    if isinstance(value, (list, tuple)) and any(isinstance(v, StrayLight) for v in value):
        i = next(i for i, v in enumerate(value) if not isinstance(v, StrayLight))
        raise InvalidInputError(f"{name}[{i}] must be a StrayLight like the other elements, got {value[i]!r}",
                                f"{name}[{i}]")
    if isinstance(value, np.ndarray) or (isinstance(value, (list, tuple)) and is_real(value)):
        raise InvalidInputError(f"{name} cannot be an (H, W) array: an array has no centre to move; give a "
                                "StrayLight, a tuple of them, a Ramp or a Ring (or a static array to Camera)", name)
    raise InvalidInputError(f"{name} must be a StrayLight, a non-empty tuple of StrayLight, a Ramp or a Ring, "
                            f"got {value!r}", name)


def _gaussian_image(H: int, W: int, g: StrayLight, cx: float, cy: float) -> np.ndarray:
    """``g``'s image with its centre at (cx, cy): StrayLight.image's arithmetic, bit for bit,
    where the light reaches the sensor; exactly 0 where it is farther than _FAR_SIGMAS."""
    if _far(H, W, g, np.array([cx]), np.array([cy]))[0]:
        return np.zeros((H, W))
    dx = np.arange(W, dtype=float) - cx
    dy = np.arange(H, dtype=float) - cy
    P = g.cov_inv
    q = P[0, 0] * dx[None, :] ** 2 + 2 * P[0, 1] * dy[:, None] * dx[None, :]
    q = q + P[1, 1] * dy[:, None] ** 2
    with np.errstate(under="ignore"):
        return g.peak * np.exp(-0.5 * q)


def _far(H: int, W: int, g: StrayLight, cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
    """Whether the centres (cx, cy) lie more than _FAR_SIGMAS of ``g``'s largest standard
    deviation from every pixel centre (then every pixel's q >= 64^2: its image is exactly 0).
    A non-finite centre (a light run off to infinity) is far."""
    with np.errstate(invalid="ignore", over="ignore"):
        ex = np.maximum(np.maximum(-cx, cx - (W - 1)), 0.0)
        ey = np.maximum(np.maximum(-cy, cy - (H - 1)), 0.0)
        dist = np.hypot(ex, ey)
    return ~(dist <= _FAR_SIGMAS * math.sqrt(float(np.linalg.eigvalsh(g.cov)[-1])))


def _span(lo: float, hi: float, n: int) -> slice:
    """The pixel indices of ``0 .. n - 1`` within ``[lo, hi]`` (finite bounds), as a slice."""
    a = min(n, max(0, math.ceil(lo)))
    return slice(a, max(a, min(n, math.floor(hi) + 1)))


def _gaussian_mean(H: int, W: int, g: StrayLight, cx: np.ndarray, cy: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``sum_k w_k image(centre (cx_k, cy_k))``: the weighted sum of ``g``'s images at the
    centres, computed without a Python loop over the steps.

    A diagonal covariance separates: ``image_k[r, c] = peak ex_k[c] ey_k[r]`` with
    ``ex_k[c] = exp(-(c - cx_k)^2 / (2 sx^2))``, so the sum is one product
    ``peak * Ey^T diag(w) Ex`` of (steps, H) and (steps, W) factors. A correlated one is
    summed over (chunk, H, W) stacks of whole images, at most _CHUNK_ELEMENTS at a time.
    Only exact zeros are skipped: steps whose light is far off the sensor, and the pixels
    more than _FAR_SIGMAS marginal standard deviations from every centre along an axis
    (there ``q >= dx^2 / Sigma_xx > 64^2``).
    """
    keep = ~_far(H, W, g, cx, cy) & (w != 0)
    cx, cy, w = cx[keep], cy[keep], w[keep]
    out = np.zeros((H, W))
    if not len(w):
        return out
    reach = _FAR_SIGMAS * g.std
    cs = _span(cx.min() - reach[0], cx.max() + reach[0], W)
    rs = _span(cy.min() - reach[1], cy.max() + reach[1], H)
    P = g.cov_inv
    c = np.arange(W, dtype=float)[cs]
    r = np.arange(H, dtype=float)[rs]
    with np.errstate(under="ignore"):
        if g.is_diagonal:
            ex = np.exp(-0.5 * P[0, 0] * (c[None, :] - cx[:, None]) ** 2)
            ey = np.exp(-0.5 * P[1, 1] * (r[None, :] - cy[:, None]) ** 2)
            out[rs, cs] = g.peak * ((ey * w[:, None]).T @ ex)
            return out
        part = out[rs, cs]
        m = max(1, _CHUNK_ELEMENTS // max(1, part.size))
        for a in range(0, len(w), m):  # chunks of whole images: bounded memory on any sensor
            dx = c[None, None, :] - cx[a : a + m, None, None]
            dy = r[None, :, None] - cy[a : a + m, None, None]
            q = P[0, 0] * dx**2 + 2 * P[0, 1] * dy * dx + P[1, 1] * dy**2
            part += np.tensordot(w[a : a + m], np.exp(-0.5 * q), axes=1)
    out[rs, cs] = g.peak * part
    return out


def _ring_mean(H: int, W: int, ring_: Ring, cx: np.ndarray, cy: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``sum_k w_k`` of the ring's images at the centres (cx_k, cy_k), in (chunk, H, W)
    stacks of at most _CHUNK_ELEMENTS (a ring does not separate along the axes), over the
    pixels within ``radius + 64 width`` of a centre along both axes (0 beyond)."""
    reach = ring_.radius + _FAR_SIGMAS * ring_.width
    with np.errstate(invalid="ignore"):  # an infinite centre is far
        near = (np.abs(cx - np.clip(cx, 0, W - 1)) <= reach) & (np.abs(cy - np.clip(cy, 0, H - 1)) <= reach)
    keep = near & (w != 0)
    cx, cy, w = cx[keep], cy[keep], w[keep]
    out = np.zeros((H, W))
    if not len(w):
        return out
    cs = _span(cx.min() - reach, cx.max() + reach, W)
    rs = _span(cy.min() - reach, cy.max() + reach, H)
    c = np.arange(W, dtype=float)[cs]
    r = np.arange(H, dtype=float)[rs]
    part = out[rs, cs]
    m = max(1, _CHUNK_ELEMENTS // max(1, part.size))
    with np.errstate(over="ignore", under="ignore"):
        for a in range(0, len(w), m):
            dist = np.hypot(c[None, None, :] - cx[a : a + m, None, None], r[None, :, None] - cy[a : a + m, None, None])
            part += np.tensordot(w[a : a + m], np.exp(-0.5 * ((dist - ring_.radius) / ring_.width) ** 2), axes=1)
    out[rs, cs] = ring_.peak * part
    return out


def _light_dict(light) -> dict | list:
    """A Changing's light as a config table: ``kind`` first (``"gaussian"`` for a
    StrayLight, a pattern's kind), a list of tables for a tuple of StrayLights."""
    if isinstance(light, tuple):
        return [_light_dict(v) for v in light]
    if isinstance(light, StrayPattern):
        return light.to_dict()
    return {
        "kind": "gaussian",
        "peak": float(light.peak),
        "center": [float(v) for v in light.center],
        "sigma": np.asarray(light.sigma, dtype=float).tolist(),  # as given: a scalar, a pair or a 2x2
    }


def _light_from(data, name: str):
    """The light of a ``light`` table (or list of ``kind = "gaussian"`` tables)."""
    if isinstance(data, (list, tuple)):
        if not data:
            raise InvalidValueError(f"{name} must not be an empty list of lights", name)
        out = []
        for i, d in enumerate(data):
            light = _light_from(d, f"{name}[{i}]")
            if not isinstance(light, StrayLight):
                raise InvalidValueError(f"{name}[{i}].kind must be 'gaussian' in a list of lights, got "
                                        f"{d.get('kind')!r}", f"{name}[{i}].kind")
            out.append(light)
        return tuple(out)
    if not isinstance(data, Mapping):
        raise InvalidInputError(f"{name} must be a table with a 'kind' (or a list of them), got {data!r}", name)
    kinds = ["gaussian", *sorted(PATTERNS)]
    kind = data.get("kind")
    if "kind" not in data or not isinstance(kind, str) or kind not in kinds:
        what = "is required" if "kind" not in data else f"must be one of {kinds}, got {kind!r}"
        err = InvalidInputError if "kind" in data and not isinstance(kind, str) else InvalidValueError
        raise err(f"{name}.kind {what}" + (f", one of {kinds}" if "kind" not in data else ""), f"{name}.kind")
    try:
        if kind == "gaussian":
            return StrayLight(**_parameters(_GaussianKeys, data))
        return StrayPattern.from_dict(data)
    except InvalidValueError as exc:  # the field as the light's key path: Changing.light.peak
        key = exc.field.split(".")[-1] if exc.field else None
        raise type(exc)(exc.relabel(f"{name}.{key}") if key else f"{name}: {exc}",
                        f"{name}.{key}" if key else name) from None


@dataclass(frozen=True)
class _GaussianKeys:
    """The keys of a ``kind = "gaussian"`` light table (StrayLight's fields)."""

    kind: ClassVar[str] = "gaussian"
    peak: float = 50.0
    center: object = (0.0, 0.0)
    sigma: object = 100.0


@dataclass(frozen=True, eq=False)
class Changing:
    """Stray light whose centre moves and whose peak changes while the camera runs.

    At time ``t`` (in ``unit``: frames or fast steps) the light is the static ``light`` with
    every centre moved by ``velocity * t`` (each StrayLight's of a tuple, a Ring's), times the
    profile's gain, in counts per frame like
    :attr:`StrayLight.peak <blur_env.kernel.StrayLight>`::

        Y_d(eta, t) = g(t) * light(eta - v t)            (g = 1 without a profile)

    Frame ``j`` (exposed on fast steps ``k0 .. k0 + Ne - 1``) adds :meth:`frame_image`:

    - unit ``"frame"``: ``Y_d(eta, j)``, the light held constant over the frame's exposure;
    - unit ``"step"``: the mean ``(1 / Ne) sum_k Y_d(eta, k)`` over the exposure's steps (a
      light moving during the exposure is smeared along its path, the way the spot is).

    A light that moves off the sensor renders exactly 0 there (no warning, no NaN). Its
    value never exceeds :meth:`peak_bound` (a moving light's peak is its static peak; the
    profile's :attr:`~Profile.max_gain` scales it), which the camera's count limits use.
    With ``velocity = (0, 0)`` and no profile the light is its static light at every ``t``,
    bit for bit.

    Args:
        light: the light at ``t = 0``: a :class:`~blur_env.kernel.StrayLight`, a non-empty
            tuple (or list, stored as a tuple) of them, a :class:`Ramp` or a :class:`Ring`
            (not an array, not a Changing).
        velocity: ``(v_x, v_y)`` pixels per unit that the centre(s) move; a Ramp has no
            centre, so its velocity must be (0, 0).
        profile: the gain ``g(t) >= 0`` (:class:`Switching`, :class:`Linear`, :class:`Table`),
            None for a steady light.
        unit: ``"frame"`` (``t`` is the frame index ``j``) or ``"step"`` (``t`` is the fast step
            ``k``).

    Changings compare by value (their light's fields, velocity, profile and unit) and hash alike.

    Raises:
        InvalidInputError: a field of the wrong kind (an array or a Changing as ``light``, a
            profile that is no :class:`Profile`, a non-string unit).
        InvalidValueError: an empty light sequence, a velocity that is not a finite pair or
            that moves a Ramp, an unknown unit; the error's ``field`` names the field
            (``Changing.velocity``).
    """

    light: StrayLight | tuple[StrayLight, ...] | Ramp | Ring
    velocity: tuple[float, float] = (0.0, 0.0)
    profile: Profile | None = None
    unit: str = "frame"

    def __post_init__(self) -> None:
        object.__setattr__(self, "light", _static_light(self.light))
        if isinstance(self.velocity, (str, bytes)) or not is_real(self.velocity):
            raise InvalidInputError(f"Changing.velocity must be a pair (v_x, v_y) of real numbers, got "
                                    f"{self.velocity!r}", "Changing.velocity")
        v = real_array("Changing.velocity", self.velocity, finite=False).reshape(-1)
        if v.shape != (2,) or not np.all(np.isfinite(v)):
            raise InvalidValueError(f"Changing.velocity must be a finite pair (v_x, v_y) in pixels per "
                                    f"{self.unit if isinstance(self.unit, str) else 'unit'}, got {self.velocity!r}",
                                    "Changing.velocity")
        velocity = (float(v[0]) + 0.0, float(v[1]) + 0.0)
        if isinstance(self.light, Ramp) and velocity != (0.0, 0.0):
            raise InvalidValueError(f"Changing.velocity must be (0, 0) for a Ramp (a ramp has no centre to move), "
                                    f"got {self.velocity!r}", "Changing.velocity")
        object.__setattr__(self, "velocity", velocity)
        if self.profile is not None and not isinstance(self.profile, Profile):
            raise InvalidInputError(f"Changing.profile must be None or a profile (Switching, Linear, Table), got "
                                    f"{self.profile!r}", "Changing.profile")
        if not isinstance(self.unit, str):
            raise InvalidInputError(f"Changing.unit must be one of {list(_UNITS)}, got {self.unit!r}", "Changing.unit")
        if self.unit not in _UNITS:
            raise InvalidValueError(f"Changing.unit must be one of {list(_UNITS)}, got {self.unit!r}", "Changing.unit")

    # values ------------------------------------------------------------------------------
    def _key(self) -> tuple:
        lights = self.light if isinstance(self.light, tuple) else (self.light,)
        parts = tuple(
            ("gaussian", float(g.peak), tuple(g.cov.ravel().tolist()), tuple(g.center.tolist()))
            if isinstance(g, StrayLight) else g
            for g in lights
        )
        return isinstance(self.light, tuple), parts, self.velocity, self.profile, self.unit

    def __eq__(self, other) -> bool:
        if not isinstance(other, Changing):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    @property
    def moves(self) -> bool:
        """Whether the centre moves (a non-zero velocity)."""
        return self.velocity != (0.0, 0.0)

    def peak_bound(self) -> float:
        """The largest value any frame's light can have, in counts per frame: the profile's
        ``max_gain`` times the light's largest value anywhere its centre can go -- a
        StrayLight's ``peak``, the sum of a tuple's peaks, a Ring's ``peak``, a Ramp's
        ``max(low, high)``."""
        light = self.light
        if isinstance(light, tuple):
            top = math.fsum(g.peak for g in light)
        elif isinstance(light, Ramp):
            top = max(light.low, light.high)
        else:
            top = light.peak
        return top * (1.0 if self.profile is None else self.profile.max_gain)

    # images ------------------------------------------------------------------------------
    def image(self, shape: tuple[int, int], t: float) -> np.ndarray:
        """``Y_d(eta, t) = g(t) light(eta - v t)`` on a sensor of ``shape``: a fresh (H, W)
        float array of counts per frame (``t`` in the light's unit).

        Raises:
            InvalidInputError, ValueError: ``shape`` not a pair of positive integers of at
                most 2^26 pixels, ``t`` not a finite real number.
        """
        H, W = _shape("Changing.image", shape)
        t = number("Changing.image: t", t)
        img = self._at(H, W, self.velocity[0] * t, self.velocity[1] * t)
        if self.profile is not None:
            img *= float(self.profile.gain(t))
        return img

    def _at(self, H: int, W: int, sx: float, sy: float) -> np.ndarray:
        """The static light with its centre(s) moved by (sx, sy): a fresh (H, W) array."""
        light = self.light
        if isinstance(light, Ramp):
            return _ramp_image(H, W, light.low, light.high, light.axis)
        if isinstance(light, Ring):
            center = (light.center[0] + sx, light.center[1] + sy)
            if not (math.isfinite(center[0]) and math.isfinite(center[1])):
                return np.zeros((H, W))
            return _ring_image(H, W, center, light.radius, light.width, light.peak)
        lights = light if isinstance(light, tuple) else (light,)
        img = _gaussian_image(H, W, lights[0], lights[0].center[0] + sx, lights[0].center[1] + sy)
        for g in lights[1:]:  # the camera's order: the first image, then each added
            img += _gaussian_image(H, W, g, g.center[0] + sx, g.center[1] + sy)
        return img

    def frame_image(self, shape: tuple[int, int], frame: int, first_step: int, steps: int) -> np.ndarray:
        """Frame ``j``'s stray light: a fresh (H, W) float array of counts per frame.

        Unit ``"frame"``: ``image(shape, frame)``. Unit ``"step"``: the mean of
        ``image(shape, k)`` over ``k = first_step .. first_step + steps - 1``, computed
        without a Python loop over the steps: a still light's is ``mean_k g(k)`` times its
        image; a moving Gaussian of diagonal covariance separates along the axes into one
        matrix product (:func:`_gaussian_mean`); a correlated Gaussian or a Ring is summed
        over whole-image stacks of bounded size.

        Args:
            shape: the sensor (H, W).
            frame: the frame index j (>= 0).
            first_step: the first fast step of its exposure (>= 0).
            steps: the exposure's fast steps Ne (>= 1).

        Raises:
            InvalidInputError, ValueError: a shape as :meth:`image`; ``frame``,
                ``first_step`` or ``steps`` not an integer in range.
        """
        H, W = _shape("Changing.frame_image", shape)
        j = integer("Changing.frame_image: frame", frame, 0)
        k0 = integer("Changing.frame_image: first_step", first_step, 0)
        n = integer("Changing.frame_image: steps", steps, 1)
        if self.unit == "frame":
            return self.image((H, W), j)
        k = np.arange(n, dtype=float) + float(k0)
        g = np.ones(n) if self.profile is None else self.profile.gain(k)
        if not self.moves or isinstance(self.light, Ramp):
            return self._at(H, W, 0.0, 0.0) * (math.fsum(g.tolist()) / n)
        w = g / n
        light = self.light
        lights = light if isinstance(light, tuple) else (light,)
        with np.errstate(over="ignore"):  # a light run off to infinity: inf centres, rendered as 0
            sx, sy = self.velocity[0] * k, self.velocity[1] * k
            centres = [(s.center[0] + sx, s.center[1] + sy) for s in lights]
        if isinstance(light, Ring):
            return _ring_mean(H, W, light, *centres[0], w)
        out = _gaussian_mean(H, W, lights[0], *centres[0], w)
        for s, (cx, cy) in zip(lights[1:], centres[1:]):
            out += _gaussian_mean(H, W, s, cx, cy, w)
        return out

    # config form -------------------------------------------------------------------------
    def to_dict(self) -> dict:
        """The Changing as plain values: what a config's ``[camera.stray_light_changing]``
        holds (docs/config.md).

        Returns:
            ``{"light": <table or list of tables, kind first>, "velocity": [v_x, v_y],
            "profile": <the profile's to_dict> (left out when None), "unit": ...}``.
        """
        out: dict = {"light": _light_dict(self.light), "velocity": list(self.velocity)}
        if self.profile is not None:
            out["profile"] = self.profile.to_dict()
        out["unit"] = self.unit
        return out

    @staticmethod
    def from_dict(data: Mapping) -> Changing:
        """The Changing a dict describes (the inverse of :meth:`to_dict`).

        Args:
            data: ``light`` (required: a table with ``kind`` ``"gaussian"`` -- keys ``peak``,
                ``center``, ``sigma`` --, ``"ramp"`` or ``"ring"`` -- the pattern's keys --, or
                a list of ``"gaussian"`` tables), ``velocity``, ``profile`` (a table with its
                ``kind``) and ``unit``, the last three optional.

        Returns:
            The Changing.

        Raises:
            InvalidInputError: ``data`` is not a mapping, or a value is of the wrong kind.
            InvalidValueError: a key unknown or missing, a value out of range; the error's
                ``field`` names it as ``Changing.<key>`` (``Changing.light.peak``,
                ``Changing.profile.period``).
        """
        if not isinstance(data, Mapping):
            raise InvalidInputError(f"a Changing stray light must be a dict with a 'light', got {data!r}", "Changing")
        known = ("light", "velocity", "profile", "unit")
        for key in data:
            if key not in known:
                raise InvalidValueError(f"Changing.{key} is no field of a Changing; known: {', '.join(known)}",
                                        f"Changing.{key}")
        if "light" not in data:
            raise InvalidValueError("Changing.light is required", "Changing.light")
        fields = {k: v for k, v in data.items() if k != "light"}
        fields["light"] = _light_from(data["light"], "Changing.light")
        if "velocity" in fields and isinstance(fields["velocity"], list):
            fields["velocity"] = tuple(fields["velocity"])
        if "profile" in fields:
            try:
                fields["profile"] = Profile.from_dict(fields["profile"])
            except InvalidValueError as exc:
                key = exc.field.split(".")[-1] if exc.field and exc.field != "profile" else None
                path = f"Changing.profile.{key}" if key else "Changing.profile"
                raise type(exc)(exc.relabel(path), path) from None
        return Changing(**fields)
