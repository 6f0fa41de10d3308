"""Transport-agnostic inference engine: served model versions, per-stream episodes, batched submit.

A transport (the gRPC servicer, a zenoh bridge) does, per stream:
    sid = engine.open_stream()
    result = await engine.submit(sid, codec.decode_act_request(msg, engine.obs_specs), received=t)
    ...
    engine.close_stream(sid)        # always, however the stream ended: frees its episodes
`submit` takes and returns the engine's own types (server/requests.py) and raises a `ServingError`
(a status name + one line) for a failed request and never anything else for a request's fault. A
pipelining transport calls the synchronous `enqueue` instead and awaits the returned ticket's future
later (`abandon(ticket)` if it stops waiting). All calls happen on the event loop thread; the forward
passes run on each model version's batcher thread, which hands each finished batch back to the loop
in one `call_soon_threadsafe`, where the batch's futures are resolved together. A request with a
deadline has a loop timer that answers it DEADLINE_EXCEEDED at that deadline and takes it out of its
batcher's queue.

Each stream's episodes (server/episodes.py) hold one model version each from start to end
(server/registry.py), so a new version serves new episodes only; with a recorder, each episode is
recorded (server/recorder.py).

History rule: a request refused before it is queued (bad input, unknown model, queue full,
shutting down) leaves the stream's history untouched; a queued request counts as seen even if
it then expires (DEADLINE_EXCEEDED). An observe-only frame is never queued, so a full queue does
not refuse it: a client that keeps observing while the server is overloaded loses no frames.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Mapping
from dataclasses import dataclass, replace

import numpy as np

from flowpolicy.server.batcher import DynamicBatcher
from flowpolicy.server.episodes import Episodes
from flowpolicy.server.errors import DeadlineExceeded, ResourceExhausted, Unavailable
from flowpolicy.server.metrics import ServerMetrics
from flowpolicy.server.models import Payload, ServedModel
from flowpolicy.server.registry import Registry, Version
from flowpolicy.server.requests import ActInput, ActResult, resolve_model, split_version
from flowpolicy.server.tickets import Ticket
from flowpolicy.v1.spec import ModelSpec


@dataclass(frozen=True)
class BatchingOptions:
    max_batch_size: int = 32
    max_delay_s: float = 0.002
    max_queue: int = 256
    # A lone request at an idle worker runs on the event loop itself when a pass of one takes at most
    # this (docs/serving.md, "Hot path"); 0 = always through the worker thread.
    inline_max_s: float = 0.0


class _Request:
    """What the engine keeps of a queued request (Ticket.context)."""

    __slots__ = ("request_id", "model", "version", "batcher", "key", "received", "history_reset", "finished")

    def __init__(self, request_id: str, v: Version, key: tuple, received: float, history_reset: bool):
        self.request_id, self.model, self.version, self.batcher = request_id, v.name, v.version, v.batcher
        self.key, self.received, self.history_reset, self.finished = key, received, history_reset, False


class Engine:
    def __init__(self, models: Mapping[str, ServedModel], options: BatchingOptions = BatchingOptions(),
                 metrics: ServerMetrics | None = None, recorder=None):
        self.options = options
        self.metrics = metrics
        self.registry = Registry(self._make_batcher, on_change=self._model_changed, on_retire=self._retired)
        self.obs_specs = self.registry.specs  # name -> spec requests are decoded against (kept up to date)
        for m in models.values():
            self.registry.add(m)
        self.episodes = Episodes(self.registry, recorder, metrics)
        self._loop: asyncio.AbstractEventLoop | None = None  # the loop the requests come from
        self._in_flight = 0
        self._idle = asyncio.Event()
        self._idle.set()
        self.draining = False

    def _make_batcher(self, m: ServedModel) -> DynamicBatcher:
        o = self.options
        return DynamicBatcher(
            m.run_batch, max_batch_size=o.max_batch_size, max_delay_s=o.max_delay_s, max_queue=o.max_queue,
            name=m.name, on_batch=self.metrics.batch_hook(m.name) if self.metrics else None,
            deliver=self._deliver, inline_max_s=o.inline_max_s)

    # ---- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        try:
            self._bind_loop()
        except RuntimeError:  # started outside a loop: bound at the first request
            pass
        self.registry.start()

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
        self.episodes.close_all()
        self.registry.stop(timeout)

    # ---- models ------------------------------------------------------------------------------
    @property
    def models(self) -> dict[str, ServedModel]:
        """name -> the ServedModel new episodes of that name get."""
        return {n: self.registry.current(n).model for n in self.registry.names()}

    @property
    def batchers(self) -> dict[str, DynamicBatcher]:
        return {n: self.registry.current(n).batcher for n in self.registry.names()}

    def add_model(self, model: ServedModel) -> ModelSpec:
        """Serve a loaded, warmed-up model: new episodes of its name get it (SpecChanged if its shapes differ)."""
        v, _ = self.registry.add(model)
        return self._spec(v)

    def describe(self, name: str = "") -> ModelSpec:
        """A model's current version ('' = the only model; NAME@VERSION = that version)."""
        name, version = split_version(name)
        return self._spec(self.registry.choose(resolve_model(name, self.obs_specs), version))

    def descriptions(self) -> list[ModelSpec]:
        """Every loaded version (ModelSpec.current marks those new episodes get)."""
        return [self._spec(v) for v in self.registry.versions()]

    def _spec(self, v: Version) -> ModelSpec:
        return replace(self.registry.describe(v), recording=self.episodes.recorder is not None)

    def _model_changed(self, name: str) -> None:
        if self.metrics:
            for v in self.registry.versions():
                if v.name == name:
                    self.metrics.set_model_info(self.registry.describe(v))
            self.metrics.track_queue(name, lambda n=name: sum(v.batcher.depth for v in self.registry.versions()
                                                                 if v.name == n), self.options.max_queue)

    def _retired(self, v: Version) -> None:
        if self.metrics:
            self.metrics.drop_model_info(v.model.description)

    # ---- streams and episodes ----------------------------------------------------------------
    def open_stream(self) -> int:
        return self.episodes.open()

    def close_stream(self, sid: int) -> None:
        self.episodes.close(sid)

    @property
    def stream_count(self) -> int:
        return len(self.episodes)

    @property
    def in_flight(self) -> int:
        """Requests submitted and not yet answered."""
        return self._in_flight

    def enqueue(self, sid: int, inp: ActInput, *, received: float | None = None,
                deadline: float | None = None) -> Ticket | ActResult:
        """The synchronous half of a request: episode, history, admission, queueing (on the event loop).

        -> an ActResult at once (observe-only, episode end, or computed inline), or the queued Ticket,
        whose `future` (an asyncio future) resolves to an ActResult or raises a ServingError; a
        transport that stops waiting for it calls `abandon(ticket)`. Raises ServingError for a request
        refused before it is queued. received: time.monotonic() when the transport got the message
        (default: now); the request's timeout_s counts from it. deadline: an extra monotonic deadline.
        """
        received = time.monotonic() if received is None else received
        if self.draining:
            raise Unavailable("server is shutting down; reconnect to another replica")
        name = inp.model
        ep = self.episodes.get(sid, name)
        if inp.episode_end:
            version = ep.version.version if ep else ""
            self.episodes.end(sid, name, inp.success)
            return ActResult(request_id=inp.request_id, model=name, version=version,
                             actions=np.zeros((0, 0), np.float32), queue_wait_s=0.0, compute_s=0.0,
                             server_s=time.monotonic() - received, batch_size=0, history_reset=False,
                             observe_only=True)
        reset = (ep is None or inp.reset or len(ep.history) == 0
                 or (inp.version is not None and inp.version != ep.version.version))
        v = self.registry.choose(name, inp.version) if reset else ep.version
        batcher = v.batcher
        # checked before touching the history (see module doc); an observe-only frame takes no queue slot
        if not inp.observe_only and batcher.depth >= batcher.max_queue:
            raise ResourceExhausted(f"model {name}: queue full ({batcher.max_queue} requests waiting); "
                                    "retry later")
        if reset:
            ep = self.episodes.start(sid, name, v)
        ep.history.push(inp.points, inp.agent_pos)
        key = (sid, name)
        self.episodes.record_frame(key, v, inp)
        if inp.observe_only:
            return ActResult(
                request_id=inp.request_id, model=name, version=v.version,
                actions=np.zeros((0, v.model.spec.action_dim), np.float32), queue_wait_s=0.0, compute_s=0.0,
                server_s=time.monotonic() - received, batch_size=0, history_reset=reset, observe_only=True)
        if inp.timeout_s is not None:
            req_deadline = received + inp.timeout_s
            deadline = req_deadline if deadline is None else min(deadline, req_deadline)
        points, agent_pos = ep.history.frames()  # the read-only frames themselves; the worker copies them once
        payload = Payload(points, agent_pos, inp.noise_seed)
        done = batcher.run_inline(payload)  # idle worker, short pass: no thread hand-off at all
        if done is not None:
            actions, info = done
            return self.episodes.record_result(key, ActResult(
                request_id=inp.request_id, model=name, version=v.version, actions=actions, queue_wait_s=0.0,
                compute_s=info.compute_s, server_s=time.monotonic() - received, batch_size=1, history_reset=reset))
        loop = self._loop or self._bind_loop()
        ticket = batcher.submit(payload, deadline, loop.create_future())
        ticket.context = _Request(inp.request_id, v, key, received, reset)
        if deadline is not None:  # answered at its deadline even while the worker is busy
            ticket.timer = loop.call_at(deadline, self._expire, ticket)
        self._in_flight += 1
        self._idle.clear()
        return ticket

    async def submit(self, sid: int, inp: ActInput, *, received: float | None = None,
                     deadline: float | None = None) -> ActResult:
        """One request through its stream's episode and its model version's batcher (see `enqueue`)."""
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
        ticket.context.batcher.discard(ticket)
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
                    fut.set_result(self.episodes.record_result(c.key, ActResult(
                        request_id=c.request_id, model=c.model, version=c.version, actions=actions,
                        queue_wait_s=info.queue_wait_s, compute_s=info.compute_s, server_s=now - c.received,
                        batch_size=info.batch_size, history_reset=c.history_reset)))
            self._finish(t)

    def _expire(self, ticket: Ticket) -> None:
        """Event loop, at the ticket's deadline: answer DEADLINE_EXCEEDED now; a queued request leaves
        the queue (a running one's result is dropped when it comes)."""
        ticket.timer = None
        if ticket.future.done():
            return
        c = ticket.context
        c.batcher.discard(ticket)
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
