"""ModelSpec: what a model takes and returns, one torch-free type for every package.

The server describes each loaded model with it (ModelInfo on the wire), the client returns it from
`models()` / `model_info()`, and the sim worker checks a local checkpoint or a served model against
its observation pipeline with it. It lives beside policy.proto, the Python form of its ModelInfo
message, and imports no protobuf: the server's codec and the client's protocol module map it to and
from the message.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class ModelSpec:
    name: str
    n_points: int         # points per frame: observation.points is (n_points, 3)
    state_dim: int        # observation.agent_pos is (state_dim,)
    action_dim: int
    n_obs_steps: int = 1
    n_action_steps: int = 1
    executed_steps: int = 1   # an Act answer is (executed_steps, action_dim)
    horizon: int = 1
    method: str = ""
    version: str = ""
    device: str = ""
    task: str = ""
    obs_meta: dict = field(default_factory=dict)  # the training data's pipeline settings (camera, crop, ...)
    max_batch_size: int = 0
    max_request_bytes: int = 0  # largest ActRequest the server accepts (0: not stated)
    current: bool = True   # new episodes of this name get this version
    pinned: bool = False   # an operator chose it (fp-serve's AdminService PinModel)
    recording: bool = False  # the server records episodes: send it every frame (observe_only between calls)
    precision: str = ""    # what serves it: "fp32", or "bf16" / "int8" after passing the accuracy gate

    @classmethod
    def from_policy(cls, spec, *, name: str, task: str = "", obs_meta: dict | None = None, **served) -> "ModelSpec":
        """From a policy's shape config (flowpolicy.policy.config.PolicySpec, read by attribute) plus the
        served fields (method, version, device, max_batch_size, max_request_bytes, precision)."""
        return cls(name=name, n_points=spec.n_points, state_dim=spec.state_dim, action_dim=spec.action_dim,
                   n_obs_steps=spec.n_obs_steps, n_action_steps=spec.n_action_steps,
                   executed_steps=spec.executed_steps, horizon=spec.horizon, task=task,
                   obs_meta=dict(obs_meta or {}), **served)
