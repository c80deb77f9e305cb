"""The error types every layer raises at its boundary, each with a stable wire code."""
from __future__ import annotations


class ClearanceError(Exception):
    """Base of every error this package raises on purpose.

    ``code`` is the stable identifier that travels in ``reply_err`` payloads.
    """

    code = "error"


class InvalidInput(ClearanceError, ValueError):
    """An argument or field had the wrong type, shape, or value."""

    code = "invalid_argument"


class UnknownObject(ClearanceError, KeyError):
    """A cloud, robot, or collision pair named in a request does not exist."""

    code = "not_found"

    def __str__(self) -> str:  # KeyError would repr() the message
        return str(self.args[0]) if self.args else ""
