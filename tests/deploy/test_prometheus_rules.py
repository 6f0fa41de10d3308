"""promtool on the Prometheus config and rules, and the Kubernetes copy of the rules."""

from __future__ import annotations

import subprocess
import sys

import pytest
import yaml

from tests.deploy.deploy_support import DEPLOY, REPO, RULES_FILE, rules

pytestmark = pytest.mark.unit

PROM = DEPLOY / "prometheus"


def _promtool(promtool: str, *args: str) -> str:
    result = subprocess.run([promtool, *args], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, f"promtool {' '.join(args)} failed:\n{result.stdout}\n{result.stderr}"
    return result.stdout + result.stderr


def test_promtool_check_config(promtool):
    out = _promtool(promtool, "check", "config", str(PROM / "prometheus.yml"))
    assert "SUCCESS" in out and "1 rule files found" in out


def test_promtool_check_rules(promtool):
    out = _promtool(promtool, "check", "rules", str(RULES_FILE))
    assert f"SUCCESS: {len(rules())} rules found" in out


def test_promtool_rule_unit_tests(promtool):
    _promtool(promtool, "test", "rules", str(PROM / "tests" / "flowpolicy.rules.test.yml"))


def test_every_alert_is_unit_tested():
    tests = yaml.safe_load((PROM / "tests" / "flowpolicy.rules.test.yml").read_text())["tests"]
    fired = {a["alertname"] for t in tests for a in t.get("alert_rule_test", []) if a["exp_alerts"]}
    alerts = {r["alert"] for r in rules() if "alert" in r}
    assert alerts == fired, f"alerts without a firing unit test: {sorted(alerts - fired)}"


def test_required_alerts_present():
    by_name = {r["alert"]: r for r in rules() if "alert" in r}
    latency = by_name["FlowPolicyActLatencyAboveControlPeriod"]
    # p99 above one 30 Hz control period for 5 minutes.
    assert "0.033" in latency["expr"] and "p99" in latency["expr"] and latency["for"] == "5m"
    assert "request_errors:ratio" in by_name["FlowPolicyErrorRatioHigh"]["expr"]
    assert "queue_utilization" in by_name["FlowPolicyQueueSaturated"]["expr"]
    assert 'up{job="fp-serve"}' in by_name["FlowPolicyNoTargetsUp"]["expr"]
    for rule in by_name.values():
        assert rule["labels"]["severity"] in {"warning", "critical"}
        assert rule["annotations"]["summary"] and rule["annotations"]["description"]


def test_recording_rules_follow_naming_convention():
    # level:metric:operations (https://prometheus.io/docs/practices/rules/)
    for r in rules():
        if "record" in r:
            level, metric, ops = r["record"].split(":")
            assert level and metric.startswith("flowpolicy_") and ops, r["record"]


def test_prometheusrule_is_in_sync_with_rules_file():
    result = subprocess.run([sys.executable, str(PROM / "sync_prometheusrule.py"), "--check"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    manifest = yaml.safe_load((DEPLOY / "k8s/components/monitoring/prometheusrule.yaml").read_text())
    assert manifest["kind"] == "PrometheusRule"
    assert manifest["spec"]["groups"] == yaml.safe_load(RULES_FILE.read_text())["groups"]
