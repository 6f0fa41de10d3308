"""flowpolicy.client over zenoh against real servers: the gRPC session API, connect(), typed errors,
deadlines, a server restart, and no torch."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from flowpolicy.client import ActionChunkQueue, PolicyClient, PolicyError, ServerUnavailable, connect
from flowpolicy.client.zenoh_client import ZenohPolicyClient
from flowpolicy.v1.zenoh_keys import parse_target
from tests.server.serving_helpers import GatedModel, load_model, random_obs
from tests.server.test_zenoh import free_endpoint, start_zenoh_server


@pytest.fixture(scope="module")
def served(tiny_checkpoint):
    server, endpoint = start_zenoh_server([load_model(tiny_checkpoint)])
    yield server, endpoint
    server.stop(grace=1)


def test_importing_the_client_loads_neither_torch_nor_zenoh_until_asked():
    code = ("import sys, flowpolicy.client as c; assert 'torch' not in sys.modules and 'zenoh' not in sys.modules; "
            "c.ZenohPolicyClient; import flowpolicy.client.zenoh_client; assert 'torch' not in sys.modules; "
            "print('ok')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_connect_picks_the_transport_from_the_target(served):
    server, endpoint = served
    with connect("zenoh/" + endpoint) as z, connect(server.address) as g:
        assert isinstance(z, ZenohPolicyClient) and isinstance(g, PolicyClient)
        assert z.target == "zenoh/" + endpoint and z.model_info() == g.model_info()
    with pytest.raises(ValueError, match="apply to gRPC only"):
        connect("zenoh/" + endpoint, token="secret")
    assert parse_target("zenoh/tcp/a:7447,tcp/b:7447") == ["tcp/a:7447", "tcp/b:7447"]
    with pytest.raises(ValueError, match="expected zenoh/<protocol>/<address>"):
        parse_target("zenoh/")


def test_same_session_api_as_grpc(served):
    server, endpoint = served
    obs = [random_obs(np.random.default_rng(i)) for i in range(3)]
    with ZenohPolicyClient(endpoint) as zc, PolicyClient(server.address) as gc:
        with zc.session() as s:
            got = [s.act(p, a, noise_seed=i, timeout_s=2.0) for i, (p, a) in enumerate(obs)]
            t = s.last_timings
            assert t.batch_size == 1 and 0 < t.server_ms < t.round_trip_ms and t.compute_ms > 0
            assert s.last_model_version == zc.model_info().version and s.reconnects == 0
        gs = gc.session()
        want = [gs.act(p, a, noise_seed=i) for i, (p, a) in enumerate(obs)]
        for x, y in zip(got, want):
            np.testing.assert_array_equal(x, y)
        # The chunk queue works on any session with act().
        ref = zc.session().act(*obs[0], noise_seed=1)
        q = ActionChunkQueue(zc.session())
        np.testing.assert_array_equal(np.stack([q.next(*obs[0], noise_seed=1) for _ in range(3)]), ref)
        assert q.requests == 1


def test_server_errors_raise_typed_exceptions_and_the_session_goes_on(served):
    with ZenohPolicyClient(served[1]) as c:
        s = c.session()
        with pytest.raises(PolicyError) as ei:
            s.act(np.zeros((10, 3), np.float32), np.zeros(9, np.float32))
        assert ei.value.code == "INVALID_ARGUMENT" and "expected (64, 3)" in ei.value.message
        with pytest.raises(PolicyError) as ei:
            s.act(np.zeros(3, np.float32), np.zeros(9, np.float32))  # refused before sending
        assert ei.value.code == "INVALID_ARGUMENT"
        assert s.act(*random_obs(np.random.default_rng(0))).shape == (3, 4)
        with pytest.raises(PolicyError, match="NOT_FOUND"):
            c.model_info("nope")


def test_no_server_is_server_unavailable_within_the_timeout():
    endpoint = free_endpoint()
    t0 = time.monotonic()
    with ZenohPolicyClient(endpoint, timeout_s=0.5) as c:
        with pytest.raises(ServerUnavailable) as ei:
            c.list_models()
        assert endpoint in str(ei.value) and "\n" not in str(ei.value)
        with pytest.raises(ServerUnavailable):
            c.session("door-open").act(np.zeros((64, 3), np.float32), np.zeros(9, np.float32))
    assert time.monotonic() - t0 < 5


def test_a_restarted_server_is_found_again_and_the_session_says_its_history_restarted(tiny_checkpoint):
    first, endpoint = start_zenoh_server([load_model(tiny_checkpoint)])
    obs = random_obs(np.random.default_rng(0))
    c = ZenohPolicyClient(endpoint, timeout_s=10)
    s = c.session()
    try:
        s.act(*obs)
        s.act(*obs)
        assert not s.history_restarted
        first.stop(grace=1)
        from tests.server.serving_helpers import start_server
        second = start_server([load_model(tiny_checkpoint)], zenoh_listen=(endpoint,))  # same endpoint, new server
        try:
            assert s.act(*obs).shape == (3, 4)  # zenoh reconnects; the new server knows nothing of the session
            assert s.history_restarted and s.reconnects == 1
            s.act(*obs)
            assert not s.history_restarted
        finally:
            second.stop(grace=1)
    finally:
        c.close()


def test_deadline_exceeded_when_the_server_holds_the_request(tiny_checkpoint):
    gated = GatedModel(load_model(tiny_checkpoint, max_batch_size=1))
    server, endpoint = start_zenoh_server([gated], max_batch_size=1)
    try:
        with ZenohPolicyClient(endpoint) as c:
            blocker = threading.Thread(target=lambda: c.session().act(*random_obs(np.random.default_rng(0)),
                                                                      timeout_s=30))
            blocker.start()
            assert gated.entered.wait(10)
            t0 = time.monotonic()
            with pytest.raises(PolicyError) as ei:
                c.session().act(*random_obs(np.random.default_rng(1)), timeout_s=0.3)
            # Answered by the server at the request's deadline (timeout_ms), while its worker is busy.
            assert ei.value.code == "DEADLINE_EXCEEDED" and "no result within the deadline" in ei.value.message
            assert time.monotonic() - t0 < 1.2
            gated.gate.set()
            blocker.join(10)
    finally:
        gated.gate.set()
        server.stop(grace=1)
