"""Write the Kubernetes PrometheusRule from the Prometheus rules file, so both stay one set of rules.

    python deploy/prometheus/sync_prometheusrule.py          # rewrite the PrometheusRule
    python deploy/prometheus/sync_prometheusrule.py --check  # exit 1 when it is out of date (CI)

Input:  deploy/prometheus/rules/flowpolicy.rules.yml   (groups: [...], as promtool reads it)
Output: deploy/k8s/components/monitoring/prometheusrule.yaml  (spec.groups = the same groups)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import yaml

DEPLOY = Path(__file__).resolve().parent.parent
RULES = DEPLOY / "prometheus" / "rules" / "flowpolicy.rules.yml"
TARGET = DEPLOY / "k8s" / "components" / "monitoring" / "prometheusrule.yaml"
HEADER = (
    "# Generated from deploy/prometheus/rules/flowpolicy.rules.yml by\n"
    "# `python deploy/prometheus/sync_prometheusrule.py`: edit the rules file, not this one.\n"
)


def render() -> str:
    """The PrometheusRule manifest text for the current rules file."""
    groups = yaml.safe_load(RULES.read_text())["groups"]
    manifest = {
        "apiVersion": "monitoring.coreos.com/v1",
        "kind": "PrometheusRule",
        "metadata": {"name": "fp-serve", "labels": {"app.kubernetes.io/name": "fp-serve"}},
        "spec": {"groups": groups},
    }
    return HEADER + yaml.safe_dump(manifest, sort_keys=False, width=100, allow_unicode=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only check; exit 1 when out of date")
    args = parser.parse_args(argv)
    text = render()
    if args.check:
        current = TARGET.read_text() if TARGET.exists() else ""
        if current != text:
            print(f"{TARGET.relative_to(DEPLOY.parent)} is out of date: run "
                  f"python deploy/prometheus/sync_prometheusrule.py", file=sys.stderr)
            return 1
        return 0
    TARGET.write_text(text)
    print(f"wrote {TARGET.relative_to(DEPLOY.parent)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
