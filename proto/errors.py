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


class DecodeError(InvalidInput):
    """A payload could not be decoded (not msgpack / JSON, or not a map)."""

    code = "decode_error"


class PayloadTooLarge(InvalidInput):
    """A request payload exceeded the server's configured limit."""

    code = "payload_too_large"


class Unsupported(ClearanceError):
    """The request is well formed but this server cannot do it (e.g. a method not built in)."""

    code = "unimplemented"


class Busy(ClearanceError):
    """The server's queue for this kind of request is full; retry later."""

    code = "busy"


class StoreError(ClearanceError):
    """The durable cloud store could not be written; the change was not applied."""

    code = "store_error"


class InternalError(ClearanceError):
    """An unexpected failure inside the server (a bug); the server keeps serving."""

    code = "internal"


class TransportError(ClearanceError):
    """A Zenoh session could not be opened: a bad or taken endpoint, a bad config file,
    nothing to connect to, or a session the other side refused (authentication).
    ``str()`` names the flag and the endpoint and says what is wrong, in words."""

    code = "transport"


class RequestError(ClearanceError):
    """Base of what a requester (``proto.rpc``, the Client) raises about one request."""

    code = "client"


class ServerError(RequestError):
    """The server answered with an error reply.

    code : the stable wire code (see CODES), e.g. "invalid_argument",
        "not_found", "decode_error"; message : its text.
    """

    def __init__(self, code: str, message: str) -> None:
        super().__init__(f"[{code}] {message}")
        self.code = code
        self.message = message


class RequestTimeout(RequestError):
    """A server is there but did not answer within the timeout."""

    code = "timeout"


class ReplyMismatch(RequestError):
    """A reply that is not tied to the request it came back for: its echoed ``request_id``,
    ``state_stamp_s`` or ``inputs_sha256`` differs from the request's, or is missing (a server
    that does not echo: older than the client). ``str()`` says which field and both values."""

    code = "reply_mismatch"


class NoServer(RequestError):
    """No server answered: not running, wrong key (scene name / version), or denied by access control."""

    code = "no_server"


#: Every wire code this package emits, for documentation and client-side mapping.
CODES = {
    cls.code: cls
    for cls in (ClearanceError, InvalidInput, UnknownObject, DecodeError, PayloadTooLarge, Unsupported, Busy, StoreError, InternalError)
}
