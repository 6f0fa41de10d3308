"""A real Prometheus scrapes a real fp-serve on loopback; PromQL over its HTTP API returns the
request count that was sent and the latency quantile the scraped histogram implies. The project's
rules are loaded and evaluated, and every dashboard query runs."""

from __future__ import annotations

import json
import math
import subprocess
import time
import urllib.parse
import urllib.request
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml
from prometheus_client.parser import text_string_to_metric_families

from tests.deploy.fp_serve_support import send_traffic
from tests.deploy.deploy_support import RULES_FILE, dashboard_exprs, free_port, grafana_to_promql, rules

WAIT_S = 60  # upper bound of every wait below; each returns as soon as its condition holds


@dataclass
class Prometheus:
    url: str
    proc: subprocess.Popen
    log: Path

    def api(self, path: str, **params) -> dict:
        query = urllib.parse.urlencode(params)
        with urllib.request.urlopen(f"{self.url}/api/v1/{path}?{query}", timeout=10) as resp:
            body = json.loads(resp.read())
        assert body["status"] == "success", body
        return body["data"]

    def query(self, expr: str) -> list[dict]:
        """Instant vector result of expr, evaluated now."""
        data = self.api("query", query=expr)
        assert data["resultType"] == "vector", (expr, data)
        return data["result"]

    def scalar(self, expr: str) -> float:
        result = self.query(expr)
        assert len(result) == 1, (expr, result)
        return float(result[0]["value"][1])

    def wait_for(self, what: str, condition) -> None:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                pytest.fail(f"prometheus exited:\n{self.log.read_text()[-3000:]}")
            if condition():
                return
            time.sleep(0.2)
        pytest.fail(f"prometheus: timed out waiting for {what}\n{self.log.read_text()[-2000:]}")


def _start(binary: str, config: Path, tmp: Path) -> Prometheus:
    """Start prometheus on a free loopback port; retried if another process takes the port first."""
    for attempt in range(3):
        port = free_port()
        log = tmp / f"prometheus-{attempt}.log"
        proc = subprocess.Popen(
            [binary, f"--config.file={config}", f"--storage.tsdb.path={tmp / f'data-{attempt}'}",
             f"--web.listen-address=127.0.0.1:{port}", "--log.level=info"],
            stdout=open(log, "w"), stderr=subprocess.STDOUT)
        prom = Prometheus(f"http://127.0.0.1:{port}", proc, log)
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                with urllib.request.urlopen(f"{prom.url}/-/ready", timeout=2) as resp:
                    if resp.status == 200:
                        return prom
            except OSError:
                pass
            time.sleep(0.1)
        _stop(proc)
        if "address already in use" not in log.read_text():
            pytest.fail(f"prometheus did not become ready:\n{log.read_text()[-3000:]}")
    pytest.fail("prometheus: no free port after 3 tries")


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def prometheus(prometheus_bin, served_with_traffic, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("prometheus")
    config = tmp / "prometheus.yml"
    config.write_text(yaml.safe_dump({
        "global": {"scrape_interval": "1s", "scrape_timeout": "900ms", "evaluation_interval": "1s"},
        "rule_files": [str(RULES_FILE)],
        "scrape_configs": [{"job_name": "fp-serve",
                            "static_configs": [{"targets": [f"127.0.0.1:{served_with_traffic.metrics_port}"]}]}],
    }))
    prom = _start(prometheus_bin, config, tmp)
    yield prom
    _stop(prom.proc)


def histogram_quantile(q: float, buckets: list[tuple[float, float]]) -> float:
    """Prometheus' histogram_quantile on cumulative (upper bound, count) pairs, for checking it."""
    buckets = sorted(buckets)
    total = buckets[-1][1]
    rank = q * total
    for i, (upper, count) in enumerate(buckets):
        if count >= rank:
            if math.isinf(upper):
                return buckets[i - 1][0]
            lower, below = (0.0, 0.0) if i == 0 else buckets[i - 1]
            return lower + (upper - lower) * (rank - below) / (count - below)
    raise AssertionError("unreachable: the +Inf bucket holds every observation")


def _scraped_buckets(metrics_port: int, model: str) -> list[tuple[float, float]]:
    """Cumulative request-duration buckets of `model` (all transports summed), read from /metrics."""
    with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=10) as resp:
        text = resp.read().decode()
    sums: dict[float, float] = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            if s.name == "flowpolicy_request_duration_seconds_bucket" and s.labels["model"] == model:
                le = float(s.labels["le"])
                sums[le] = sums.get(le, 0.0) + s.value
    return list(sums.items())


def test_prometheus_scrapes_counts_and_latency(prometheus, served_with_traffic):
    served, prom = served_with_traffic, prometheus
    sel = f'model="{served.model}"'
    prom.wait_for("fp-serve target up", lambda: prom.query('up{job="fp-serve"} == 1'))
    # A second wave while Prometheus scrapes every second, so rates and the recording rules see it.
    send_traffic(served, n_ok=60, n_bad=2)
    sent = served.ok + served.bad
    prom.wait_for(f"{sent} requests scraped", lambda: (r := prom.query(f"sum(flowpolicy_requests_total{{{sel}}})"))
                  and float(r[0]["value"][1]) == sent)

    by_code = {r["metric"]["code"]: float(r["value"][1])
               for r in prom.query(f"sum by (code) (flowpolicy_requests_total{{{sel}}})")}
    assert by_code == {"OK": served.ok, "INVALID_ARGUMENT": served.bad}
    # The latency histogram counts the successful requests (errors have no server latency).
    assert prom.scalar(f"sum(flowpolicy_request_duration_seconds_count{{{sel}}})") == served.ok

    buckets = _scraped_buckets(served.metrics_port, served.model)
    assert max(c for _, c in buckets) == served.ok
    for q in (0.5, 0.9, 0.99):
        got = prom.scalar(f"histogram_quantile({q}, sum by (le) (flowpolicy_request_duration_seconds_bucket{{{sel}}}))")
        assert got == pytest.approx(histogram_quantile(q, buckets), rel=1e-9), q
        # Server time is part of the client's round trip: the quantile cannot pass the bucket that
        # holds the slowest round trip the client measured.
        bound = min(le for le, _ in buckets if le >= max(served.client_latencies_s))
        assert 0 < got <= bound, (q, got, bound)
    print(f"PromQL p50/p90/p99 request latency: "
          + ", ".join(f"{prom.scalar(f'histogram_quantile({q}, sum by (le) (flowpolicy_request_duration_seconds_bucket{{{sel}}}))') * 1e3:.3f} ms"
                      for q in (0.5, 0.9, 0.99)) + f"; requests {by_code}")

    rate_q = prom.scalar(f"histogram_quantile(0.99, sum by (le) (rate(flowpolicy_request_duration_seconds_bucket{{{sel}}}[1m])))")
    assert math.isfinite(rate_q) and rate_q > 0


def test_recording_and_alerting_rules_evaluate(prometheus, served_with_traffic):
    prom, sel = prometheus, f'model="{served_with_traffic.model}"'
    prom.wait_for("fp-serve target up", lambda: prom.query('up{job="fp-serve"} == 1'))
    p99 = f"model_transport:flowpolicy_request_duration_seconds:p99_5m{{{sel}}}"
    prom.wait_for("the p99 recording rule", lambda: any(math.isfinite(float(r["value"][1])) for r in prom.query(p99)))
    assert prom.scalar(f"model_instance:flowpolicy_queue_utilization:ratio{{{sel}}}") >= 0
    groups = prom.api("rules")["groups"]
    loaded = {r["name"]: r for g in groups for r in g["rules"]}
    expected = {r.get("record") or r["alert"] for r in rules()}
    assert set(loaded) == expected
    bad = {n: r.get("lastError") for n, r in loaded.items() if r["health"] != "ok"}
    assert not bad, f"rules failing on real data: {bad}"
    # One healthy target, little traffic: none of the alerts may fire.
    firing = [a for a in prom.api("alerts")["alerts"] if a["state"] == "firing"]
    assert not firing, firing


def test_every_dashboard_query_runs(prometheus, served_with_traffic):
    prom = prometheus
    prom.wait_for("flowpolicy_model_info", lambda: prom.query("flowpolicy_model_info"))
    empty = []
    for expr in dashboard_exprs():
        promql = grafana_to_promql(expr, rate_interval="30s")
        if not prom.query(promql):  # a PromQL error fails inside query()
            empty.append(promql)
    # Error-only panels may be empty; the latency, throughput and model panels must not be.
    assert all("code!=" in e or "RESOURCE_EXHAUSTED" in e for e in empty), empty
