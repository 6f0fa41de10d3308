"""ModelInfo: the observation/action spec of a served model, as a plain dataclass."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

from flowpolicy.v1 import policy_pb2 as pb


@dataclass(frozen=True)
class ModelInfo:
    name: str
    n_points: int         # points per frame: observation.points is (n_points, 3)
    state_dim: int        # observation.agent_pos is (state_dim,)
    action_dim: int
    n_obs_steps: int
    n_action_steps: int
    executed_steps: int   # act() returns (executed_steps, action_dim)
    horizon: int
    method: str
    version: str
    device: str
    task: str
    obs_meta: dict = field(default_factory=dict)
    max_batch_size: int = 0
    max_request_bytes: int = 0  # largest ActRequest the server accepts (0: the server does not say)

    @classmethod
    def from_proto(cls, m: pb.ModelInfo) -> "ModelInfo":
        try:
            meta = json.loads(m.obs_meta_json) if m.obs_meta_json else {}
        except json.JSONDecodeError:
            meta = {}
        return cls(name=m.name, n_points=m.n_points, state_dim=m.state_dim, action_dim=m.action_dim,
                   n_obs_steps=m.n_obs_steps, n_action_steps=m.n_action_steps, executed_steps=m.executed_steps,
                   horizon=m.horizon, method=m.method, version=m.version, device=m.device, task=m.task,
                   obs_meta=meta if isinstance(meta, dict) else {}, max_batch_size=m.max_batch_size,
                   max_request_bytes=m.max_request_bytes)
