"""What a queued request is to its model's batcher: a Ticket, and how its batch computed it.

The batcher sets a ticket's `state` and `outcome`; the caller keeps its own per-request data in
`context` and its deadline timer in `timer` (the engine: an asyncio TimerHandle).
"""

from __future__ import annotations

from concurrent.futures import InvalidStateError
from dataclasses import dataclass
from typing import Any

QUEUED, TAKEN, DROPPED = 0, 1, 2  # Ticket.state


@dataclass(frozen=True)
class BatchInfo:
    """How one request was computed: seconds queued, seconds of its batch's pass, batch size."""

    queue_wait_s: float
    compute_s: float
    batch_size: int


class Ticket:
    """One queued request. `outcome` is (output, BatchInfo) or a ServingError once it is decided."""

    __slots__ = ("payload", "future", "enqueued", "deadline", "state", "outcome", "timer", "context")

    def __init__(self, payload: Any, future: Any, enqueued: float, deadline: float | None):
        self.payload = payload
        self.future = future      # concurrent Future by default; whatever `deliver` resolves otherwise
        self.enqueued = enqueued  # time.monotonic() at submit
        self.deadline = deadline  # time.monotonic() after which it is not computed
        self.state = QUEUED
        self.outcome: Any = None
        self.timer: Any = None    # the caller's deadline timer (the engine's asyncio TimerHandle)
        self.context: Any = None  # the caller's own data (the engine's per-request fields)


def resolve_futures(tickets: list[Ticket]) -> None:
    """The default `deliver`: each ticket's concurrent Future gets its outcome (if still pending)."""
    for t in tickets:
        try:
            if isinstance(t.outcome, Exception):
                t.future.set_exception(t.outcome)
            else:
                t.future.set_result(t.outcome)
        except InvalidStateError:  # cancelled after the worker took it
            pass
