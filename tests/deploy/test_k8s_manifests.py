"""deploy/k8s offline: `kubectl kustomize` builds every variant, the output validates against the
Kubernetes schemas (kubernetes-validate, strict, one fixed version), the Prometheus Operator objects
have the structure the operator reads, and the objects agree with each other and with fp-serve."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import kubernetes_validate
import pytest
import yaml

from tests.deploy.deploy_support import DEPLOY, K8S_VERSION, contract_flags, flags_in

K8S = DEPLOY / "k8s"
VARIANTS = ["", "overlays/gpu", "sim-eval"]
COMPONENTS = ["gpu", "monitoring", "models-pvc"]
OPERATOR_KINDS = {"PodMonitor", "PrometheusRule"}

# kubectl ships with this project's machine image (no Debian package provides it).
pytestmark = pytest.mark.skipif(shutil.which("kubectl") is None, reason="kubectl is not installed")


def kustomize(path: Path) -> list[dict]:
    result = subprocess.run(["kubectl", "kustomize", str(path)], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, f"kubectl kustomize {path} failed:\n{result.stderr}"
    return [d for d in yaml.safe_load_all(result.stdout) if d]


@pytest.fixture(scope="module")
def everything(tmp_path_factory) -> list[dict]:
    """The base with every component, built from an overlay outside the repo (relative paths only)."""
    overlay = tmp_path_factory.mktemp("overlay")
    rel = lambda p: os.path.relpath(p, overlay)  # noqa: E731
    (overlay / "kustomization.yaml").write_text(yaml.safe_dump({
        "apiVersion": "kustomize.config.k8s.io/v1beta1", "kind": "Kustomization",
        "resources": [rel(K8S / "base")], "components": [rel(K8S / "components" / c) for c in COMPONENTS],
        "images": [{"name": "flowpolicy-serving", "newName": "registry.example.com/flowpolicy-serving"}]}))
    return kustomize(overlay)


def by_kind(docs: list[dict]) -> dict[str, dict]:
    return {d["kind"]: d for d in docs}


def container(doc: dict) -> dict:
    (c,) = doc["spec"]["template"]["spec"]["containers"]
    return c


def arg(args: list[str], flag: str) -> str:
    return args[args.index(flag) + 1]


@pytest.mark.parametrize("variant", VARIANTS)
def test_builds_and_validates(variant):
    docs = kustomize(K8S / variant)
    assert docs
    for doc in docs:
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)


def test_all_components_together_validate(everything):
    kinds = sorted(d["kind"] for d in everything)
    assert kinds == sorted(["Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget",
                            "PersistentVolumeClaim", "PodMonitor", "PrometheusRule"])
    for doc in everything:
        if doc["kind"] not in OPERATOR_KINDS:  # CRDs: no offline schema, checked below
            kubernetes_validate.validate(doc, K8S_VERSION, strict=True)
    image = container(by_kind(everything)["Deployment"])["image"]
    assert image == "registry.example.com/flowpolicy-serving:cuda"


def test_the_models_volume_is_the_directory_fp_serve_watches(everything):
    c = container(by_kind(everything)["Deployment"])
    assert arg(c["args"], "--models-dir") == "/models" and "--ckpt" not in c["args"]
    (mount,) = [m for m in c["volumeMounts"] if m["name"] == "models"]
    assert mount["mountPath"] == "/models" and mount["readOnly"]


def test_schema_validation_rejects_a_typo():
    doc = by_kind(kustomize(K8S))["Deployment"]
    container(doc)["readinessProbe"]["grpc"]["prot"] = container(doc)["readinessProbe"]["grpc"].pop("port")
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)


def test_deployment_probes_ports_and_args_agree():
    docs = by_kind(kustomize(K8S))
    dep, svc = docs["Deployment"], docs["Service"]
    c = container(dep)
    assert c["command"] == ["fp-serve"]
    args = c["args"]
    assert set(flags_in(args)) <= contract_flags()
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    zenoh_port = int(arg(args, "--zenoh-listen").rsplit(":", 1)[1])  # tcp/0.0.0.0:7447
    assert ports == {"grpc": int(arg(args, "--port")), "metrics": int(arg(args, "--metrics-port")), "zenoh": zenoh_port}
    assert arg(args, "--host") == "0.0.0.0"
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert c[probe]["grpc"]["port"] == ports["grpc"], probe  # the grpc.health.v1 service
    # Kubernetes expands $(FP_DEVICE) from the container env; the GPU component changes only that.
    env = {e["name"]: e for e in c["env"]}
    assert arg(args, "--device") == "$(FP_DEVICE)" and env["FP_DEVICE"]["value"] == "cpu"
    assert env["OMP_NUM_THREADS"]["valueFrom"]["resourceFieldRef"]["resource"] == "limits.cpu"
    # Headless, every port of the pods, same selector as the pods' labels.
    assert svc["spec"]["clusterIP"] == "None"
    assert {p["name"]: p["port"] for p in svc["spec"]["ports"]} == ports
    labels = dep["spec"]["template"]["metadata"]["labels"]
    assert svc["spec"]["selector"].items() <= labels.items()
    assert dep["spec"]["selector"]["matchLabels"].items() <= labels.items()


def test_termination_grace_covers_prestop_and_drain():
    dep = by_kind(kustomize(K8S))["Deployment"]
    c = container(dep)
    grace = float(arg(c["args"], "--grace"))
    (pause,) = [float(w) for w in c["lifecycle"]["preStop"]["exec"]["command"][1:]]
    assert c["lifecycle"]["preStop"]["exec"]["command"][0] == "sleep"
    total = dep["spec"]["template"]["spec"]["terminationGracePeriodSeconds"]
    # The kubelet's budget runs from the start of preStop: pause + drain, and a margin for exit.
    assert pause + grace < total <= pause + grace + 15


def test_resources_and_security():
    base = container(by_kind(kustomize(K8S))["Deployment"])
    assert base["resources"]["requests"] == base["resources"]["limits"]  # Guaranteed QoS
    assert "nvidia.com/gpu" not in base["resources"]["limits"]
    sec = base["securityContext"]
    assert sec["readOnlyRootFilesystem"] and not sec["allowPrivilegeEscalation"]
    assert {"name": "tmp", "mountPath": "/tmp"} in base["volumeMounts"]
    pod = by_kind(kustomize(K8S))["Deployment"]["spec"]["template"]["spec"]["securityContext"]
    assert pod["runAsNonRoot"] and pod["runAsUser"] == 10001  # the Dockerfile's USER


def test_gpu_variant():
    dep = by_kind(kustomize(K8S / "overlays/gpu"))["Deployment"]
    c = container(dep)
    assert c["image"].endswith(":cuda")
    assert {e["name"]: e.get("value") for e in c["env"]}["FP_DEVICE"] == "cuda"
    assert c["resources"]["limits"]["nvidia.com/gpu"] == c["resources"]["requests"]["nvidia.com/gpu"] == 1
    assert any(t["key"] == "nvidia.com/gpu" for t in dep["spec"]["template"]["spec"]["tolerations"])


def test_hpa_and_pdb_target_the_deployment():
    docs = by_kind(kustomize(K8S))
    dep, hpa, pdb = docs["Deployment"], docs["HorizontalPodAutoscaler"], docs["PodDisruptionBudget"]
    ref = hpa["spec"]["scaleTargetRef"]
    assert (ref["kind"], ref["name"]) == ("Deployment", dep["metadata"]["name"])
    assert hpa["spec"]["minReplicas"] >= 2 and hpa["spec"]["maxReplicas"] > hpa["spec"]["minReplicas"]
    # One pod may go at a time, and the HPA never scales below what the budget can spare.
    assert pdb["spec"]["maxUnavailable"] < hpa["spec"]["minReplicas"]
    assert pdb["spec"]["selector"]["matchLabels"].items() <= dep["spec"]["template"]["metadata"]["labels"].items()


def test_indexed_job_gives_each_index_its_own_seeds():
    docs = kustomize(K8S / "sim-eval")
    (job,) = docs
    spec = job["spec"]
    assert spec["completionMode"] == "Indexed" and spec["completions"] >= spec["parallelism"] >= 1
    tmpl = spec["template"]["spec"]
    assert tmpl["restartPolicy"] == "Never"
    c = container(job)
    script = " ".join(c["command"][2:] + c["args"]) if c["command"][:2] == ["/bin/sh", "-c"] else ""
    assert re.search(r'--seed "\$\(\(SEED_BASE \+ JOB_COMPLETION_INDEX\)\)"', script)
    # The shell sees what the index would give: distinct seeds for distinct indices.
    env = {e["name"]: e.get("value") for e in c["env"]}
    seeds = set()
    for index in range(spec["completions"]):
        out = subprocess.run(["/bin/sh", "-c", 'echo "$((SEED_BASE + JOB_COMPLETION_INDEX))"'], text=True,
                             capture_output=True, env={"SEED_BASE": env["SEED_BASE"],
                                                       "JOB_COMPLETION_INDEX": str(index)}, check=True)
        seeds.add(int(out.stdout))
    assert len(seeds) == spec["completions"]
    server = env["FP_SERVER"]
    assert server.startswith("dns:///fp-serve.$(POD_NAMESPACE).svc") and server.endswith(":50051")


def test_job_target_form_reaches_a_server(fp_serve):
    """The `dns:///host:port` target the Job passes to sim_worker works with the project's client."""
    from flowpolicy.client import PolicyClient

    _, ready = fp_serve
    with PolicyClient(f"dns:///127.0.0.1:{ready['port']}", timeout_s=10.0) as client:
        assert client.list_models()


def test_podmonitor_structure(everything):
    docs = by_kind(everything)
    pm, dep = docs["PodMonitor"], docs["Deployment"]
    assert pm["apiVersion"] == "monitoring.coreos.com/v1"
    labels = dep["spec"]["template"]["metadata"]["labels"]
    assert pm["spec"]["selector"]["matchLabels"].items() <= labels.items()
    # job label "fp-serve", the job the rules and the dashboard select.
    assert labels[pm["spec"]["jobLabel"]] == "fp-serve"
    (endpoint,) = pm["spec"]["podMetricsEndpoints"]
    ports = {p["name"] for p in container(dep)["ports"]}
    assert endpoint["port"] in ports and endpoint["path"] == "/metrics"
    assert set(endpoint) <= {"port", "path", "interval", "scrapeTimeout", "scheme", "honorLabels",
                             "relabelings", "metricRelabelings"}


def test_prometheusrule_structure(everything):
    rule = by_kind(everything)["PrometheusRule"]
    assert rule["apiVersion"] == "monitoring.coreos.com/v1"
    for group in rule["spec"]["groups"]:
        assert set(group) <= {"name", "interval", "rules"} and group["rules"]
        for r in group["rules"]:
            assert ("record" in r) != ("alert" in r) and isinstance(r["expr"], str)
            assert set(r) <= {"record", "alert", "expr", "for", "labels", "annotations"}
