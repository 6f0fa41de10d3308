"""Shared test helpers: tiny random-weight checkpoints and small generated datasets."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from flowpolicy.policy.checkpoint import save_checkpoint
from flowpolicy.policy.config import make_config
from flowpolicy.policy.dataset import DatasetWriter
from flowpolicy.policy.policy import Policy


def make_tiny_policy(seed: int = 0, method: str = "flowpolicy", **spec) -> Policy:
    """A tiny-preset policy with random weights and normalizers fitted to a plausible range."""
    kw = {"n_points": 64, "state_dim": 9, "action_dim": 4, **spec}
    torch.manual_seed(seed)
    policy = Policy(make_config("tiny", method=method, **kw))
    g = torch.Generator().manual_seed(seed)
    policy.fit_normalizers(torch.rand(256, 1, 3, generator=g) * 2 - 1, torch.rand(256, kw["state_dim"], generator=g),
                           torch.rand(256, kw["action_dim"], generator=g) * 2 - 1)
    return policy.eval()


def make_tiny_checkpoint(path: str | Path, *, task: str = "door-open", seed: int = 0, method: str = "flowpolicy",
                         obs_meta: dict | None = None, **spec) -> Path:
    policy = make_tiny_policy(seed, method, **spec)
    return save_checkpoint(path, policy, task=task, obs_meta=obs_meta or {},
                           provenance={"steps": 0, "seed": seed, "note": "random weights (test fixture)"})


def make_toy_dataset(path: str | Path, *, episodes: int = 4, length: int = 30, n_points: int = 64,
                     state_dim: int = 9, action_dim: int = 4, seed: int = 0, task: str = "toy",
                     observation: dict | None = None) -> Path:
    """Episodes whose action is a smooth function of the state, so that a policy can learn it;
    `observation`: the pipeline settings to record (what fp-collect writes), none by default."""
    rng = np.random.default_rng(seed)
    w = DatasetWriter(path, {"task": task, **({"observation": observation} if observation else {})})
    for _ in range(episodes):
        state = np.cumsum(rng.normal(0, 0.05, (length, state_dim)), axis=0).astype(np.float32)
        action = np.tanh(state[:, :action_dim] * 3).astype(np.float32)
        points = rng.uniform(-1, 1, (length, n_points, 3)).astype(np.float32)
        w.add_episode(points, state, action)
    w.close()
    return Path(path)
