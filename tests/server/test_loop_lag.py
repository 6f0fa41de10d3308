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
        lag = lambda: metric_value(scrape(srv.metrics_port), "flowpolicy_event_loop_lag_seconds_sum")
        wait_until(lambda: metric_value(scrape(srv.metrics_port), "flowpolicy_event_loop_lag_seconds_count"),
                   what="a first probe")
        assert lag() < 0.2
        srv._loop.call_soon_threadsafe(time.sleep, 0.3)
        wait_until(lambda: lag() >= 0.25, what="the blocked loop in the histogram")
        assert metric_value(scrape(srv.metrics_port), "flowpolicy_event_loop_lag_seconds_bucket", le="0.25") \
            < metric_value(scrape(srv.metrics_port), "flowpolicy_event_loop_lag_seconds_bucket", le="0.5")
    finally:
        srv.stop(grace=1)
