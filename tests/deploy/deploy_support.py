"""Readers for the files under deploy/ and docs/CONTRACTS.md, shared by the deploy tests.

Plain parsing: a PromQL reader that finds metric names, label matchers and grouping labels, the
dashboard's queries, and the metric table and fp-serve flags of the contracts document. The
Dockerfile and shell readers are in shell_support.py.
"""

from __future__ import annotations

import json
import re
import socket
from dataclasses import dataclass
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
DEPLOY = REPO / "deploy"
CONTRACTS = REPO / "docs" / "CONTRACTS.md"
RULES_FILE = DEPLOY / "prometheus" / "rules" / "flowpolicy.rules.yml"
DASHBOARD_FILE = DEPLOY / "grafana" / "dashboards" / "flowpolicy-serving.json"
K8S_VERSION = "1.32.0"  # the Kubernetes schema version the manifests are validated against


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for programs that cannot bind port 0 and report it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---- contracts ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ContractMetric:
    name: str
    type: str  # "histogram" | "counter" | "gauge"
    labels: frozenset[str]

    def sample_names(self) -> set[str]:
        """Names of the time series this metric exposes (histograms: _bucket, _sum, _count)."""
        if self.type == "histogram":
            return {f"{self.name}_bucket", f"{self.name}_sum", f"{self.name}_count"}
        return {self.name}


def contract_metrics() -> dict[str, ContractMetric]:
    """The metric table of docs/CONTRACTS.md, by metric name."""
    text = CONTRACTS.read_text()
    section = text.split("## Prometheus metrics", 1)[1].split("\n## ", 1)[0]
    metrics = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 3 or not cells[0].startswith("flowpolicy_"):
            continue
        kind = cells[1].split()[0]
        labels = frozenset(x.strip() for x in cells[2].split(",") if x.strip())
        metrics[cells[0]] = ContractMetric(cells[0], kind, labels)
    return metrics


def contract_series() -> dict[str, ContractMetric]:
    """Every series name of the contract table -> its metric."""
    return {s: m for m in contract_metrics().values() for s in m.sample_names()}


def contract_flags() -> set[str]:
    """The fp-serve flags listed in docs/CONTRACTS.md ("## fp-serve flags")."""
    section = CONTRACTS.read_text().split("## fp-serve flags", 1)[1].split("\n## ", 1)[0]
    return set(re.findall(r"`(--[a-z][a-z0-9-]*)", section))


def flags_in(args: list[str]) -> list[str]:
    """The `--flag` tokens of an argument list (values and `--flag=value` forms handled)."""
    return [a.split("=", 1)[0] for a in args if a.startswith("--")]


# ---- PromQL ---------------------------------------------------------------------------------------

_KEYWORDS = {"by", "without", "on", "ignoring", "group_left", "group_right", "bool", "offset",
             "and", "or", "unless", "inf", "nan", "start", "end"}
_STRING = re.compile(r'"(?:[^"\\]|\\.)*"|\'(?:[^\'\\]|\\.)*\'|`[^`]*`')
_IDENT = re.compile(r"(?<![\w.$])([a-zA-Z_:][a-zA-Z0-9_:]*)")
_SELECTOR = re.compile(r"(?<![\w.$])([a-zA-Z_:][a-zA-Z0-9_:]*)\s*\{([^}]*)\}")
_MATCHER = re.compile(r'\s*([a-zA-Z_][a-zA-Z0-9_]*)\s*(=~|!~|!=|=)\s*("(?:[^"\\]|\\.)*")\s*,?')


def metric_names(expr: str) -> set[str]:
    """Metric names an expression reads: identifiers that are not functions, keywords or labels."""
    s = _STRING.sub('""', expr)
    s = re.sub(r"\{[^}]*\}", " ", s)  # label matchers
    s = re.sub(r"\[[^\]]*\]", " ", s)  # ranges, subqueries
    s = re.sub(r"\b(by|without|on|ignoring|group_left|group_right)\s*\([^)]*\)", " ", s)
    names = set()
    for m in _IDENT.finditer(s):
        name, rest = m.group(1), s[m.end():]
        if name in _KEYWORDS or rest.lstrip().startswith("("):
            continue
        names.add(name)
    return names


def selectors(expr: str) -> list[tuple[str, dict[str, tuple[str, str]]]]:
    """(metric name, {label: (operator, quoted value)}) for each `name{...}` selector."""
    found = []
    for m in _SELECTOR.finditer(expr):
        body, matchers, pos = m.group(2), {}, 0
        while pos < len(body.strip()):
            mm = _MATCHER.match(body, pos)
            if not mm:
                raise ValueError(f"cannot read label matchers {body!r} in {expr!r}")
            matchers[mm.group(1)] = (mm.group(2), mm.group(3))
            pos = mm.end()
        found.append((m.group(1), matchers))
    return found


def grouping_labels(expr: str) -> set[str]:
    """Labels named in by (...) / without (...) / on (...) clauses."""
    labels = set()
    for m in re.finditer(r"\b(?:by|without|on|ignoring)\s*\(([^)]*)\)", _STRING.sub('""', expr)):
        labels |= {x.strip() for x in m.group(1).split(",") if x.strip()}
    return labels


def rules() -> list[dict]:
    """Every rule (recording and alerting) of the rules file."""
    doc = yaml.safe_load(RULES_FILE.read_text())
    return [r for g in doc["groups"] for r in g["rules"]]


def dashboard() -> dict:
    return json.loads(DASHBOARD_FILE.read_text())


def dashboard_panels() -> list[dict]:
    """All panels, rows' nested panels included."""
    out = []
    for p in dashboard()["panels"]:
        out.append(p)
        out.extend(p.get("panels", []))
    return out


def dashboard_exprs() -> list[str]:
    """PromQL of every panel target and every query variable."""
    exprs = [t["expr"] for p in dashboard_panels() for t in p.get("targets", []) if "expr" in t]
    for v in dashboard()["templating"]["list"]:
        if v["type"] == "query":
            q = v["query"]["query"] if isinstance(v["query"], dict) else v["query"]
            exprs.append(re.fullmatch(r"label_values\((.*),\s*\w+\)", q).group(1)
                         if q.startswith("label_values(") else q)
    return exprs


def grafana_to_promql(expr: str, rate_interval: str = "1m") -> str:
    """Substitute the dashboard's variables the way Grafana does with every value selected."""
    s = expr.replace("$__rate_interval", rate_interval).replace("$__range", "5m")
    return re.sub(r"\$\{?(model|instance|transport)\}?", ".*", s)
