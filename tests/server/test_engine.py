"""The transport-agnostic engine on its own (what a non-gRPC transport would drive)."""

from __future__ import annotations

import asyncio
import threading

import numpy as np
import pytest

from flowpolicy.server.requests import ActInput
from flowpolicy.server.engine import BatchingOptions, Engine
from flowpolicy.server.errors import ResourceExhausted, Unavailable
from flowpolicy.server.metrics import ServerMetrics
from tests.server.serving_helpers import GatedModel, load_model, random_obs


def inp(rid: str, obs, reset=False, seed=None, timeout_s=None) -> ActInput:
    return ActInput(rid, "door-open", obs[0], obs[1], reset, timeout_s, seed)


def run(coro_fn, model, **opts):
    async def main():
        engine = Engine({"door-open": model}, BatchingOptions(**opts), ServerMetrics())
        engine.start()
        try:
            return await coro_fn(engine)
        finally:
            engine.stop()
    return asyncio.run(main())


def test_histories_are_per_stream_and_freed_on_close(tiny_checkpoint):
    rng = np.random.default_rng(0)
    a, b = random_obs(rng), random_obs(rng)

    async def scenario(engine):
        s1, s2 = engine.open_stream(), engine.open_stream()
        r1 = await engine.submit(s1, inp("1", a, seed=1))
        await engine.submit(s1, inp("2", b, seed=2))            # s1 history: [a, b]
        r3 = await engine.submit(s2, inp("3", b, seed=2))       # s2 history: [b, b]
        r4 = await engine.submit(s1, inp("4", b, reset=True, seed=2))  # s1 history: [b, b]
        assert r1.history_reset and r3.history_reset and r4.history_reset
        np.testing.assert_array_equal(r3.actions, r4.actions)
        assert r1.actions.shape == (3, 4) and r1.batch_size == 1 and r1.version == engine.describe().version
        assert engine.stream_count == 2
        engine.close_stream(s1)
        engine.close_stream(s2)
        assert engine.stream_count == 0
        with pytest.raises(Unavailable, match="stream is closed"):
            await engine.submit(s1, inp("5", a))
    run(scenario, load_model(tiny_checkpoint))


def test_concurrent_streams_share_forward_passes(tiny_checkpoint):
    gated = GatedModel(load_model(tiny_checkpoint))

    async def scenario(engine):
        rng = np.random.default_rng(1)
        sids = [engine.open_stream() for _ in range(9)]
        first = asyncio.ensure_future(engine.submit(sids[0], inp("0", random_obs(rng))))
        await asyncio.to_thread(gated.entered.wait, 10)   # the worker holds request 0
        rest = [asyncio.ensure_future(engine.submit(s, inp(str(k), random_obs(rng)))) for k, s in enumerate(sids[1:], 1)]
        await asyncio.sleep(0)                            # let all eight reach the queue
        gated.gate.set()
        results = await asyncio.gather(first, *rest)
        assert results[0].batch_size == 1
        assert {r.batch_size for r in results[1:]} == {8}
        assert [r.request_id for r in results] == [str(k) for k in range(9)]
    try:
        run(scenario, gated, max_batch_size=32, max_delay_s=0.002)
    finally:
        gated.gate.set()


def test_refused_requests_leave_the_history_untouched(tiny_checkpoint):
    gated = GatedModel(load_model(tiny_checkpoint, max_batch_size=1))

    async def scenario(engine):
        rng = np.random.default_rng(2)
        holder, sid = engine.open_stream(), engine.open_stream()
        busy = asyncio.ensure_future(engine.submit(holder, inp("busy", random_obs(rng))))
        await asyncio.to_thread(gated.entered.wait, 10)
        queued = asyncio.ensure_future(engine.submit(holder, inp("queued", random_obs(rng))))
        await asyncio.sleep(0)
        with pytest.raises(ResourceExhausted):          # the queue (1) is full
            await engine.submit(sid, inp("refused", random_obs(rng)))
        gated.gate.set()
        await asyncio.gather(busy, queued)
        ok = await engine.submit(sid, inp("ok", random_obs(rng)))
        assert ok.history_reset  # the refused request never started this stream's history
        engine.begin_drain()
        with pytest.raises(Unavailable, match="shutting down"):
            await engine.submit(sid, inp("late", random_obs(rng)))
        assert await engine.wait_idle(1.0)
    try:
        run(scenario, gated, max_batch_size=1, max_delay_s=0.0, max_queue=1)
    finally:
        gated.gate.set()


def test_a_lone_short_request_runs_inline_with_the_same_result(tiny_checkpoint):
    """With inline_max_s, a lone request at an idle worker is computed on the event loop itself
    (once a pass of one is known to be short enough), and gives what the worker thread gives."""
    rng = np.random.default_rng(3)
    obs = random_obs(rng)
    calls: list[str] = []
    model = load_model(tiny_checkpoint)
    base_run = model.run_batch
    model.run_batch = lambda payloads: (calls.append(threading.current_thread().name), base_run(payloads))[1]

    async def scenario(engine):
        s1, s2 = engine.open_stream(), engine.open_stream()
        first = await engine.submit(s1, inp("1", obs, seed=7))    # no estimate yet: the worker computes it
        second = await engine.submit(s2, inp("2", obs, seed=7))   # idle, short: computed right here
        assert calls[0].startswith("batcher-") and calls[1] == threading.current_thread().name
        np.testing.assert_array_equal(first.actions, second.actions)
        assert second.batch_size == 1 and second.queue_wait_s == 0.0 and engine.in_flight == 0
    run(scenario, model, inline_max_s=1.0)


def test_inline_is_off_by_default(tiny_checkpoint):
    calls: list[str] = []
    model = load_model(tiny_checkpoint)
    base_run = model.run_batch
    model.run_batch = lambda payloads: (calls.append(threading.current_thread().name), base_run(payloads))[1]

    async def scenario(engine):
        sid = engine.open_stream()
        for i in range(3):
            await engine.submit(sid, inp(str(i), random_obs(np.random.default_rng(i))))
        assert all(name.startswith("batcher-") for name in calls)
    run(scenario, model)
