"""Act latency over zenoh vs gRPC, same run: one fp-serve process serving both transports from the
same engine, the clients in this process, plus each transport's bare floor (a ping-pong server in
its own process answering a fixed reply of the ActResponse's size).

    python -m flowpolicy.bench.transports --preset cpu-small --n-points 512 --json transports.json

Rounds interleave the four measurements, so load from other processes on a shared machine hits
each alike; each figure pools the rounds' samples.
"""

from __future__ import annotations

import os
import socket
import tempfile
from contextlib import ExitStack
from pathlib import Path

from flowpolicy.client import PolicyClient
from flowpolicy.client.zenoh_client import ZenohPolicyClient

from . import pingpong
from .harness import fp_serve, pingpong_server, print_latency, random_model, report, script_parser
from .serving import act_latency_sync
from .timing import summarize


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def run(preset: str, n_points: int, threads: int, n_latency: int, rounds: int = 3) -> dict:
    with tempfile.TemporaryDirectory(prefix="fp-bench-transports-") as tmp, ExitStack() as stack:
        tmp = Path(tmp)
        ckpt, obs = random_model(tmp, preset, n_points)
        req, resp = pingpong.floor_messages(obs[0])
        payload = req.SerializeToString()
        z_endpoint, pp_endpoint = free_endpoint(), free_endpoint()
        served = stack.enter_context(fp_serve(ckpt, tmp / "serve.json", threads, "--zenoh-listen", z_endpoint))
        grpc_pp = stack.enter_context(pingpong_server(tmp / "pp.json", resp.ByteSize()))
        stack.enter_context(pingpong_server(tmp / "zpp.json", resp.ByteSize(), "--zenoh-listen", pp_endpoint))
        grpc_client = stack.enter_context(PolicyClient(f"127.0.0.1:{served['port']}", timeout_s=30))
        zenoh_client = stack.enter_context(ZenohPolicyClient(z_endpoint, timeout_s=30))
        zenoh_pp = stack.enter_context(ZenohPolicyClient(pp_endpoint, timeout_s=30))
        gs, zs = grpc_client.session(), zenoh_client.session()
        pp_addr = f"127.0.0.1:{grpc_pp['port']}"
        measure = {"grpc_act": lambda n: act_latency_sync(gs, obs, n),
                   "zenoh_act": lambda n: act_latency_sync(zs, obs, n),
                   "grpc_pingpong": lambda n: pingpong.sync_round_trips(pp_addr, payload, n),
                   "zenoh_pingpong": lambda n: pingpong.zenoh_round_trips(zenoh_pp, payload, n)}
        for m in measure.values():  # warm-up
            m(20)
        per_round = max(1, n_latency // rounds)
        samples: dict[str, list[float]] = {k: [] for k in measure}
        for _ in range(rounds):
            for k, m in measure.items():
                samples[k] += m(per_round)
        gs.close()
        zs.close()
        return {
            "preset": preset, "n_points": n_points, "torch_threads": threads, "cpu_count": os.cpu_count(),
            "load_average": os.getloadavg(), "rounds": rounds, "request_bytes": len(payload),
            "response_bytes": resp.ByteSize(), "clients": "blocking (PolicyClient, ZenohPolicyClient)",
            "latency": {k: summarize(v) for k, v in samples.items()},
        }


def print_report(r: dict) -> None:
    print_latency(r, "one session, closed loop", f"{r['rounds']} interleaved rounds")


def main(argv: list[str] | None = None) -> int:
    args = script_parser("python -m flowpolicy.bench.transports", __doc__, latency_requests=600).parse_args(argv)
    r = run(args.preset, args.n_points, args.torch_threads, args.latency_requests, args.rounds)
    return report(r, print_report, args.json)


if __name__ == "__main__":
    raise SystemExit(main())
