"""fp-bench swap: new checkpoint versions dropped into `fp-serve --models-dir` under load.

One fp-serve follows a models directory; `streams` asyncio client sessions run episodes (a reset, then
`episode_steps` Act calls) without pause. After a quiet `warm_s`, a new version of the model (random
weights of another seed) is written beside the directory and renamed into it, `swaps` times, one every
`interval_s`. Reported: failed requests, episodes whose answers carried more than one version, how long
after each file landed the first episode started on the new version, Act latency p99 before the first
swap and in the `interval_s` after each one, and the server's RSS after the first and after the last
swap (sampled once the old versions are unloaded, or at the end of the interval).
"""

from __future__ import annotations

import asyncio
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from flowpolicy.client import AsyncPolicyClient, PolicyError
from flowpolicy.policy.random_checkpoint import make_random_checkpoint
from flowpolicy.server.models import file_version

from .harness import process, random_observation
from .timing import percentiles_ms


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


async def _episodes(client, obs, stop: asyncio.Event, log: list, episode_steps: int) -> None:
    """One stream: episodes until `stop`; log rows (t_start, latency_s | None, version, episode id)."""
    s = client.session("bench")
    episode = 0
    while not stop.is_set():
        episode += 1
        key = (id(s), episode)
        for step in range(episode_steps):
            t0 = time.monotonic()
            try:
                await s.act(*obs[step % len(obs)])
                log.append((t0, time.monotonic() - t0, s.last_model_version, key))
            except PolicyError as e:
                log.append((t0, None, e.code, key))
        s.reset()
    await s.close()


async def _drive(address: str, models_dir: Path, preset: str, n_points: int, streams: int, swaps: int,
                 interval_s: float, warm_s: float, episode_steps: int, pid: int) -> dict:
    obs = [random_observation(np.random.default_rng(i), n_points) for i in range(8)]
    log: list = []
    stop = asyncio.Event()
    landed: list[tuple[float, str]] = []
    rss: list[float] = []
    async with AsyncPolicyClient(address, timeout_s=30.0) as client:
        tasks = [asyncio.create_task(_episodes(client, obs, stop, log, episode_steps)) for _ in range(streams)]
        await asyncio.sleep(warm_s)
        with tempfile.TemporaryDirectory(dir=models_dir.parent) as tmp:
            for i in range(1, swaps + 1):
                src = make_random_checkpoint(Path(tmp) / "next.pt", preset, n_points, seed=i)
                new = file_version(src)
                os.replace(src, models_dir / "bench.pt")
                t = time.monotonic()
                landed.append((t, (await client.model_info("bench")).version))
                # RSS once the old versions are unloaded (only the new one listed), or at the interval's end
                alone = False
                while not alone and time.monotonic() < t + interval_s - 1.0:
                    alone = [m.version for m in await client.models()] == [new]
                    await asyncio.sleep(0.1)
                await asyncio.sleep(0.5)  # the retired version's batcher thread stops and frees it
                rss.append((rss_mb(pid), alone))
                await asyncio.sleep(max(0.0, t + interval_s - time.monotonic()))
        stop.set()
        await asyncio.gather(*tasks)
    return _summary(log, landed, rss, interval_s)


def _summary(log: list, landed: list, rss: list, interval_s: float) -> dict:
    ok = [r for r in log if r[1] is not None]
    failed = [r for r in log if r[1] is None]
    versions: dict = {}
    starts: dict = {}
    for t0, _, version, key in ok:
        versions.setdefault(key, set()).add(version)
        starts[key] = min(starts.get(key, t0), t0)
    first = landed[0][0] if landed else float("inf")
    before = [lat for t0, lat, _, _ in ok if t0 < first]
    during = [lat for t0, lat, _, _ in ok if any(t <= t0 < t + interval_s for t, _ in landed)]
    # seconds from a file landing to the first episode started on a version other than the one served then
    served_at = {}
    for t0, _, version, key in sorted(ok):
        served_at.setdefault(version, t0)
    to_new = []
    for i, (t, old) in enumerate(landed):
        later = [t0 for v, t0 in served_at.items() if t0 >= t and v != old]
        to_new.append(round(min(later) - t, 3) if later else None)
    return {
        "requests": len(log), "failed_requests": len(failed),
        "failed_codes": sorted({r[2] for r in failed}),
        "episodes": len(versions), "episodes_with_mixed_versions": sum(len(v) > 1 for v in versions.values()),
        "versions_seen": len(served_at), "swaps": len(landed),
        "new_version_after_s": {"max": max((x for x in to_new if x is not None), default=None),
                                "all": to_new, "never": sum(x is None for x in to_new)},
        "p99_before_ms": _p99(before), "p99_during_swaps_ms": _p99(during),
        # (RSS, whether the new version was then the only one loaded) after each swap
        "rss_mb_after_each_swap": [[round(x, 1), alone] for x, alone in rss],
        "rss_mb_after_first_swap": _first_alone(rss),
        "rss_mb_after_last_swap": _first_alone(rss[::-1]),
    }


def _first_alone(rss: list[tuple[float, bool]]) -> float | None:
    """The first RSS sample taken with one version loaded (a sample with two measures the overlap)."""
    return next((round(x, 1) for x, alone in rss if alone), None)


def _p99(samples: list[float]) -> float | None:
    return round(percentiles_ms(samples)["p99"], 2) if samples else None


def run(preset: str = "cpu-small", n_points: int = 512, streams: int = 32, swaps: int = 20, interval_s: float = 3.0,
        warm_s: float = 5.0, episode_steps: int = 20, threads: int = 1) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        models = Path(tmp) / "models"
        models.mkdir()
        make_random_checkpoint(models / "bench.pt", preset, n_points, seed=0)
        ready = Path(tmp) / "ready.json"
        cmd = [sys.executable, "-m", "flowpolicy.server.cli", "--models-dir", str(models), "--models-poll-s", "0.2",
               "--port", "0", "--metrics-port", "-1", "--threads", str(threads), "--ready-file", str(ready),
               "--log-level", "WARNING"]
        with process(cmd, ready, env={"OMP_NUM_THREADS": str(threads)}) as srv:
            r = asyncio.run(_drive(f"127.0.0.1:{srv['port']}", models, preset, n_points, streams, swaps,
                                   interval_s, warm_s, episode_steps, srv["pid"]))
    rss0, rss1 = r["rss_mb_after_first_swap"], r["rss_mb_after_last_swap"]
    p0, p1 = r["p99_before_ms"], r["p99_during_swaps_ms"]
    return {"preset": preset, "n_points": n_points, "streams": streams, "interval_s": interval_s,
            "episode_steps": episode_steps, "torch_threads": threads, **r,
            "p99_ratio_during_over_before": round(p1 / p0, 2) if p0 and p1 else None,
            "rss_ratio_last_over_first": round(rss1 / rss0, 3) if rss0 and rss1 else None}
