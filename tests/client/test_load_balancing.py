"""Client channels use round_robin: with a name that resolves to several servers (a headless
Kubernetes Service gives one address per pod), sessions spread over all of them."""

from __future__ import annotations

import numpy as np

from flowpolicy.client import PolicyClient
from tests.server.serving_helpers import load_model, metric_value, random_obs, scrape, start_server, wait_until


def test_sessions_spread_over_every_resolved_address(tiny_checkpoint):
    servers = [start_server([load_model(tiny_checkpoint)]) for _ in range(2)]
    try:
        target = "ipv4:" + ",".join(f"127.0.0.1:{s.port}" for s in servers)  # one name, two addresses
        obs = random_obs(np.random.default_rng(0))

        def counts() -> list[float]:
            return [metric_value(scrape(s.metrics_port), "flowpolicy_requests_total", transport="grpc", code="OK")
                    for s in servers]

        with PolicyClient(target) as c:
            def one_session() -> None:
                with c.session() as s:
                    s.act(*obs)

            # round_robin picks among connected addresses; the second may connect a moment later.
            # pick_first would send every session to the first address, and this wait would fail.
            wait_until(lambda: one_session() or min(counts()) >= 1, 10, "sessions on both servers")
            before = counts()
            for _ in range(8):
                one_session()
            after = counts()
        assert [a - b for a, b in zip(after, before)] == [4.0, 4.0], (before, after)
    finally:
        for s in servers:
            s.stop(grace=1.0)
