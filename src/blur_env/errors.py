"""The project's one exception class for values of the wrong kind, and the rule it serves.

The rule, followed by every constructor and function of :mod:`blur_env`:

- a value of the wrong *kind* -- a string or bytes where a number is meant, a bool
  (``True`` is not the number 1 here), a complex number, ``None`` or a dict inside an
  array, a ragged nesting, a list where the options dict is meant, an object of the
  wrong class -- raises :class:`InvalidInputError`, a ``ValueError`` and a ``TypeError``
  at once, so that either ``except`` catches it;
- a value of the right kind but out of range -- negative, zero, NaN, inf, the wrong
  shape, or so large that a state, frame or reward would stop being finite -- raises
  ``ValueError``;
- every message names the field (``Camera.background``, ``options['state']``,
  ``action``) and the value given.
"""

from __future__ import annotations

__all__ = ["InvalidInputError"]


class InvalidInputError(ValueError, TypeError):
    """A value of the wrong kind (a string for a state, a complex image, a bool for a number):
    raised as both ``ValueError`` and ``TypeError`` so that either ``except`` catches it."""
