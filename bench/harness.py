"""What the serving benchmarks share: servers as child processes (fp-serve, the ping-pong floors),
random observations, and the flags and report of their `python -m flowpolicy.bench.<name>` scripts.

Every server runs in its own process so that the client in the benchmark's process competes with it
for the CPU as a real client would, and none shares the other's interpreter lock.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

import numpy as np

from flowpolicy.policy.random_checkpoint import make_random_checkpoint


def random_observation(rng: np.random.Generator, n_points: int, state_dim: int = 9) -> tuple[np.ndarray, np.ndarray]:
    """(points (n_points, 3) in [-1, 1), agent_pos (state_dim,) in [0, 1)), float32."""
    return rng.uniform(-1, 1, (n_points, 3)).astype(np.float32), rng.uniform(0, 1, state_dim).astype(np.float32)


def random_model(tmp: Path, preset: str, n_points: int, n_obs: int = 64) -> tuple[Path, list]:
    """A random-weight checkpoint of `preset` at tmp/bench.pt and `n_obs` seeded random observations for it."""
    rng = np.random.default_rng(0)
    obs = [random_observation(rng, n_points) for _ in range(n_obs)]
    return make_random_checkpoint(tmp / "bench.pt", preset, n_points), obs


class ServerStartError(RuntimeError):
    """A benchmark's server child exited before it was ready (e.g. an fp-serve flag it does not know)."""


@contextmanager
def process(cmd: list[str], ready: Path, env: dict | None = None, timeout: float = 120.0):
    """A server child process; yields its ready-file JSON plus the child's "pid"; SIGTERM and wait on exit."""
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, **(env or {})})
    try:
        deadline = time.monotonic() + timeout
        while not ready.exists():
            if p.poll() is not None:
                last = (p.stderr.read().strip().splitlines() or ["(no output)"])[-1]
                raise ServerStartError(f"{cmd[2]} exited {p.returncode} before it was ready: {last}")
            if time.monotonic() > deadline:
                raise ServerStartError(f"{cmd[2]} not ready after {timeout}s")
            time.sleep(0.05)
        yield {**json.loads(ready.read_text()), "pid": p.pid}
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()


def fp_serve(ckpt: Path, ready: Path, threads: int, *flags: str, metrics_port: int = -1, timeout: float = 120.0):
    """fp-serve on a free port serving `ckpt` as model "bench" with `threads` torch threads (and
    OMP_NUM_THREADS), plus `flags`; a `process`. metrics_port -1: no /metrics, 0: a free port."""
    cmd = [sys.executable, "-m", "flowpolicy.server.cli", "--ckpt", f"{ckpt}=bench", "--port", "0",
           "--metrics-port", str(metrics_port), "--threads", str(threads), "--ready-file", str(ready),
           "--log-level", "WARNING", *flags]
    return process(cmd, ready, env={"OMP_NUM_THREADS": str(threads)}, timeout=timeout)


def _metrics_text(metrics_port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=10) as r:
        return r.read().decode()


def metric_totals(metrics_port: int, names: tuple[str, ...]) -> dict[str, float]:
    """Each named series of fp-serve's /metrics summed over its labels (0.0 if absent)."""
    vals = dict.fromkeys(names, 0.0)
    for line in _metrics_text(metrics_port).splitlines():
        name = line.split("{", 1)[0].split(" ", 1)[0]
        if name in vals:
            vals[name] += float(line.rsplit(" ", 1)[1])
    return vals


def histogram_buckets(metrics_port: int, name: str) -> dict[float, float]:
    """A histogram of fp-serve's /metrics: upper bound (seconds, inf for +Inf) -> cumulative count,
    summed over its labels."""
    out: dict[float, float] = {}
    for line in _metrics_text(metrics_port).splitlines():
        if line.startswith(name + "_bucket{"):
            le = line.split('le="', 1)[1].split('"', 1)[0]
            bound = float("inf") if le == "+Inf" else float(le)
            out[bound] = out.get(bound, 0.0) + float(line.rsplit(" ", 1)[1])
    return out


def bucket_quantile(before: dict[float, float], after: dict[float, float], q: float) -> float | None:
    """The upper bound of the bucket that holds quantile `q` of what was observed between two scrapes
    (None if nothing was); as histogram_quantile, but without interpolating inside the bucket."""
    bounds = sorted(after)
    counts = [after[b] - before.get(b, 0.0) for b in bounds]
    if not counts or counts[-1] <= 0:
        return None
    for b, c in zip(bounds, counts):
        if c >= q * counts[-1]:
            return b
    return bounds[-1]


def pingpong_server(ready: Path, reply_bytes: int, *flags: str):
    """A bare ping-pong server (flowpolicy.bench.pingpong) answering `reply_bytes` bytes; a `process`."""
    cmd = [sys.executable, "-m", "flowpolicy.bench.pingpong", "--reply-bytes", str(reply_bytes),
           "--ready-file", str(ready), *flags]
    return process(cmd, ready)


def script_parser(prog: str, doc: str, latency_requests: int) -> argparse.ArgumentParser:
    """The flags every serving benchmark script takes; each adds its own."""
    p = argparse.ArgumentParser(prog=prog, description=doc.split("\n\n")[0])
    p.add_argument("--preset", default="cpu-small", help="tiny | cpu-small | cpu-base | paper (random weights)")
    p.add_argument("--n-points", type=int, default=512)
    p.add_argument("--torch-threads", type=int, default=1)
    p.add_argument("--latency-requests", type=int, default=latency_requests,
                   help="per latency figure, over all rounds")
    p.add_argument("--rounds", type=int, default=3, help="interleaved repetitions")
    p.add_argument("--json", help="write the results here")
    return p


def print_latency(r: dict, title: str, rounds_note: str) -> None:
    """A latency run's header (model, threads, machine load, message sizes) and one row per figure of
    r["latency"] (as from timing.summarize)."""
    print(f"model {r['preset']} ({r['n_points']} points), torch threads {r['torch_threads']}, {r['cpu_count']} CPUs "
          f"(load {r['load_average'][0]:.1f}); request {r['request_bytes']} B, response {r['response_bytes']} B; "
          f"{rounds_note}")
    print(f"{title:<28}{'n':>6}{'p50 ms':>9}{'p90 ms':>9}{'p99 ms':>9}")
    for name, s in r["latency"].items():
        print(f"  {name:<26}{s['n']:>6}{s['p50_ms']:>9.3f}{s['p90_ms']:>9.3f}{s['p99_ms']:>9.3f}")


def write_json(result, path: str | os.PathLike | None) -> None:
    """`result` as indented JSON at `path` (nothing when path is None)."""
    if path:
        Path(path).write_text(json.dumps(result, indent=2))


def report(result: dict, print_report: Callable[[dict], None], json_path: str | None) -> int:
    """A script's ending: the printed report, the JSON file; exit status 0."""
    print_report(result)
    write_json(result, json_path)
    return 0
