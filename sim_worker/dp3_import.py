"""Validation and import of existing DP3-format zarr datasets (e.g. Adroit demos from the DP3 pipeline).

DP3 datasets hold data/{point_cloud (T,N,6), state, action, img, depth} and meta/episode_ends. The
clouds in them were made by DP3's own pipeline (its camera frame and crop), not by this project's
world-frame pipeline: an imported dataset records that (``observation.frame = "dp3"``), and a model
trained on it is flagged when evaluated through the world-frame pipeline.
"""

from __future__ import annotations

import datetime
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from flowpolicy.sim_worker.collect import package_versions
from flowpolicy.sim_worker.tasks import resolve_task


class DatasetCheckError(ValueError):
    """A dataset that does not fit; str() is one line naming the path, the array and the problem."""


@dataclass
class DatasetSummary:
    path: str
    episodes: int
    frames: int
    n_points: int
    channels: int
    state_dim: int
    action_dim: int
    arrays: dict  # name -> shape

    def line(self) -> str:
        return (f"{self.path}: {self.episodes} episodes, {self.frames} frames, "
                f"point_cloud {self.n_points}x{self.channels}, "
                f"state {self.state_dim}, action {self.action_dim}")


def validate(path: str | Path, task: str | None = None) -> tuple[DatasetSummary, dict]:
    """Check a DP3-layout dataset; with ``task``, also the state / action sizes the task's env uses.

    Returns (summary, arrays); raises DatasetCheckError (or the core DatasetError) with one line.
    """
    from flowpolicy.policy.dataset import read_dataset

    data = read_dataset(path, load_optional=True)
    d, n = data.data, data.n_frames
    for key, arr in d.items():
        if arr.shape[0] != n:
            raise DatasetCheckError(f"{path}: data/{key} has {arr.shape[0]} frames, the episodes cover {n}")
    pc = d["point_cloud"]
    if pc.shape[2] not in (3, 6):
        raise DatasetCheckError(f"{path}: data/point_cloud must have 3 (xyz) or 6 (xyz+rgb) channels, got {pc.shape[2]}")
    if "img" in d and (d["img"].ndim != 4 or d["img"].shape[3] != 3):
        raise DatasetCheckError(f"{path}: data/img must be (T, H, W, 3), got {d['img'].shape}")
    if "depth" in d and d["depth"].ndim != 3:
        raise DatasetCheckError(f"{path}: data/depth must be (T, H, W), got {d['depth'].shape}")
    summary = DatasetSummary(str(path), data.n_episodes, n, pc.shape[1], pc.shape[2], d["state"].shape[1],
                             d["action"].shape[1], {k: list(v.shape) for k, v in d.items()})
    if task is not None:
        from flowpolicy.sim_worker.envs import make_env

        env = make_env(task)
        try:
            want = {"state": env.state_dim, "action": env.action_dim}
        finally:
            env.close()
        for key, dim in want.items():
            if d[key].shape[1] != dim:
                name = resolve_task(task).name
                raise DatasetCheckError(f"{path}: data/{key} has {d[key].shape[1]} dims, task {name} uses {dim}")
    return summary, dict(d, episode_ends=data.episode_ends, attrs=data.attrs)


def import_dp3(src: str | Path, out: str | Path, task: str) -> DatasetSummary:
    """Validate ``src`` against ``task`` and write it to ``out`` in this project's layout and metadata."""
    from flowpolicy.policy.dataset import DatasetWriter

    t = resolve_task(task)
    summary, arrays = validate(src, task)
    ends = arrays["episode_ends"]
    attrs = {
        "task": t.name, "env_id": t.env_id, "env_kind": t.kind,
        "observation": {"env_kind": t.kind, "frame": "dp3", "n_points": summary.n_points,
                        "note": "clouds recorded by the DP3 pipeline (camera frame and crop of that code)"},
        "n_points": summary.n_points, "source": f"imported DP3 dataset {Path(src).resolve()}",
        "source_attrs": {k: v for k, v in arrays["attrs"].items()
                         if isinstance(v, (str, int, float, bool, list, dict))},
        "versions": package_versions(),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }
    writer = DatasetWriter(out, attrs)
    start = 0
    for end in ends:
        sl = slice(start, int(end))
        opt = {k: arrays[k][sl] for k in ("depth", "img", "full_state") if k in arrays}
        writer.add_episode(np.asarray(arrays["point_cloud"][sl]), arrays["state"][sl], arrays["action"][sl], **opt)
        start = int(end)
    writer.close()
    return summary
