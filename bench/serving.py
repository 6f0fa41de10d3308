"""Serving benchmark: Act latency over gRPC vs in-process vs a bare gRPC ping-pong, and
throughput at 1, 8 and 32 concurrent streams with batching on and off. One run, with every
server in its own process (the client runs in this one).

    python -m flowpolicy.bench.serving --preset cpu-small --n-points 512 --json serving.json

Batching off = --max-batch-size 1; on = --max-batch-size 32 --max-delay-ms 2. The servers get
OMP_NUM_THREADS=--torch-threads and the in-process call torch.set_num_threads(--torch-threads),
so all latency figures use the same compute. Two more floors separate the platform's cost from
fp-serve's: the ping-pong server with a busy pass as long as the in-process call on a worker thread
(`pingpong --think-ms`), on its event loop (`--think-inline`) and on the stream's own thread of gRPC's
blocking server (`--sync-server`, the thread-per-stream design), beside a third fp-serve with
`--inline-max-ms 1000` (a lone request computed on the event loop), and the same Act bytes sent to
fp-serve without the client library (what its codec and session cost). `fp-bench serve` is `serve()`:
this run without the throughput part, summarized.
"""

from __future__ import annotations

import asyncio
import os
import tempfile
import time
from contextlib import ExitStack
from pathlib import Path

import numpy as np

from flowpolicy.client import AsyncPolicyClient, PolicyClient
from flowpolicy.server.models import BACKENDS
from flowpolicy.v1 import policy_pb2 as pb

from . import pingpong
from .harness import (fp_serve, metric_totals, pingpong_server, print_latency, random_model, random_observation,
                      report, script_parser)
from .timing import summarize, torch_threads


class InProcess:
    """The same call the server makes for one request (history push + ServedModel.run_batch of
    one), in this process."""

    def __init__(self, ckpt: Path, threads: int, backend: str = "auto"):
        import torch
        from flowpolicy.policy.history import ObservationHistory
        from flowpolicy.server.models import Payload, ServedModel
        torch.set_num_threads(threads)
        self.Payload = Payload
        self.model = ServedModel.load(ckpt, name="bench", device="cpu", max_batch_size=1, backend=backend)
        self.model.warm_up()
        spec = self.model.spec
        self.hist = ObservationHistory(spec.n_obs_steps)
        rng = np.random.default_rng(0)
        self.obs = [random_observation(rng, spec.n_points, spec.state_dim) for _ in range(64)]
        self.i = 0

    def round_trips(self, n: int) -> list[float]:
        times = []
        for _ in range(n):
            t0 = time.perf_counter()
            self.hist.push(*self.obs[self.i % 64])
            pts, ap = self.hist.stacked()
            self.model.run_batch([self.Payload(pts, ap, noise_seed=self.i)])
            times.append(time.perf_counter() - t0)
            self.i += 1
        return times


def act_latency_sync(session, obs, n: int, parts: dict[str, list[float]] | None = None) -> list[float]:
    """n closed-loop Act calls; seconds each. With `parts`, also where each call's time went (ms): the
    server's own Timings (queue wait, compute, server total) and what lies outside the server."""
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        session.act(*obs[i % len(obs)])
        dt = time.perf_counter() - t0
        times.append(dt)
        if parts is not None:
            t = session.last_timings
            for key, v in (("queue_wait", t.queue_wait_ms), ("compute", t.compute_ms),
                           ("server_other", t.server_ms - t.compute_ms - t.queue_wait_ms),
                           ("outside_server", dt * 1e3 - t.server_ms)):
                parts.setdefault(key, []).append(v)
    return times


async def act_latency_aio(addr: str, obs, n: int) -> list[float]:
    async with AsyncPolicyClient(addr, timeout_s=30) as c:
        s = c.session()
        for i in range(10):
            await s.act(*obs[i % len(obs)])
        times = []
        for i in range(n):
            t0 = time.perf_counter()
            await s.act(*obs[i % len(obs)])
            times.append(time.perf_counter() - t0)
        await s.close()
    return times


BUSY = ("flowpolicy_inference_seconds_sum", "flowpolicy_inference_seconds_count")


async def throughput(addr: str, streams: int, duration_s: float, n_points: int, warm_s: float = 0.5,
                     metrics_port: int | None = None) -> dict:
    """`streams` closed-loop sessions for warm_s + duration_s; counts what completes in the window.
    With the server's `metrics_port`, also how busy its batcher was over the whole run (share of the
    wall time in forward passes) and its mean pass, from flowpolicy_inference_seconds."""
    rng = np.random.default_rng(2)
    obs = [random_observation(rng, n_points) for _ in range(64)]
    done: list[tuple[float, float, int]] = []  # (finish time, latency s, batch size)

    async def loop(client, k, t_end):
        s = client.session()
        i = k
        while time.perf_counter() < t_end:
            t0 = time.perf_counter()
            await s.act(*obs[i % 64])
            t1 = time.perf_counter()
            done.append((t1, t1 - t0, s.last_timings.batch_size))
            i += 1
        await s.close()

    async with AsyncPolicyClient(addr, timeout_s=60) as c:
        await c.list_models()
        before = metric_totals(metrics_port, BUSY) if metrics_port else None
        t_start = time.perf_counter()
        await asyncio.gather(*(loop(c, k, t_start + warm_s + duration_s) for k in range(streams)))
        wall = time.perf_counter() - t_start
        after = metric_totals(metrics_port, BUSY) if metrics_port else None
    window = [d for d in done if t_start + warm_s <= d[0] <= t_start + warm_s + duration_s]
    out = {"streams": streams, "requests_per_s": len(window) / duration_s,
           "mean_batch_size": float(np.mean([d[2] for d in window])) if window else 0.0}
    if before is not None:
        busy_s, passes = (after[k] - before[k] for k in BUSY)
        out["worker_busy"] = busy_s / wall
        out["server_pass_ms"] = busy_s / passes * 1e3 if passes else 0.0
    out.update({k: v for k, v in summarize([d[1] for d in window]).items() if k != "mean_ms"})
    return out


def run(preset: str, n_points: int, threads: int, n_latency: int, duration_s: float, streams: list[int],
        rounds: int = 3, backend: str = "auto", server_args: tuple[str, ...] = ()) -> dict:
    """All servers run at once; the measurements are interleaved in `rounds` so that load from
    other processes on a shared machine hits every variant alike (medians over rounds)."""
    with tempfile.TemporaryDirectory(prefix="fp-bench-serving-") as tmp, ExitStack() as stack:
        tmp = Path(tmp)
        ckpt, obs = random_model(tmp, preset, n_points)
        req, resp = pingpong.floor_messages(obs[0])
        payload = req.SerializeToString()
        pp = stack.enter_context(pingpong_server(tmp / "pp.json", resp.ByteSize()))
        modes = {"batching_on": (32, 2.0), "batching_off": (1, 0.0)}
        addrs, mports = {}, {}
        for m, (batch, delay_ms) in modes.items():
            info = stack.enter_context(fp_serve(ckpt, tmp / f"{m}.json", threads, "--backend", backend,
                                                "--max-batch-size", str(batch), "--max-delay-ms", str(delay_ms),
                                                *server_args, metrics_port=0))
            addrs[m] = f"127.0.0.1:{info['port']}"
            mports[m] = info["metrics_port"]
        # Latency only: batching on, and a lone request at an idle model computed on the event loop.
        info = stack.enter_context(fp_serve(ckpt, tmp / "inline.json", threads, "--backend", backend,
                                            "--inline-max-ms", "1000", *server_args))
        inline_addr = f"127.0.0.1:{info['port']}"
        pp_addr = f"127.0.0.1:{pp['port']}"
        local = InProcess(ckpt, threads, backend)
        # The floor with a pass as long as the model's on a thread of its own (pingpong --think-ms).
        think_ms = float(np.median(local.round_trips(30))) * 1e3
        tpp = stack.enter_context(pingpong_server(tmp / "tpp.json", resp.ByteSize(), "--think-ms", f"{think_ms:.4f}"))
        tpp_addr = f"127.0.0.1:{tpp['port']}"
        tpi = stack.enter_context(pingpong_server(tmp / "tpi.json", resp.ByteSize(), "--think-ms", f"{think_ms:.4f}",
                                                  "--think-inline"))
        tpi_addr = f"127.0.0.1:{tpi['port']}"
        tps = stack.enter_context(pingpong_server(tmp / "tps.json", resp.ByteSize(), "--think-ms", f"{think_ms:.4f}",
                                                  "--sync-server"))
        tps_addr = f"127.0.0.1:{tps['port']}"
        client = stack.enter_context(PolicyClient(addrs["batching_on"], timeout_s=30))
        session = client.session()
        act_latency_sync(session, obs, 10)
        pingpong.sync_round_trips(pp_addr, payload, 20)
        asyncio.run(pingpong.aio_round_trips(tpp_addr, payload, 10))
        asyncio.run(pingpong.aio_round_trips(tpi_addr, payload, 10))
        asyncio.run(pingpong.aio_round_trips(tps_addr, payload, 10))
        asyncio.run(act_latency_aio(inline_addr, obs, 10))
        act = "/" + pb.DESCRIPTOR.services_by_name["PolicyService"].full_name + "/Act"
        per_round = max(1, n_latency // rounds)
        parts: dict[str, list[float]] = {}
        samples: dict[str, list[float]] = {k: [] for k in
                                           ("in_process", "grpc_act_sync", "grpc_act_aio", "pingpong_sync", "pingpong_aio",
                                            "pingpong_think_aio", "pingpong_think_inline_aio",
                                            "pingpong_think_sync_server_aio", "grpc_act_aio_inline", "grpc_act_raw_aio")}
        for _ in range(rounds):
            samples["in_process"] += local.round_trips(per_round)
            samples["grpc_act_sync"] += act_latency_sync(session, obs, per_round, parts)
            samples["grpc_act_aio"] += asyncio.run(act_latency_aio(addrs["batching_on"], obs, per_round))
            samples["pingpong_sync"] += pingpong.sync_round_trips(pp_addr, payload, per_round)
            samples["pingpong_aio"] += asyncio.run(pingpong.aio_round_trips(pp_addr, payload, per_round))
            samples["pingpong_think_aio"] += asyncio.run(pingpong.aio_round_trips(tpp_addr, payload, per_round))
            samples["pingpong_think_inline_aio"] += asyncio.run(pingpong.aio_round_trips(tpi_addr, payload, per_round))
            samples["pingpong_think_sync_server_aio"] += asyncio.run(pingpong.aio_round_trips(tps_addr, payload,
                                                                                              per_round))
            samples["grpc_act_aio_inline"] += asyncio.run(act_latency_aio(inline_addr, obs, per_round))
            # the same Act bytes without the client library (no codec, no session): what the library costs
            samples["grpc_act_raw_aio"] += asyncio.run(pingpong.aio_round_trips(addrs["batching_on"], payload,
                                                                                per_round, act))
        session.close()
        tput: dict[str, dict[int, list[dict]]] = {m: {n: [] for n in streams} for m in modes}
        for _ in range(rounds):
            for n in streams:
                for m in modes:
                    tput[m][n].append(asyncio.run(throughput(addrs[m], n, duration_s / rounds, n_points, warm_s=0.3,
                                                             metrics_port=mports[m])))
        return {
            "preset": preset, "backend": backend, "n_points": n_points, "torch_threads": threads, "cpu_count": os.cpu_count(),
            "load_average": os.getloadavg(), "rounds": rounds,
            "request_bytes": req.ByteSize(), "response_bytes": resp.ByteSize(),
            "think_ms": think_ms,
            "latency": {k: summarize(v) for k, v in samples.items()},
            # Where one gRPC Act call's time goes (medians, ms): the in-process call is ~compute plus the
            # history push; everything else is what serving adds.
            "breakdown_p50_ms": {k: float(np.median(v)) for k, v in parts.items()},
            "throughput": {m: [_median_row(rows) for rows in by_n.values()] for m, by_n in tput.items()},
        }


def _median_row(rows: list[dict]) -> dict:
    """Median of each figure over rounds."""
    return {k: (rows[0][k] if k == "streams" else float(np.median([r[k] for r in rows]))) for k in rows[0]}


def print_report(r: dict) -> None:
    print_latency(r, "latency (one stream)", f"medians of {r['rounds']} interleaved rounds")
    print("  where a gRPC Act call's time goes (p50 ms): " + ", ".join(
        f"{k} {v:.3f}" for k, v in r["breakdown_p50_ms"].items()))
    print(f"{'throughput':<28}{'streams':>8}{'req/s':>9}{'batch':>7}{'p50 ms':>9}{'p99 ms':>9}")
    for mode, rows in r["throughput"].items():
        for t in rows:
            print(f"  {mode:<26}{t['streams']:>8}{t['requests_per_s']:>9.1f}{t['mean_batch_size']:>7.1f}"
                  f"{t.get('p50_ms', float('nan')):>9.2f}{t.get('p99_ms', float('nan')):>9.2f}")


def serve(preset: str = "paper", n_points: int = 512, threads: int = 2, requests: int = 300, rounds: int = 3,
          server_args: tuple[str, ...] = ()) -> dict:
    """fp-bench serve: Act over gRPC vs the same call in-process vs a bare gRPC ping-pong of the same
    payload (asyncio clients), and where a gRPC call's time goes. server_args: more flags for every fp-serve."""
    with torch_threads(threads):  # the in-process reference runs with the servers' thread count
        r = run(preset, n_points, threads, requests, 1.0, [], rounds, server_args=server_args)
    lat = r["latency"]
    inproc, grpc, floor, think = lat["in_process"], lat["grpc_act_aio"], lat["pingpong_aio"], lat["pingpong_think_aio"]
    return {
        "preset": preset, "n_points": n_points, "torch_threads": threads, "server_args": list(server_args),
        "request_bytes": r["request_bytes"],
        "inproc_p50_ms": inproc["p50_ms"], "inproc_p99_ms": inproc["p99_ms"],
        "grpc_p50_ms": grpc["p50_ms"], "grpc_p99_ms": grpc["p99_ms"],
        "grpc_sync_p50_ms": lat["grpc_act_sync"]["p50_ms"], "grpc_sync_p99_ms": lat["grpc_act_sync"]["p99_ms"],
        "floor_p50_ms": floor["p50_ms"], "floor_p99_ms": floor["p99_ms"],
        "overhead_ratio": (grpc["p50_ms"] - inproc["p50_ms"]) / floor["p50_ms"],
        # The same transport with a pass of the model's length on a worker thread: what any threaded
        # server pays; grpc minus this is what fp-serve's own code adds on top.
        "think_ms": r["think_ms"], "floor_think_p50_ms": think["p50_ms"],
        "served_minus_think_floor_p50_ms": grpc["p50_ms"] - think["p50_ms"],
        # The same two with the pass on the event loop (pingpong --think-inline, fp-serve --inline-max-ms).
        "floor_think_inline_p50_ms": lat["pingpong_think_inline_aio"]["p50_ms"],
        "grpc_inline_p50_ms": lat["grpc_act_aio_inline"]["p50_ms"],
        # ... and on the stream's own thread of gRPC's blocking server (the thread-per-stream design).
        "floor_think_sync_server_p50_ms": lat["pingpong_think_sync_server_aio"]["p50_ms"],
        "grpc_raw_client_p50_ms": lat["grpc_act_raw_aio"]["p50_ms"],
        "breakdown_p50_ms": r["breakdown_p50_ms"], "backend": r["backend"],
        "latency": lat, "load_average": r["load_average"],
    }


def main(argv: list[str] | None = None) -> int:
    p = script_parser("python -m flowpolicy.bench.serving", __doc__, latency_requests=300)
    p.add_argument("--duration", type=float, default=3.0, help="seconds measured per throughput point")
    p.add_argument("--streams", type=int, nargs="+", default=[1, 8, 32])
    p.add_argument("--backend", default="auto", choices=BACKENDS)
    args = p.parse_args(argv)
    r = run(args.preset, args.n_points, args.torch_threads, args.latency_requests, args.duration, args.streams,
            args.rounds, args.backend)
    return report(r, print_report, args.json)


if __name__ == "__main__":
    raise SystemExit(main())
