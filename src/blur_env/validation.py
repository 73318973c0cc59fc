"""Checks of arguments, shared by every constructor: one wording, one behaviour.

The rule (see :mod:`blur_env.errors`): a value of the wrong *kind* (a string or bytes for
a number, a bool, a complex number, ``None`` in an array, a ragged nesting) raises
:class:`~blur_env.errors.InvalidInputError`, both a ``ValueError`` and a ``TypeError``; a
value of the right kind that is out of range (negative, zero, NaN, inf, too large, the
wrong shape) raises :class:`~blur_env.errors.InvalidValueError`, a ``ValueError``. Every
message names the field and the value, and every error carries the field as its ``field``
attribute (the ``name`` the helper was given).

A model that is legal but cannot work as meant (an output matrix ``C = 0``: the spot never
moves; ``B = 0``: the actions do nothing; an unstable plant) is not refused but warned
about, with one category, :class:`ModelWarning`, so that a user can filter it.
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import math
import numbers
import warnings
from collections.abc import Callable, Iterator

import numpy as np

from .errors import InvalidInputError, InvalidValueError

__all__ = [
    "MAX_PIXELS",
    "ModelWarning",
    "check_fields",
    "count_rule",
    "flag",
    "integer",
    "is_real",
    "model_context",
    "number",
    "real_array",
    "real_rule",
    "warn_model",
]

MAX_PIXELS = 2**26  # H W of a sensor or stray-light image: a float64 frame of 512 MiB


class ModelWarning(RuntimeWarning):
    """A model that is legal but useless as given: ``Plant.C = 0`` (the spot never moves),
    ``Plant.B = 0`` (the actions never move the mirror), an unstable ``Plant.A`` (an
    uncontrolled episode and the estimators' covariances grow without bound).

    One category for all of them, so that a user who means it can say so once::

        warnings.simplefilter("ignore", ModelWarning)

    The message names the field and the value, as errors do, and the warning carries the
    field as its :attr:`field` attribute, as errors do (:mod:`blur_env.errors`).

    Args:
        message: what is useless and why, starting with the field.
        field: the field the message names (``"Plant.A"``; ``"plant.axis[1].A"`` where the
            model was read from a config), or None.

    Attributes:
        field: as given.
    """

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


# (prefixes, relabels) of the models being read (a config file, a recording): per thread
# and task, unlike warnings.catch_warnings, so concurrent loads do not see each other's. A
# relabel maps a field of a model's class ("Plant.A") to the name its reader knows it by
# (a key path, "plant.axis[1].A"), or to None where the field is not one it renames.
_Relabel = Callable[[str], str | None]
_CONTEXT: contextvars.ContextVar[tuple[tuple[str, ...], tuple[_Relabel, ...]]] = contextvars.ContextVar(
    "blur_env_model_context", default=((), ())
)


@contextlib.contextmanager
def model_context(prefix: str, relabel: Callable[[str], str | None] | None = None) -> Iterator[None]:
    """Within the block, :func:`warn_model` names where the model comes from, as errors do.

    A reader of files (a config, a recording) wraps the construction of the model's parts:
    a :class:`ModelWarning` then reads ``paper.toml: plant.C is zero, ...`` rather than
    ``Plant.C is zero, ...``. Blocks nest (a recording's model is a config): the outer
    prefix comes first, the inner relabel applies first.

    Args:
        prefix: what the message starts with (a file name, a key path).
        relabel: maps a warning's field (``"Plant.A"``) to the name the reader knows it by
            (``"plant.axis[1].A"``), or to None to keep it: the same mapping the reader
            applies to its errors' fields (:attr:`blur_env.errors.InvalidValueError.field`).
            None (the default): the fields keep their names.
    """
    prefixes, outer = _CONTEXT.get()
    inner = () if relabel is None else (relabel,)
    token = _CONTEXT.set(((*prefixes, prefix), (*inner, *outer)))
    try:
        yield
    finally:
        _CONTEXT.reset(token)


def warn_model(field: str, problem: str, stacklevel: int = 2) -> None:
    """Issue a :class:`ModelWarning` about ``field``: the message is the field (relabelled by
    the enclosing :func:`model_context` blocks, if any) followed by ``problem``, prefixed
    by the blocks' prefixes; the warning's :attr:`~ModelWarning.field` is the relabelled
    field.

    Args:
        field: the field that is useless, as its class names it (``"Plant.C"``).
        problem: what is wrong and why, naming the value, as the message continues after
            the field (``"is zero, got C=[[0.0]]: ..."``).
        stacklevel: as :func:`warnings.warn`, counted from the caller of this function
            (2: the caller's caller, the code that built the model).
    """
    prefixes, relabels = _CONTEXT.get()
    for relabel in relabels:
        field = relabel(field) or field
    message = ": ".join((*prefixes, f"{field} {problem}"))
    warnings.warn(ModelWarning(message, field), stacklevel=stacklevel + 1)


def is_real(value) -> bool:
    """Whether ``value`` is a real number or a (nested) array of them.

    Real numbers are ints and floats of Python or numpy (and other ``numbers.Real``);
    bools, complex numbers, strings, bytes, ``None`` and other objects are not, at any
    depth of a list or tuple (``numpy`` would silently read ``[0.5, True]`` as
    ``[0.5, 1.0]`` and ``"1.5"`` as ``1.5``).
    """
    if isinstance(value, (bool, np.bool_, str, bytes)):
        return False
    if isinstance(value, numbers.Real):
        return True
    if isinstance(value, (list, tuple)):
        return all(is_real(v) for v in value)
    if isinstance(value, np.ndarray) and value.dtype.kind == "O":
        return all(is_real(v) for v in value.flat)
    try:  # other array-likes (0-d and n-d arrays, memoryviews) by their dtype
        return np.asarray(value).dtype.kind in "iuf"
    except Exception:  # anything numpy cannot read is not a real array
        return False


def number(
    name: str, value, *, positive: bool = False, nonnegative: bool = False, limit: float | None = None
) -> float:
    """``value`` as a finite float.

    Args:
        name: the field, as the message names it and as the error's ``field``.
        value: a real scalar (int or float of Python or numpy; not a bool, string or array).
        positive: require ``> 0``.
        nonnegative: require ``>= 0``.
        limit: require ``|value| <= limit``.

    Returns:
        The float.

    Raises:
        InvalidInputError: ``value`` is not a real scalar.
        InvalidValueError: it is NaN, infinite or out of range.
    """
    if isinstance(value, (list, tuple)) or not is_real(value) or np.ndim(value) != 0:
        raise InvalidInputError(f"{name} must be a real number, got {value!r}", name)
    try:
        v = float(value)
    except OverflowError:  # an int beyond the float range
        v = math.inf
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{name} must be a real number, got {value!r}", name) from exc
    if not math.isfinite(v):
        raise InvalidValueError(f"{name} must be finite, got {value!r}", name)
    v += 0.0  # -0.0 is 0.0: numpy's samplers reject a scale of -0.0
    if positive and not v > 0:
        raise InvalidValueError(f"{name} must be > 0 and finite, got {value!r}", name)
    if nonnegative and v < 0:
        raise InvalidValueError(f"{name} must be >= 0 and finite, got {value!r}", name)
    if limit is not None and abs(v) > limit:
        what = f"<= {limit:g}" if positive or nonnegative else f"at most {limit:g} in magnitude"
        raise InvalidValueError(f"{name} must be {what}, got {value!r}", name)
    return v


def integer(name: str, value, minimum: int | None = None, maximum: int | None = None) -> int:
    """``value`` as an int.

    Args:
        name: the field, as the message names it and as the error's ``field``.
        value: an integer of Python or numpy (not a bool, not a float however integral).
        minimum: require ``>= minimum``.
        maximum: require ``<= maximum``.

    Returns:
        The int.

    Raises:
        InvalidInputError: ``value`` is not an integer (a float, a bool, a string).
        InvalidValueError: it is below ``minimum`` or above ``maximum``.
    """
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise InvalidInputError(f"{name} must be an integer, got {value!r}", name)
    if minimum is not None and value < minimum:
        raise InvalidValueError(f"{name} must be >= {minimum}, got {value}", name)
    if maximum is not None and value > maximum:
        raise InvalidValueError(f"{name} must be <= {maximum}, got {value}", name)
    return int(value)


def check_fields(owner: object, rules: dict[str, Callable[[str, object], object]]) -> None:
    """Check and normalize every field of a frozen dataclass ``owner`` in place.

    Args:
        owner: the dataclass instance (its ``__post_init__`` calls this).
        rules: a rule per field, ``(name, value) -> value``, that raises naming ``name``
            (``"Class.field"``): :func:`count_rule`, :func:`real_rule` or the caller's own.

    Raises:
        KeyError: a field without a rule (a bug of the caller, not of its user).
        InvalidInputError: a field of the wrong kind (raised by its rule).
        InvalidValueError: a field out of range (raised by its rule).
    """
    cls = type(owner).__name__
    for f in dataclasses.fields(owner):
        object.__setattr__(owner, f.name, rules[f.name](f"{cls}.{f.name}", getattr(owner, f.name)))


def count_rule(low: int = 1, high: int | None = None) -> Callable[[str, object], int]:
    """A rule for :func:`check_fields`: an integer in ``[low, high]`` (:func:`integer`)."""
    return lambda name, v: integer(name, v, low, high)


def real_rule(*, positive: bool = False, low: float | None = None, high: float | None = None,
              above: float | None = None, below: float | None = None) -> Callable[[str, object], float]:
    """A rule for :func:`check_fields`: a finite real (:func:`number`), positive (``> 0``)
    if asked, ``>= low``, ``<= high``, ``> above`` and ``< below`` where given.

    Returns:
        ``rule(name, value) -> float``, raising :class:`~blur_env.errors.InvalidInputError`
        for a value that is no real number and :class:`~blur_env.errors.InvalidValueError`
        (naming ``name``) for one out of range.
    """

    def rule(name: str, v) -> float:
        x = number(name, v, positive=positive)
        for bound, bad, what in ((low, low is not None and x < low, ">="), (high, high is not None and x > high, "<="),
                                 (above, above is not None and not x > above, ">"),
                                 (below, below is not None and not x < below, "<")):
            if bad:
                raise InvalidValueError(f"{name} must be {what} {bound:g}, got {v!r}", name)
        return x

    return rule


def flag(name: str, value) -> bool:
    """``value`` as a bool: only ``True`` or ``False`` (numpy's too), not 0, 1 or a string
    (``"false"`` would be true).

    Args:
        name: the field, as the message names it and as the error's ``field``.
        value: the switch.

    Returns:
        The bool.

    Raises:
        InvalidInputError: ``value`` is not a bool.
    """
    if not isinstance(value, (bool, np.bool_)):
        raise InvalidInputError(f"{name} must be True or False, got {value!r}", name)
    return bool(value)


def real_array(name: str, value, *, finite: bool = True) -> np.ndarray:
    """``value`` as a new float array (never a view of the caller's).

    Args:
        name: the field, as the message names it and as the error's ``field``.
        value: a real number or a (nested) array of them.
        finite: refuse NaN and infinite elements.

    Returns:
        The float64 array, of ``value``'s shape.

    Raises:
        InvalidInputError: ``value`` holds something that is not a real number (a bool,
            a complex number, a string, ``None``) or is ragged.
        InvalidValueError: ``finite`` and an element is NaN or infinite.
    """
    if not is_real(value):
        raise InvalidInputError(f"{name} must hold real numbers only, got {value!r}", name)
    try:
        arr = np.array(value, dtype=float)
    except OverflowError:  # ints beyond the float range
        raise InvalidValueError(f"{name} must be finite, got {value!r}", name) from None
    except (TypeError, ValueError) as exc:  # ragged nesting
        raise InvalidInputError(f"{name} must be a regular array of real numbers, got {value!r}", name) from exc
    if finite and not np.all(np.isfinite(arr)):
        raise InvalidValueError(f"{name} must be finite, got {value!r}", name)
    return arr
