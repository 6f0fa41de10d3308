"""Timing helpers shared by the benchmarks: interleaved repetitions, medians and percentiles."""
from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Callable

import numpy as np


def percentiles_ms(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1000.0
    return {"p50": float(np.median(a)), "p90": float(np.percentile(a, 90)), "p99": float(np.percentile(a, 99)),
            "mean": float(a.mean()), "n": int(len(a))}


def summarize(samples_s: list[float]) -> dict:
    """percentiles_ms under the serving benchmarks' keys (their JSON in docs/bench/): n, p50_ms, p90_ms,
    p99_ms, mean_ms."""
    q = percentiles_ms(samples_s)
    return {"n": q["n"], **{f"{k}_ms": q[k] for k in ("p50", "p90", "p99", "mean")}}


def interleaved(fns: dict[str, Callable[[], object]], runs: int, warmup: int = 3) -> dict[str, list[float]]:
    """Times each function `runs` times, round-robin, so that machine noise hits every variant alike."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    out: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(runs):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            out[name].append(time.perf_counter() - t0)
    return out


def median_ms(samples_s: list[float]) -> float:
    return float(np.median(samples_s) * 1000.0)


@contextmanager
def torch_threads(n: int):
    """torch's intra-op thread count set to n inside the block and restored after: a benchmark called
    from a longer-lived process (a test run, a notebook) must not change that process's setting."""
    import torch
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
