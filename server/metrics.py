"""Prometheus metrics of fp-serve (names and labels: docs/CONTRACTS.md).

Each server owns its own CollectorRegistry (several servers can live in one test process).
Latency histograms are in seconds with buckets from 0.25 ms to 1 s: the client library's
defaults start at 5 ms, coarser than a whole one-step inference.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, start_http_server

if TYPE_CHECKING:
    from flowpolicy.v1.spec import ModelSpec

LATENCY_BUCKETS = (0.00025, 0.0005, 0.00075, 0.001, 0.0015, 0.002, 0.003, 0.005, 0.0075, 0.01,
                   0.015, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0)
BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
NO_MODEL = "none"  # model label of requests refused before a served model was resolved
LOOP_LAG_INTERVAL_S = 0.05  # the event-loop lag probe's period (server/app.py)


class ServerMetrics:
    def __init__(self, registry: CollectorRegistry | None = None):
        self.registry = registry or CollectorRegistry()
        r = self.registry
        self.request_duration = Histogram(
            "flowpolicy_request_duration_seconds", "Successful Act request time inside the server, decode to response ready",
            ["model", "transport"], buckets=LATENCY_BUCKETS, registry=r)
        self.queue_wait = Histogram(
            "flowpolicy_queue_wait_seconds", "Time a request waited in its model's batcher queue",
            ["model"], buckets=LATENCY_BUCKETS, registry=r)
        self.inference = Histogram(
            "flowpolicy_inference_seconds", "Forward pass time of one batch",
            ["model"], buckets=LATENCY_BUCKETS, registry=r)
        self.batch_size = Histogram(
            "flowpolicy_batch_size", "Requests per forward pass", ["model"], buckets=BATCH_BUCKETS, registry=r)
        self.requests = Counter(
            "flowpolicy_requests_total", "Act requests answered, by gRPC status code name",
            ["model", "code", "transport"], registry=r)
        self.active_streams = Gauge(
            "flowpolicy_active_streams", "Open Act streams (episode sessions)", ["transport"], registry=r)
        self.queue_depth = Gauge(
            "flowpolicy_queue_depth", "Requests waiting in the batcher queue", ["model"], registry=r)
        self.queue_capacity = Gauge(
            "flowpolicy_queue_capacity", "Batcher queue bound (--max-queue)", ["model"], registry=r)
        self.too_large = Counter(
            "flowpolicy_requests_too_large_total", "Act requests refused for exceeding --max-request-bytes",
            ["transport"], registry=r)
        self.model_info = Gauge(
            "flowpolicy_model_info", "Loaded model version: 1 if new episodes get it, 0 if it only finishes "
            "running ones", ["model", "version", "method", "device", "task", "precision"], registry=r)
        self.episodes = Counter(
            "flowpolicy_episodes_total", "Episodes started, by the model version that serves them",
            ["model", "version"], registry=r)
        self.model_loads = Counter(
            "flowpolicy_model_loads_total", "Checkpoints loaded while serving (models directory, AdminService), "
            "by result: loaded or refused", ["model", "result"], registry=r)
        self.loop_lag = Histogram(
            "flowpolicy_event_loop_lag_seconds", "How late the event loop ran a timer due every "
            f"{LOOP_LAG_INTERVAL_S * 1e3:.0f} ms: what a deadline or an answer waits while the loop is busy",
            buckets=LATENCY_BUCKETS, registry=r)
        self._http = None
        self._http_thread: threading.Thread | None = None
        self._models: list[str] = []
        self._transports: list[str] = ["grpc"]

    # ---- wiring ------------------------------------------------------------------------------
    def set_model_info(self, d: "ModelSpec") -> None:
        self.model_info.labels(d.name, d.version, d.method, d.device, d.task, d.precision).set(1 if d.current else 0)
        self.episodes.labels(d.name, d.version)       # zero baselines, as for the request series
        if d.name not in self._models:
            for result in ("loaded", "refused"):
                self.model_loads.labels(d.name, result)
            self._models.append(d.name)
            for transport in self._transports:
                self._baseline(d.name, transport)

    def drop_model_info(self, d: "ModelSpec") -> None:
        """A version was unloaded: its info series goes away."""
        try:
            self.model_info.remove(d.name, d.version, d.method, d.device, d.task, d.precision)
        except KeyError:
            pass

    def episode_started(self, model: str, version: str) -> None:
        self.episodes.labels(model, version).inc()

    def model_load(self, model: str, loaded: bool) -> None:
        self.model_loads.labels(model, "loaded" if loaded else "refused").inc()

    def _baseline(self, model: str, transport: str) -> None:
        """Series present from the start, so that rate() has a zero baseline."""
        self.requests.labels(model, "OK", transport)
        self.request_duration.labels(model, transport)

    def track_queue(self, model: str, depth: Callable[[], int], capacity: int) -> None:
        """depth(): requests waiting for the model, over all its loaded versions."""
        self.queue_depth.labels(model).set_function(depth)
        self.queue_capacity.labels(model).set(capacity)

    def batch_hook(self, model: str) -> Callable[[int, float, Sequence[float]], None]:
        """The batcher's on_batch callback for one model."""
        wait = self.queue_wait.labels(model)
        inf = self.inference.labels(model)
        size = self.batch_size.labels(model)

        def on_batch(batch_size: int, compute_s: float, waits: Sequence[float]) -> None:
            size.observe(batch_size)
            inf.observe(compute_s)
            for w in waits:
                wait.observe(w)
        return on_batch

    def transport(self, transport: str) -> None:
        """Declare a transport ("grpc", "zenoh"): its active-streams gauge reads 0 before the first
        stream (a zenoh session counts as a stream) and its request series exist for every model."""
        self.active_streams.labels(transport).set(0)
        self.too_large.labels(transport)
        if transport not in self._transports:
            self._transports.append(transport)
            for model in self._models:
                self._baseline(model, transport)

    # ---- per request / stream ----------------------------------------------------------------
    def observe_request(self, model: str | None, transport: str, code: str, duration_s: float | None) -> None:
        m = model or NO_MODEL
        self.requests.labels(m, code, transport).inc()
        if duration_s is not None:
            self.request_duration.labels(m, transport).observe(duration_s)

    def request_too_large(self, transport: str) -> None:
        self.too_large.labels(transport).inc()

    def stream_opened(self, transport: str) -> None:
        self.active_streams.labels(transport).inc()

    def stream_closed(self, transport: str) -> None:
        self.active_streams.labels(transport).dec()

    # ---- /metrics endpoint -------------------------------------------------------------------
    def serve_http(self, host: str, port: int) -> int:
        """Start /metrics on host:port (0 = any free port); returns the bound port."""
        self._http, self._http_thread = start_http_server(port, addr=host, registry=self.registry)
        return int(self._http.server_port)

    def close(self) -> None:
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None
