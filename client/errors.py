"""Errors a Client raises, all under ClientError (itself a ClearanceError)."""
from __future__ import annotations

from clearance.proto.errors import ClearanceError


class ClientError(ClearanceError):
    """Base of everything the client raises about a request."""

    code = "client"


class ServerError(ClientError):
    """The server answered with an error reply.

    code : the stable wire code (see clearance.proto.errors.CODES), e.g.
        "invalid_argument", "not_found", "decode_error"; message : its text.
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"[{code}] {message}")
        self.code = code
        self.message = message


class RequestTimeout(ClientError):
    """A server is there but did not answer within the timeout."""

    code = "timeout"


class NoServer(ClientError):
    """No server answered: not running, wrong key (scene name / version), or denied by access control."""

    code = "no_server"
