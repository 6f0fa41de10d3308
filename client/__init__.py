"""Python client for the FlowPolicy gRPC server (needs grpcio and numpy, not torch).

    from flowpolicy.client import PolicyClient, PolicyError
    with PolicyClient("127.0.0.1:50051") as c:
        s = c.session()
        actions = s.act(points, agent_pos)      # (executed_steps, Da) float32
"""

from flowpolicy.client.aio import AsyncPolicyClient, AsyncPolicySession
from flowpolicy.client.chunks import ActionChunkQueue
from flowpolicy.client.errors import PolicyError, ServerUnavailable
from flowpolicy.client.info import ModelInfo
from flowpolicy.client.protocol import Timings
from flowpolicy.client.sync import PolicyClient, PolicySession

__all__ = [
    "ActionChunkQueue", "AsyncPolicyClient", "AsyncPolicySession", "ModelInfo", "PolicyClient", "PolicyError",
    "PolicySession", "ServerUnavailable", "Timings",
]
