"""The gRPC connection of the blocking and asyncio clients: channel options, credentials, PEM files."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, Protocol, TypeVar

import grpc

from flowpolicy.v1 import policy_pb2_grpc as pb_grpc

CHANNEL_OPTIONS = [
    ("grpc.keepalive_time_ms", 20_000),     # notice a dead server on an idle stream
    ("grpc.keepalive_timeout_ms", 10_000),
    ("grpc.max_receive_message_length", 64 << 20),
    # One subchannel per resolved address (e.g. dns:///fp-serve.<ns>.svc.cluster.local:50051 behind a
    # headless Service: one per pod) and streams spread over them; pick_first would pin all to one.
    ("grpc.lb_policy_name", "round_robin"),
]


@dataclass(frozen=True)
class Credentials:
    token: str | None = None
    root_certificates: bytes | None = None
    client_cert: bytes | None = None
    client_key: bytes | None = None
    tls: bool | None = None  # None: TLS when any certificate is given

    @property
    def secure(self) -> bool:
        return bool(self.tls) if self.tls is not None else bool(self.root_certificates or self.client_cert)

    def channel_credentials(self) -> grpc.ChannelCredentials:
        return grpc.ssl_channel_credentials(self.root_certificates, self.client_key, self.client_cert)

    def metadata(self) -> tuple[tuple[str, str], ...]:
        return (("authorization", f"Bearer {self.token}"),) if self.token else ()


def read_pem(value: bytes | str | None) -> bytes | None:
    """PEM bytes, or a path to a PEM file -> bytes."""
    if value is None or isinstance(value, bytes):
        return value
    with open(value, "rb") as f:
        return f.read()


class GrpcClientBase:
    """Target, credentials, channel and stub of a gRPC client; `channels` is grpc or grpc.aio."""

    channels = grpc

    def __init__(self, target: str, token: str | None = None, root_certificates: bytes | str | None = None,
                 timeout_s: float = 5.0, *, tls: bool | None = None, client_cert: bytes | str | None = None,
                 client_key: bytes | str | None = None, max_reconnects: int = 5, backoff_base_s: float = 0.1,
                 backoff_max_s: float = 2.0):
        self.target = target
        self.timeout_s = timeout_s
        self.max_reconnects = max_reconnects
        self.backoff = (backoff_base_s, backoff_max_s)
        self.creds = Credentials(token, read_pem(root_certificates), read_pem(client_cert), read_pem(client_key), tls)
        self.metadata = self.creds.metadata()
        self._channel = (self.channels.secure_channel(target, self.creds.channel_credentials(), CHANNEL_OPTIONS)
                         if self.creds.secure else self.channels.insecure_channel(target, CHANNEL_OPTIONS))
        self._stub = pb_grpc.PolicyServiceStub(self._channel)


class Cancellable(Protocol):
    def cancel(self) -> object: ...


S = TypeVar("S", bound=Cancellable)


class StreamSlot(Generic[S]):
    """The one Act stream of a gRPC session: opened on first use, cancelled when dropped.
    Each new stream starts a new observation history on the server."""

    def __init__(self, open_stream: Callable[[], S]):
        self._open_stream = open_stream
        self.stream: S | None = None
        self.opened = 0

    def get(self) -> S:
        if self.stream is None:
            self.stream = self._open_stream()
            self.opened += 1
        return self.stream

    def drop(self) -> None:
        if self.stream is not None:
            self.stream.cancel()
            self.stream = None

    @property
    def reconnects(self) -> int:
        """Streams opened after the first one."""
        return max(0, self.opened - 1)
