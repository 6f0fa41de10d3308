"""A checkpoint with random weights: for timing the stack and for trying fp-serve before any training.

Speed depends on the network's shapes only, so the benchmarks serve these; the actions are noise.
"""
from __future__ import annotations

import os
from pathlib import Path

import torch

from .checkpoint import save_checkpoint
from .config import make_config
from .policy import Policy


def make_random_checkpoint(path: str | os.PathLike, preset: str, n_points: int, state_dim: int = 9,
                           action_dim: int = 4, task: str = "bench", seed: int = 0) -> Path:
    """Writes a seeded random-weight policy of `preset` (points (n_points, 3), agent_pos (state_dim,),
    actions (., action_dim)) to `path`; returns the path."""
    torch.manual_seed(seed)
    policy = Policy(make_config(preset, n_points=n_points, state_dim=state_dim, action_dim=action_dim)).eval()
    return save_checkpoint(path, policy, task=task, provenance={"note": f"random weights, {preset} (benchmark)"})
