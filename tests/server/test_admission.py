"""Admission never wastes capacity: cancelled and expired requests leave the queue (and its count)
when they are cancelled or expire, never take a batch slot, and an expired one is answered
DEADLINE_EXCEEDED at its deadline, not at the next batch."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from flowpolicy.server.batcher import DynamicBatcher
from flowpolicy.server.engine import BatchingOptions, Engine
from flowpolicy.server.errors import DeadlineExceeded, ResourceExhausted
from flowpolicy.server.metrics import ServerMetrics
from tests.server.serving_helpers import GatedModel, load_model, random_obs
from tests.server.test_engine import inp


class Recorder:
    """run_batch: x -> x, blocking on a gate; records each batch."""

    def __init__(self):
        self.batches: list[list] = []
        self.gate, self.entered = threading.Event(), threading.Event()

    def __call__(self, payloads):
        self.batches.append(list(payloads))
        self.entered.set()
        assert self.gate.wait(10)
        return list(payloads)


@pytest.fixture
def busy_batcher():
    made = []

    def make(**kw):
        model = Recorder()
        b = DynamicBatcher(model, max_delay_s=0.0, **kw)
        b.start()
        made.append((b, model))
        b.submit("busy")
        assert model.entered.wait(5)  # the worker holds "busy" until the gate opens
        return b, model
    yield make
    for b, model in made:
        model.gate.set()
        b.stop(drain=False, timeout=5)


def test_a_cancelled_request_frees_its_queue_slot_at_once(busy_batcher):
    b, model = busy_batcher(max_batch_size=8, max_queue=2)
    first, second = b.submit("a").future, b.submit("b").future
    assert b.depth == 2
    with pytest.raises(ResourceExhausted):
        b.submit("refused")
    assert first.cancel()
    assert b.depth == 1                  # counted out when cancelled, not when the worker gets there
    third = b.submit("c").future         # so its slot serves another request
    model.gate.set()
    assert second.result(5)[0] == "b" and third.result(5)[0] == "c"
    assert model.batches == [["busy"], ["b", "c"]]  # the cancelled request was never computed


def test_an_expired_request_takes_no_batch_slot(busy_batcher):
    b, model = busy_batcher(max_batch_size=2, max_queue=8)
    deadline = time.monotonic() + 0.05
    expired = b.submit("late", deadline=deadline).future
    rest = [b.submit(x).future for x in ("a", "b", "c")]
    while time.monotonic() <= deadline:  # the deadline passes while the worker is busy
        time.sleep(0.01)
    model.gate.set()
    with pytest.raises(DeadlineExceeded, match="not computed"):
        expired.result(5)
    assert [f.result(5)[0] for f in rest] == ["a", "b", "c"]
    assert model.batches == [["busy"], ["a", "b"], ["c"]]  # a full batch of 2 live requests


class CountingGated(GatedModel):
    """The gated tiny model, recording how many requests each forward pass computed."""

    def __init__(self, base):
        super().__init__(base)
        self.sizes: list[int] = []

    def run_batch(self, payloads):
        self.sizes.append(len(payloads))
        return super().run_batch(payloads)


def _run(scenario, model, **opts):
    async def main():
        engine = Engine({"door-open": model}, BatchingOptions(**opts), ServerMetrics())
        engine.start()
        try:
            return await scenario(engine)
        finally:
            model.gate.set()
            engine.stop()
    return asyncio.run(main())


def test_an_expiring_request_is_answered_at_its_deadline_and_never_computed(tiny_checkpoint):
    model = CountingGated(load_model(tiny_checkpoint))
    budget = 0.3

    async def scenario(engine):
        rng = np.random.default_rng(0)
        holder, sid, other = engine.open_stream(), engine.open_stream(), engine.open_stream()
        busy = asyncio.ensure_future(engine.submit(holder, inp("busy", random_obs(rng))))
        await asyncio.to_thread(model.entered.wait, 10)   # the worker is busy with "busy", gated
        alive = asyncio.ensure_future(engine.submit(other, inp("alive", random_obs(rng))))
        t0 = time.monotonic()
        with pytest.raises(DeadlineExceeded, match="within the deadline"):
            await engine.submit(sid, inp("short", random_obs(rng), timeout_s=budget), received=t0)
        answered = time.monotonic() - t0
        assert budget <= answered < budget + 0.25          # at its deadline, the worker still busy
        assert engine.batchers["door-open"].depth == 1     # it left the queue then: only "alive" waits
        model.gate.set()
        await asyncio.gather(busy, alive)
        assert model.sizes == [1, 1]                       # "short" was never computed
        assert await engine.wait_idle(1.0)
    _run(scenario, model, max_batch_size=8, max_delay_s=0.0)


def test_the_budget_counts_from_receipt(tiny_checkpoint):
    """A request received earlier than it is queued has only what is left of its budget."""
    model = CountingGated(load_model(tiny_checkpoint))

    async def scenario(engine):
        rng = np.random.default_rng(1)
        holder, sid = engine.open_stream(), engine.open_stream()
        busy = asyncio.ensure_future(engine.submit(holder, inp("busy", random_obs(rng))))
        await asyncio.to_thread(model.entered.wait, 10)
        t0 = time.monotonic()
        with pytest.raises(DeadlineExceeded):
            await engine.submit(sid, inp("old", random_obs(rng), timeout_s=1.0), received=t0 - 0.9)
        assert time.monotonic() - t0 < 0.5                 # 0.1 s were left, not the whole second
        model.gate.set()
        await busy
    _run(scenario, model, max_batch_size=8, max_delay_s=0.0)


def test_a_cancelled_request_leaves_the_engine_queue_and_in_flight_count(tiny_checkpoint):
    model = CountingGated(load_model(tiny_checkpoint))

    async def scenario(engine):
        rng = np.random.default_rng(2)
        holder, sid = engine.open_stream(), engine.open_stream()
        busy = asyncio.ensure_future(engine.submit(holder, inp("busy", random_obs(rng))))
        await asyncio.to_thread(model.entered.wait, 10)
        gone = asyncio.ensure_future(engine.submit(sid, inp("gone", random_obs(rng))))
        await asyncio.sleep(0)
        assert engine.batchers["door-open"].depth == 1 and engine.in_flight == 2
        gone.cancel()                                      # e.g. its stream ended
        with pytest.raises(asyncio.CancelledError):
            await gone
        assert engine.batchers["door-open"].depth == 0 and engine.in_flight == 1
        model.gate.set()
        await busy
        assert model.sizes == [1] and await engine.wait_idle(1.0)
    _run(scenario, model, max_batch_size=8, max_delay_s=0.0, max_queue=1)
