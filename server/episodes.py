"""The episodes running on each stream: per model, its observation history and the version it holds.

An episode starts at a stream's first request for a model, a reset, or a request pinning another
version, and ends at the next start, an episode_end request or the stream's end. It holds its model
version (registry.acquire / release) throughout, and with a recorder it is recorded as one episode.
"""

from __future__ import annotations

import itertools

from flowpolicy.policy.history import ObservationHistory
from flowpolicy.server.errors import Unavailable
from flowpolicy.server.metrics import ServerMetrics
from flowpolicy.server.registry import Registry, Version
from flowpolicy.server.requests import ActInput, ActResult


class Episode:
    __slots__ = ("history", "version")

    def __init__(self, history: ObservationHistory, version: Version):
        self.history, self.version = history, version


class Episodes:
    def __init__(self, registry: Registry, recorder=None, metrics: ServerMetrics | None = None):
        self.registry, self.recorder, self.metrics = registry, recorder, metrics
        self._streams: dict[int, dict[str, Episode]] = {}
        self._ids = itertools.count(1)

    def __len__(self) -> int:
        return len(self._streams)

    def open(self) -> int:
        sid = next(self._ids)
        self._streams[sid] = {}
        return sid

    def close(self, sid: int) -> None:
        for name in list(self._streams.get(sid, ())):
            self.end(sid, name, None)
        self._streams.pop(sid, None)

    def close_all(self) -> None:
        for sid in list(self._streams):
            self.close(sid)

    def get(self, sid: int, name: str) -> Episode | None:
        episodes = self._streams.get(sid)
        if episodes is None:
            raise Unavailable("stream is closed")
        return episodes.get(name)

    def start(self, sid: int, name: str, v: Version) -> Episode:
        self.end(sid, name, None)
        self.registry.acquire(v)
        ep = self._streams[sid][name] = Episode(ObservationHistory(v.model.spec.n_obs_steps), v)
        if self.metrics:
            self.metrics.episode_started(name, v.version)
        return ep

    def end(self, sid: int, name: str, success: bool | None) -> None:
        ep = self._streams.get(sid, {}).pop(name, None)
        if ep is None:
            return
        if self.recorder is not None:
            self.recorder.end((sid, name), success)
        self.registry.release(ep.version)

    # ---- recording (server/recorder.py; key = (sid, name)) -----------------------------------
    def record_frame(self, key: tuple, v: Version, inp: ActInput) -> None:
        if self.recorder is not None:
            d = v.model.description
            self.recorder.frame(key, model=d.name, version=v.version, obs_meta=d.obs_meta, task=d.task,
                                points=inp.points, agent_pos=inp.agent_pos, acted=not inp.observe_only,
                                noise_seed=inp.noise_seed)

    def record_result(self, key: tuple, r: ActResult) -> ActResult:
        if self.recorder is not None:
            self.recorder.actions(key, r.actions, server_ms=r.server_s * 1e3, queue_wait_ms=r.queue_wait_s * 1e3,
                                  compute_ms=r.compute_s * 1e3, batch_size=r.batch_size)
        return r

