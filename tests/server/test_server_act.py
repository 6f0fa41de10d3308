"""Act over a real gRPC server (127.0.0.1, port 0) on a tiny checkpoint."""

from __future__ import annotations

import asyncio
import struct

import grpc
import numpy as np
import pytest
import torch
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from flowpolicy.client import PolicyClient
from flowpolicy.policy.history import ObservationHistory
from flowpolicy.server.codec import encode_tensor
from flowpolicy.server.models import noise_for_seed
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1 import policy_pb2_grpc as pb_grpc
from tests.server.serving_helpers import health_status, metric_value, random_obs, scrape


def act_request(rid: str, points, agent_pos, **kw) -> pb.ActRequest:
    return pb.ActRequest(request_id=rid, observation=pb.Observation(
        points=encode_tensor(points), agent_pos=encode_tensor(agent_pos)), **kw)


def test_health_serving_and_reflection_lists_the_service(server):
    assert health_status(server.address) == "SERVING"
    assert health_status(server.address, "flowpolicy.v1.PolicyService") == "SERVING"
    with grpc.insecure_channel(server.address) as ch:
        stub = reflection_pb2_grpc.ServerReflectionStub(ch)
        listed, described = stub.ServerReflectionInfo(iter([
            reflection_pb2.ServerReflectionRequest(list_services=""),  # grpcurl list
            reflection_pb2.ServerReflectionRequest(file_containing_symbol="flowpolicy.v1.PolicyService"),  # describe
        ]))
    names = {s.name for s in listed.list_services_response.service}
    assert {"flowpolicy.v1.PolicyService", "grpc.health.v1.Health"} <= names
    from google.protobuf import descriptor_pb2
    files = [descriptor_pb2.FileDescriptorProto.FromString(b)
             for b in described.file_descriptor_response.file_descriptor_proto]
    assert any(f.package == "flowpolicy.v1" and "PolicyService" in [s.name for s in f.service] for f in files)


def test_list_models_and_model_info(server, tiny_model):
    with PolicyClient(server.address) as c:
        assert c.list_models() == ["door-open"]
        info = c.model_info()
        assert info == c.model_info("door-open")
    assert (info.n_points, info.state_dim, info.action_dim) == (64, 9, 4)
    assert (info.n_obs_steps, info.horizon, info.executed_steps) == (2, 4, 3)
    assert info.method == "flowpolicy" and info.task == "door-open" and info.device == "cpu"
    assert info.version == tiny_model.description.version and len(info.version) == 12


def test_grpc_results_equal_the_in_process_policy(server, tiny_policy):
    """Same observation history and noise seed -> the same actions over gRPC as in-process."""
    rng = np.random.default_rng(3)
    steps = [random_obs(rng) for _ in range(6)]
    policy = tiny_policy
    spec = policy.spec
    hist = ObservationHistory(spec.n_obs_steps)
    with PolicyClient(server.address) as c:
        s = c.session()
        for i, (pts, ap) in enumerate(steps):
            if i == 4:  # an episode boundary in the middle: both sides start a new history
                s.reset()
                hist.reset()
            got = s.act(pts, ap, noise_seed=100 + i)
            hist.push(pts, ap)
            hp, ha = hist.stacked()
            with torch.inference_mode():
                want = policy.predict_action(torch.from_numpy(hp)[None], torch.from_numpy(ha)[None],
                                             noise=noise_for_seed(100 + i, spec.horizon, spec.action_dim)[None])[0]
            assert got.shape == (spec.executed_steps, spec.action_dim) and got.dtype == np.float32
            np.testing.assert_allclose(got, want.numpy(), rtol=1e-5, atol=1e-6)
        # Without a seed the server draws fresh noise: a different chunk for the same history.
        a, b = s.act(*steps[-1]), s.act(*steps[-1])
        assert not np.allclose(a, b)
        s.close()


def test_32_concurrent_streams_in_order_right_shapes_and_batched(server):
    """32 streams, each pipelining two requests per round: ids, order and shapes all check out."""
    n_streams, n_rounds = 32, 8

    async def one_stream(stub, k):
        rng = np.random.default_rng(k)
        call = stub.Act()
        sizes = []
        for i in range(n_rounds):
            ids = [f"s{k}-{i}-{j}" for j in range(2)]
            for rid in ids:
                await call.write(act_request(rid, *random_obs(rng)))
            for rid in ids:
                r = await call.read()
                assert r.request_id == rid and r.status.code == 0, (rid, r.request_id, r.status)
                assert tuple(r.actions.shape) == (3, 4) and len(r.actions.data) == 48
                sizes.append(r.timings.batch_size)
        await call.done_writing()
        assert await call.read() is grpc.aio.EOF
        return sizes

    async def main():
        async with grpc.aio.insecure_channel(server.address) as ch:
            stub = pb_grpc.PolicyServiceStub(ch)
            return await asyncio.gather(*(one_stream(stub, k) for k in range(n_streams)))

    before = scrape(server.metrics_port)
    sizes = [b for per_stream in asyncio.run(main()) for b in per_stream]
    assert len(sizes) == n_streams * n_rounds * 2
    assert max(sizes) > 1, "32 concurrent streams never shared a forward pass"
    after = scrape(server.metrics_port)
    count = lambda t: metric_value(t, "flowpolicy_batch_size_count", model="door-open")
    alone = lambda t: metric_value(t, "flowpolicy_batch_size_bucket", model="door-open", le="1.0")
    assert count(after) - count(before) > alone(after) - alone(before), "the batch-size histogram saw no batch > 1"
    assert count(after) - count(before) < len(sizes)  # fewer forward passes than requests


def test_pipelined_requests_on_one_stream_come_back_in_order(server):
    rng = np.random.default_rng(0)
    reqs = [act_request(f"p{i}", *random_obs(rng), noise_seed=i) for i in range(20)]
    with grpc.insecure_channel(server.address) as ch:
        responses = list(pb_grpc.PolicyServiceStub(ch).Act(iter(reqs), timeout=30))
    assert [r.request_id for r in responses] == [f"p{i}" for i in range(20)]
    assert all(r.status.code == 0 and tuple(r.actions.shape) == (3, 4) for r in responses)
    assert responses[0].history_reset and not any(r.history_reset for r in responses[1:])


def _bad_requests(points, agent_pos):
    """(request, expected status code name, text the message must contain)."""
    good = act_request("x", points, agent_pos)

    def variant(rid, mutate):
        r = pb.ActRequest()
        r.CopyFrom(good)
        r.request_id = rid
        mutate(r)
        return r

    return [
        (variant("shape", lambda r: r.observation.points.CopyFrom(encode_tensor(points[:10]))),
         "INVALID_ARGUMENT", "observation.points.shape: expected (64, 3)"),
        (variant("count", lambda r: r.observation.points.CopyFrom(encode_tensor(np.zeros((128, 3))))),
         "INVALID_ARGUMENT", "expected (64, 3), got (128, 3)"),
        (variant("dtype", lambda r: setattr(r.observation.points, "dtype", pb.DTYPE_UNSPECIFIED)),
         "INVALID_ARGUMENT", "observation.points.dtype: expected DTYPE_FLOAT32"),
        (variant("bytes", lambda r: setattr(r.observation.agent_pos, "data", b"\0" * 7)),
         "INVALID_ARGUMENT", "observation.agent_pos.data: expected 36 bytes"),
        (variant("nan", lambda r: setattr(r.observation.agent_pos, "data", struct.pack("<9f", *[float("nan")] * 9))),
         "INVALID_ARGUMENT", "finite values"),
        (variant("state", lambda r: r.observation.agent_pos.CopyFrom(encode_tensor(agent_pos[:4]))),
         "INVALID_ARGUMENT", "observation.agent_pos.shape: expected (9,)"),
        (variant("noobs", lambda r: r.ClearField("observation")), "INVALID_ARGUMENT", "observation: expected"),
        (variant("nopts", lambda r: r.observation.ClearField("points")), "INVALID_ARGUMENT", "observation.points"),
        (variant("model", lambda r: setattr(r, "model", "assembly")), "NOT_FOUND", "no model named 'assembly'"),
        (variant("", lambda r: None), "INVALID_ARGUMENT", "request_id: expected a non-empty string"),
    ]


def test_each_bad_input_gets_its_code_in_stream_and_the_stream_goes_on(server):
    rng = np.random.default_rng(1)
    points, agent_pos = random_obs(rng)
    before = scrape(server.metrics_port)
    cases = _bad_requests(points, agent_pos)
    msgs = []
    for i, (bad, _, _) in enumerate(cases):
        msgs += [bad, act_request(f"good{i}", points, agent_pos)]
    with grpc.insecure_channel(server.address) as ch:
        responses = list(pb_grpc.PolicyServiceStub(ch).Act(iter(msgs), timeout=30))
    assert len(responses) == 2 * len(cases)
    for i, (_, code, text) in enumerate(cases):
        bad, good = responses[2 * i], responses[2 * i + 1]
        assert bad.status.code == grpc.StatusCode[code].value[0], (bad.request_id, bad.status)
        assert text in bad.status.message and "Traceback" not in bad.status.message
        assert not bad.HasField("actions")
        assert good.request_id == f"good{i}" and good.status.code == 0 and tuple(good.actions.shape) == (3, 4)
    # The first good request started the history; the bad ones before it did not touch it.
    assert responses[1].history_reset and not responses[3].history_reset
    after = scrape(server.metrics_port)
    inv = lambda t: metric_value(t, "flowpolicy_requests_total", model="door-open", code="INVALID_ARGUMENT") or 0
    nf = lambda t: metric_value(t, "flowpolicy_requests_total", model="none", code="NOT_FOUND") or 0
    ok = lambda t: metric_value(t, "flowpolicy_requests_total", model="door-open", code="OK") or 0
    assert inv(after) - inv(before) == len(cases) - 1
    assert nf(after) - nf(before) == 1
    assert ok(after) - ok(before) == len(cases)


def test_metrics_expose_the_histograms_and_count_requests(server):
    text = scrape(server.metrics_port)
    for name in ("flowpolicy_request_duration_seconds", "flowpolicy_queue_wait_seconds",
                 "flowpolicy_inference_seconds", "flowpolicy_batch_size"):
        assert f"# TYPE {name} histogram" in text
    assert 'flowpolicy_request_duration_seconds_bucket{le="0.00025",model="door-open",transport="grpc"}' in text
    assert 'flowpolicy_model_info{device="cpu",method="flowpolicy",model="door-open"' in text
    assert metric_value(text, "flowpolicy_model_info", model="door-open", precision="fp32") == 1
    assert metric_value(text, "flowpolicy_queue_capacity", model="door-open") == 256
    ok0 = metric_value(text, "flowpolicy_requests_total", model="door-open", code="OK", transport="grpc")
    dur0 = metric_value(text, "flowpolicy_request_duration_seconds_count", model="door-open", transport="grpc")
    rng = np.random.default_rng(2)
    with PolicyClient(server.address) as c:
        s = c.session()
        for _ in range(7):
            s.act(*random_obs(rng))
        s.close()
    text = scrape(server.metrics_port)
    assert metric_value(text, "flowpolicy_requests_total", model="door-open", code="OK", transport="grpc") == ok0 + 7
    assert metric_value(text, "flowpolicy_request_duration_seconds_count", model="door-open", transport="grpc") == dur0 + 7


def test_unknown_model_in_model_info_is_not_found(server):
    from flowpolicy.client import PolicyError
    with PolicyClient(server.address) as c, pytest.raises(PolicyError) as ei:
        c.model_info("assembly")
    assert ei.value.code == "NOT_FOUND" and "assembly" in ei.value.message


def test_bytes_that_are_no_act_request_end_only_that_stream(server):
    rng = np.random.default_rng(4)
    good = act_request("before", *random_obs(rng)).SerializeToString()
    with grpc.insecure_channel(server.address) as ch:
        raw = ch.stream_stream("/flowpolicy.v1.PolicyService/Act", request_serializer=lambda b: b,
                               response_deserializer=pb.ActResponse.FromString)
        call = raw(iter([good, b"\xff\xff\xff not protobuf"]), timeout=10)
        first = next(call)
        with pytest.raises(grpc.RpcError) as ei:
            next(call)
    assert first.request_id == "before" and first.status.code == 0  # answered before the stream ended
    assert ei.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "not a valid flowpolicy.v1.ActRequest" in ei.value.details()
    with PolicyClient(server.address) as c:  # the server goes on serving
        assert c.session().act(*random_obs(rng)).shape == (3, 4)
