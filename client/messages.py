"""The client's side of the wire: numpy arrays <-> flowpolicy.v1 tensors, Act requests, model info."""

from __future__ import annotations

import json
import math

import numpy as np

from flowpolicy.client.errors import PolicyError
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1.spec import ModelSpec

FLOAT32_LE = np.dtype("<f4")


def encode(array, field: str, dims: int) -> pb.Tensor:
    """A `dims`-D array -> Tensor of raw little-endian float32 bytes; INVALID_ARGUMENT for another rank."""
    a = np.ascontiguousarray(array, dtype=FLOAT32_LE)
    if a.ndim != dims:
        raise PolicyError("INVALID_ARGUMENT", f"{field}: expected a {dims}-D array, got shape {a.shape}")
    return pb.Tensor(shape=list(a.shape), dtype=pb.DTYPE_FLOAT32, data=a.tobytes())


def decode(t: pb.Tensor) -> np.ndarray:
    """Tensor -> writable float32 array (checked against its shape). Once per answer: math.prod, not
    np.prod (a few microseconds of numpy's reduction machinery for a handful of ints)."""
    shape = tuple(t.shape)  # python ints already (repeated int64)
    if (t.dtype != pb.DTYPE_FLOAT32 or min(shape, default=0) < 0
            or len(t.data) != FLOAT32_LE.itemsize * math.prod(shape)):
        raise PolicyError("INTERNAL", f"malformed actions tensor from the server (shape {shape})")
    return np.frombuffer(t.data, dtype=FLOAT32_LE).reshape(shape).astype(np.float32)


def build_request(rid: str, model: str | None, points, agent_pos, *, reset: bool, timeout_s: float | None,
                  noise_seed: int | None, observe_only: bool = False) -> pb.ActRequest:
    """points (N, 3), agent_pos (Ds,) -> ActRequest; timeout_s None or 0 sends no deadline (timeout_ms 0)."""
    req = pb.ActRequest(
        request_id=rid, model=model or "", reset=reset, observe_only=observe_only,
        observation=pb.Observation(points=encode(points, "points", 2), agent_pos=encode(agent_pos, "agent_pos", 1)),
        timeout_ms=max(1, int(timeout_s * 1000)) if timeout_s else 0)
    if noise_seed is not None:
        req.noise_seed = int(noise_seed)
    return req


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
                     max_request_bytes=m.max_request_bytes, current=m.current, pinned=m.pinned,
                     recording=m.recording, precision=m.precision)
