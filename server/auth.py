"""Bearer-token authentication for the gRPC server.

Every RPC must carry `authorization: Bearer <token>` metadata, except the standard health
service, which stays open for load-balancer and Kubernetes probes. A service can have tokens of its
own (the AdminService: a robot's token cannot change models); the others share the general ones. Rejected calls end with
UNAUTHENTICATED before reaching the servicer. Tokens are compared in constant time. Send tokens
only over TLS outside loopback: metadata is plain text on an insecure channel.
"""

from __future__ import annotations

import hmac
from collections.abc import Awaitable, Callable
from pathlib import Path

import grpc

OPEN_PREFIXES = ("/grpc.health.v1.Health/",)


class TokenFileError(ValueError):
    """An unusable --auth-token-file; str() is one line."""


def read_tokens(path: str | Path) -> list[str]:
    """One token per line (several allow rotation); blank lines and '#' comments ignored."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TokenFileError(f"{p}: no such token file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise TokenFileError(f"{p}: cannot read token file ({type(e).__name__})") from None
    tokens = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    if not tokens:
        raise TokenFileError(f"{p}: token file holds no token")
    bad = [t for t in tokens if any(c.isspace() for c in t)]
    if bad:
        raise TokenFileError(f"{p}: a token must not contain whitespace")
    return tokens


class BearerTokenInterceptor(grpc.aio.ServerInterceptor):
    def __init__(self, tokens: list[str], per_service: dict[str, list[str]] | None = None):
        """tokens: for every service not in per_service ([]: those are open); per_service: full service
        name ("flowpolicy.v1.AdminService") -> the only tokens that service accepts."""
        if not tokens and not per_service:
            raise ValueError("BearerTokenInterceptor needs at least one token")
        self._tokens = [t.encode() for t in tokens]
        self._per_service = {k: [t.encode() for t in v] for k, v in (per_service or {}).items()}

    def _tokens_for(self, method: str) -> list[bytes]:
        service = method.split("/")[1] if method.count("/") >= 2 else ""
        return self._per_service.get(service, self._tokens)

    def _authorized(self, metadata, tokens: list[bytes]) -> bool:
        for key, value in metadata or ():
            if key != "authorization":
                continue
            value = value.decode() if isinstance(value, bytes) else value
            scheme, _, token = value.partition(" ")
            if scheme.lower() != "bearer":
                return False
            given = token.strip().encode()
            # Check every token (no early exit) so timing does not reveal which one matched.
            ok = False
            for t in tokens:
                ok |= hmac.compare_digest(given, t)
            return ok
        return False

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(details)
        if handler is None or details.method.startswith(OPEN_PREFIXES):
            return handler
        tokens = self._tokens_for(details.method)
        if not tokens or self._authorized(details.invocation_metadata, tokens):
            return handler
        return _deny_like(handler)


def _deny_like(handler: grpc.RpcMethodHandler) -> grpc.RpcMethodHandler:
    """A handler of the same streaming kind as `handler` that aborts UNAUTHENTICATED."""
    msg = "missing or invalid bearer token (metadata 'authorization: Bearer <token>')"

    async def deny(request_or_iterator, context: grpc.aio.ServicerContext):
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, msg)

    async def deny_stream(request_or_iterator, context: grpc.aio.ServicerContext):
        await context.abort(grpc.StatusCode.UNAUTHENTICATED, msg)
        yield  # pragma: no cover - makes this an async generator, as response-streaming handlers are

    kw = dict(request_deserializer=handler.request_deserializer, response_serializer=handler.response_serializer)
    if handler.request_streaming and handler.response_streaming:
        return grpc.stream_stream_rpc_method_handler(deny_stream, **kw)
    if handler.request_streaming:
        return grpc.stream_unary_rpc_method_handler(deny, **kw)
    if handler.response_streaming:
        return grpc.unary_stream_rpc_method_handler(deny_stream, **kw)
    return grpc.unary_unary_rpc_method_handler(deny, **kw)
