"""Protobuf <-> numpy for the flowpolicy.v1 wire contract, with strict validation.

Arrays arrive as `Tensor{shape, dtype, data}`; `decode_tensor` views the raw bytes with
`numpy.frombuffer` (no copy beyond the bytes object protobuf hands out) after checking dtype,
rank, every dimension against the model's spec, the byte count and finiteness. Any message either
decodes to arrays of exactly the expected shape and dtype, or raises a `ServingError` subclass
whose message names the field and the expected value (tests/server check this property with
hypothesis).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from flowpolicy.server.errors import InvalidArgument, NotFound, clip
from flowpolicy.v1 import policy_pb2 as pb

FLOAT32_LE = np.dtype("<f4")
MAX_REQUEST_ID_CHARS = 128
MAX_TIMEOUT_MS = 3_600_000  # one hour: anything larger is almost certainly a unit mistake


class ObsSpec(Protocol):
    """What decoding needs from a model's spec (flowpolicy.policy.config.PolicySpec has both)."""

    n_points: int
    state_dim: int


@dataclass(frozen=True)
class ActInput:
    """One validated Act request: points (N, 3) and agent_pos (Ds,) float32, read-only views."""

    request_id: str
    model: str
    points: np.ndarray
    agent_pos: np.ndarray
    reset: bool
    timeout_s: float | None
    noise_seed: int | None
    observe_only: bool = False


def encode_tensor(array: np.ndarray) -> pb.Tensor:
    """(any shape) array -> Tensor of little-endian float32 bytes."""
    a = np.ascontiguousarray(array, dtype=FLOAT32_LE)
    return pb.Tensor(shape=list(a.shape), dtype=pb.DTYPE_FLOAT32, data=a.tobytes())


def decode_tensor(t: pb.Tensor, field: str, expected_shape: tuple[int, ...]) -> np.ndarray:
    """Tensor -> float32 array of exactly `expected_shape`, finite; InvalidArgument otherwise.

    Per request on the event loop: the success path does no string formatting and no numpy
    reduction but the finiteness check (error messages are built only when raised)."""
    if t.dtype != pb.DTYPE_FLOAT32:
        name = pb.DType.Name(t.dtype) if t.dtype in pb.DType.values() else str(t.dtype)
        raise InvalidArgument(f"{field}.dtype", "DTYPE_FLOAT32", name)
    shape = tuple(t.shape)  # python ints already (repeated int64)
    if shape != expected_shape:
        raise InvalidArgument(f"{field}.shape", _fmt_shape(expected_shape), _fmt_shape(shape))
    data = t.data
    n_bytes = FLOAT32_LE.itemsize * math.prod(expected_shape)
    if len(data) != n_bytes:
        raise InvalidArgument(f"{field}.data", f"{n_bytes} bytes for shape {_fmt_shape(expected_shape)} float32",
                              f"{len(data)} bytes")
    a = np.frombuffer(data, dtype=FLOAT32_LE).reshape(expected_shape)
    if not np.isfinite(a).all():
        bad = int(np.count_nonzero(~np.isfinite(a)))
        raise InvalidArgument(f"{field}.data", "finite values", f"{bad} NaN/Inf values")
    return a


def resolve_model(name: str, specs: Mapping[str, ObsSpec]) -> str:
    """The served model a request addresses: its name, or the only model when name is empty."""
    if name:
        if name not in specs:
            raise NotFound(f"model: no model named {clip(name)!r}; served: {', '.join(sorted(specs))}")
        return name
    if len(specs) == 1:
        return next(iter(specs))
    raise InvalidArgument("model", f"one of {', '.join(sorted(specs))} (several models are served)", "empty")


def decode_act_request(msg: pb.ActRequest, specs: Mapping[str, ObsSpec]) -> ActInput:
    """ActRequest -> ActInput validated against the addressed model's spec."""
    if not msg.request_id:
        raise InvalidArgument("request_id", "a non-empty string", "empty")
    if len(msg.request_id) > MAX_REQUEST_ID_CHARS:
        raise InvalidArgument("request_id", f"at most {MAX_REQUEST_ID_CHARS} characters", f"{len(msg.request_id)}")
    model = resolve_model(msg.model, specs)
    spec = specs[model]
    if not msg.HasField("observation"):
        raise InvalidArgument("observation", "an Observation message", "none")
    obs = msg.observation
    if not obs.HasField("points"):
        raise InvalidArgument("observation.points", f"a Tensor of shape ({spec.n_points}, 3)", "none")
    if not obs.HasField("agent_pos"):
        raise InvalidArgument("observation.agent_pos", f"a Tensor of shape ({spec.state_dim},)", "none")
    points = decode_tensor(obs.points, "observation.points", (int(spec.n_points), 3))
    agent_pos = decode_tensor(obs.agent_pos, "observation.agent_pos", (int(spec.state_dim),))
    if msg.timeout_ms > MAX_TIMEOUT_MS:
        raise InvalidArgument("timeout_ms", f"at most {MAX_TIMEOUT_MS} (0 = none)", str(msg.timeout_ms))
    return ActInput(
        request_id=msg.request_id,
        model=model,
        points=points,
        agent_pos=agent_pos,
        reset=bool(msg.reset),
        timeout_s=msg.timeout_ms / 1000.0 if msg.timeout_ms else None,
        noise_seed=int(msg.noise_seed) if msg.HasField("noise_seed") else None,
        observe_only=bool(msg.observe_only),
    )


def _fmt_shape(shape: tuple[int, ...]) -> str:
    if len(shape) > 8:  # keep the error one short line even for absurd ranks
        return f"rank {len(shape)}"
    return "(" + ", ".join(str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"
