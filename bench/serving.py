"""Serving benchmark: Act latency over gRPC vs in-process vs a bare gRPC ping-pong, and
throughput at 1, 8 and 32 concurrent streams with batching on and off. One run, with every
server in its own process (the client runs in this one).

    python -m flowpolicy.bench.serving --preset cpu-small --n-points 512 --json serving.json

Batching off = --max-batch-size 1; on = --max-batch-size 32 --max-delay-ms 2. The servers get
OMP_NUM_THREADS=--torch-threads and the in-process call torch.set_num_threads(--torch-threads),
so all three latency figures use the same compute.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack, contextmanager
from pathlib import Path

import numpy as np

from flowpolicy.client import AsyncPolicyClient, PolicyClient
from flowpolicy.client.protocol import build_request
from flowpolicy.policy.random_checkpoint import make_random_checkpoint
from flowpolicy.bench import pingpong
from flowpolicy.server.models import BACKENDS
from flowpolicy.v1 import policy_pb2 as pb


def summarize(seconds: list[float]) -> dict:
    ms = np.asarray(seconds) * 1e3
    return {"n": int(ms.size), "p50_ms": float(np.percentile(ms, 50)), "p90_ms": float(np.percentile(ms, 90)),
            "p99_ms": float(np.percentile(ms, 99)), "mean_ms": float(ms.mean())}


def observation(rng: np.random.Generator, n_points: int, state_dim: int = 9):
    return rng.uniform(-1, 1, (n_points, 3)).astype(np.float32), rng.uniform(0, 1, state_dim).astype(np.float32)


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
        self.obs = [observation(rng, spec.n_points, spec.state_dim) for _ in range(64)]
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


@contextmanager
def process(cmd: list[str], ready: Path, env: dict | None = None, timeout: float = 120.0):
    """A server child process; yields its ready-file JSON plus the child's "pid"; SIGTERM and wait on exit."""
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, **(env or {})})
    try:
        deadline = time.monotonic() + timeout
        while not ready.exists():
            if p.poll() is not None:
                raise RuntimeError(f"{cmd[2]} exited {p.returncode}: {p.stderr.read().strip()}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"{cmd[2]} not ready after {timeout}s")
            time.sleep(0.05)
        yield {**json.loads(ready.read_text()), "pid": p.pid}
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()


def fp_serve(ckpt: Path, ready: Path, threads: int, max_batch: int, max_delay_ms: float, backend: str = "auto"):
    cmd = [sys.executable, "-m", "flowpolicy.server.cli", "--ckpt", f"{ckpt}=bench", "--port", "0", "--backend", backend,
           "--metrics-port", "-1", "--max-batch-size", str(max_batch), "--max-delay-ms", str(max_delay_ms), "--threads", str(threads),
           "--ready-file", str(ready), "--log-level", "WARNING"]
    return process(cmd, ready, env={"OMP_NUM_THREADS": str(threads)})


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


async def throughput(addr: str, streams: int, duration_s: float, n_points: int, warm_s: float = 0.5) -> dict:
    """`streams` closed-loop sessions for warm_s + duration_s; counts what completes in the window."""
    rng = np.random.default_rng(2)
    obs = [observation(rng, n_points) for _ in range(64)]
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
        t_start = time.perf_counter()
        await asyncio.gather(*(loop(c, k, t_start + warm_s + duration_s) for k in range(streams)))
    window = [d for d in done if t_start + warm_s <= d[0] <= t_start + warm_s + duration_s]
    out = {"streams": streams, "requests_per_s": len(window) / duration_s,
           "mean_batch_size": float(np.mean([d[2] for d in window])) if window else 0.0}
    out.update({k: v for k, v in summarize([d[1] for d in window]).items() if k != "mean_ms"})
    return out


def floor_messages(obs) -> tuple[pb.ActRequest, pb.ActResponse]:
    """A real Act request for `obs` and a response of the served size: the bare ping-pong servers echo
    payloads of exactly these sizes, so the transport floor is measured on the same bytes."""
    req = build_request("0123456789ab-1", "bench", *obs, reset=False, timeout_s=30, noise_seed=None)
    resp = pb.ActResponse(request_id="0123456789ab-1", status=pb.Status(code=0), model="bench",
                          model_version="0123456789ab", actions=pb.Tensor(shape=[3, 4], dtype=1, data=b"\0" * 48),
                          timings=pb.Timings(queue_wait_ms=0.1, compute_ms=1.0, server_ms=1.2, batch_size=1))
    return req, resp


def run(preset: str, n_points: int, threads: int, n_latency: int, duration_s: float, streams: list[int],
        rounds: int = 3, backend: str = "auto") -> dict:
    """All servers run at once; the measurements are interleaved in `rounds` so that load from
    other processes on a shared machine hits every variant alike (medians over rounds)."""
    with tempfile.TemporaryDirectory(prefix="fp-bench-serving-") as tmp, ExitStack() as stack:
        tmp = Path(tmp)
        ckpt = make_random_checkpoint(tmp / "bench.pt", preset, n_points)
        rng = np.random.default_rng(0)
        obs = [observation(rng, n_points) for _ in range(64)]
        req, resp = floor_messages(obs[0])
        payload = req.SerializeToString()
        pp = stack.enter_context(process([sys.executable, "-m", "flowpolicy.bench.pingpong", "--reply-bytes",
                                          str(resp.ByteSize()), "--ready-file", str(tmp / "pp.json")], tmp / "pp.json"))
        modes = {"batching_on": (32, 2.0), "batching_off": (1, 0.0)}
        addrs = {m: f"127.0.0.1:{stack.enter_context(fp_serve(ckpt, tmp / f'{m}.json', threads, b, d, backend))['port']}"
                 for m, (b, d) in modes.items()}
        pp_addr = f"127.0.0.1:{pp['port']}"
        local = InProcess(ckpt, threads, backend)
        client = stack.enter_context(PolicyClient(addrs["batching_on"], timeout_s=30))
        session = client.session()
        act_latency_sync(session, obs, 10)
        pingpong.sync_round_trips(pp_addr, payload, 20)
        per_round = max(1, n_latency // rounds)
        parts: dict[str, list[float]] = {}
        samples: dict[str, list[float]] = {k: [] for k in
                                           ("in_process", "grpc_act_sync", "grpc_act_aio", "pingpong_sync", "pingpong_aio")}
        for _ in range(rounds):
            samples["in_process"] += local.round_trips(per_round)
            samples["grpc_act_sync"] += act_latency_sync(session, obs, per_round, parts)
            samples["grpc_act_aio"] += asyncio.run(act_latency_aio(addrs["batching_on"], obs, per_round))
            samples["pingpong_sync"] += pingpong.sync_round_trips(pp_addr, payload, per_round)
            samples["pingpong_aio"] += asyncio.run(pingpong.aio_round_trips(pp_addr, payload, per_round))
        session.close()
        tput: dict[str, dict[int, list[dict]]] = {m: {n: [] for n in streams} for m in modes}
        for _ in range(rounds):
            for n in streams:
                for m in modes:
                    tput[m][n].append(asyncio.run(throughput(addrs[m], n, duration_s / rounds, n_points, warm_s=0.3)))
        return {
            "preset": preset, "backend": backend, "n_points": n_points, "torch_threads": threads, "cpu_count": os.cpu_count(),
            "load_average": os.getloadavg(), "rounds": rounds,
            "request_bytes": req.ByteSize(), "response_bytes": resp.ByteSize(),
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
    print(f"model {r['preset']} ({r['n_points']} points), torch threads {r['torch_threads']}, "
          f"{r['cpu_count']} CPUs (load {r['load_average'][0]:.1f}); request {r['request_bytes']} B, "
          f"response {r['response_bytes']} B; medians of {r['rounds']} interleaved rounds")
    print(f"{'latency (one stream)':<28}{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}")
    for name, s in r["latency"].items():
        print(f"  {name:<26}{s['p50_ms']:>9.3f}{s['p90_ms']:>9.3f}{s['p99_ms']:>9.3f}")
    print("  where a gRPC Act call's time goes (p50 ms): " + ", ".join(
        f"{k} {v:.3f}" for k, v in r["breakdown_p50_ms"].items()))
    print(f"{'throughput':<28}{'streams':>8}{'req/s':>9}{'batch':>7}{'p50 ms':>9}{'p99 ms':>9}")
    for mode, rows in r["throughput"].items():
        for t in rows:
            print(f"  {mode:<26}{t['streams']:>8}{t['requests_per_s']:>9.1f}{t['mean_batch_size']:>7.1f}"
                  f"{t.get('p50_ms', float('nan')):>9.2f}{t.get('p99_ms', float('nan')):>9.2f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flowpolicy.bench.serving", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="cpu-small", help="tiny | cpu-small | cpu-base | paper (random weights)")
    p.add_argument("--n-points", type=int, default=512)
    p.add_argument("--torch-threads", type=int, default=1)
    p.add_argument("--latency-requests", type=int, default=300)
    p.add_argument("--duration", type=float, default=3.0, help="seconds measured per throughput point")
    p.add_argument("--streams", type=int, nargs="+", default=[1, 8, 32])
    p.add_argument("--rounds", type=int, default=3, help="interleaved repetitions (medians reported)")
    p.add_argument("--backend", default="auto", choices=BACKENDS)
    p.add_argument("--json", help="write the results here")
    args = p.parse_args(argv)
    r = run(args.preset, args.n_points, args.torch_threads, args.latency_requests, args.duration, args.streams,
            args.rounds, args.backend)
    print_report(r)
    if args.json:
        Path(args.json).write_text(json.dumps(r, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
