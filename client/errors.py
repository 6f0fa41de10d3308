"""Typed client errors carrying the server's gRPC status code name and message."""

from __future__ import annotations

import grpc


class PolicyError(Exception):
    """A failed call: `code` is a grpc.StatusCode name ('INVALID_ARGUMENT', ...), `message` one line."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message

    @property
    def status_code(self) -> grpc.StatusCode:
        return grpc.StatusCode[self.code]


class ServerUnavailable(PolicyError):
    """The server cannot be reached (down, restarting, shutting down) even after reconnecting."""

    def __init__(self, message: str, code: str = "UNAVAILABLE"):
        super().__init__(code, message)


_BY_VALUE = {c.value[0]: c for c in grpc.StatusCode}


def code_name(value: int) -> str:
    """Numeric gRPC status code (as in ActResponse.status.code) -> its name."""
    c = _BY_VALUE.get(int(value))
    return c.name if c is not None else "UNKNOWN"


def from_rpc_error(e: grpc.RpcError, target: str) -> PolicyError:
    """An RpcError of a call to `target` -> PolicyError / ServerUnavailable with one clean line."""
    code = e.code() if hasattr(e, "code") else grpc.StatusCode.UNKNOWN
    details = (e.details() if hasattr(e, "details") else None) or ""
    details = details.splitlines()[0] if details else code.name.lower()
    if code == grpc.StatusCode.UNAVAILABLE:
        return ServerUnavailable(f"cannot reach policy server {target}: {details}")
    return PolicyError(code.name, details)
