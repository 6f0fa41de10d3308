"""What a policy did, step by step: the simulator's state and the executed action of every step of every episode,
written as one .npz laid out like a collected dataset's arrays, so that the same code reads both.

    full_state   (T, Dfull) float32   the simulator's low-dimensional observation before each step (Metaworld: 39-D)
    action       (T, Da)    float32   the action executed at that step (clipped to the action box)
    episode_ends (E,)       int64     cumulative exclusive episode ends, as meta/episode_ends of a dataset
    seed, episode, layout_seed (E,) int64; success (E,) bool

Written with numpy alone and read back with allow_pickle=False.
"""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np


def check_path(path: str | Path) -> None:
    """Refuses a trace path that is not a .npz before any episode runs."""
    if Path(path).suffix != ".npz":
        raise ValueError(f"trace {path}: expected a .npz path")


class Trace:
    def __init__(self) -> None:
        self.full_state: list[np.ndarray] = []
        self.action: list[np.ndarray] = []
        self.ends: list[int] = []
        self.episodes: list[tuple[int, int, int, bool]] = []

    def step(self, full_state: np.ndarray, action: np.ndarray) -> None:
        self.full_state.append(np.asarray(full_state, dtype=np.float32))
        self.action.append(np.asarray(action, dtype=np.float32))

    def end_episode(self, seed: int, episode: int, layout_seed: int, success: bool) -> None:
        self.ends.append(len(self.action))
        self.episodes.append((seed, episode, layout_seed, success))

    def save(self, path: str | Path) -> None:
        check_path(path)
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        steps = {"full_state": self.full_state, "action": self.action}
        per_episode = dict(zip(("seed", "episode", "layout_seed", "success"), list(zip(*self.episodes)) or [()] * 4))
        np.savez_compressed(
            path, **{k: np.stack(v) if v else np.zeros((0, 0), np.float32) for k, v in steps.items()},
            episode_ends=np.asarray(self.ends, dtype=np.int64),
            **{k: np.asarray(v, dtype=bool if k == "success" else np.int64) for k, v in per_episode.items()})


def load_trace(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a written trace; one clear ValueError for a file that is not one."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ValueError(f"trace {path}: not a readable .npz ({e})") from None
    missing = {"full_state", "action", "episode_ends"} - arrays.keys()
    if missing:
        raise ValueError(f"trace {path}: not a trace (no {', '.join(sorted(missing))})")
    return arrays
