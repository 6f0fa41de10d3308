"""Dynamic batcher: requests from every stream for one model -> stacked forward passes.

One batcher per model, one dedicated worker thread (inference runs on the event loop only through
`run_inline`, for a lone short request when the engine enables it).
`submit(payload, deadline, future)` queues a `Ticket`; when its batch has run, the worker sets the
ticket's `outcome` and hands the whole batch to `deliver` in one call. The default `deliver` resolves
each ticket's `concurrent.futures.Future` on the worker thread; the engine passes one that makes a
single `call_soon_threadsafe` per batch onto its event loop (one loop wake-up per batch, not one per
request), where asyncio futures are resolved.

When a batch goes (the policy):
- a request that finds the worker idle (nothing ran for longer than `max_delay_s`) goes at once,
  alone if it is alone: no added latency at low load;
- otherwise (under load) the worker waits until as many requests are queued as the previous
  batch had (the clients it just served coming back), or until `max_delay_s` after the later of
  the previous batch's end and the oldest request's arrival, whichever comes first;
- a batch holds at most `max_batch_size` requests; at most `max_queue` requests wait, and `submit`
  refuses more with ResourceExhausted instead of growing.

Admission never wastes capacity: `discard(ticket)` (a cancelled or expired request) takes a waiting
ticket out of the queue's count at once (it is skipped, never computed, when the worker reaches it),
and a ticket whose deadline has passed when its batch is formed is answered DeadlineExceeded and does
not take a batch slot.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from typing import Any

from flowpolicy.server.errors import DeadlineExceeded, InternalError, ResourceExhausted, Unavailable
from flowpolicy.server.tickets import DROPPED, QUEUED, TAKEN, BatchInfo, Ticket, resolve_futures

log = logging.getLogger(__name__)

# run_batch(payloads) -> one output per payload, same order. Called on the worker thread only.
RunBatch = Callable[[Sequence[Any]], Sequence[Any]]
# on_batch(batch_size, compute_s, queue_waits_s) -> None: metrics hook, worker thread.
OnBatch = Callable[[int, float, Sequence[float]], None]
# deliver(tickets) -> None: the decided tickets of one batch, worker thread.
Deliver = Callable[[list[Ticket]], None]


class DynamicBatcher:
    def __init__(
        self,
        run_batch: RunBatch,
        *,
        max_batch_size: int = 32,
        max_delay_s: float = 0.002,
        max_queue: int = 256,
        name: str = "model",
        on_batch: OnBatch | None = None,
        deliver: Deliver = resolve_futures,
        inline_max_s: float = 0.0,
    ):
        if max_batch_size < 1:
            raise ValueError(f"max_batch_size must be >= 1, got {max_batch_size}")
        if max_delay_s < 0:
            raise ValueError(f"max_delay_s must be >= 0, got {max_delay_s}")
        if max_queue < 1:
            raise ValueError(f"max_queue must be >= 1, got {max_queue}")
        self.run_batch = run_batch
        self.max_batch_size = max_batch_size
        self.max_delay_s = max_delay_s
        self.max_queue = max_queue
        self.name = name
        self.on_batch = on_batch
        self.deliver = deliver
        self.inline_max_s = inline_max_s  # run_inline only for models whose lone pass takes at most this
        self._solo_s: float | None = None  # the last batch-of-1 pass, seconds
        self._inline = False               # a caller runs a pass itself: the worker waits
        self._queue: collections.deque[Ticket] = collections.deque()  # may hold DROPPED tickets
        self._live = 0                   # QUEUED tickets in _queue: what max_queue bounds
        self._cv = threading.Condition()
        self._wake_at = 1                # the worker wants a notify once _live reaches this
        self._stopping = False
        self._accepting = True
        self._last_done = float("-inf")  # monotonic end of the previous batch
        self._last_size = 1
        self._busy = False
        self._thread = threading.Thread(target=self._loop, name=f"batcher-{name}", daemon=True)

    # ---- caller side -----------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    @property
    def depth(self) -> int:
        """Requests waiting (not counting the batch being computed, nor discarded ones)."""
        return self._live

    @property
    def idle(self) -> bool:
        with self._cv:
            return not self._live and not self._busy

    def submit(self, payload: Any, deadline: float | None = None, future: Any = None) -> Ticket:
        """Queue one request; ResourceExhausted / Unavailable when it cannot be queued. Without a
        `future`, the ticket gets a concurrent Future whose cancel() discards it."""
        own = future is None
        ticket = Ticket(payload, Future() if own else future, time.monotonic(), deadline)
        with self._cv:
            if not self._accepting:
                raise Unavailable(f"model {self.name}: server is shutting down")
            if self._live >= self.max_queue:
                raise ResourceExhausted(
                    f"model {self.name}: queue full ({self.max_queue} requests waiting); retry later")
            self._queue.append(ticket)
            self._live += 1
            if self._live >= self._wake_at:  # only wake a worker that waits for this many
                self._cv.notify()
        if own:
            ticket.future.add_done_callback(lambda f: f.cancelled() and self.discard(ticket))
        return ticket

    def run_inline(self, payload: Any) -> tuple[Any, BatchInfo] | None:
        """Compute a lone request on the caller's thread, if the worker is idle with nothing queued
        and a pass of one is known to take at most `inline_max_s` -> (output, BatchInfo); None
        otherwise (submit it). Saves the two thread hand-offs a queued request costs; the caller
        (the event loop) is blocked for that one short pass, as the worker would be busy with it."""
        solo = self._solo_s
        if solo is None or solo > self.inline_max_s:
            return None
        with self._cv:
            if self._busy or self._inline or self._live or not self._accepting or self._last_size > 1:
                return None
            self._inline = True
        t0 = time.monotonic()
        try:
            (out,) = self.run_batch([payload])
        except Exception as exc:
            log.exception("model %s: inline pass failed", self.name)
            raise InternalError(f"model {self.name}: inference failed ({type(exc).__name__})") from None
        finally:
            with self._cv:
                self._inline = False
                self._last_done = time.monotonic()
                self._cv.notify()
        self._solo_s = compute_s = self._last_done - t0
        if self.on_batch is not None:
            self.on_batch(1, compute_s, (0.0,))
        return out, BatchInfo(0.0, compute_s, 1)

    def discard(self, ticket: Ticket) -> bool:
        """Take a waiting ticket out of the queue (its request was cancelled or expired); False if
        the worker already took it."""
        with self._cv:
            if ticket.state != QUEUED:
                return False
            ticket.state = DROPPED
            self._live -= 1
            return True

    def stop(self, drain: bool = True, timeout: float | None = None) -> None:
        """Refuse new requests; compute the queued ones (drain) or fail them Unavailable; join."""
        failed: list[Ticket] = []
        with self._cv:
            self._accepting = False
            self._stopping = True
            if not drain:
                while self._queue:
                    t = self._queue.popleft()
                    if t.state == QUEUED:
                        t.state, t.outcome = TAKEN, Unavailable(f"model {self.name}: server stopped")
                        failed.append(t)
                self._live = 0
            self._cv.notify_all()
        if failed:
            self.deliver(failed)
        if self._thread.is_alive():
            self._thread.join(timeout)

    # ---- worker thread ---------------------------------------------------------------------
    def _first_live(self) -> Ticket | None:
        """Drop discarded tickets from the head of the queue; the oldest waiting one (lock held)."""
        q = self._queue
        while q and q[0].state == DROPPED:
            q.popleft()
        return q[0] if q else None

    def _take_batch(self) -> tuple[list[Ticket], list[Ticket]] | None:
        """Block until a batch should go (see module docstring) -> (batch, expired); None when
        stopped and empty."""
        with self._cv:
            while (first := self._first_live()) is None or self._inline:
                if self._stopping and first is None:
                    return None
                self._wake_at = 1
                self._cv.wait()
            under_load = first.enqueued - self._last_done <= self.max_delay_s
            if under_load and not self._stopping:
                target = min(self._last_size, self.max_batch_size)
                go_at = max(first.enqueued, self._last_done) + self.max_delay_s
                while self._live < target and not self._stopping:
                    remaining = go_at - time.monotonic()
                    if remaining <= 0:
                        break
                    self._wake_at = target
                    self._cv.wait(remaining)
            self._wake_at = 1 << 62  # busy: submit need not notify, the worker looks when done
            now = time.monotonic()
            batch: list[Ticket] = []
            expired: list[Ticket] = []
            q = self._queue
            while q and len(batch) < self.max_batch_size:
                t = q.popleft()
                if t.state != QUEUED:
                    continue
                t.state = TAKEN
                self._live -= 1
                if t.deadline is not None and now > t.deadline:  # takes no slot
                    t.outcome = DeadlineExceeded(f"deadline passed after {(now - t.enqueued) * 1e3:.1f} ms "
                                                 f"in the queue of model {self.name}; not computed")
                    expired.append(t)
                else:
                    batch.append(t)
            self._busy = True
            return batch, expired

    def _loop(self) -> None:
        while True:
            taken = self._take_batch()
            if taken is None:
                return
            batch, expired = taken
            stats = None
            try:
                if expired:
                    self.deliver(expired)
                if batch:
                    stats = self._run(batch)
            finally:
                with self._cv:  # idle again before the results go out: their callers may come right back
                    self._busy = False
                    self._last_done = time.monotonic()
            try:
                if batch:
                    self.deliver(batch)
                if stats is not None and self.on_batch is not None:
                    self.on_batch(*stats)
            except Exception:  # a failing hook must not kill the worker
                log.exception("model %s: delivering results failed", self.name)

    def _run(self, batch: list[Ticket]) -> tuple[int, float, list[float]] | None:
        """One forward pass: every ticket of `batch` gets its outcome -> on_batch's arguments."""
        n = len(batch)
        t0 = time.monotonic()
        try:
            outputs = self.run_batch([t.payload for t in batch])
            if len(outputs) != n:
                raise RuntimeError(f"run_batch returned {len(outputs)} outputs for {n} inputs")
        except Exception as exc:  # the server must not die of one batch: fail its requests
            log.exception("model %s: batch of %d failed", self.name, n)
            err = InternalError(f"model {self.name}: inference failed ({type(exc).__name__})")
            for t in batch:
                t.outcome = err
            return None
        compute_s = time.monotonic() - t0
        waits = [t0 - t.enqueued for t in batch]
        self._last_size = n
        if n == 1:
            self._solo_s = compute_s
        for t, out, wait in zip(batch, outputs, waits):
            t.outcome = (out, BatchInfo(wait, compute_s, n))
        return n, compute_s, waits
