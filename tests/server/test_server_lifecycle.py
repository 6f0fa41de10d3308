"""Backpressure, deadlines, graceful drain and stream cleanup on real in-process servers."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading

import grpc
import numpy as np
import pytest

from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1 import policy_pb2_grpc as pb_grpc
from tests.server.serving_helpers import (
    GatedModel, health_status, load_model, metric_value, random_obs, scrape, start_server, wait_until)
from tests.server.test_server_act import act_request


@pytest.fixture
def gated(tiny_checkpoint):
    return GatedModel(load_model(tiny_checkpoint, max_batch_size=1))


class Stream:
    """A raw Act stream fed from a queue, its responses collected by a thread."""

    def __init__(self, address: str):
        import queue
        self.q: queue.SimpleQueue = queue.SimpleQueue()
        self.channel = grpc.insecure_channel(address)
        self.call = pb_grpc.PolicyServiceStub(self.channel).Act(iter(self.q.get, None))
        self.responses: list[pb.ActResponse] = []
        self.error: grpc.RpcError | None = None
        self.thread = threading.Thread(target=self._collect, daemon=True)
        self.thread.start()

    def _collect(self):
        try:
            for r in self.call:
                self.responses.append(r)
        except grpc.RpcError as e:
            self.error = e

    def send(self, req):
        self.q.put(req)

    def close(self):
        self.q.put(None)
        self.thread.join(10)
        self.channel.close()


def test_full_queue_answers_resource_exhausted_in_stream(gated):
    srv = start_server([gated], max_batch_size=1, max_queue=2)
    try:
        rng = np.random.default_rng(0)
        obs = random_obs(rng)
        s = Stream(srv.address)
        s.send(act_request("a0", *obs))
        assert gated.entered.wait(10)          # a0 is being computed (held at the gate)
        for i in range(1, 6):                  # a1, a2 fill the queue; a3..a5 are refused
            s.send(act_request(f"a{i}", *obs))
        wait_until(lambda: srv.server.engine.batchers["door-open"].depth == 2, what="two queued requests")
        refused = lambda: metric_value(scrape(srv.metrics_port), "flowpolicy_requests_total",
                                       model="door-open", code="RESOURCE_EXHAUSTED")
        wait_until(lambda: refused() == 3, what="three refusals")  # answered at once, sent in order
        gated.gate.set()
        wait_until(lambda: len(s.responses) == 6, what="six responses")
        s.send(act_request("after", *obs))  # the queue has room again
        wait_until(lambda: len(s.responses) == 7, what="seven responses")
        codes = [(r.request_id, grpc.StatusCode.OK.value[0] == r.status.code) for r in s.responses]
        assert [c[0] for c in codes] == ["a0", "a1", "a2", "a3", "a4", "a5", "after"]
        assert [c[1] for c in codes] == [True, True, True, False, False, False, True]
        for r in s.responses[3:6]:
            assert r.status.code == grpc.StatusCode.RESOURCE_EXHAUSTED.value[0]
            assert "queue full (2 requests waiting)" in r.status.message
        s.close()
    finally:
        gated.gate.set()
        srv.stop(grace=1)


def test_full_queue_still_takes_observe_only_frames(gated):
    srv = start_server([gated], max_batch_size=1, max_queue=1)
    try:
        obs = random_obs(np.random.default_rng(0))
        s = Stream(srv.address)
        s.send(act_request("a0", *obs))
        assert gated.entered.wait(10)          # a0 is being computed (held at the gate)
        s.send(act_request("a1", *obs))        # fills the one-request queue
        wait_until(lambda: srv.server.engine.batchers["door-open"].depth == 1, what="one queued request")
        s.send(act_request("o1", *obs, observe_only=True))  # needs no queue slot: taken
        s.send(act_request("a2", *obs))        # needs one: refused
        refused = lambda: metric_value(scrape(srv.metrics_port), "flowpolicy_requests_total",
                                       model="door-open", code="RESOURCE_EXHAUSTED")
        wait_until(lambda: refused() == 1, what="one refusal")
        gated.gate.set()
        wait_until(lambda: len(s.responses) == 4, what="four responses")
        by_id = {r.request_id: r for r in s.responses}
        assert [r.request_id for r in s.responses] == ["a0", "a1", "o1", "a2"]
        assert by_id["o1"].status.code == 0 and by_id["o1"].timings.batch_size == 0
        assert by_id["a2"].status.code == grpc.StatusCode.RESOURCE_EXHAUSTED.value[0]
        s.close()
    finally:
        gated.gate.set()
        srv.stop(grace=1)


def test_request_past_its_deadline_is_not_computed(gated):
    srv = start_server([gated], max_batch_size=1)
    try:
        obs = random_obs(np.random.default_rng(0))
        s = Stream(srv.address)
        s.send(act_request("slow", *obs))
        assert gated.entered.wait(10)
        s.send(act_request("late", *obs, timeout_ms=300))
        s.send(act_request("patient", *obs, timeout_ms=60_000))
        depth = lambda: srv.server.engine.batchers["door-open"].depth
        wait_until(lambda: depth() == 2, what="two queued requests")
        # the 300 ms budget of "late" runs out while it is queued: it leaves the queue then,
        # while the worker is still busy with "slow"
        wait_until(lambda: depth() == 1, what="the late request to leave the queue")
        gated.gate.set()
        wait_until(lambda: len(s.responses) == 3, what="three responses")
        late = s.responses[1]
        assert late.request_id == "late" and late.status.code == grpc.StatusCode.DEADLINE_EXCEEDED.value[0]
        assert "deadline" in late.status.message
        assert late.timings.server_ms >= 300  # how long after its arrival it was answered
        assert s.responses[0].status.code == 0 and s.responses[2].status.code == 0
        text = scrape(srv.metrics_port)
        assert metric_value(text, "flowpolicy_requests_total", model="door-open", code="DEADLINE_EXCEEDED") == 1
        assert metric_value(text, "flowpolicy_batch_size_count", model="door-open") == 2  # "late" never ran
        s.close()
    finally:
        gated.gate.set()
        srv.stop(grace=1)


def test_shutdown_drains_in_flight_then_refuses(gated):
    srv = start_server([gated], max_batch_size=1, grace=20)
    try:
        obs = random_obs(np.random.default_rng(0))
        streams = [Stream(srv.address) for _ in range(3)]
        for k, s in enumerate(streams):
            s.send(act_request(f"s{k}", *obs))
        wait_until(lambda: srv.server.engine.in_flight == 3, what="three requests in flight")
        result = {}
        stopper = threading.Thread(target=lambda: result.setdefault("drained", srv.stop()), daemon=True)
        stopper.start()
        wait_until(lambda: health_status(srv.address) == "NOT_SERVING", what="NOT_SERVING while draining")
        streams[0].send(act_request("too-late", *obs))  # arrives while draining
        gated.gate.set()
        stopper.join(20)
        assert result["drained"] is True
        for k, s in enumerate(streams):
            s.thread.join(10)
            assert s.responses[0].request_id == f"s{k}" and s.responses[0].status.code == 0
            assert s.error is not None and s.error.code() == grpc.StatusCode.UNAVAILABLE
        # A request that arrived after the drain began is answered UNAVAILABLE (or never read).
        extra = streams[0].responses[1:]
        assert all(r.status.code == grpc.StatusCode.UNAVAILABLE.value[0] for r in extra)
    finally:
        gated.gate.set()


CLIENT = textwrap.dedent("""
    import sys, numpy as np
    from flowpolicy.client import PolicyClient
    c = PolicyClient(sys.argv[1])
    s = c.session()
    s.act(np.zeros((64, 3), np.float32), np.zeros(9, np.float32))
    print("acted", flush=True)
    sys.stdin.read()  # wait to be killed
""")


def test_killed_client_frees_its_stream(tiny_checkpoint):
    srv = start_server([load_model(tiny_checkpoint)])
    try:
        procs = [subprocess.Popen([sys.executable, "-c", CLIENT, srv.address], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True) for _ in range(3)]
        for p in procs:
            assert p.stdout.readline().strip() == "acted"
        gauge = lambda: metric_value(scrape(srv.metrics_port), "flowpolicy_active_streams", transport="grpc")
        assert gauge() == 3 and srv.server.engine.stream_count == 3
        procs[0].kill()
        procs[1].kill()
        for p in procs[:2]:
            p.wait(10)
        wait_until(lambda: gauge() == 1, what="active streams back to the one live client")
        assert srv.server.engine.stream_count == 1
        procs[2].kill()
        procs[2].wait(10)
        wait_until(lambda: gauge() == 0 and srv.server.engine.stream_count == 0, what="no streams left")
    finally:
        for p in procs:
            p.kill()
        srv.stop(grace=1)


def test_two_models_are_addressed_by_name(tmp_path, tiny_checkpoint):
    from flowpolicy.client import PolicyClient, PolicyError
    from tests.helpers import make_tiny_checkpoint
    other = make_tiny_checkpoint(tmp_path / "assembly.pt", task="assembly", n_points=32, state_dim=5, seed=1)
    srv = start_server([load_model(tiny_checkpoint), load_model(other)])
    try:
        with PolicyClient(srv.address) as c:
            assert sorted(c.list_models()) == ["assembly", "door-open"]
            a = c.session("assembly").act(np.zeros((32, 3), np.float32), np.zeros(5, np.float32))
            d = c.session("door-open").act(np.zeros((64, 3), np.float32), np.zeros(9, np.float32))
            assert a.shape == d.shape == (3, 4)
            with pytest.raises(PolicyError, match="INVALID_ARGUMENT: model: expected one of assembly, door-open"):
                c.session().act(np.zeros((64, 3), np.float32), np.zeros(9, np.float32))
    finally:
        srv.stop(grace=1)
