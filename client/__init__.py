"""Python client for the FlowPolicy server, over gRPC or zenoh (needs grpcio and numpy, not torch).

    from flowpolicy.client import PolicyClient, PolicyError, connect
    with PolicyClient("127.0.0.1:50051") as c:          # or connect("zenoh/tcp/127.0.0.1:7447")
        s = c.session()
        actions = s.act(points, agent_pos)      # (executed_steps, Da) float32
"""

from flowpolicy.client.aio import AsyncPolicyClient, AsyncPolicySession
from flowpolicy.client.chunks import ActionChunkQueue
from flowpolicy.client.errors import PolicyError, ServerUnavailable
from flowpolicy.client.session import Timings
from flowpolicy.client.sync import PolicyClient, PolicySession
from flowpolicy.v1.spec import ModelSpec

ModelInfo = ModelSpec  # the wire message's name for the same type

ZENOH_SCHEME = "zenoh/"

__all__ = [
    "ActionChunkQueue", "AsyncPolicyClient", "AsyncPolicySession", "ModelInfo", "ModelSpec", "PolicyClient", "PolicyError",
    "PolicySession", "ServerUnavailable", "Timings", "ZenohPolicyClient", "connect",
]


def connect(target: str, *, token: str | None = None, root_certificates: bytes | str | None = None,
            timeout_s: float = 5.0, **kw):
    """A blocking client for `target`: 'host:port' (gRPC) or 'zenoh/<endpoint>[,<endpoint>...]'
    such as 'zenoh/tcp/127.0.0.1:7447' (zenoh). Both have list_models(), model_info(), session()
    and close(); sessions have act(), reset(), close(). Extra keywords go to the client class."""
    if target.startswith(ZENOH_SCHEME):
        if token or root_certificates:
            # zenoh has its own authentication and TLS, set in its config file
            raise ValueError(f"{target}: bearer tokens and TLS CAs apply to gRPC only; zenoh's own "
                             "authentication and TLS go in a zenoh JSON5 config file")
        from flowpolicy.client.zenoh_client import ZenohPolicyClient
        return ZenohPolicyClient(target, timeout_s=timeout_s, **kw)
    return PolicyClient(target, token=token, root_certificates=root_certificates, timeout_s=timeout_s, **kw)


def __getattr__(name: str):
    if name == "ZenohPolicyClient":  # imported on first use: gRPC-only users never load zenoh
        from flowpolicy.client.zenoh_client import ZenohPolicyClient
        return ZenohPolicyClient
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
