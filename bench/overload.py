"""fp-bench overload: goodput of one fp-serve under more load than it can take, as outside clients
would bring it, with and without short request budgets, in one run against one server.

`streams` Act streams spread over `channels` gRPC channels, each keeping `in_flight` requests
pipelined (closed loop: a new request as soon as one is answered, RESOURCE_EXHAUSTED included, no
backoff). Phase "without_budgets": no timeout_ms. Phase "with_short_budgets": a `short_fraction` of
the streams send timeout_ms=`budget_ms`. Phases alternate over `rounds`. Per phase: OK answers/s,
RESOURCE_EXHAUSTED and DEADLINE_EXCEEDED counts, OK latency (client send -> answer), how long after
its budget a DEADLINE_EXCEEDED came (p99; after arrival, from the answer's timings.server_ms, and
from the client's send), lost / duplicated / misordered answers, the server's mean
batch size and how late its event loop ran a timer (p50 / p99, from its /metrics). Over the run: the
server's RSS growth after a warm-up, and health.
"""
from __future__ import annotations

import asyncio
import os
import tempfile
import time
from pathlib import Path

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from flowpolicy.server.codec import encode_tensor
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1 import policy_pb2_grpc as pb_grpc

from .harness import bucket_quantile, fp_serve, histogram_buckets, metric_totals, random_model

DEADLINE = grpc.StatusCode.DEADLINE_EXCEEDED.value[0]
EXHAUSTED = grpc.StatusCode.RESOURCE_EXHAUSTED.value[0]


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def batch_totals(metrics_port: int) -> tuple[float, float]:
    """(sum, count) of the server's flowpolicy_batch_size histogram."""
    v = metric_totals(metrics_port, ("flowpolicy_batch_size_sum", "flowpolicy_batch_size_count"))
    return v["flowpolicy_batch_size_sum"], v["flowpolicy_batch_size_count"]


class Tally:
    """What the streams of one phase saw."""

    def __init__(self):
        self.ok_ms: list[float] = []
        self.over_budget_ms: list[float] = []  # DEADLINE_EXCEEDED: server's answer time after arrival - budget
        self.over_budget_client_ms: list[float] = []  # the same from the client: answer - send - budget
        self.exhausted = self.deadline = self.other = 0
        self.lost = self.duplicated = self.misordered = self.stream_errors = 0


async def one_stream(stub, k: int, obs, budget_ms: int, in_flight: int, t_stop: float, tally: Tally) -> None:
    """One Act stream with `in_flight` requests pipelined until t_stop; checks order and completeness."""
    req = pb.ActRequest(request_id="", model="bench", timeout_ms=budget_ms, observation=pb.Observation(
        points=encode_tensor(obs[k % len(obs)][0]), agent_pos=encode_tensor(obs[k % len(obs)][1])))
    call = stub.Act()
    window = asyncio.Semaphore(in_flight)
    pending: dict[str, float] = {}
    order: list[str] = []  # request ids sent and not yet answered, oldest first
    answered: set[str] = set()

    async def writer():
        i = 0
        while time.perf_counter() < t_stop:
            await window.acquire()
            req.request_id = f"{k}-{i}"
            pending[req.request_id] = time.perf_counter()
            order.append(req.request_id)
            await call.write(req)  # serializes now: the message may be reused
            i += 1
        await call.done_writing()

    w = asyncio.create_task(writer())
    try:
        async for resp in call:
            now = time.perf_counter()
            rid = resp.request_id
            if rid in answered:
                tally.duplicated += 1
                continue
            if not order or order[0] != rid:
                tally.misordered += 1
                if rid in order:
                    order.remove(rid)
            else:
                order.pop(0)
            answered.add(rid)
            dt_ms = (now - pending.pop(rid, now)) * 1e3
            code = resp.status.code
            if code == 0:
                tally.ok_ms.append(dt_ms)
            elif code == EXHAUSTED:
                tally.exhausted += 1
            elif code == DEADLINE:
                tally.deadline += 1
                tally.over_budget_ms.append(resp.timings.server_ms - budget_ms)
                tally.over_budget_client_ms.append(dt_ms - budget_ms)
            else:
                tally.other += 1
            window.release()
    except grpc.aio.AioRpcError:
        tally.stream_errors += 1
    await w
    tally.lost += len(order)


async def phase(addr: str, channels: int, streams: int, in_flight: int, duration_s: float, obs,
                budgets: list[int]) -> tuple[Tally, float]:
    chans = [grpc.aio.insecure_channel(addr) for _ in range(channels)]
    try:
        stubs = [pb_grpc.PolicyServiceStub(c) for c in chans]
        tally = Tally()
        t0 = time.perf_counter()
        await asyncio.gather(*(one_stream(stubs[k % channels], k, obs, budgets[k], in_flight, t0 + duration_s, tally)
                               for k in range(streams)))
        return tally, time.perf_counter() - t0
    finally:
        for c in chans:
            await c.close()


LAG = "flowpolicy_event_loop_lag_seconds"


def _summary(t: Tally, seconds: float, batches: tuple[float, float], lag: tuple[dict, dict]) -> dict:
    ok = np.asarray(t.ok_ms)
    over = np.asarray(t.over_budget_ms)
    over_c = np.asarray(t.over_budget_client_ms)
    return {
        "ok_per_s": ok.size / seconds, "ok": int(ok.size), "exhausted": t.exhausted, "deadline_exceeded": t.deadline,
        "other_errors": t.other, "ok_p50_ms": float(np.percentile(ok, 50)) if ok.size else None,
        "ok_p99_ms": float(np.percentile(ok, 99)) if ok.size else None,
        "deadline_answer_p50_ms_over_budget": float(np.percentile(over, 50)) if over.size else None,
        "deadline_answer_p99_ms_over_budget": float(np.percentile(over, 99)) if over.size else None,
        # from the client's send: adds the time the request waited before the server read it
        "deadline_answer_p99_ms_over_budget_client": float(np.percentile(over_c, 99)) if over_c.size else None,
        "lost": t.lost, "duplicated": t.duplicated, "misordered": t.misordered, "stream_errors": t.stream_errors,
        "mean_batch": batches[0] / batches[1] if batches[1] else None, "seconds": seconds,
        # how late the server's event loop ran its 50 ms probe timer (bucket upper bounds): a timer's wait
        "loop_lag_p50_ms": _ms(bucket_quantile(*lag, 0.5)), "loop_lag_p99_ms": _ms(bucket_quantile(*lag, 0.99)),
    }


def _ms(seconds: float | None) -> float | None:
    return None if seconds is None else seconds * 1e3


def _merge(rows: list[dict]) -> dict:
    """Phases of several rounds: counts and seconds add up, rates and quantiles are medians of rounds."""
    out = {}
    for key in rows[0]:
        vals = [r[key] for r in rows if r[key] is not None]
        if key in ("ok", "exhausted", "deadline_exceeded", "other_errors", "lost", "duplicated", "misordered",
                   "stream_errors", "seconds"):
            out[key] = sum(vals)
        else:
            out[key] = float(np.median(vals)) if vals else None
    return out


def run(preset: str = "tiny", n_points: int = 64, threads: int = 1, streams: int = 128, channels: int = 8,
        in_flight: int = 4, duration_s: float = 60.0, budget_ms: int = 5, short_fraction: float = 0.25,
        rounds: int = 2, warm_s: float = 3.0, server_args: tuple[str, ...] = ()) -> dict:
    # the short-budget streams are spread evenly over the stream indices, so over the channels too
    short = set(np.linspace(0, streams, int(round(streams * short_fraction)), endpoint=False).astype(int).tolist())
    plans = {"without_budgets": [0] * streams,
             "with_short_budgets": [budget_ms if k in short else 0 for k in range(streams)]}
    with tempfile.TemporaryDirectory(prefix="fp-bench-overload-") as tmp:
        tmp = Path(tmp)
        ckpt, obs = random_model(tmp, preset, n_points, n_obs=16)
        # fp-serve's own defaults (max-queue 256, max-batch 32, max-delay 2 ms) unless server_args say otherwise;
        # /metrics on a free port: the mean batch size is read from it
        with fp_serve(ckpt, tmp / "overload-ready.json", threads, *server_args, metrics_port=0) as info:
            pid = info["pid"]
            addr, mport = f"127.0.0.1:{info['port']}", info["metrics_port"]
            asyncio.run(phase(addr, channels, streams, in_flight, warm_s, obs, plans["without_budgets"]))
            rss0 = rss_mb(pid)
            rows: dict[str, list[dict]] = {name: [] for name in plans}
            for _ in range(rounds):
                for name, budgets in plans.items():
                    b0, lag0 = batch_totals(mport), histogram_buckets(mport, LAG)
                    tally, secs = asyncio.run(phase(addr, channels, streams, in_flight, duration_s / rounds, obs, budgets))
                    b1, lag1 = batch_totals(mport), histogram_buckets(mport, LAG)
                    rows[name].append(_summary(tally, secs, (b1[0] - b0[0], b1[1] - b0[1]), (lag0, lag1)))
            rss1 = rss_mb(pid)
            with grpc.insecure_channel(addr) as ch:
                health = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(), timeout=10)
    phases = {name: _merge(r) for name, r in rows.items()}
    base, short = phases["without_budgets"], phases["with_short_budgets"]
    return {
        "preset": preset, "n_points": n_points, "torch_threads": threads, "streams": streams, "channels": channels,
        "in_flight": in_flight, "duration_s": duration_s, "rounds": rounds, "budget_ms": budget_ms,
        "short_budget_streams": sum(1 for b in plans["with_short_budgets"] if b), "server_args": list(server_args),
        **phases,
        "ok_ratio_with_short_budgets": short["ok_per_s"] / base["ok_per_s"] if base["ok_per_s"] else None,
        "rss_mb_after_warmup": rss0, "rss_mb_end": rss1, "rss_growth": rss1 / rss0 - 1,
        "health_end": health_pb2.HealthCheckResponse.ServingStatus.Name(health.status),
        "cpu_count": os.cpu_count(), "load_average": os.getloadavg(),
    }
