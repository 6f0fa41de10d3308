"""fp-serve's zenoh transport over real zenoh sessions on 127.0.0.1 (multicast scouting off), next to
gRPC on the same engine: Act, equality with the gRPC path, error replies, per-session histories."""

from __future__ import annotations

import signal
import socket
import threading
import time

import numpy as np
import pytest
import zenoh

from flowpolicy.client import PolicyClient, PolicyError
from flowpolicy.client.errors import code_name
from flowpolicy.client.zenoh_client import ZenohPolicyClient
from flowpolicy.v1.zenoh_keys import act_key, encoding, info_key, zenoh_config
from flowpolicy.server.cli import main
from flowpolicy.server.codec import encode_tensor
from flowpolicy.server.engine import Engine
from flowpolicy.server.zenoh_transport import _Sessions
from flowpolicy.v1 import policy_pb2 as pb
from tests.server.serving_helpers import (
    GatedModel, fp_serve, load_model, metric_value, random_obs, scrape, start_server, wait_ready_file, wait_until)


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def start_zenoh_server(models, **kw):
    """A gRPC + zenoh server; a port taken between probing and binding is retried."""
    for attempt in range(3):
        endpoint = free_endpoint()
        try:
            return start_server(models, zenoh_listen=(endpoint,), **kw), endpoint
        except Exception as e:
            if "in use" not in str(e) or attempt == 2:
                raise


@pytest.fixture(scope="module")
def served(tiny_model):
    server, endpoint = start_zenoh_server([tiny_model])
    yield server, endpoint
    server.stop(grace=1.0)


@pytest.fixture(scope="module")
def raw(served):
    """A bare zenoh peer connected to the server: sends whatever bytes a test wants."""
    z = zenoh.open(zenoh_config(connect=[served[1]]))
    wait_until(lambda: list(z.get(info_key("door-open"), timeout=1.0)), 10, "the server's queryables")
    yield z
    z.close()


def ask(z: zenoh.Session, key: str, payload: bytes | None = None, params: str = "session=t1") -> zenoh.Reply:
    (reply,) = list(z.get(f"{key}?{params}" if params else key, payload=payload, timeout=10.0,
                          encoding=encoding("ActRequest")))
    return reply


def act_request(rid: str, points, agent_pos, **kw) -> bytes:
    return pb.ActRequest(request_id=rid, observation=pb.Observation(
        points=encode_tensor(points), agent_pos=encode_tensor(agent_pos)), **kw).SerializeToString()


def response(reply: zenoh.Reply) -> pb.ActResponse:
    assert reply.ok is not None, reply.err and reply.err.payload.to_bytes()
    assert str(reply.ok.encoding) == "application/protobuf;flowpolicy.v1.ActResponse"
    return pb.ActResponse.FromString(reply.ok.payload.to_bytes())


def test_serves_act_and_model_info_like_grpc(served, tiny_model):
    server, endpoint = served
    with ZenohPolicyClient(endpoint) as zc, PolicyClient(server.address) as gc:
        assert zc.list_models() == gc.list_models() == ["door-open"]
        assert zc.model_info() == zc.model_info("door-open") == gc.model_info()
        actions = zc.session().act(*random_obs(np.random.default_rng(0)))
    assert actions.shape == (3, 4) and actions.dtype == np.float32


def test_results_equal_the_grpc_path(served):
    """Same observations, resets and noise seeds -> the same action chunks over zenoh and gRPC."""
    server, endpoint = served
    rng = np.random.default_rng(7)
    steps = [random_obs(rng) for _ in range(6)]
    with ZenohPolicyClient(endpoint) as zc, PolicyClient(server.address) as gc:
        zs, gs = zc.session(), gc.session()
        for i, obs in enumerate(steps):
            if i == 3:  # an episode boundary on both
                zs.reset()
                gs.reset()
            z, g = zs.act(*obs, noise_seed=10 + i), gs.act(*obs, noise_seed=10 + i)
            np.testing.assert_array_equal(z, g)
            assert zs.last_model_version == gs.last_model_version
            assert not zs.history_restarted
        assert not np.allclose(zs.act(*steps[0]), zs.act(*steps[0]))  # no seed: fresh noise each time
        zs.close()
        gs.close()


def test_bad_payloads_get_error_replies_and_the_server_keeps_serving(served, raw):
    server = served[0]
    pts, ap = random_obs(np.random.default_rng(1))
    before = scrape(server.metrics_port)
    invalid = lambda text: metric_value(text, "flowpolicy_requests_total", transport="zenoh",  # noqa: E731
                                        code="INVALID_ARGUMENT", model="door-open") or 0.0

    # Bytes that are no ActRequest: no request id to answer, so an error reply with a Status.
    err = ask(raw, act_key("door-open"), b"\xff\xff\xff\xff garbage").err
    assert err is not None and str(err.encoding) == "application/protobuf;flowpolicy.v1.Status"
    status = pb.Status.FromString(err.payload.to_bytes())
    assert code_name(status.code) == "INVALID_ARGUMENT" and "flowpolicy.v1.ActRequest" in status.message

    # A request that parses gets an ActResponse with its status, like an in-stream gRPC error.
    r = response(ask(raw, act_key("door-open"), act_request("bad-shape", pts[:10], ap)))
    assert (r.request_id, code_name(r.status.code)) == ("bad-shape", "INVALID_ARGUMENT")
    assert r.status.message == "observation.points.shape: expected (64, 3), got (10, 3)"
    assert not r.HasField("actions")
    r = response(ask(raw, act_key("door-open"), act_request("nope", pts, ap, model="nope")))
    assert code_name(r.status.code) == "NOT_FOUND" and "no model named 'nope'" in r.status.message
    r = response(ask(raw, act_key("door-open"), act_request("no-session", pts, ap), params=""))
    assert code_name(r.status.code) == "INVALID_ARGUMENT" and "session" in r.status.message
    r = response(ask(raw, act_key("door-open"), act_request("bad-id", pts, ap), params="session=a/b"))
    assert code_name(r.status.code) == "INVALID_ARGUMENT"
    r = response(ask(raw, act_key("door-open"), act_request("nan", np.full_like(pts, np.nan), ap)))
    assert code_name(r.status.code) == "INVALID_ARGUMENT" and "finite" in r.status.message

    # A model nobody serves has no queryable: the client says NOT_FOUND, naming what is served.
    with ZenohPolicyClient(served[1]) as zc:
        t0 = time.monotonic()
        with pytest.raises(PolicyError) as ei:
            zc.session("nope").act(pts, ap)
        assert ei.value.code == "NOT_FOUND" and "served: door-open" in ei.value.message
        assert time.monotonic() - t0 < 2.0
        assert zc.session().act(pts, ap).shape == (3, 4)  # still serving

    r = response(ask(raw, act_key("door-open"), act_request("good", pts, ap, noise_seed=3)))
    assert (r.request_id, r.status.code, tuple(r.actions.shape)) == ("good", 0, (3, 4))
    assert invalid(scrape(server.metrics_port)) - invalid(before) == 5


def test_session_history_is_per_session_id_and_reset_works(served, raw):
    rng = np.random.default_rng(2)
    o1, o2, o3 = (random_obs(rng) for _ in range(3))
    key = act_key("door-open")

    def act(session: str, obs, seed: int, **kw) -> pb.ActResponse:
        r = response(ask(raw, key, act_request(f"{session}-{seed}", *obs, noise_seed=seed, **kw), f"session={session}"))
        assert r.status.code == 0, r.status.message
        return r

    a1 = act("A", o1, 1)
    b1 = act("B", o3, 1)   # interleaved: B's frames must not enter A's history
    a2 = act("A", o2, 2)   # A's history [o1, o2]
    assert a1.history_reset and b1.history_reset and not a2.history_reset
    fresh = act("C", o1, 2)  # a new session with the same frames gives the same chunk
    c2 = act("C", o2, 2)
    assert c2.actions.data == a2.actions.data and fresh.history_reset
    reset = act("A", o2, 2, reset=True)  # history [o2, o2]
    assert reset.history_reset and reset.actions.data != a2.actions.data
    assert act("D", o2, 2).actions.data == reset.actions.data


def test_close_frees_the_session(served):
    server, endpoint = served

    def gauge():
        return metric_value(scrape(server.metrics_port), "flowpolicy_active_streams", transport="zenoh")

    base = gauge()
    with ZenohPolicyClient(endpoint) as zc:
        s = zc.session()
        s.act(*random_obs(np.random.default_rng(0)))
        assert gauge() == base + 1
        s.close()
        wait_until(lambda: gauge() == base, 5, "the session to be freed")
        s.act(*random_obs(np.random.default_rng(0)))  # a closed session starts over, like gRPC
        assert not s.history_restarted
        s.close()
    wait_until(lambda: gauge() == base, 5, "the session to be freed")


def test_sessions_expire_when_idle_and_the_oldest_go_beyond_the_cap(tiny_model):
    engine = Engine({"door-open": tiny_model})
    sessions = _Sessions(engine, None, idle_s=10.0, max_sessions=2)
    a = sessions.stream("a", now=0.0)
    assert sessions.stream("a", now=5.0) == a  # the same id keeps its engine stream
    sessions.stream("b", now=8.0)
    assert engine.stream_count == 2
    sessions.expire(now=14.0)  # a was last used at 5: idle for 9 s, kept
    assert len(sessions) == 2
    sessions.expire(now=15.5)
    assert len(sessions) == 1 and engine.stream_count == 1
    sessions.stream("c", now=16.0)
    sessions.stream("d", now=16.5)  # beyond the cap: b, the least recently used, goes
    assert len(sessions) == 2 and sessions.stream("b", now=17.0) != a
    sessions.close_all()
    assert engine.stream_count == 0


def test_zenoh_and_grpc_share_the_batcher_and_zenoh_threads_stay_free(tiny_checkpoint):
    gated = GatedModel(load_model(tiny_checkpoint))
    server, endpoint = start_zenoh_server([gated])
    obs = random_obs(np.random.default_rng(0))
    try:
        with ZenohPolicyClient(endpoint, timeout_s=30) as zc, PolicyClient(server.address, timeout_s=30) as gc:
            results = {}
            first = threading.Thread(target=lambda: results.update(first=gc.session().act(*obs)))
            first.start()
            assert gated.entered.wait(10)  # the batcher is busy with the first request
            zs, gs = zc.session(), gc.session()
            threads = [threading.Thread(target=lambda: results.update(z=zs.act(*obs, noise_seed=4))),
                       threading.Thread(target=lambda: results.update(g=gs.act(*obs, noise_seed=4)))]
            for t in threads:
                t.start()
            wait_until(lambda: server.server.engine.batchers["door-open"].depth == 2, 10, "both requests queued")
            # While inference is held, zenoh still answers other queries: its threads are not blocked.
            assert zc.model_info("door-open").n_points == 64
            gated.gate.set()
            for t in (first, *threads):
                t.join(10)
            np.testing.assert_array_equal(results["z"], results["g"])
            assert zs.last_timings.batch_size == gs.last_timings.batch_size == 2  # one forward pass for both
    finally:
        gated.gate.set()
        server.stop(grace=1.0)


def test_fp_serve_zenoh_flags(tmp_path, tiny_checkpoint):
    endpoint = free_endpoint()
    ready = tmp_path / "ready.json"
    p = fp_serve(["--ckpt", tiny_checkpoint, "--port", "0", "--metrics-port", "0", "--ready-file", str(ready),
                  "--zenoh-listen", endpoint, "--max-connection-age-s", "60"])
    try:
        info = wait_ready_file(ready, p)
        with ZenohPolicyClient(endpoint, timeout_s=10) as zc:
            assert zc.session().act(*random_obs(np.random.default_rng(0))).shape == (3, 4)
        text = scrape(info["metrics_port"])
        assert metric_value(text, "flowpolicy_requests_total", transport="zenoh", code="OK") == 1.0
        p.send_signal(signal.SIGTERM)
        assert p.wait(30) == 0
    finally:
        if p.poll() is None:
            p.kill()


@pytest.mark.parametrize("extra, expected", [
    (["--zenoh-listen", "nonsense"], "zenoh endpoint: Endpoints must be of the form"),
    (["--zenoh-listen", "tcp/127.0.0.1:7447", "--auth-token-file", "tokens.txt"], "does not guard the zenoh"),
    (["--zenoh-config", "missing.json5"], "--zenoh-config missing.json5: no such file"),
])
def test_fp_serve_refuses_bad_zenoh_settings_in_one_line(tmp_path, tiny_checkpoint, extra, expected, capsys,
                                                          monkeypatch):
    (tmp_path / "tokens.txt").write_text("secret\n")
    monkeypatch.chdir(tmp_path)  # refused before any model is loaded or port bound: run main() here
    assert main(["--ckpt", tiny_checkpoint, "--port", "0", "--metrics-port", "-1", *extra]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1, err
    assert err.startswith("fp-serve: error: ") and expected in err and "Traceback" not in err


def test_shutdown_answers_in_flight_zenoh_queries_and_refuses_new_ones(tiny_checkpoint):
    gated = GatedModel(load_model(tiny_checkpoint))
    server, endpoint = start_zenoh_server([gated], grace=10.0)
    z = zenoh.open(zenoh_config(connect=[endpoint]))
    pts, ap = random_obs(np.random.default_rng(0))
    try:
        wait_until(lambda: list(z.get(info_key("door-open"), timeout=1.0)), 10, "the server's queryables")
        in_flight = z.get(f"{act_key('door-open')}?session=s1", payload=act_request("r1", pts, ap), timeout=10.0)
        assert gated.entered.wait(10)
        stopper = threading.Thread(target=server.stop)
        stopper.start()
        wait_until(lambda: server.server.engine.draining, 5, "the drain to begin")
        r = response(ask(z, act_key("door-open"), act_request("r2", pts, ap), "session=s2"))
        assert code_name(r.status.code) == "UNAVAILABLE" and r.request_id == "r2"
        gated.gate.set()
        (reply,) = list(in_flight)
        assert response(reply).status.code == 0  # accepted before the drain: answered
        stopper.join(15)
        assert not stopper.is_alive()
    finally:
        gated.gate.set()
        z.close()


def test_fp_serve_zenoh_port_in_use_is_one_line_exit_2(tiny_checkpoint, capsys):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["--ckpt", tiny_checkpoint, "--port", "0", "--metrics-port", "-1",
                     "--zenoh-listen", f"tcp/127.0.0.1:{port}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert [line for line in err if line.startswith("fp-serve: error: ")] == [err[-1]], err
    assert f"zenoh: cannot listen on tcp/127.0.0.1:{port}" in err[-1] and "Address already in use" in err[-1]
