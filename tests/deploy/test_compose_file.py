"""deploy/compose.yaml without a Docker engine: it parses, every file it mounts or builds from
exists, and the services agree with each other (ports, names, paths, grace period)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from tests.deploy.deploy_support import DEPLOY, contract_flags, flags_in
from tests.deploy.shell_support import exec_form, parse_dockerfile

pytestmark = pytest.mark.unit

COMPOSE = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
SERVICES = COMPOSE["services"]
_DEFAULT = re.compile(r"\$\{([A-Z_]+):-([^}]*)\}")


def expand(value: str) -> str:
    """Compose's ${VAR:-default} with nothing set in the environment."""
    return _DEFAULT.sub(lambda m: m.group(2), value)


def _bind_mounts(service: dict) -> list[tuple[str, str]]:
    mounts = []
    for v in service.get("volumes", []):
        # A ${VAR:-default} source holds a colon of its own.
        cut = v.index("}") + 1 if v.startswith("${") else 0
        source, target = v[:cut] + v[cut:].split(":")[0], v[cut:].split(":")[1]
        if source.startswith((".", "/", "$")):  # named volumes have bare names
            mounts.append((source, target))
    return mounts


def test_services_present():
    assert {"fp-serve", "sim_worker", "prometheus", "grafana"} <= set(SERVICES)
    assert set(COMPOSE.get("volumes", {})) >= {v.split(":")[0] for s in SERVICES.values()
                                              for v in s.get("volumes", []) if not v.startswith((".", "/", "$"))}


def test_every_referenced_file_exists():
    for name, service in SERVICES.items():
        build = service.get("build")
        if build:
            context = (DEPLOY / build["context"]).resolve()
            assert context.is_dir(), f"{name}: build context {context}"
            assert (context / build["dockerfile"]).is_file(), f"{name}: {build['dockerfile']}"
            assert build["target"] in {s.name for s in parse_dockerfile((context / build["dockerfile"]).read_text())}
        for source, _ in _bind_mounts(service):
            if source.startswith("${"):
                continue  # the user's own data (checkpoints), documented in the file header
            assert (DEPLOY / source).exists(), f"{name}: mount source {source} does not exist"


def test_server_and_workers_share_the_built_image():
    server, worker = SERVICES["fp-serve"], SERVICES["sim_worker"]
    assert server["image"] == worker["image"] and server["build"] == worker["build"]
    assert worker["entrypoint"] == ["sim_worker"]
    assert worker["depends_on"]["fp-serve"]["condition"] == "service_healthy"
    assert worker["healthcheck"] == {"disable": True}  # the image's check probes a server
    assert int(expand(str(worker["deploy"]["replicas"]))) >= 1


def _entrypoint() -> list[str]:
    stage = {s.name: s for s in parse_dockerfile((DEPLOY / "Dockerfile").read_text())}["cpu"]
    return exec_form(stage.all("ENTRYPOINT")[-1])


def test_server_command_and_grace():
    server = SERVICES["fp-serve"]
    args = _entrypoint() + [expand(a) for a in server["command"]]
    assert set(flags_in(args)) <= contract_flags()
    grace = float(args[args.index("--grace") + 1])
    stop = server["stop_grace_period"]
    assert stop.endswith("s") and float(stop[:-1]) > grace, "Docker's SIGKILL must come after --grace"
    ckpt = args[args.index("--ckpt") + 1]
    mount_targets = [t for _, t in _bind_mounts(server)]
    assert any(ckpt.startswith(t + "/") for t in mount_targets), f"{ckpt} is on no mounted volume"
    port = args[args.index("--port") + 1]
    assert f"{port}:{port}" in server["ports"]
    if "--zenoh-listen" in args:  # tcp/0.0.0.0:7447 -> published as 7447:7447
        zenoh_port = args[args.index("--zenoh-listen") + 1].rsplit(":", 1)[1]
        assert f"{zenoh_port}:{zenoh_port}" in server["ports"]


def test_worker_command_points_at_the_server():
    args = [expand(a) for a in SERVICES["sim_worker"]["command"]]
    server_port = _entrypoint()[_entrypoint().index("--port") + 1]
    assert args[args.index("--server") + 1] == f"fp-serve:{server_port}"


def test_worker_flags_exist_in_sim_worker_cli():
    result = subprocess.run([sys.executable, "-m", "flowpolicy.sim_worker.cli", "--help"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    known = set(re.findall(r"(--[a-z][a-z0-9-]*)", result.stdout))
    used = set(flags_in([expand(a) for a in SERVICES["sim_worker"]["command"]]))
    assert used <= known, f"sim_worker has no {sorted(used - known)}"


def test_prometheus_scrapes_the_server_metrics_port_and_loads_the_rules():
    prom = SERVICES["prometheus"]
    mounts = dict(_bind_mounts(prom))
    assert mounts["./prometheus/prometheus.yml"] == "/etc/prometheus/prometheus.yml"
    config = yaml.safe_load((DEPLOY / "prometheus/prometheus.yml").read_text())
    # rule_files are relative to the config file: rules/ must be mounted beside it.
    assert config["rule_files"] == ["rules/*.yml"] and mounts["./prometheus/rules"] == "/etc/prometheus/rules"
    job = next(j for j in config["scrape_configs"] if j["job_name"] == "fp-serve")
    sd = job["dns_sd_configs"][0]
    metrics_port = _entrypoint()[_entrypoint().index("--metrics-port") + 1]
    assert sd["names"] == ["fp-serve"] and sd["port"] == int(metrics_port)
    assert "--config.file=/etc/prometheus/prometheus.yml" in prom["command"]


def test_grafana_provisioning_paths_agree():
    mounts = dict(_bind_mounts(SERVICES["grafana"]))
    provider = yaml.safe_load((DEPLOY / "grafana/provisioning/dashboards/flowpolicy.yml").read_text())
    assert mounts["./grafana/dashboards"] == provider["providers"][0]["options"]["path"]
    assert mounts["./grafana/provisioning/datasources"] == "/etc/grafana/provisioning/datasources"
    assert mounts["./grafana/provisioning/dashboards"] == "/etc/grafana/provisioning/dashboards"
    home = SERVICES["grafana"]["environment"]["GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH"]
    inside = Path(home).relative_to(mounts["./grafana/dashboards"])
    assert (DEPLOY / "grafana/dashboards" / inside).is_file()
    ds = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yml").read_text())["datasources"][0]
    assert ds["type"] == "prometheus" and ds["url"] == "http://prometheus:9090"


@pytest.mark.parametrize("text,expected", [("${A:-x}", "x"), ("/m/${B:-door.pt}", "/m/door.pt"), ("plain", "plain")])
def test_expand_defaults(text, expected):
    assert expand(text) == expected
