"""The project's exception classes for bad values, and the rule they serve.

The rule, followed by every constructor and function of :mod:`blur_env`:

- a value of the wrong *kind* -- a string or bytes where a number is meant, a bool
  (``True`` is not the number 1 here), a complex number, ``None`` or a dict inside an
  array, a ragged nesting, a list where the options dict is meant, an object of the
  wrong class -- raises :class:`InvalidInputError`, a ``ValueError`` and a ``TypeError``
  at once, so that either ``except`` catches it;
- a value of the right kind but out of range -- negative, zero, NaN, inf, the wrong
  shape, or so large that a state, frame or reward would stop being finite -- raises
  ``ValueError`` (:class:`InvalidValueError` where the field is known);
- every message names the field (``Camera.background``, ``options['state']``,
  ``action``) and the value given.

Both classes carry the field they are about as :attr:`InvalidValueError.field`, so that a
caller that knows where the value came from (a config file's key path, a recording's
field) can say so from the attribute rather than by reading the message::

    try:
        GaussianKernel(sigma=-3.0)
    except InvalidValueError as exc:
        exc.field                       # 'GaussianKernel.sigma'
        exc.relabel("camera.kernel.sigma")  # 'camera.kernel.sigma must be > 0, got -3.0'
"""

from __future__ import annotations

__all__ = ["InvalidInputError", "InvalidValueError", "field_of"]


class InvalidValueError(ValueError):
    """A bad value of a known field: a ``ValueError`` with the field as an attribute.

    Args:
        message: what is wrong, naming the field and the value; by the project's wording
            it starts with the field (``"Timing.tf must be > 0, got 0.0"``).
        field: the field's name as the message spells it (``"Timing.tf"``,
            ``"Camera.stray_light[1].sigma"``, ``"max_frames"``), or None where no one
            field is to blame.

    Attributes:
        field: as given.
    """

    def __init__(self, message: str, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field

    def relabel(self, field: str) -> str:
        """The message with ``field`` in place of :attr:`field` where the message starts
        with it (``"camera.kernel.sigma must be > 0, got -3.0"``), else ``field`` prefixed
        (``"camera: a pixel's expected counts ..."``).

        Args:
            field: the name the reader knows the field by (a key path).

        Returns:
            The message for that reader.
        """
        message = str(self)
        if self.field and message.startswith(self.field):
            return field + message[len(self.field):]
        return f"{field}: {message}"


class InvalidInputError(InvalidValueError, TypeError):
    """A value of the wrong kind (a string for a state, a complex image, a bool for a number):
    raised as both ``ValueError`` and ``TypeError`` so that either ``except`` catches it. Its
    :attr:`~InvalidValueError.field` names the field, as the message does."""


def field_of(exc: BaseException) -> str | None:
    """The field an error is about: its ``field`` attribute, None where it has none (an
    error of numpy or of the standard library, or one raised without naming a field)."""
    field = getattr(exc, "field", None)
    return field if isinstance(field, str) else None
