"""Checks of scalar arguments, shared by every constructor: one wording, one behaviour.

Each raises :class:`~blur_env.errors.InvalidInputError` (a ValueError and a TypeError)
for a value of the wrong kind and ``ValueError`` for one out of range, naming the field.
"""

from __future__ import annotations

import math
import numbers

from .errors import InvalidInputError

__all__ = ["number", "integer"]


def number(name: str, value, *, positive: bool = False, nonnegative: bool = False) -> float:
    """``value`` as a finite float; ``> 0`` with ``positive``, ``>= 0`` with ``nonnegative``."""
    if isinstance(value, bool):
        raise InvalidInputError(f"{name} must be a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a number, got {value!r}") from exc
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {value!r}")
    if positive and not v > 0:
        raise ValueError(f"{name} must be > 0 and finite, got {value!r}")
    if nonnegative and v < 0:
        raise ValueError(f"{name} must be >= 0 and finite, got {value!r}")
    return v


def integer(name: str, value, minimum: int | None = None) -> int:
    """``value`` as an int (any integral type, not bool), at least ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise InvalidInputError(f"{name} must be an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)
