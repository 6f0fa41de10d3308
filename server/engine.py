"""Transport-agnostic inference engine: served models, per-stream histories, batched submit.

A transport (the gRPC servicer, a zenoh bridge) does, per stream:
    sid = engine.open_stream()
    result = await engine.submit(sid, codec.decode_act_request(msg, engine.obs_specs), received=t)
    ...
    engine.close_stream(sid)        # always, however the stream ended: frees its histories
`submit` takes and returns the engine's own types (server/requests.py) and raises a `ServingError`
(a status name + one line) for a failed request and never anything else for a request's fault. A pipelining transport calls the synchronous `enqueue`
instead and awaits the returned ticket's future later (`abandon(ticket)` if it stops waiting).
All calls happen on the event loop thread; the forward passes run on each model's batcher thread,
which hands each finished batch back to the loop in one `call_soon_threadsafe`, where the batch's
futures are resolved together. A request with a deadline has a loop timer that answers it
DEADLINE_EXCEEDED at that deadline and takes it out of its batcher's queue.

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
from flowpolicy.server.tickets import Ticket
from flowpolicy.server.errors import DeadlineExceeded, ResourceExhausted, Unavailable
from flowpolicy.server.metrics import ServerMetrics
from flowpolicy.server.models import Payload, ServedModel
from flowpolicy.server.requests import ActInput, ActResult, resolve_model
from flowpolicy.v1.spec import ModelSpec


@dataclass(frozen=True)
class BatchingOptions:
    max_batch_size: int = 32
    max_delay_s: float = 0.002
    max_queue: int = 256
    # A lone request at an idle worker runs on the event loop itself when a pass of one takes at most
    # this (docs/serving.md, "Hot path"); 0 = always through the worker thread.
    inline_max_s: float = 0.0


@dataclass
class _Stream:
    histories: dict[str, ObservationHistory] = field(default_factory=dict)


class _Request:
    """What the engine keeps of a queued request (Ticket.context)."""

    __slots__ = ("request_id", "model", "version", "received", "history_reset", "finished")

    def __init__(self, request_id: str, model: str, version: str, received: float, history_reset: bool):
        self.request_id, self.model, self.version = request_id, model, version
        self.received, self.history_reset, self.finished = received, history_reset, False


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
                on_batch=metrics.batch_hook(name) if metrics else None, deliver=self._deliver,
                inline_max_s=options.inline_max_s)
            for name, m in self.models.items()
        }
        if metrics:
            for name, b in self.batchers.items():
                metrics.track_queue(name, b)
                metrics.set_model_info(self.models[name].description)
        self._loop: asyncio.AbstractEventLoop | None = None  # the loop the requests come from
        self._streams: dict[int, _Stream] = {}
        self._ids = itertools.count(1)
        self._in_flight = 0
        self._idle = asyncio.Event()
        self._idle.set()
        self.draining = False

    # ---- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        try:
            self._bind_loop()
        except RuntimeError:  # started outside a loop: bound at the first request
            pass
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
    def describe(self, name: str = "") -> ModelSpec:
        """A model's description; '' means the only model (NotFound / InvalidArgument otherwise)."""
        return self.models[resolve_model(name, self.obs_specs)].description

    def descriptions(self) -> list[ModelSpec]:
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

    def enqueue(self, sid: int, inp: ActInput, *, received: float | None = None,
                deadline: float | None = None) -> Ticket | ActResult:
        """The synchronous half of a request: history, admission, queueing (on the event loop).

        -> an ActResult at once (observe-only, or computed inline), or the queued Ticket, whose
        `future` (an asyncio future) resolves to an ActResult or raises a ServingError; a transport
        that stops waiting for it calls `abandon(ticket)`. Raises ServingError for a request refused before it is queued.
        received: time.monotonic() when the transport got the message (default: now); the request's
        timeout_s counts from it. deadline: an extra monotonic deadline (e.g. the stream's own).
        """
        received = time.monotonic() if received is None else received
        if self.draining:
            raise Unavailable("server is shutting down; reconnect to another replica")
        stream = self._streams.get(sid)
        if stream is None:
            raise Unavailable("stream is closed")
        name = inp.model
        model = self.models[name]
        batcher = self.batchers[name]
        if batcher.depth >= batcher.max_queue:  # checked before touching the history (see module doc)
            raise ResourceExhausted(f"model {name}: queue full ({batcher.max_queue} requests waiting); "
                                    "retry later")
        hist = stream.histories.get(name)
        reset = hist is None or inp.reset or len(hist) == 0
        if hist is None:
            hist = stream.histories[name] = ObservationHistory(model.spec.n_obs_steps)
        if reset:
            hist.reset()
        hist.push(inp.points, inp.agent_pos)
        version = model.description.version
        if inp.observe_only:
            return ActResult(
                request_id=inp.request_id, model=name, version=version,
                actions=np.zeros((0, model.spec.action_dim), np.float32), queue_wait_s=0.0, compute_s=0.0,
                server_s=time.monotonic() - received, batch_size=0, history_reset=reset, observe_only=True)
        if inp.timeout_s is not None:
            req_deadline = received + inp.timeout_s
            deadline = req_deadline if deadline is None else min(deadline, req_deadline)
        points, agent_pos = hist.frames()  # the read-only frames themselves; the worker copies them once
        payload = Payload(points, agent_pos, inp.noise_seed)
        done = batcher.run_inline(payload)  # idle worker, short pass: no thread hand-off at all
        if done is not None:
            actions, info = done
            return ActResult(
                request_id=inp.request_id, model=name, version=version, actions=actions, queue_wait_s=0.0,
                compute_s=info.compute_s, server_s=time.monotonic() - received, batch_size=1, history_reset=reset)
        loop = self._loop or self._bind_loop()
        ticket = batcher.submit(payload, deadline, loop.create_future())
        ticket.context = _Request(inp.request_id, name, version, received, reset)
        if deadline is not None:  # answered at its deadline even while the worker is busy
            ticket.timer = loop.call_at(deadline, self._expire, ticket)
        self._in_flight += 1
        self._idle.clear()
        return ticket

    async def submit(self, sid: int, inp: ActInput, *, received: float | None = None,
                     deadline: float | None = None) -> ActResult:
        """One request through its stream's history and its model's batcher (see `enqueue`)."""
        ticket = self.enqueue(sid, inp, received=received, deadline=deadline)
        if isinstance(ticket, ActResult):
            return ticket
        try:
            return await ticket.future
        except asyncio.CancelledError:
            self.abandon(ticket)
            raise

    def abandon(self, ticket: Ticket) -> None:
        """Nobody waits for this request any more (its stream is gone): a queued one leaves the queue
        and its capacity count now and is never computed."""
        self.batchers[ticket.context.model].discard(ticket)
        if not ticket.future.done():
            ticket.future.cancel()
        self._finish(ticket)

    # ---- event-loop side of the batchers ------------------------------------------------------
    def _bind_loop(self) -> asyncio.AbstractEventLoop:
        self._loop = asyncio.get_running_loop()
        return self._loop

    def _deliver(self, tickets: list[Ticket]) -> None:
        """Batcher worker thread: one batch's decided tickets -> one wake-up of the event loop."""
        loop = self._loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self._settle, tickets)

    def _settle(self, tickets: list[Ticket]) -> None:
        """Event loop: resolve the futures of one batch (those not expired or abandoned meanwhile)."""
        now = time.monotonic()
        for t in tickets:
            fut = t.future
            if not fut.done():
                out = t.outcome
                if isinstance(out, Exception):
                    fut.set_exception(out)
                else:
                    actions, info = out
                    c = t.context
                    fut.set_result(ActResult(
                        request_id=c.request_id, model=c.model, version=c.version, actions=actions,
                        queue_wait_s=info.queue_wait_s, compute_s=info.compute_s, server_s=now - c.received,
                        batch_size=info.batch_size, history_reset=c.history_reset))
            self._finish(t)

    def _expire(self, ticket: Ticket) -> None:
        """Event loop, at the ticket's deadline: answer DEADLINE_EXCEEDED now; a queued request leaves
        the queue (a running one's result is dropped when it comes)."""
        ticket.timer = None
        if ticket.future.done():
            return
        c = ticket.context
        self.batchers[c.model].discard(ticket)
        waited_ms = (time.monotonic() - c.received) * 1e3
        ticket.future.set_exception(DeadlineExceeded(
            f"model {c.model}: no result within the deadline ({waited_ms:.0f} ms after arrival)"))
        self._finish(ticket)

    def _finish(self, ticket: Ticket) -> None:
        """Once per ticket, however it ended: stop its timer, count it out of the in-flight total."""
        c = ticket.context
        if c.finished:
            return
        c.finished = True
        if ticket.timer is not None:
            ticket.timer.cancel()
            ticket.timer = None
        self._in_flight -= 1
        if self._in_flight == 0:
            self._idle.set()
