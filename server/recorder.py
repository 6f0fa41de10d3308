"""fp-serve --record: every served episode as a DP3 zarr, to train on and to replay a candidate model against.

The engine calls these on the event loop thread, per episode key (one per stream and model):
    rec.frame(key, model=, version=, obs_meta=, task=, points (N, 3), agent_pos (Ds,), acted=, noise_seed=)
    rec.actions(key, actions (k, Da), server_ms=, queue_wait_ms=, compute_ms=, batch_size=)
    rec.end(key, success)          # the client reset, sent episode_end, or the stream closed
    rec.close(timeout)             # server stop: open episodes end, everything pending is written
They copy the arrays and append to lists; one writer thread labels the frames and writes the zarr, so a
slow disk never stalls the loop (past MAX_PENDING episodes waiting, a finished episode is dropped).

On disk, one zarr per episode: root/<UTC end time>-<seq>-<model>.zarr (name order is time order;
written as .<name>.tmp and renamed, so a reader never sees half an episode):
    data/point_cloud (T, N, 3) float32  the frames whose executed action is known, in order
    data/state       (T, Ds)   float32
    data/action      (T, Da)   float32  the action the client executed at that frame: an acted frame i served
                                        chunk a[0..k-1] labels frames i..i+k-1 with a[0], a[1], ...
    meta/episode_ends (E,)     int64    one end per run of consecutive labelled frames (E = 1 unless
                                        unlabelled frames sit between labelled ones)
    record/frame_row (F,) int64         every frame the client sent, in order: its row in data/, -1 if unlabelled
    record/acted     (F,) bool          an Act request (else observe-only)
    record/unlabelled_point_cloud (U, N, 3), record/unlabelled_state (U, Ds): the frames with row -1, in order
    record/act_frame (A,) int64         frame index of each acted frame
    record/chunk     (A, k, Da) float32 the chunk served for it (NaN where none was)
    record/served    (A,) bool
    record/noise_seed (A,) int64        -1: none (the server's own random stream); a seed >= 2**63 as seed - 2**64
    record/server_ms, record/queue_wait_ms, record/compute_ms (A,) float64; record/batch_size (A,) int64
    attrs: task, observation (the model's obs_meta), model, version, success (true / false / null),
           source "fp-serve --record", frames F, acted A, started / ended (UTC ISO 8601), truncated
The total size of the root's episodes stays under max_bytes: after each write the oldest are deleted.
"""
from __future__ import annotations

import logging
import os
import queue
import re
import shutil
import tempfile
import threading
import time
from collections import OrderedDict
from collections.abc import Hashable
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from flowpolicy.policy.dataset import DatasetWriter

log = logging.getLogger(__name__)

SOURCE = "fp-serve --record"
MAX_PENDING = 64              # finished episodes waiting for the writer
MAX_FRAMES = 20_000           # frames kept per episode (later ones are not recorded: truncated)
EPISODE_NAME = re.compile(r"^\d{8}T\d{6}\.\d{6}Z-\d{6,}-.+\.zarr$")
_STOP = None


class RecorderError(ValueError):
    """A recording directory that cannot be used; str() is one line."""


class _Episode:
    def __init__(self, model: str, version: str, obs_meta: dict, task: str):
        self.model, self.version, self.obs_meta, self.task = model, version, dict(obs_meta or {}), task
        self.started = datetime.now(timezone.utc)
        self.points: list[np.ndarray] = []
        self.agent_pos: list[np.ndarray] = []
        self.acted: list[bool] = []
        self.act_frames: list[int] = []         # frame index of each acted frame
        self.seeds: list[int] = []              # per acted frame, -1 for none
        self.chunks: dict[int, tuple] = {}      # acted index -> (actions, server_ms, queue_wait_ms, compute_ms, batch)
        self.truncated = False


def episode_name(ended: datetime, seq: int, model: str) -> str:
    safe = re.sub(r"[^A-Za-z0-9._-]", "_", model) or "model"
    return f"{ended:%Y%m%dT%H%M%S}.{ended.microsecond:06d}Z-{seq:06d}-{safe}.zarr"


def label(ep: _Episode) -> tuple[np.ndarray, list[np.ndarray]]:
    """-> frame_row (F,) int64 (-1: no known action) and the action (Da,) of each labelled frame."""
    rows = np.full(len(ep.acted), -1, np.int64)
    actions: list[np.ndarray] = []
    chunk, start, a = None, 0, -1
    for f, acted in enumerate(ep.acted):
        if acted:
            a += 1
            served = ep.chunks.get(a)
            chunk, start = (served[0] if served else None), f
        if chunk is not None and f - start < len(chunk):
            rows[f] = len(actions)
            actions.append(chunk[f - start])
    return rows, actions


def _dir_size(path: Path) -> int:
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(path) for f in files)


class EpisodeRecorder:
    def __init__(self, root: Path, max_bytes: int):
        self.root = Path(root)
        if isinstance(max_bytes, bool) or not isinstance(max_bytes, (int, float)) or not max_bytes >= 1:
            raise RecorderError(f"recording size bound must be a positive number of bytes, got {max_bytes!r}")
        self.max_bytes = int(max_bytes)
        try:
            if self.root.exists() and not self.root.is_dir():
                raise RecorderError(f"recording directory {self.root}: exists and is not a directory")
            self.root.mkdir(parents=True, exist_ok=True)
            fd, probe = tempfile.mkstemp(dir=self.root, prefix=".probe-")
            os.close(fd)
            os.unlink(probe)
        except OSError as e:
            raise RecorderError(f"recording directory {self.root}: {e.strerror or e}") from None
        for stale in self.root.glob(".*.zarr.tmp"):  # left by a server that was killed mid-write
            shutil.rmtree(stale, ignore_errors=True)
        self._sizes: OrderedDict[str, int] = OrderedDict(
            (p.name, _dir_size(p)) for p in sorted(self.root.iterdir()) if EPISODE_NAME.match(p.name) and p.is_dir())
        self._total = sum(self._sizes.values())
        self._episodes: dict[Hashable, _Episode] = {}
        self._jobs: queue.Queue = queue.Queue(MAX_PENDING)
        self._seq = 0
        self._closed = False
        self.written = self.errors = self.dropped = self.deleted = 0
        self._writer = threading.Thread(target=self._run, name="episode-recorder", daemon=True)
        self._writer.start()

    # ---- event loop side: copy and append, nothing else ----------------------------------------
    def frame(self, key: Hashable, *, model: str, version: str, obs_meta: dict, task: str, points: np.ndarray,
              agent_pos: np.ndarray, acted: bool, noise_seed: int | None) -> None:
        """One frame the client sent on this episode, in order (acted: an Act request, not observe-only)."""
        if self._closed:
            return
        ep = self._episodes.get(key)
        if ep is not None and (ep.model, ep.version) != (model, version):  # a new version starts a new episode
            self.end(key, None)
            ep = None
        if ep is None:
            ep = self._episodes[key] = _Episode(model, version, obs_meta, task)
        if len(ep.acted) >= MAX_FRAMES:
            ep.truncated = True
            return
        ep.points.append(np.array(points, dtype=np.float32, copy=True))
        ep.agent_pos.append(np.array(agent_pos, dtype=np.float32, copy=True))
        ep.acted.append(bool(acted))
        if acted:
            ep.act_frames.append(len(ep.acted) - 1)
            ep.seeds.append(-1 if noise_seed is None else int(noise_seed) - (1 << 64 if noise_seed >= 1 << 63 else 0))

    def actions(self, key: Hashable, actions: np.ndarray, *, server_ms: float, queue_wait_ms: float,
                compute_ms: float, batch_size: int) -> None:
        """The chunk (k, Da) served for the latest acted frame of this episode."""
        ep = self._episodes.get(key)
        if self._closed or ep is None or ep.truncated or not ep.act_frames:
            return
        a = len(ep.act_frames) - 1
        if a not in ep.chunks:
            ep.chunks[a] = (np.array(actions, dtype=np.float32, copy=True), float(server_ms), float(queue_wait_ms),
                            float(compute_ms), int(batch_size))

    def end(self, key: Hashable, success: bool | None) -> None:
        """The episode is over: it goes to the writer (dropped when no action was served in it)."""
        ep = self._episodes.pop(key, None)
        if ep is None or not ep.chunks:
            return
        self._seq += 1
        ended = datetime.now(timezone.utc)
        try:
            self._jobs.put_nowait((ep, None if success is None else bool(success), ended, self._seq))
        except queue.Full:
            self.dropped += 1
            if self.dropped == 1:
                log.warning("recording to %s: the writer is behind (%d episodes waiting), episodes are dropped",
                            self.root, MAX_PENDING)

    def close(self, timeout: float = 10.0) -> bool:
        """End the open episodes and wait (up to timeout seconds) until every episode is written -> done."""
        deadline = time.monotonic() + timeout
        if not self._closed:
            for key in list(self._episodes):
                self.end(key, None)
            self._closed = True
            try:
                self._jobs.put(_STOP, timeout=timeout)
            except queue.Full:
                return False
        self._writer.join(max(0.0, deadline - time.monotonic()))
        return not self._writer.is_alive()

    def stats(self) -> dict:
        return {"written": self.written, "errors": self.errors, "dropped": self.dropped, "deleted": self.deleted,
                "open": len(self._episodes), "bytes": self._total}

    # ---- writer thread -------------------------------------------------------------------------
    def _run(self) -> None:
        while (job := self._jobs.get()) is not _STOP:
            name = episode_name(job[2], job[3], job[0].model)
            try:
                if not self._write(name, *job):
                    continue
            except Exception as e:  # never into the engine: one line, then only counted
                shutil.rmtree(self.root / f".{name}.tmp", ignore_errors=True)
                self.errors += 1
                if self.errors == 1:
                    text = (str(e).strip().splitlines() or [type(e).__name__])[0]
                    log.error("recording to %s: cannot write episode %s: %s (later errors are only counted)",
                              self.root, name, text)
                continue
            self.written += 1
            self._bound()

    def _write(self, name: str, ep: _Episode, success: bool | None, ended: datetime, seq: int) -> bool:
        """-> False when no frame has a known action (nothing to write)."""
        rows, actions = label(ep)
        if not actions:
            return False
        points, agent_pos = np.stack(ep.points), np.stack(ep.agent_pos)
        keep = rows >= 0
        idx = np.flatnonzero(keep)
        breaks = np.flatnonzero(np.diff(idx) > 1) + 1          # a run of consecutive labelled frames ends there
        ends = [*breaks.tolist(), len(idx)]
        n = len(ep.act_frames)
        k = max(c[0].shape[0] for c in ep.chunks.values())
        chunk = np.full((n, k, actions[0].shape[-1]), np.nan, np.float32)
        timing = np.zeros((4, n), np.float64)
        for a, (c, *t) in ep.chunks.items():
            chunk[a, : len(c)] = c
            timing[:, a] = t
        attrs = {"task": ep.task, "observation": ep.obs_meta, "model": ep.model, "version": ep.version,
                 "success": success, "source": SOURCE, "frames": len(rows), "acted": n,
                 "started": ep.started.isoformat(), "ended": ended.isoformat(), "truncated": ep.truncated}
        tmp = self.root / f".{name}.tmp"
        w = DatasetWriter(tmp, attrs)
        start = 0
        for end in ends:
            seg = idx[start:end]
            w.add_episode(points[seg], agent_pos[seg], np.stack(actions[start:end]))
            start = end
        w.add_group("record", {
            "frame_row": rows, "acted": np.asarray(ep.acted, bool),
            "unlabelled_point_cloud": points[~keep], "unlabelled_state": agent_pos[~keep],
            "act_frame": np.asarray(ep.act_frames, np.int64), "chunk": chunk,
            "served": np.isin(np.arange(n), list(ep.chunks)), "noise_seed": np.asarray(ep.seeds, np.int64),
            "server_ms": timing[0], "queue_wait_ms": timing[1], "compute_ms": timing[2],
            "batch_size": timing[3].astype(np.int64)})
        w.close()
        os.rename(tmp, self.root / name)
        size = _dir_size(self.root / name)
        self._sizes[name] = size
        self._total += size
        return True

    def _bound(self) -> None:
        """Delete the oldest episodes until the root's episodes fit in max_bytes."""
        while self._total > self.max_bytes and self._sizes:
            name, size = self._sizes.popitem(last=False)
            shutil.rmtree(self.root / name, ignore_errors=True)
            self._total -= size
            self.deleted += 1
