"""Every metric and label the dashboard and the rules read exists: in the contract table of
docs/CONTRACTS.md, and in the /metrics output of a real fp-serve."""

from __future__ import annotations

import urllib.request

import pytest
from prometheus_client.parser import text_string_to_metric_families

from tests.deploy.deploy_support import (contract_metrics, contract_series, dashboard_exprs,
                                         grouping_labels, metric_names, rules, selectors)

TARGET_LABELS = {"job", "instance"}  # added by Prometheus at scrape time
RECORDED = {r["record"] for r in rules() if "record" in r}


def _all_exprs() -> list[tuple[str, str]]:
    out = [(f"rule {r.get('record') or r.get('alert')}", r["expr"]) for r in rules()]
    out += [(f"dashboard query {i}", e) for i, e in enumerate(dashboard_exprs())]
    return out


def _used_raw_metrics() -> set[str]:
    return {n for _, e in _all_exprs() for n in metric_names(e)} - RECORDED - {"up"}


def test_promql_reader_finds_names_and_labels():
    expr = ('histogram_quantile(0.99, sum by (model, le) (rate(flowpolicy_request_duration_seconds_bucket'
            '{model=~"$model",code!="OK"}[$__rate_interval]))) / on(model) group_left max(up offset 5m)'
            ' > bool 1e-3 and absent(flowpolicy_queue_depth{transport="by"} == 1)')
    assert metric_names(expr) == {"flowpolicy_request_duration_seconds_bucket", "up",
                                  "flowpolicy_queue_depth"}
    sels = dict(selectors(expr))
    assert sels["flowpolicy_request_duration_seconds_bucket"] == {"model": ("=~", '"$model"'),
                                                                  "code": ("!=", '"OK"')}
    assert grouping_labels(expr) == {"model", "le"}


def test_contract_table_is_read():
    metrics = contract_metrics()
    assert len(metrics) == 13
    assert metrics["flowpolicy_request_duration_seconds"].type == "histogram"
    assert metrics["flowpolicy_requests_total"].labels == {"model", "code", "transport"}
    assert metrics["flowpolicy_event_loop_lag_seconds"].labels == frozenset()   # one per server


def test_rules_and_dashboard_use_only_contract_metrics():
    series = contract_series()
    unknown = {}
    for where, expr in _all_exprs():
        for name in metric_names(expr) - RECORDED - {"up"}:
            if name not in series:
                unknown.setdefault(name, []).append(where)
    assert not unknown, f"metrics not in docs/CONTRACTS.md: {unknown}"


def test_label_matchers_use_labels_the_metric_has():
    series = contract_series()
    for where, expr in _all_exprs():
        for name, matchers in selectors(expr):
            if name == "up" or name in RECORDED:
                continue
            allowed = series[name].labels | TARGET_LABELS | ({"le"} if name.endswith("_bucket") else set())
            assert set(matchers) <= allowed, f"{where}: {name} has no label {set(matchers) - allowed}"


def test_grouping_labels_exist_on_some_metric():
    known = set().union(*(m.labels for m in contract_metrics().values())) | TARGET_LABELS | {"le"}
    for where, expr in _all_exprs():
        assert grouping_labels(expr) <= known, f"{where}: {grouping_labels(expr) - known}"


def test_dashboard_and_rules_cover_every_contract_metric():
    used = _used_raw_metrics()
    for metric in contract_metrics().values():
        assert metric.sample_names() & used, f"{metric.name} is on no panel and in no rule"


@pytest.fixture(scope="module")
def exposed(served_with_traffic) -> set[str]:
    """Series names in a real fp-serve's /metrics after Act traffic."""
    url = f"http://127.0.0.1:{served_with_traffic.metrics_port}/metrics"
    with urllib.request.urlopen(url, timeout=10) as resp:
        text = resp.read().decode()
    return {s.name for fam in text_string_to_metric_families(text) for s in fam.samples}


def test_every_used_metric_is_exported_by_fp_serve(exposed):
    missing = sorted(_used_raw_metrics() - exposed)
    assert not missing, f"used by deploy/ but absent from fp-serve /metrics: {missing}"


def test_every_contract_metric_is_exported_by_fp_serve(exposed):
    missing = sorted(set(contract_series()) - exposed)
    assert not missing, f"in docs/CONTRACTS.md but absent from fp-serve /metrics: {missing}"
