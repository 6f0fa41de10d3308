"""Per-episode observation history: the last n_obs_steps frames, padded by repeating the first frame."""
from __future__ import annotations

from collections import deque

import numpy as np


class ObservationHistory:
    def __init__(self, n_obs_steps: int):
        if n_obs_steps < 1:
            raise ValueError(f"n_obs_steps must be >= 1, got {n_obs_steps}")
        self.n_obs_steps = n_obs_steps
        self._frames: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=n_obs_steps)

    def reset(self) -> None:
        self._frames.clear()

    def __len__(self) -> int:
        return len(self._frames)

    def push(self, points: np.ndarray, agent_pos: np.ndarray) -> None:
        """points (N, 3), agent_pos (Ds,). The first frame after a reset fills the whole history."""
        frame = (np.asarray(points, dtype=np.float32), np.asarray(agent_pos, dtype=np.float32))
        if not self._frames:
            self._frames.extend([frame] * self.n_obs_steps)
        else:
            self._frames.append(frame)

    def frames(self) -> tuple[tuple[np.ndarray, ...], tuple[np.ndarray, ...]]:
        """-> (points frames (N, 3), agent_pos frames (Ds,)), oldest first: the stored arrays, not copies."""
        if not self._frames:
            raise RuntimeError("no observation pushed since the last reset")
        points, agent_pos = zip(*self._frames)
        return points, agent_pos

    def stacked(self) -> tuple[np.ndarray, np.ndarray]:
        """-> points (To, N, 3), agent_pos (To, Ds), oldest first."""
        if not self._frames:
            raise RuntimeError("no observation pushed since the last reset")
        return np.stack([f[0] for f in self._frames]), np.stack([f[1] for f in self._frames])
