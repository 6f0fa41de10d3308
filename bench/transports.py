"""Act latency over zenoh vs gRPC, same run: one fp-serve process serving both transports from the
same engine, the clients in this process, plus each transport's bare floor (a ping-pong server in
its own process answering a fixed reply of the ActResponse's size).

    python -m flowpolicy.bench.transports --preset cpu-small --n-points 512 --json transports.json

Rounds interleave the four measurements, so load from other processes on a shared machine hits
each alike; each figure pools the rounds' samples.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import sys
import tempfile
import threading
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from flowpolicy.client import PolicyClient
from flowpolicy.client.zenoh_client import ZenohPolicyClient
from flowpolicy.v1.zenoh_keys import zenoh_config
from flowpolicy.bench import pingpong
from flowpolicy.policy.random_checkpoint import make_random_checkpoint
from flowpolicy.bench.serving import floor_messages, observation, process, summarize

PINGPONG_KEY = "flowpolicy-bench/pingpong"


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


# ---- bare zenoh floor ------------------------------------------------------------------------------
def serve_pingpong(endpoint: str, reply_bytes: int, ready_file: str) -> None:
    """A queryable answering every query at once, from zenoh's own thread, with reply_bytes bytes."""
    import zenoh
    reply = b"\x01" * reply_bytes
    z = zenoh.open(zenoh_config(listen=[endpoint]))

    def on_query(q):
        with q:
            q.reply(PINGPONG_KEY, reply)

    qa = z.declare_queryable(PINGPONG_KEY, on_query, complete=True)
    Path(ready_file + ".tmp").write_text(json.dumps({"endpoint": endpoint}))
    os.replace(ready_file + ".tmp", ready_file)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    stop.wait()
    qa.undeclare()
    z.close()


def zenoh_round_trips(client: ZenohPolicyClient, payload: bytes, n: int) -> list[float]:
    """n closed-loop query/reply round trips to the ping-pong queryable; seconds each."""
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        (reply,) = client.query(PINGPONG_KEY, payload=payload, timeout_s=10.0)
        reply.ok.payload.to_bytes()  # what a real client does with the answer
        out.append(time.perf_counter() - t0)
    return out


def act_latency(session, obs, n: int) -> list[float]:
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        session.act(*obs[i % len(obs)])
        times.append(time.perf_counter() - t0)
    return times


# ---- the run ----------------------------------------------------------------------------------------
def run(preset: str, n_points: int, threads: int, n_latency: int, rounds: int = 3) -> dict:
    with tempfile.TemporaryDirectory(prefix="fp-bench-transports-") as tmp, ExitStack() as stack:
        tmp = Path(tmp)
        ckpt = make_random_checkpoint(tmp / "bench.pt", preset, n_points)
        rng = np.random.default_rng(0)
        obs = [observation(rng, n_points) for _ in range(64)]
        req, resp = floor_messages(obs[0])
        payload = req.SerializeToString()
        py = [sys.executable, "-m"]
        z_endpoint, pp_endpoint = free_endpoint(), free_endpoint()
        served = stack.enter_context(process(
            py + ["flowpolicy.server.cli", "--ckpt", f"{ckpt}=bench", "--port", "0", "--metrics-port", "-1",
                  "--zenoh-listen", z_endpoint, "--ready-file", str(tmp / "serve.json"), "--log-level", "WARNING"],
            tmp / "serve.json", env={"OMP_NUM_THREADS": str(threads)}))
        grpc_pp = stack.enter_context(process(
            py + ["flowpolicy.bench.pingpong", "--reply-bytes", str(resp.ByteSize()), "--ready-file",
                  str(tmp / "pp.json")], tmp / "pp.json"))
        stack.enter_context(process(
            py + ["flowpolicy.bench.transports", "--pingpong-server", pp_endpoint, "--reply-bytes",
                  str(resp.ByteSize()), "--ready-file", str(tmp / "zpp.json")], tmp / "zpp.json"))
        grpc_client = stack.enter_context(PolicyClient(f"127.0.0.1:{served['port']}", timeout_s=30))
        zenoh_client = stack.enter_context(ZenohPolicyClient(z_endpoint, timeout_s=30))
        zenoh_pp = stack.enter_context(ZenohPolicyClient(pp_endpoint, timeout_s=30))
        gs, zs = grpc_client.session(), zenoh_client.session()
        pp_addr = f"127.0.0.1:{grpc_pp['port']}"
        for warm in (lambda: act_latency(gs, obs, 20), lambda: act_latency(zs, obs, 20),
                     lambda: pingpong.sync_round_trips(pp_addr, payload, 20),
                     lambda: zenoh_round_trips(zenoh_pp, payload, 20)):
            warm()
        per_round = max(1, n_latency // rounds)
        samples: dict[str, list[float]] = {k: [] for k in ("grpc_act", "zenoh_act", "grpc_pingpong", "zenoh_pingpong")}
        for _ in range(rounds):
            samples["grpc_act"] += act_latency(gs, obs, per_round)
            samples["zenoh_act"] += act_latency(zs, obs, per_round)
            samples["grpc_pingpong"] += pingpong.sync_round_trips(pp_addr, payload, per_round)
            samples["zenoh_pingpong"] += zenoh_round_trips(zenoh_pp, payload, per_round)
        gs.close()
        zs.close()
        return {
            "preset": preset, "n_points": n_points, "torch_threads": threads, "cpu_count": os.cpu_count(),
            "load_average": os.getloadavg(), "rounds": rounds, "request_bytes": len(payload),
            "response_bytes": resp.ByteSize(), "clients": "blocking (PolicyClient, ZenohPolicyClient)",
            "latency": {k: summarize(v) for k, v in samples.items()},
        }


def print_report(r: dict) -> None:
    print(f"model {r['preset']} ({r['n_points']} points), torch threads {r['torch_threads']}, {r['cpu_count']} CPUs "
          f"(load {r['load_average'][0]:.1f}); request {r['request_bytes']} B, response {r['response_bytes']} B; "
          f"{r['rounds']} interleaved rounds")
    print(f"{'one session, closed loop':<28}{'n':>6}{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}")
    for name, s in r["latency"].items():
        print(f"  {name:<26}{s['n']:>6}{s['p50_ms']:>9.3f}{s['p90_ms']:>9.3f}{s['p99_ms']:>9.3f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flowpolicy.bench.transports", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="cpu-small", help="tiny | cpu-small | cpu-base | paper (random weights)")
    p.add_argument("--n-points", type=int, default=512)
    p.add_argument("--torch-threads", type=int, default=1)
    p.add_argument("--latency-requests", type=int, default=600, help="per measurement, over all rounds")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--json", help="write the results here")
    p.add_argument("--pingpong-server", metavar="ENDPOINT", help=argparse.SUPPRESS)  # internal: the zenoh floor
    p.add_argument("--reply-bytes", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--ready-file", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.pingpong_server:
        serve_pingpong(args.pingpong_server, args.reply_bytes, args.ready_file)
        return 0
    r = run(args.preset, args.n_points, args.torch_threads, args.latency_requests, args.rounds)
    print_report(r)
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
