"""The project's one exception class for values of the wrong kind."""

from __future__ import annotations

__all__ = ["InvalidInputError"]


class InvalidInputError(ValueError, TypeError):
    """A value of the wrong kind (a string for a state, a complex image): raised as both
    ``ValueError`` and ``TypeError`` so that either ``except`` catches it."""
