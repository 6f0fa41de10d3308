"""Protobuf <-> the engine's own types for the flowpolicy.v1 wire contract, with strict validation.

The only module of the server that maps wire messages: ActRequest -> ActInput, ActResult or an error
-> ActResponse, ModelSpec -> ModelInfo. Both transports (gRPC, zenoh) call it.

Arrays arrive as `Tensor{shape, dtype, data}`; `decode_tensor` views the raw bytes with
`numpy.frombuffer` (no copy beyond the bytes object protobuf hands out) after checking dtype,
rank, every dimension against the model's spec, the byte count and finiteness. Any message either
decodes to arrays of exactly the expected shape and dtype, or raises a `ServingError` subclass
whose message names the field and the expected value (tests/server check this property with
hypothesis).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping

import numpy as np

from flowpolicy.server.errors import InvalidArgument
from flowpolicy.server.requests import ActInput, ActResult, ObsSpec, resolve_model, split_version
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1.spec import ModelSpec

FLOAT32_LE = np.dtype("<f4")
MAX_REQUEST_ID_CHARS = 128
MAX_TIMEOUT_MS = 3_600_000  # one hour: anything larger is almost certainly a unit mistake
DEFAULT_MAX_REQUEST_BYTES = 64 * 1024 * 1024  # the Python client's send limit
INTERNAL_MESSAGE = "internal server error (logged on the server)"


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


def decode_act_request(msg: pb.ActRequest, specs: Mapping[str, ObsSpec]) -> ActInput:
    """ActRequest -> ActInput validated against the addressed model's spec."""
    if not msg.request_id:
        raise InvalidArgument("request_id", "a non-empty string", "empty")
    if len(msg.request_id) > MAX_REQUEST_ID_CHARS:
        raise InvalidArgument("request_id", f"at most {MAX_REQUEST_ID_CHARS} characters", f"{len(msg.request_id)}")
    name, version = split_version(msg.model)
    model = resolve_model(name, specs)
    if msg.timeout_ms > MAX_TIMEOUT_MS:
        raise InvalidArgument("timeout_ms", f"at most {MAX_TIMEOUT_MS} (0 = none)", str(msg.timeout_ms))
    if msg.HasField("episode_end"):
        end = msg.episode_end
        return ActInput(request_id=msg.request_id, model=model, points=None, agent_pos=None, reset=False,
                        timeout_s=None, noise_seed=None, version=version, episode_end=True,
                        success=bool(end.success) if end.HasField("success") else None)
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
    return ActInput(
        request_id=msg.request_id,
        model=model,
        points=points,
        agent_pos=agent_pos,
        reset=bool(msg.reset),
        timeout_s=msg.timeout_ms / 1000.0 if msg.timeout_ms else None,
        noise_seed=int(msg.noise_seed) if msg.HasField("noise_seed") else None,
        observe_only=bool(msg.observe_only),
        version=version,
    )


# The canonical status codes (google.rpc.Code, the numbers gRPC uses) that the server answers with.
STATUS_CODES = {"OK": 0, "CANCELLED": 1, "INVALID_ARGUMENT": 3, "DEADLINE_EXCEEDED": 4, "NOT_FOUND": 5,
                "RESOURCE_EXHAUSTED": 8, "INTERNAL": 13, "UNAVAILABLE": 14, "UNAUTHENTICATED": 16}


def status(code: str, message: str = "") -> pb.Status:
    """A Status message for a status name ("INVALID_ARGUMENT")."""
    return pb.Status(code=STATUS_CODES[code], message=message)


def ok_response(r: ActResult) -> pb.ActResponse:
    return pb.ActResponse(
        request_id=r.request_id, status=pb.Status(code=0), actions=encode_tensor(r.actions),
        model=r.model, model_version=r.version, history_reset=r.history_reset,
        timings=pb.Timings(queue_wait_ms=r.queue_wait_s * 1e3, compute_ms=r.compute_s * 1e3,
                           server_ms=r.server_s * 1e3, batch_size=r.batch_size))


def error_response(request_id: str, model: str | None, code: str, message: str,
                   received: float | None = None) -> pb.ActResponse:
    """An error answer; for a request that was queued (`received`: its time.monotonic() of arrival),
    timings.server_ms says how long after its arrival it was answered."""
    resp = pb.ActResponse(request_id=request_id, status=status(code, message), model=model or "")
    if received is not None:
        resp.timings.server_ms = (time.monotonic() - received) * 1e3
    return resp


def model_info(s: ModelSpec) -> pb.ModelInfo:
    return pb.ModelInfo(
        name=s.name, n_points=s.n_points, state_dim=s.state_dim, action_dim=s.action_dim,
        n_obs_steps=s.n_obs_steps, n_action_steps=s.n_action_steps, executed_steps=s.executed_steps,
        horizon=s.horizon, method=s.method, version=s.version, device=s.device, task=s.task,
        obs_meta_json=json.dumps(s.obs_meta, sort_keys=True), max_batch_size=s.max_batch_size,
        max_request_bytes=s.max_request_bytes, current=s.current, pinned=s.pinned,
        recording=s.recording, precision=s.precision)


def _fmt_shape(shape: tuple[int, ...]) -> str:
    if len(shape) > 8:  # keep the error one short line even for absurd ranks
        return f"rank {len(shape)}"
    return "(" + ", ".join(str(d) for d in shape) + ("," if len(shape) == 1 else "") + ")"
