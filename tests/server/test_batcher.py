"""DynamicBatcher with a plain Python model: real threads, real batching, no mocks."""

from __future__ import annotations

import threading
import time
from concurrent.futures import wait

import pytest

from flowpolicy.server.batcher import DynamicBatcher
from flowpolicy.server.errors import DeadlineExceeded, InternalError, ResourceExhausted, Unavailable
from tests.server.serving_helpers import wait_until

pytestmark = pytest.mark.unit


class GatedDoubler:
    """run_batch: x -> 2x, optionally blocking on a gate; records every batch it was given."""

    def __init__(self, gated: bool = False, fail_on=None):
        self.batches: list[list] = []
        self.gate = threading.Event()
        self.entered = threading.Event()
        if not gated:
            self.gate.set()
        self.fail_on = fail_on

    def __call__(self, payloads):
        self.batches.append(list(payloads))
        self.entered.set()
        assert self.gate.wait(10), "test gate never opened"
        if self.fail_on is not None and self.fail_on in payloads:
            raise ValueError("boom")
        return [2 * p for p in payloads]


def submit(b: DynamicBatcher, payload, deadline=None):
    """Queue one payload; its concurrent Future (the batcher's default delivery)."""
    return b.submit(payload, deadline).future


@pytest.fixture
def make():
    made = []

    def _make(model, **kw):
        b = DynamicBatcher(model, **kw)
        b.start()
        made.append(b)
        return b
    yield _make
    for b in made:
        b.stop(drain=False, timeout=5)


def test_lone_request_at_idle_goes_at_once(make):
    model = GatedDoubler()
    b = make(model, max_batch_size=8, max_delay_s=0.5)  # a wait for company would take 0.5 s
    out, info = submit(b, 21).result(5)
    assert out == 42 and info.batch_size == 1
    assert info.queue_wait_s < 0.25


def test_requests_queued_during_a_pass_share_the_next_one(make):
    model = GatedDoubler(gated=True)
    b = make(model, max_batch_size=32, max_delay_s=0.005)
    first = submit(b, 0)
    assert model.entered.wait(5)          # the worker is busy with [0]
    futs = [submit(b, i) for i in range(1, 11)]
    model.gate.set()
    assert first.result(5)[1].batch_size == 1
    results = [f.result(5) for f in futs]
    assert [r[0] for r in results] == [2 * i for i in range(1, 11)]  # each caller gets its own row
    assert {r[1].batch_size for r in results} == {10}
    assert model.batches == [[0], list(range(1, 11))]


def test_max_batch_size_caps_each_pass(make):
    model = GatedDoubler(gated=True)
    b = make(model, max_batch_size=4, max_delay_s=0.0)
    submit(b, -1)
    assert model.entered.wait(5)
    futs = [submit(b, i) for i in range(10)]
    model.gate.set()
    assert [f.result(5)[0] for f in futs] == [2 * i for i in range(10)]
    assert [len(x) for x in model.batches] == [1, 4, 4, 2]


def test_under_load_waits_at_most_max_delay_for_the_previous_batch_size(make):
    model = GatedDoubler(gated=True)
    delay = 0.2
    b = make(model, max_batch_size=8, max_delay_s=delay)
    submit(b, -1)
    assert model.entered.wait(5)
    futs = [submit(b, i) for i in range(4)]
    model.gate.set()
    [f.result(5) for f in futs]           # a batch of 4 ran: the batcher now expects 4 clients back
    t0 = time.monotonic()
    lone = submit(b, 99)                   # only one comes back
    out, info = lone.result(5)
    waited = time.monotonic() - t0
    assert out == 198 and info.batch_size == 1
    assert delay * 0.8 <= waited < delay + 1.0  # it waited for company, but no longer than max_delay


def test_under_load_goes_as_soon_as_the_expected_batch_is_there(make):
    model = GatedDoubler(gated=True)
    b = make(model, max_batch_size=8, max_delay_s=5.0)  # a timeout would show as a 5 s wait
    submit(b, -1)
    assert model.entered.wait(5)
    futs = [submit(b, i) for i in range(3)]
    model.gate.set()
    assert {f.result(5)[1].batch_size for f in futs} == {3}  # the batcher now expects 3 clients back
    t0 = time.monotonic()
    futs = [submit(b, i) for i in range(3)]
    assert {f.result(5)[1].batch_size for f in futs} == {3}
    assert time.monotonic() - t0 < 2.0


def test_full_queue_refuses_with_resource_exhausted(make):
    model = GatedDoubler(gated=True)
    b = make(model, max_batch_size=2, max_delay_s=0.0, max_queue=3)
    submit(b, 0)
    assert model.entered.wait(5)
    queued = [submit(b, i) for i in range(3)]
    with pytest.raises(ResourceExhausted, match="queue full"):
        submit(b, 99)
    model.gate.set()
    assert [f.result(5)[0] for f in queued] == [0, 2, 4]
    assert submit(b, 5).result(5)[0] == 10  # room again


def test_expired_and_cancelled_requests_are_not_computed(make):
    model = GatedDoubler(gated=True)
    b = make(model, max_batch_size=8, max_delay_s=0.0)
    submit(b, 0)
    assert model.entered.wait(5)
    deadline = time.monotonic() + 0.05
    expired = submit(b, 1, deadline=deadline)
    cancelled = submit(b, 2)
    alive = submit(b, 3, deadline=time.monotonic() + 60)
    assert cancelled.cancel()
    while time.monotonic() <= deadline:  # the first deadline passes while the worker is busy
        time.sleep(0.005)
    model.gate.set()
    with pytest.raises(DeadlineExceeded, match="not computed"):
        expired.result(5)
    assert alive.result(5)[0] == 6
    assert model.batches == [[0], [3]]


def test_a_failing_batch_fails_its_requests_and_the_worker_goes_on(make):
    model = GatedDoubler(fail_on=13)
    b = make(model, max_batch_size=8, max_delay_s=0.0)
    with pytest.raises(InternalError, match="inference failed"):
        submit(b, 13).result(5)
    assert submit(b, 4).result(5)[0] == 8


def test_stop_drains_queued_requests_then_refuses(make):
    model = GatedDoubler(gated=True)
    b = make(model, max_batch_size=2, max_delay_s=0.0)
    futs = [submit(b, i) for i in range(5)]
    assert model.entered.wait(5)
    stopper = threading.Thread(target=b.stop, kwargs={"drain": True, "timeout": 10})
    stopper.start()
    model.gate.set()
    stopper.join(10)
    done, _ = wait(futs, 5)
    assert sorted(f.result()[0] for f in done) == [0, 2, 4, 6, 8]
    with pytest.raises(Unavailable):
        submit(b, 1)


def test_concurrent_producers_every_result_reaches_its_caller(make):
    model = GatedDoubler(gated=True)
    b = make(model, max_batch_size=16, max_delay_s=0.002)
    results: dict[int, int] = {}

    def producer(k: int) -> None:
        for i in range(50):
            x = k * 1000 + i
            results[x] = submit(b, x).result(10)[0]

    threads = [threading.Thread(target=producer, args=(k,)) for k in range(8)]
    for t in threads:
        t.start()
    # Hold the first batch until every other producer is queued behind it: a batch then holds several
    # requests whatever the machine's timing.
    assert model.entered.wait(10)
    wait_until(lambda: len(model.batches[0]) + b.depth == 8, what="every producer queued")
    model.gate.set()
    for t in threads:
        t.join(30)
    assert len(results) == 400 and all(v == 2 * k for k, v in results.items())
    assert max(len(x) for x in model.batches) > 1  # eight closed-loop producers do get batched
    assert sum(len(x) for x in model.batches) == 400
