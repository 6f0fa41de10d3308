"""The zenoh vs gRPC benchmark runs end to end (tiny model, a few requests): every figure present."""

from __future__ import annotations

from flowpolicy.bench import transports


def test_transport_benchmark_reports_every_measurement(capsys):
    r = transports.run("tiny", 64, threads=1, n_latency=20, rounds=1)
    assert set(r["latency"]) == {"grpc_act", "zenoh_act", "grpc_pingpong", "zenoh_pingpong"}
    for name, s in r["latency"].items():
        assert s["n"] == 20 and 0 < s["p50_ms"] <= s["p99_ms"], name
    # Act does inference on top of the transport: slower than the bare floor of the same transport.
    assert r["latency"]["zenoh_act"]["p50_ms"] > r["latency"]["zenoh_pingpong"]["p50_ms"]
    transports.print_report(r)
    assert "zenoh_act" in capsys.readouterr().out
