"""Transport-agnostic inference engine: served models, per-stream histories, batched submit.

A transport (the gRPC servicer, a zenoh bridge) does, per stream:
    sid = engine.open_stream()
    result = await engine.submit(sid, decode_act_request(msg, engine.obs_specs), received=t)
    ...
    engine.close_stream(sid)        # always, however the stream ended: frees its histories
`submit` raises a `ServingError` (typed gRPC code + one line) for a failed request and never
anything else for a request's fault. All calls happen on the event loop thread; the forward
passes run on each model's batcher thread.

History rule: a request refused before it is queued (bad input, unknown model, queue full,
shutting down) leaves the stream's history untouched; a queued request counts as seen even if
it then expires (DEADLINE_EXCEEDED).
"""

from __future__ import annotations

import asyncio
import itertools
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from flowpolicy.policy.history import ObservationHistory
from flowpolicy.server.batcher import DynamicBatcher
from flowpolicy.server.codec import ActInput, resolve_model
from flowpolicy.server.errors import DeadlineExceeded, ResourceExhausted, Unavailable
from flowpolicy.server.metrics import ServerMetrics
from flowpolicy.server.models import ModelDescription, Payload, ServedModel


@dataclass(frozen=True)
class BatchingOptions:
    max_batch_size: int = 32
    max_delay_s: float = 0.002
    max_queue: int = 256


@dataclass(frozen=True)
class ActResult:
    """A computed action chunk and how it was computed."""

    request_id: str
    model: str
    version: str
    actions: np.ndarray  # (executed_steps, Da) float32
    queue_wait_s: float
    compute_s: float
    server_s: float
    batch_size: int
    history_reset: bool
    observe_only: bool = False

    @property
    def latency_s(self) -> float | None:
        """What the request-duration histogram records: observe-only frames cost no inference and
        would drag the latency quantiles towards zero, so they are counted but not timed."""
        return None if self.observe_only else self.server_s


@dataclass
class _Stream:
    histories: dict[str, ObservationHistory] = field(default_factory=dict)


class Engine:
    def __init__(self, models: Mapping[str, ServedModel], options: BatchingOptions = BatchingOptions(),
                 metrics: ServerMetrics | None = None):
        if not models:
            raise ValueError("an engine needs at least one model")
        self.models = dict(models)
        self.options = options
        self.metrics = metrics
        self.obs_specs = {name: m.spec for name, m in self.models.items()}
        self.batchers = {
            name: DynamicBatcher(
                m.run_batch, max_batch_size=options.max_batch_size, max_delay_s=options.max_delay_s,
                max_queue=options.max_queue, name=name,
                on_batch=metrics.batch_hook(name) if metrics else None)
            for name, m in self.models.items()
        }
        if metrics:
            for name, b in self.batchers.items():
                metrics.track_queue(name, b)
                metrics.set_model_info(self.models[name].description)
        self._streams: dict[int, _Stream] = {}
        self._ids = itertools.count(1)
        self._in_flight = 0
        self._idle = asyncio.Event()
        self._idle.set()
        self.draining = False

    # ---- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        for b in self.batchers.values():
            b.start()

    def begin_drain(self) -> None:
        """Refuse new requests (UNAVAILABLE); in-flight ones still complete."""
        self.draining = True

    async def wait_idle(self, timeout: float | None) -> bool:
        """Wait until no request is in flight; False if `timeout` passed first."""
        try:
            await asyncio.wait_for(self._idle.wait(), timeout)
            return True
        except asyncio.TimeoutError:
            return False

    def stop(self, timeout: float | None = 5.0) -> None:
        for b in self.batchers.values():
            b.stop(drain=False, timeout=timeout)

    # ---- models ------------------------------------------------------------------------------
    def describe(self, name: str = "") -> ModelDescription:
        """A model's description; '' means the only model (NotFound / InvalidArgument otherwise)."""
        return self.models[resolve_model(name, self.obs_specs)].description

    def descriptions(self) -> list[ModelDescription]:
        return [m.description for m in self.models.values()]

    # ---- streams -----------------------------------------------------------------------------
    def open_stream(self) -> int:
        sid = next(self._ids)
        self._streams[sid] = _Stream()
        return sid

    def close_stream(self, sid: int) -> None:
        self._streams.pop(sid, None)

    @property
    def stream_count(self) -> int:
        return len(self._streams)

    @property
    def in_flight(self) -> int:
        """Requests submitted and not yet answered."""
        return self._in_flight

    async def submit(self, sid: int, inp: ActInput, *, received: float | None = None,
                     deadline: float | None = None) -> ActResult:
        """One request through its stream's history and its model's batcher.

        received: time.monotonic() when the transport got the message (default: now);
        deadline: an extra monotonic deadline from the transport (e.g. the stream's own).
        """
        received = time.monotonic() if received is None else received
        if self.draining:
            raise Unavailable("server is shutting down; reconnect to another replica")
        stream = self._streams.get(sid)
        if stream is None:
            raise Unavailable("stream is closed")
        model = self.models[inp.model]
        batcher = self.batchers[inp.model]
        if batcher.depth >= batcher.max_queue:  # checked before touching the history (see module doc)
            raise ResourceExhausted(f"model {inp.model}: queue full ({batcher.max_queue} requests waiting); "
                                    "retry later")
        hist = stream.histories.get(inp.model)
        reset = hist is None or inp.reset or len(hist) == 0
        if hist is None:
            hist = stream.histories[inp.model] = ObservationHistory(model.spec.n_obs_steps)
        if reset:
            hist.reset()
        hist.push(inp.points, inp.agent_pos)
        if inp.observe_only:
            return ActResult(
                request_id=inp.request_id, model=inp.model, version=model.description.version,
                actions=np.zeros((0, model.spec.action_dim), np.float32), queue_wait_s=0.0, compute_s=0.0,
                server_s=time.monotonic() - received, batch_size=0, history_reset=reset, observe_only=True,
            )
        points, agent_pos = hist.stacked()  # fresh arrays: safe to hand to the worker thread
        if inp.timeout_s is not None:
            req_deadline = received + inp.timeout_s
            deadline = req_deadline if deadline is None else min(deadline, req_deadline)
        fut = batcher.submit(Payload(points, agent_pos, inp.noise_seed), deadline)
        self._in_flight += 1
        self._idle.clear()
        try:
            waiting = asyncio.wrap_future(fut)
            if deadline is None:
                actions, info = await waiting
            else:  # answer at the deadline even while the worker is busy; a queued request is dropped
                try:
                    actions, info = await asyncio.wait_for(waiting, max(0.0, deadline - time.monotonic()))
                except asyncio.TimeoutError:
                    waited_ms = (time.monotonic() - received) * 1e3
                    raise DeadlineExceeded(f"model {inp.model}: no result within the deadline "
                                           f"({waited_ms:.0f} ms after arrival)") from None
        finally:
            self._in_flight -= 1
            if self._in_flight == 0:
                self._idle.set()
        return ActResult(
            request_id=inp.request_id, model=inp.model, version=model.description.version,
            actions=actions, queue_wait_s=info.queue_wait_s, compute_s=info.compute_s,
            server_s=time.monotonic() - received, batch_size=info.batch_size, history_reset=reset,
        )
