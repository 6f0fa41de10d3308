"""The committed generated code is what the pinned grpcio-tools makes of policy.proto."""

from __future__ import annotations

import subprocess
from importlib.metadata import version
from pathlib import Path

import pytest

pytestmark = pytest.mark.unit

ROOT = Path(__file__).resolve().parents[2]
GENERATED = ("policy_pb2.py", "policy_pb2.pyi", "policy_pb2_grpc.py")


def test_grpcio_and_grpcio_tools_are_the_same_version():
    # Generated code needs a grpcio runtime at least as new as the generator: pin both together.
    assert version("grpcio") == version("grpcio-tools")


def test_committed_code_matches_a_fresh_generation(tmp_path):
    subprocess.run(["bash", str(ROOT / "scripts" / "gen_proto.sh"), str(tmp_path)], check=True, capture_output=True)
    for name in GENERATED:
        fresh = (tmp_path / "flowpolicy" / "v1" / name).read_text()
        committed = (ROOT / "proto" / "flowpolicy" / "v1" / name).read_text()
        assert fresh == committed, f"proto/flowpolicy/v1/{name} is stale: run scripts/gen_proto.sh"


def test_generated_code_imports_as_the_installed_subpackage():
    from flowpolicy.v1 import policy_pb2, policy_pb2_grpc

    src = (ROOT / "proto" / "flowpolicy" / "v1" / "policy_pb2_grpc.py").read_text()
    assert "from flowpolicy.v1 import policy_pb2" in src
    assert policy_pb2.DESCRIPTOR.package == "flowpolicy.v1"
    assert hasattr(policy_pb2_grpc, "PolicyServiceStub")


def test_wire_contract_shape():
    from flowpolicy.v1 import policy_pb2 as pb

    svc = pb.DESCRIPTOR.services_by_name["PolicyService"]
    act = svc.methods_by_name["Act"]
    assert act.client_streaming and act.server_streaming
    assert set(svc.methods_by_name) == {"Act", "ListModels", "GetModelInfo"}
    req = pb.ActRequest.DESCRIPTOR.fields_by_name
    assert {"request_id", "model", "observation", "reset", "timeout_ms", "noise_seed"} <= set(req)
    assert req["noise_seed"].has_presence  # optional: unset means "server's own noise"
    resp = pb.ActResponse.DESCRIPTOR.fields_by_name
    assert {"request_id", "status", "actions", "model_version", "timings"} <= set(resp)
    assert set(pb.Timings.DESCRIPTOR.fields_by_name) >= {"queue_wait_ms", "compute_ms", "batch_size"}
    # Arrays are bytes with an explicit shape, never repeated floats.
    t = pb.Tensor.DESCRIPTOR.fields_by_name
    assert t["data"].type == t["data"].TYPE_BYTES and t["shape"].is_repeated


@pytest.mark.parametrize("name", GENERATED + ("policy.proto",))
def test_files_ship_in_the_package(name):
    import flowpolicy.v1
    assert (Path(flowpolicy.v1.__file__).parent / name).is_file()
