"""Typed serving errors: each carries a status name a client receives and one clear line.

The engine, codec and batcher raise these; the transports (gRPC servicer, zenoh) answer them in
their own encoding. `code` is the name of a google.rpc status code ("INVALID_ARGUMENT"): the same
names gRPC's StatusCode and the flowpolicy.v1 Status message use, so no transport type leaks into
the engine. Anything else escaping a request is a server bug: it is logged with its traceback on
the server and the client sees INTERNAL with a short message, never the trace.
"""

from __future__ import annotations

MAX_ECHO_CHARS = 128  # a client-supplied string quoted in an error is cut to this many characters


def clip(text: str, limit: int = MAX_ECHO_CHARS) -> str:
    """`text` as an error message may quote it: at most `limit` characters, '...' marking a cut."""
    return text if len(text) <= limit else text[:limit] + "..."


class ServingError(Exception):
    """A request-level failure with a status name and a one-line message."""

    code: str = "INTERNAL"

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message

    def __str__(self) -> str:
        return self.message


class InvalidArgument(ServingError):
    """A malformed request; the message names the field and the expected value."""

    code = "INVALID_ARGUMENT"

    def __init__(self, field: str, expected: str, got: str | None = None):
        msg = f"{field}: expected {expected}" + (f", got {got}" if got is not None else "")
        super().__init__(msg)
        self.field = field
        self.expected = expected
        self.got = got


class NotFound(ServingError):
    code = "NOT_FOUND"


class ResourceExhausted(ServingError):
    code = "RESOURCE_EXHAUSTED"


class DeadlineExceeded(ServingError):
    code = "DEADLINE_EXCEEDED"


class Unavailable(ServingError):
    code = "UNAVAILABLE"


class Cancelled(ServingError):
    code = "CANCELLED"


class InternalError(ServingError):
    code = "INTERNAL"
