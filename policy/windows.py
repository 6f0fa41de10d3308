"""Training windows over episodes, as DP3's SequenceSampler.

Each window has `horizon` frames; windows may start up to pad_before = n_obs_steps - 1 frames before an
episode and end up to pad_after = n_action_steps - 1 frames after it, the missing frames repeating the edge
frame. An episode of length L gives L - horizon + pad_before + pad_after + 1 windows (L + 1 for 4/2/4).
"""
from __future__ import annotations

import numpy as np

from .config import PolicySpec


def window_indices(episode_ends: np.ndarray, spec: PolicySpec, episodes: list[int] | None = None) -> np.ndarray:
    """-> (W, horizon) int64 frame indices into the flat buffer, edge-padded within each episode."""
    pad_before, pad_after = spec.n_obs_steps - 1, spec.n_action_steps - 1
    starts = np.concatenate([[0], episode_ends[:-1]])
    rows = []
    for e in episodes if episodes is not None else range(len(episode_ends)):
        s, end = int(starts[e]), int(episode_ends[e])
        length = end - s
        first = np.arange(-pad_before, length - spec.horizon + pad_after + 1)
        if len(first) == 0:
            continue
        idx = np.clip(first[:, None] + np.arange(spec.horizon)[None, :], 0, length - 1) + s
        rows.append(idx)
    if not rows:
        return np.zeros((0, spec.horizon), dtype=np.int64)
    return np.concatenate(rows).astype(np.int64)
