"""Errors a Client raises, all under ClientError (itself a ClearanceError).

They are the requester's errors of ``clearance.proto.errors`` (every process
that sends requests raises the same ones); ClientError is RequestError.
"""
from __future__ import annotations

from clearance.proto.errors import NoServer, ReplyMismatch, RequestTimeout, ServerError
from clearance.proto.errors import RequestError as ClientError

__all__ = ["ClientError", "NoServer", "ReplyMismatch", "RequestTimeout", "ServerError"]
