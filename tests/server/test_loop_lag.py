"""The event-loop lag probe (server/app.py watch_loop_lag) and its /metrics histogram."""

import asyncio
import time

from flowpolicy.server.app import watch_loop_lag
from tests.server.serving_helpers import metric_value, scrape, start_server, wait_until


def test_the_probe_sees_how_long_the_loop_was_blocked():
    async def run():
        lags: list[float] = []
        probe = asyncio.create_task(watch_loop_lag(lags.append, 0.01))
        await asyncio.sleep(0.03)
        time.sleep(0.12)                      # the loop runs nothing else meanwhile
        while len(lags) < 5:
            await asyncio.sleep(0.01)
        probe.cancel()
        return lags
    lags = asyncio.run(run())
    assert max(lags) >= 0.1 and sorted(lags)[len(lags) // 2] < 0.05 and min(lags) >= 0.0


def test_a_blocked_server_loop_shows_in_its_lag_histogram(tiny_model):
    srv = start_server([tiny_model])
    try:
        value = lambda name, **labels: metric_value(scrape(srv.metrics_port), name, **labels)
        wait_until(lambda: value("flowpolicy_event_loop_lag_seconds_count"), what="a first probe")
        before = value("flowpolicy_event_loop_lag_seconds_sum")
        srv._loop.call_soon_threadsafe(time.sleep, 0.4)   # the next 50 ms timer runs 0.35-0.4 s late
        wait_until(lambda: value("flowpolicy_event_loop_lag_seconds_sum") - before >= 0.3,
                   what="the blocked loop in the histogram")
        assert value("flowpolicy_event_loop_lag_seconds_bucket", le="0.25") \
            < value("flowpolicy_event_loop_lag_seconds_bucket", le="0.5")
    finally:
        srv.stop(grace=1)
