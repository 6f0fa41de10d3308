"""Dynamic batcher: requests from every stream for one model -> stacked forward passes.

One batcher per model, one dedicated worker thread (inference never runs on the event loop).
`submit(payload, deadline)` returns a `concurrent.futures.Future` of `(output, BatchInfo)`; the
asyncio side awaits it through `asyncio.wrap_future`.

When a batch goes (the policy):
- a request that finds the worker idle (nothing ran for longer than `max_delay_s`) goes at once,
  alone if it is alone: no added latency at low load;
- otherwise (under load) the worker waits until as many requests are queued as the previous
  batch had (the clients it just served coming back), or until `max_delay_s` after the later of
  the previous batch's end and the oldest request's arrival, whichever comes first;
- a batch holds at most `max_batch_size` requests; the queue holds at most `max_queue` waiting
  requests and `submit` refuses more with ResourceExhausted instead of growing;
- requests whose deadline passed, or whose future was cancelled (stream gone), are not computed.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

from flowpolicy.server.errors import DeadlineExceeded, InternalError, ResourceExhausted, Unavailable

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BatchInfo:
    """How one request was computed: seconds queued, seconds of its batch's pass, batch size."""

    queue_wait_s: float
    compute_s: float
    batch_size: int


@dataclass
class _Item:
    payload: Any
    future: Future
    enqueued: float       # time.monotonic() at submit
    deadline: float | None  # time.monotonic() after which it is not computed


# run_batch(payloads) -> one output per payload, same order. Called on the worker thread only.
RunBatch = Callable[[Sequence[Any]], Sequence[Any]]
# on_batch(batch_size, compute_s, queue_waits_s) -> None: metrics hook, worker thread.
OnBatch = Callable[[int, float, Sequence[float]], None]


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
        self._queue: collections.deque[_Item] = collections.deque()
        self._cv = threading.Condition()
        self._stopping = False
        self._accepting = True
        self._last_done = float("-inf")  # monotonic end of the previous batch
        self._last_size = 1
        self._busy = False
        self._thread = threading.Thread(target=self._loop, name=f"batcher-{name}", daemon=True)

    # ---- event-loop side -------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    @property
    def depth(self) -> int:
        """Requests waiting (not counting the batch being computed)."""
        return len(self._queue)

    @property
    def idle(self) -> bool:
        with self._cv:
            return not self._queue and not self._busy

    def submit(self, payload: Any, deadline: float | None = None) -> Future:
        """Queue one request; its future resolves to (output, BatchInfo) or a ServingError."""
        fut: Future = Future()
        with self._cv:
            if not self._accepting:
                raise Unavailable(f"model {self.name}: server is shutting down")
            if len(self._queue) >= self.max_queue:
                raise ResourceExhausted(
                    f"model {self.name}: queue full ({self.max_queue} requests waiting); retry later")
            self._queue.append(_Item(payload, fut, time.monotonic(), deadline))
            self._cv.notify()
        return fut

    def stop(self, drain: bool = True, timeout: float | None = None) -> None:
        """Refuse new requests; compute the queued ones (drain) or fail them Unavailable; join."""
        with self._cv:
            self._accepting = False
            self._stopping = True
            if not drain:
                while self._queue:
                    item = self._queue.popleft()
                    if item.future.set_running_or_notify_cancel():
                        item.future.set_exception(Unavailable(f"model {self.name}: server stopped"))
            self._cv.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout)

    # ---- worker thread ---------------------------------------------------------------------
    def _take_batch(self) -> list[_Item] | None:
        """Block until a batch should go (see module docstring); None when stopped and empty."""
        with self._cv:
            while not self._queue:
                if self._stopping:
                    return None
                self._cv.wait()
            first = self._queue[0].enqueued
            under_load = first - self._last_done <= self.max_delay_s
            if under_load and not self._stopping:
                target = min(self._last_size, self.max_batch_size)
                go_at = max(first, self._last_done) + self.max_delay_s
                while len(self._queue) < target and not self._stopping:
                    remaining = go_at - time.monotonic()
                    if remaining <= 0:
                        break
                    self._cv.wait(remaining)
            n = min(len(self._queue), self.max_batch_size)
            batch = [self._queue.popleft() for _ in range(n)]
            self._busy = True
            return batch

    def _loop(self) -> None:
        while True:
            items = self._take_batch()
            if items is None:
                return
            try:
                self._run(items)
            finally:
                with self._cv:
                    self._busy = False
                    self._last_done = time.monotonic()

    def _run(self, items: list[_Item]) -> None:
        now = time.monotonic()
        live: list[_Item] = []
        for item in items:
            if not item.future.set_running_or_notify_cancel():
                continue  # cancelled while queued: its stream is gone
            if item.deadline is not None and now > item.deadline:
                waited_ms = (now - item.enqueued) * 1e3
                item.future.set_exception(DeadlineExceeded(
                    f"deadline passed after {waited_ms:.1f} ms in the queue of model {self.name}; not computed"))
                continue
            live.append(item)
        if not live:
            return
        t0 = time.monotonic()
        try:
            outputs = self.run_batch([item.payload for item in live])
            if len(outputs) != len(live):
                raise RuntimeError(f"run_batch returned {len(outputs)} outputs for {len(live)} inputs")
        except Exception as exc:  # the server must not die of one batch: fail its requests
            log.exception("model %s: batch of %d failed", self.name, len(live))
            err = InternalError(f"model {self.name}: inference failed ({type(exc).__name__})")
            for item in live:
                item.future.set_exception(err)
            return
        compute_s = time.monotonic() - t0
        waits = [t0 - item.enqueued for item in live]
        self._last_size = len(live)
        for item, out, wait in zip(live, outputs, waits):
            item.future.set_result((out, BatchInfo(wait, compute_s, len(live))))
        if self.on_batch is not None:
            try:
                self.on_batch(len(live), compute_s, waits)
            except Exception:
                log.exception("model %s: on_batch hook failed", self.name)
