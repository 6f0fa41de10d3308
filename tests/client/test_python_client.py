"""flowpolicy.client against real servers: API, typed errors, deadlines, reconnect, no torch."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from flowpolicy.client import ActionChunkQueue, AsyncPolicyClient, PolicyClient, PolicyError, ServerUnavailable
from tests.server.serving_helpers import GatedModel, load_model, random_obs, start_server


@pytest.fixture(scope="module")
def server(tiny_checkpoint):
    s = start_server([load_model(tiny_checkpoint)])
    yield s
    s.stop(grace=1)


def test_importing_the_client_does_not_import_torch():
    code = "import sys, flowpolicy.client; assert 'torch' not in sys.modules, 'torch was imported'; print('ok')"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


def test_sync_and_async_clients_agree(server):
    rng = np.random.default_rng(0)
    obs = [random_obs(rng) for _ in range(4)]
    with PolicyClient(server.address) as c:
        s = c.session()
        sync = [s.act(p, a, noise_seed=i) for i, (p, a) in enumerate(obs)]
        assert s.last_timings.batch_size >= 1 and s.last_timings.round_trip_ms > 0
        assert s.last_model_version == c.model_info().version
        s.close()

    async def run():
        async with AsyncPolicyClient(server.address) as c:
            assert await c.list_models() == ["door-open"]
            assert (await c.model_info()).executed_steps == 3
            async with c.session("door-open") as s:
                return [await s.act(p, a, noise_seed=i) for i, (p, a) in enumerate(obs)]
    for x, y in zip(sync, asyncio.run(run())):
        np.testing.assert_array_equal(x, y)


def test_reset_starts_a_new_history(server):
    rng = np.random.default_rng(1)
    o1, o2 = random_obs(rng), random_obs(rng)
    with PolicyClient(server.address) as c:
        s = c.session()
        s.act(*o1)
        continued = s.act(*o2, noise_seed=5)   # history [o1, o2]
        s.reset()
        fresh = s.act(*o2, noise_seed=5)       # history [o2, o2]
        fresh_again = c.session().act(*o2, noise_seed=5)
        assert not s.history_restarted
    np.testing.assert_array_equal(fresh, fresh_again)
    assert not np.allclose(continued, fresh)


def test_server_errors_raise_typed_exceptions_and_the_session_goes_on(server):
    with PolicyClient(server.address) as c:
        s = c.session()
        with pytest.raises(PolicyError) as ei:
            s.act(np.zeros((10, 3), np.float32), np.zeros(9, np.float32))
        assert ei.value.code == "INVALID_ARGUMENT" and "expected (64, 3)" in ei.value.message
        assert ei.value.status_code.name == "INVALID_ARGUMENT"
        assert s.act(*random_obs(np.random.default_rng(0))).shape == (3, 4)
        with pytest.raises(PolicyError, match="NOT_FOUND"):
            c.session("nope").act(*random_obs(np.random.default_rng(0)))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_dead_server_is_server_unavailable_quickly():
    addr = f"127.0.0.1:{_free_port()}"
    with PolicyClient(addr, timeout_s=1.0) as c:
        t0 = time.monotonic()
        with pytest.raises(ServerUnavailable) as ei:
            c.list_models()
        assert time.monotonic() - t0 < 5
        assert addr in str(ei.value) and "\n" not in str(ei.value)
        with pytest.raises(ServerUnavailable):
            c.session().act(np.zeros((64, 3), np.float32), np.zeros(9, np.float32))


def test_reconnects_with_backoff_and_says_the_history_restarted(tiny_checkpoint):
    from flowpolicy.server.app import BackgroundServer, ServeOptions
    first = start_server([load_model(tiny_checkpoint)])
    port = first.port
    obs = random_obs(np.random.default_rng(0))
    c = PolicyClient(f"127.0.0.1:{port}", max_reconnects=8, backoff_base_s=0.05)
    s = c.session()
    s.act(*obs)
    s.act(*obs)
    assert s.reconnects == 0 and not s.history_restarted
    first.stop(grace=1)
    second = BackgroundServer({"door-open": load_model(tiny_checkpoint)}, ServeOptions(port=port, metrics_port=-1))
    second.start()  # same address, a new server: it knows nothing of the old stream
    try:
        assert s.act(*obs).shape == (3, 4)
        # round_robin reconnects a lost subchannel with gRPC's own backoff (1 s at first): stream
        # attempts made before it is READY again fail fast and count as reopened streams too.
        reconnects = s.reconnects
        assert reconnects >= 1 and s.history_restarted
        s.act(*obs)
        assert not s.history_restarted and s.reconnects == reconnects
    finally:
        c.close()
        second.stop(grace=1)


def test_deadline_exceeded_when_the_server_holds_the_request(tiny_checkpoint):
    gated = GatedModel(load_model(tiny_checkpoint, max_batch_size=1))
    srv = start_server([gated], max_batch_size=1)
    try:
        with PolicyClient(srv.address) as c:
            blocker = c.session()
            import threading
            t = threading.Thread(target=lambda: blocker.act(*random_obs(np.random.default_rng(0)), timeout_s=30))
            t.start()
            assert gated.entered.wait(10)
            s = c.session()
            t0 = time.monotonic()
            with pytest.raises(PolicyError) as ei:
                s.act(*random_obs(np.random.default_rng(1)), timeout_s=0.3)
            # Answered by the server at the request's deadline, while its worker is still busy.
            assert ei.value.code == "DEADLINE_EXCEEDED" and "no result within the deadline" in ei.value.message
            assert time.monotonic() - t0 < 1.2
            gated.gate.set()
            t.join(10)
            assert s.act(*random_obs(np.random.default_rng(1))).shape == (3, 4)
    finally:
        gated.gate.set()
        srv.stop(grace=1)


def test_action_chunk_queue_hands_out_each_chunk_in_order(server):
    obs = random_obs(np.random.default_rng(0))
    with PolicyClient(server.address) as c:
        ref = c.session().act(*obs, noise_seed=1)
        q = ActionChunkQueue(c.session())
        got = [q.next(*obs, noise_seed=1) for _ in range(3)]
        assert q.requests == 1 and q.needs_observation()
        np.testing.assert_array_equal(np.stack(got), ref)
        q.next(*obs)
        assert q.requests == 2
        q.reset()
        assert q.needs_observation()


def test_a_server_that_never_answers_hits_the_client_deadline():
    """The client's own watchdog ends a stream whose server accepted the request but went silent."""
    import threading
    from concurrent import futures

    import grpc

    got = threading.Event()

    def silent(request_iterator, context):
        for _ in request_iterator:
            got.set()  # read the request, never answer
        return iter(())

    server = grpc.server(futures.ThreadPoolExecutor(4))
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(
        "flowpolicy.v1.PolicyService", {"Act": grpc.stream_stream_rpc_method_handler(silent)}),))
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    try:
        with PolicyClient(f"127.0.0.1:{port}") as c:
            s = c.session()
            t0 = time.monotonic()
            with pytest.raises(PolicyError) as ei:
                s.act(np.zeros((64, 3), np.float32), np.zeros(9, np.float32), timeout_s=0.2)
            elapsed = time.monotonic() - t0
        assert got.is_set()
        assert ei.value.code == "DEADLINE_EXCEEDED" and "no answer" in ei.value.message
        assert 0.2 <= elapsed < 3.0
    finally:
        server.stop(0)
