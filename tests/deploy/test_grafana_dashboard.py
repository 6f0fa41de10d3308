"""The Grafana dashboard JSON: datasource as an import input that file provisioning also resolves,
the panels the operator needs (latency quantiles from histogram_quantile, throughput, batch sizes,
streams, errors by code), per-model filtering, and a layout without overlaps."""

from __future__ import annotations

import re

import pytest
import yaml

from tests.deploy.deploy_support import DEPLOY, dashboard, dashboard_exprs, dashboard_panels

pytestmark = pytest.mark.unit

DASH = dashboard()
PANELS = [p for p in dashboard_panels() if p["type"] != "row"]
VARS = {v["name"]: v for v in DASH["templating"]["list"]}
DS_REF = {"type": "prometheus", "uid": "${DS_PROMETHEUS}"}


def _exprs_of(title: str) -> list[str]:
    (panel,) = [p for p in PANELS if p["title"] == title]
    return [t["expr"] for t in panel["targets"]]


def test_datasource_is_an_input_and_a_variable():
    (inp,) = DASH["__inputs"]
    assert inp == {**inp, "name": "DS_PROMETHEUS", "type": "datasource", "pluginId": "prometheus"}
    # Import substitutes ${DS_PROMETHEUS}; file provisioning leaves it, and the datasource variable
    # of the same name then resolves it to the default Prometheus datasource.
    var = VARS["DS_PROMETHEUS"]
    assert var["type"] == "datasource" and var["query"] == "prometheus"
    for p in PANELS:
        assert p["datasource"] == DS_REF, p["title"]
        for t in p["targets"]:
            assert t["datasource"] == DS_REF, p["title"]
    for v in VARS.values():
        if v["type"] == "query":
            assert v["datasource"] == DS_REF
    # No hard-coded datasource anywhere.
    assert '"uid": "prometheus"' not in (DEPLOY / "grafana/dashboards/flowpolicy-serving.json").read_text()


def test_latency_quantiles_from_histograms():
    for title, metric in [("Request latency (p50 / p90 / p99)", "flowpolicy_request_duration_seconds"),
                          ("Queue wait (p50 / p90 / p99)", "flowpolicy_queue_wait_seconds"),
                          ("Inference (p50 / p90 / p99)", "flowpolicy_inference_seconds")]:
        exprs = _exprs_of(title)
        quantiles = sorted(float(re.match(r"histogram_quantile\(([0-9.]+),", e).group(1)) for e in exprs)
        assert quantiles == [0.5, 0.9, 0.99], title
        for e in exprs:
            assert f"rate({metric}_bucket{{" in e and "by (model, le)" in e, e
        (panel,) = [p for p in PANELS if p["title"] == title]
        assert panel["fieldConfig"]["defaults"]["unit"] == "s"


def test_control_period_threshold_on_request_latency():
    (panel,) = [p for p in PANELS if p["title"] == "Request latency (p50 / p90 / p99)"]
    steps = panel["fieldConfig"]["defaults"]["thresholds"]["steps"]
    assert any(s["value"] == 0.033 for s in steps)
    assert panel["fieldConfig"]["defaults"]["custom"]["thresholdsStyle"]["mode"] != "off"


def test_operational_panels_present():
    exprs = "\n".join(dashboard_exprs())
    assert "rate(flowpolicy_requests_total" in exprs  # throughput
    assert 'sum by (model, code)' in "\n".join(_exprs_of("Errors by code"))
    (heatmap,) = [p for p in PANELS if p["title"] == "Batch size distribution"]
    assert heatmap["type"] == "heatmap" and heatmap["targets"][0]["format"] == "heatmap"
    assert "flowpolicy_batch_size_bucket" in heatmap["targets"][0]["expr"]
    assert any("flowpolicy_active_streams" in e for e in _exprs_of("Active streams by transport"))
    assert any("flowpolicy_queue_depth" in e for e in _exprs_of("Queue depth and capacity"))
    assert any("flowpolicy_model_info" in e for e in _exprs_of("Models served"))
    assert any("flowpolicy_event_loop_lag_seconds_bucket" in e for e in _exprs_of("Event loop lag"))


def test_every_flowpolicy_query_filters_by_the_model_variable():
    model = VARS["model"]
    assert model["type"] == "query" and model["multi"] and model["includeAll"] and model["allValue"] == ".*"
    assert "flowpolicy_model_info" in model["definition"]
    for p in PANELS:
        for t in p["targets"]:
            e = t["expr"]
            for sel in re.findall(r"(flowpolicy_\w+)\{([^}]*)\}", e):
                name, matchers = sel
                if name not in ("flowpolicy_active_streams", "flowpolicy_requests_too_large_total",  # per transport
                                "flowpolicy_event_loop_lag_seconds_bucket"):  # per server
                    assert 'model=~"$model"' in matchers, (p["title"], e)
            # No bare metric name: each one carries a selector (checked above).
            assert all(brace for brace in re.findall(r"flowpolicy_\w+(\{?)", e)), (p["title"], e)


def test_unique_ids_and_no_overlap():
    ids = [p["id"] for p in dashboard_panels()]
    assert len(ids) == len(set(ids))
    titles = [p["title"] for p in PANELS]
    assert len(titles) == len(set(titles))
    cells = set()
    for p in PANELS:
        g = p["gridPos"]
        assert 0 <= g["x"] and g["x"] + g["w"] <= 24, p["title"]
        mine = {(x, y) for x in range(g["x"], g["x"] + g["w"]) for y in range(g["y"], g["y"] + g["h"])}
        assert not cells & mine, f"{p['title']} overlaps another panel"
        cells |= mine
    assert DASH["uid"] and DASH["id"] is None  # provisioning and import both need id null


def test_provisioning_files():
    ds = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yml").read_text())
    assert ds["apiVersion"] == 1 and ds["datasources"][0]["isDefault"] is True
    prov = yaml.safe_load((DEPLOY / "grafana/provisioning/dashboards/flowpolicy.yml").read_text())
    (provider,) = prov["providers"]
    assert provider["type"] == "file" and provider["options"]["path"].startswith("/var/lib/grafana/")
