"""What the sync and asyncio clients share: channels, requests, responses, backoff."""

from __future__ import annotations

import json
import random
import time
import uuid
from dataclasses import dataclass

import grpc
import numpy as np

from flowpolicy.client.errors import PolicyError, code_name
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1.spec import ModelSpec

FLOAT32_LE = np.dtype("<f4")
# Retry a request on a new stream for these in-stream codes: both are refused before the server
# touches the stream's history (UNAVAILABLE: that server is draining; RESOURCE_EXHAUSTED: queue full).
RETRY_CODES = {"UNAVAILABLE", "RESOURCE_EXHAUSTED"}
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


@dataclass(frozen=True)
class Timings:
    """Server-side timings of the last act() plus the client-measured round trip, in ms."""

    queue_wait_ms: float
    compute_ms: float
    server_ms: float
    batch_size: int
    round_trip_ms: float


def encode(array, field: str, dims: int) -> pb.Tensor:
    a = np.ascontiguousarray(array, dtype=FLOAT32_LE)
    if a.ndim != dims:
        raise PolicyError("INVALID_ARGUMENT", f"{field}: expected a {dims}-D array, got shape {a.shape}")
    return pb.Tensor(shape=list(a.shape), dtype=pb.DTYPE_FLOAT32, data=a.tobytes())


def decode(t: pb.Tensor) -> np.ndarray:
    """Tensor -> writable float32 array (checked against its shape)."""
    shape = tuple(int(d) for d in t.shape)
    if t.dtype != pb.DTYPE_FLOAT32 or len(t.data) != 4 * int(np.prod(shape, dtype=np.int64)):
        raise PolicyError("INTERNAL", f"malformed actions tensor from the server (shape {shape})")
    return np.frombuffer(t.data, dtype=FLOAT32_LE).reshape(shape).astype(np.float32)


class RequestIds:
    """Unique request ids: '<session prefix>-<counter>'."""

    def __init__(self):
        self.prefix = uuid.uuid4().hex[:12]
        self.n = 0

    def next(self) -> str:
        self.n += 1
        return f"{self.prefix}-{self.n}"


def build_request(rid: str, model: str | None, points, agent_pos, *, reset: bool, timeout_s: float | None,
                  noise_seed: int | None, observe_only: bool = False) -> pb.ActRequest:
    req = pb.ActRequest(
        request_id=rid, model=model or "", reset=reset, observe_only=observe_only,
        observation=pb.Observation(points=encode(points, "points", 2), agent_pos=encode(agent_pos, "agent_pos", 1)),
        timeout_ms=max(1, int(timeout_s * 1000)) if timeout_s else 0)
    if noise_seed is not None:
        req.noise_seed = int(noise_seed)
    return req


def parse_response(resp: pb.ActResponse, rid: str, sent_at: float) -> tuple[np.ndarray, Timings]:
    """-> (actions (executed_steps, Da), timings); PolicyError for an error status or a stray id."""
    if resp.request_id != rid:
        raise PolicyError("INTERNAL", f"response for request {resp.request_id!r} while waiting for {rid!r}")
    if resp.status.code != 0:
        raise PolicyError(code_name(resp.status.code), resp.status.message)
    t = resp.timings
    timings = Timings(t.queue_wait_ms, t.compute_ms, t.server_ms, t.batch_size,
                      (time.monotonic() - sent_at) * 1e3)
    return decode(resp.actions), timings


def model_spec(m: pb.ModelInfo) -> ModelSpec:
    """ModelInfo -> ModelSpec (obs_meta that is not a JSON object reads as {})."""
    try:
        meta = json.loads(m.obs_meta_json) if m.obs_meta_json else {}
    except json.JSONDecodeError:
        meta = {}
    return ModelSpec(name=m.name, n_points=m.n_points, state_dim=m.state_dim, action_dim=m.action_dim,
                     n_obs_steps=m.n_obs_steps, n_action_steps=m.n_action_steps, executed_steps=m.executed_steps,
                     horizon=m.horizon, method=m.method, version=m.version, device=m.device, task=m.task,
                     obs_meta=meta if isinstance(meta, dict) else {}, max_batch_size=m.max_batch_size,
                     max_request_bytes=m.max_request_bytes)


def backoff_s(attempt: int, base: float, cap: float) -> float:
    """Exponential backoff with jitter: attempt 0 -> ~base, doubling up to cap."""
    return min(cap, base * (2 ** attempt)) * random.uniform(0.5, 1.0)


class BlockingSessionCalls:
    """act() and observe() of the blocking sessions (gRPC and zenoh); each defines _send()."""

    def act(self, points: np.ndarray, agent_pos: np.ndarray, *, noise_seed: int | None = None,
            timeout_s: float | None = None) -> np.ndarray:
        """points (N, 3), agent_pos (Ds,) -> actions (executed_steps, Da) float32."""
        return self._send(points, agent_pos, noise_seed, timeout_s, observe_only=False)

    def observe(self, points: np.ndarray, agent_pos: np.ndarray, *, timeout_s: float | None = None) -> None:
        """Push a frame into this session's history on the server without inference: the frames of the
        steps between two act() calls, so that the policy sees consecutive frames as in training."""
        self._send(points, agent_pos, None, timeout_s, observe_only=True)
