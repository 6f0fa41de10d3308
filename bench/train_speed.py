"""fp-bench train: optimizer steps per second of the training loop for each CPU preset.

Runs the real training loop (`flowpolicy.policy.train.train`) on a generated dataset of the size of 10
Metaworld demos, so the figure includes batching, the encoder, both consistency branches and EMA.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from flowpolicy.policy.config import make_config
from flowpolicy.policy.dataset import DatasetWriter, read_dataset
from flowpolicy.policy.train import TrainConfig, train


def synthetic_dataset(path: Path, n_points: int, episodes: int = 10, length: int = 200, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    w = DatasetWriter(path, {"task": "synthetic"})
    for _ in range(episodes):
        w.add_episode(rng.random((length, n_points, 3), dtype=np.float32), rng.random((length, 9)), rng.random((length, 4)) * 2 - 1)
    w.close()
    return path


def run(presets=("cpu-small", "cpu-base"), n_points: int = 512, batch_size: int = 64, steps: int = 20,
        methods=("flowpolicy",)) -> dict:
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        data = read_dataset(synthetic_dataset(Path(tmp) / "d.zarr", n_points))
        for preset in presets:
            for method in methods:
                cfg = make_config(preset, n_points=n_points, state_dim=9, action_dim=4, method=method)
                tc = TrainConfig(steps=steps, batch_size=batch_size, warmup_steps=0, val_episodes=0,
                                 ckpt_every=steps, eval_every=steps)
                t0 = time.perf_counter()
                res = train(data, cfg, tc, Path(tmp) / f"{preset}-{method}.pt", task="synthetic", progress=False)
                results.append({
                    "preset": preset, "method": method, "n_points": n_points, "batch_size": batch_size,
                    "steps": steps, "steps_per_s": steps / res.seconds, "ms_per_step": 1000 * res.seconds / steps,
                    "wall_s": time.perf_counter() - t0,
                })
    return {"threads": torch.get_num_threads(), "runs": results}
