"""observe_only requests: a frame enters the stream's history without inference."""
from __future__ import annotations

import numpy as np
import torch

from flowpolicy.client import PolicyClient
from flowpolicy.server.models import noise_for_seed
from tests.server.serving_helpers import metric_value, random_obs, scrape


def _in_process(policy, frames, seed):
    spec = policy.spec
    pts = torch.from_numpy(np.stack([f[0] for f in frames]))[None]
    ap = torch.from_numpy(np.stack([f[1] for f in frames]))[None]
    with torch.inference_mode():
        return policy.predict_action(pts, ap, noise=noise_for_seed(seed, spec.horizon, spec.action_dim)[None])[0].numpy()


def test_observed_frames_become_the_history_of_the_next_act(server, tiny_policy):
    rng = np.random.default_rng(11)
    f = [random_obs(rng) for _ in range(5)]
    text = scrape(server.metrics_port)
    ok0 = metric_value(text, "flowpolicy_requests_total", model="door-open", code="OK", transport="grpc")
    dur0 = metric_value(text, "flowpolicy_request_duration_seconds_count", model="door-open", transport="grpc")
    with PolicyClient(server.address) as c:
        s = c.session()
        first = s.act(*f[0], noise_seed=1)                 # history [f0, f0]
        s.observe(*f[1])                                   # history [f0, f1], no inference
        assert s.last_timings.batch_size == 0
        s.observe(*f[2])                                   # history [f1, f2]
        got = s.act(*f[3], noise_seed=2)                   # history [f2, f3]
        s.close()
    np.testing.assert_allclose(first, _in_process(tiny_policy, [f[0], f[0]], 1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(got, _in_process(tiny_policy, [f[2], f[3]], 2), rtol=1e-5, atol=1e-6)
    assert not np.allclose(got, _in_process(tiny_policy, [f[0], f[3]], 2))
    text = scrape(server.metrics_port)
    # All four requests are counted; only the two that ran inference are timed.
    assert metric_value(text, "flowpolicy_requests_total", model="door-open", code="OK", transport="grpc") == ok0 + 4
    assert metric_value(text, "flowpolicy_request_duration_seconds_count", model="door-open", transport="grpc") == dur0 + 2


def test_an_observe_after_reset_starts_the_history(server, tiny_policy):
    rng = np.random.default_rng(12)
    f = [random_obs(rng) for _ in range(2)]
    with PolicyClient(server.address) as c:
        s = c.session()
        s.observe(*f[0])                                   # the first frame of the episode fills the history
        got = s.act(*f[1], noise_seed=5)
        s.close()
    np.testing.assert_allclose(got, _in_process(tiny_policy, [f[0], f[1]], 5), rtol=1e-5, atol=1e-6)
