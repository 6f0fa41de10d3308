"""Message size limits as a contract: an oversized request is one failed request, not a lost stream."""

from __future__ import annotations

import grpc
import numpy as np
import pytest

from flowpolicy.client import PolicyClient
from flowpolicy.server.codec import DEFAULT_MAX_REQUEST_BYTES
from flowpolicy.server.servicer import transport_limit
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1 import policy_pb2_grpc as pb_grpc
from tests.server.serving_helpers import metric_value, scrape, start_server
from tests.server.test_server_act import act_request

MiB = 1024 * 1024
GOOD = (np.zeros((64, 3), np.float32), np.zeros(9, np.float32))


def _huge(rid: str, n_bytes: int) -> pb.ActRequest:
    """A request of about n_bytes: a points tensor far too big for the model."""
    n = n_bytes // 12
    return act_request(rid, np.zeros((n, 3), np.float32), GOOD[1])


def _stream(address: str, requests) -> list[pb.ActResponse]:
    with grpc.insecure_channel(address) as ch:
        return list(pb_grpc.PolicyServiceStub(ch).Act(iter(requests), timeout=60))


@pytest.fixture(scope="module")
def small_limit_server(tiny_model):
    s = start_server([tiny_model], max_request_bytes=1 * MiB)
    yield s
    s.stop(grace=1.0)


def test_transport_limit_sits_above_the_served_limit():
    assert transport_limit(DEFAULT_MAX_REQUEST_BYTES) == 2 * DEFAULT_MAX_REQUEST_BYTES
    assert transport_limit(MiB) == 17 * MiB
    assert transport_limit(1 << 30) == 2**31 - 1  # gRPC's int32 maximum


def test_request_over_the_limit_is_refused_in_its_stream_which_goes_on(small_limit_server):
    srv = small_limit_server
    before = scrape(srv.metrics_port)
    big = _huge("big", 10 * 1000 * 1000)
    assert big.ByteSize() > MiB
    out = _stream(srv.address, [act_request("r0", *GOOD), big, act_request("r1", *GOOD)])
    assert [r.request_id for r in out] == ["r0", "big", "r1"]
    assert out[0].status.code == 0 and out[2].status.code == 0
    assert out[1].status.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
    assert f"at most {MiB} bytes" in out[1].status.message and f"got {big.ByteSize()} bytes" in out[1].status.message
    after = scrape(srv.metrics_port)
    counted = lambda text: metric_value(text, "flowpolicy_requests_too_large_total", transport="grpc") or 0
    assert counted(after) - counted(before) == 1
    refused = lambda text: metric_value(text, "flowpolicy_requests_total", code="INVALID_ARGUMENT", transport="grpc") or 0
    assert refused(after) - refused(before) == 1


def test_model_info_tells_clients_the_limit(small_limit_server):
    with PolicyClient(small_limit_server.address) as c:
        assert c.model_info().max_request_bytes == MiB
        assert all(m.max_request_bytes == MiB for m in c.models())


def test_a_10_mb_request_at_the_default_limit_is_one_failed_request(server):
    """Under the default 64 MiB a 10 MB request is decoded and refused for its shape, per request."""
    out = _stream(server.address, [_huge("big", 10 * 1000 * 1000), act_request("next", *GOOD)])
    assert out[0].status.code == grpc.StatusCode.INVALID_ARGUMENT.value[0]
    assert "observation.points.shape" in out[0].status.message
    assert out[1].request_id == "next" and out[1].status.code == 0
