"""fp-bench train: optimizer steps per second of the training loop, and the held-out action MSE at equal
steps, for each training candidate side by side in one run.

Runs the real training loop (`flowpolicy.policy.train.train`, with fp-train's heap-kept allocator) on a
dataset: a generated one of the size of 10 Metaworld demos, or `--data` (then the held-out MSE is that of
the real held-out demo). Each candidate trains `steps` steps once (its held-out MSE curve); the speed is the
median of `rounds` short runs of `round_steps` steps, the candidates interleaved so that a machine whose speed
drifts during the run moves them alike. Candidates (`CANDIDATES`: `TrainConfig.kernels` and `.precision`):
  reference   autograd through every point of the cloud, stock convolutions and AdamW, fp32
  fast        the arg-max points' backward, live-tap convolutions, fused AdamW: the same gradients, fp32
  fast-bf16   fast, the arg-max points found in bfloat16 (fp-train --precision bf16: one of the next two,
              by the CPU's bf16 units)
  fast-bf16-native   fast-bf16 in bfloat16 kernels on any CPU (emulated where it has no bf16 units)
  fast-bf16-rounded  fast-bf16 in fp32 arithmetic on bf16-rounded values on any CPU
  autocast-bf16  fast, every forward pass under bfloat16 autocast (slower: not an fp-train option)
  fast-bf16-meanpool  fast-bf16 with the point encoder's channels mean-pooled beside the max (fp-train
              --point-pooling max+mean: another network, so its held-out MSE is its own, not the same curve)
  fast-bf16-fourier   fast-bf16 with Fourier features of the points (fp-train --point-encoding fourier, 6
              octaves); fast-bf16-fourier2 the same with --fourier-octaves 2 (other networks, as meanpool)
  ...-compiled  the same with the arg-max search compiled (fp-train --compile-search)
A round's speed leaves out its first step, where a compiled candidate compiles (`first_step_s` of each round:
what a training run pays once).
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from flowpolicy.policy.allocator import retain_freed_memory
from flowpolicy.policy.config import NetworkConfig, make_config
from flowpolicy.policy.dataset import DatasetWriter, read_dataset
from flowpolicy.policy.train import TrainConfig, train

CANDIDATES = {
    "reference": {"kernels": "reference", "precision": "fp32"},
    "fast": {"kernels": "fast", "precision": "fp32"},
    "fast-bf16": {"kernels": "fast", "precision": "bf16"},
    "fast-bf16-native": {"kernels": "fast", "precision": "bf16-native"},
    "fast-bf16-rounded": {"kernels": "fast", "precision": "bf16-rounded"},
    "autocast-bf16": {"kernels": "fast", "precision": "bf16-autocast"},
    "fast-bf16-meanpool": {"kernels": "fast", "precision": "bf16", "point_pooling": "max+mean"},
    "fast-bf16-fourier": {"kernels": "fast", "precision": "bf16", "point_encoding": "fourier"},
    "fast-bf16-fourier2": {"kernels": "fast", "precision": "bf16", "point_encoding": "fourier", "fourier_octaves": 2},
    "fast-bf16-compiled": {"kernels": "fast", "precision": "bf16", "compile_search": True},
    "fast-bf16-fourier2-compiled": {"kernels": "fast", "precision": "bf16", "point_encoding": "fourier",
                                    "fourier_octaves": 2, "compile_search": True},
}


def synthetic_dataset(path: Path, n_points: int, episodes: int = 11, length: int = 200, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    w = DatasetWriter(path, {"task": "synthetic"})
    for _ in range(episodes):
        w.add_episode(rng.random((length, n_points, 3), dtype=np.float32), rng.random((length, 9)), rng.random((length, 4)) * 2 - 1)
    w.close()
    return path


def run(presets=("cpu-small",), n_points: int = 512, batch_size: int = 64, steps: int = 20,
        methods=("flowpolicy",), candidates=("reference", "fast"), data: str | None = None,
        eval_every: int | None = None, lr: float = 1e-3, rounds: int = 3, round_steps: int = 20) -> dict:
    unknown = sorted(set(candidates) - set(CANDIDATES))
    if unknown:
        raise ValueError(f"unknown training candidate(s) {', '.join(unknown)}; choose from {', '.join(CANDIDATES)}")
    if round_steps < 2:
        raise ValueError(f"round_steps must be at least 2 (a round's first step is not timed), got {round_steps}")
    retain_freed_memory()
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        replay = read_dataset(data if data else synthetic_dataset(Path(tmp) / "d.zarr", n_points))
        n_points = min(n_points, replay.data["point_cloud"].shape[1])
        for preset in presets:
            for method in methods:
                def timed(name: str, n: int, eval_every_: int):
                    settings = dict(CANDIDATES[name])
                    cfg = make_config(preset, n_points=n_points, state_dim=replay.data["state"].shape[1],
                                      action_dim=replay.data["action"].shape[1], method=method,
                                      point_pooling=settings.pop("point_pooling", "max"),
                                      point_encoding=settings.pop("point_encoding", "xyz"),
                                      fourier_octaves=settings.pop("fourier_octaves", NetworkConfig.fourier_octaves))
                    tc = TrainConfig(steps=n, batch_size=batch_size, lr=lr, warmup_steps=min(200, n // 10),
                                     val_episodes=1, ckpt_every=n, eval_every=eval_every_, **settings)
                    return train(replay, cfg, tc, Path(tmp) / f"{preset}-{method}-{name}.pt", task="synthetic",
                                 progress=False)

                ms = {name: [] for name in candidates}
                first = {name: [] for name in candidates}
                for _ in range(rounds):
                    for name in candidates:
                        res = timed(name, round_steps, round_steps)
                        ms[name].append(1000 * (res.seconds - res.first_step_seconds) / (round_steps - 1))
                        first[name].append(res.first_step_seconds)
                base = None
                for name in candidates:
                    t0 = time.perf_counter()
                    res = timed(name, steps, eval_every or steps)
                    row = {
                        "preset": preset, "method": method, "candidate": name, **CANDIDATES[name],
                        "n_points": n_points, "batch_size": batch_size, "steps": steps,
                        "ms_per_step": float(np.median(ms[name])), "ms_per_step_rounds": ms[name],
                        "first_step_s_rounds": first[name],
                        "steps_per_s": 1000 / float(np.median(ms[name])),
                        "curve_ms_per_step": 1000 * res.seconds / steps, "wall_s": time.perf_counter() - t0,
                        "val_mse": [{"step": h["step"], "val_mse": h.get("val_mse")} for h in res.history],
                    }
                    base = base or row
                    row["speedup_vs_first"] = row["steps_per_s"] / base["steps_per_s"]
                    row["val_mse_ratio_vs_first"] = [
                        (a["val_mse"] / b["val_mse"]) if a["val_mse"] and b["val_mse"] else None
                        for a, b in zip(row["val_mse"], base["val_mse"])]
                    results.append(row)
    return {"threads": torch.get_num_threads(), "data": data or "synthetic", "candidates": list(candidates),
            "rounds": rounds, "round_steps": round_steps, "runs": results}
