"""Helpers for the serving tests: real servers on 127.0.0.1 port 0 over tiny checkpoints."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import grpc
import numpy as np
from grpc_health.v1 import health_pb2, health_pb2_grpc

from flowpolicy.server.app import BackgroundServer, ServeOptions
from flowpolicy.server.engine import BatchingOptions
from flowpolicy.server.models import ServedModel


def load_model(path, name: str | None = None, max_batch_size: int = 32) -> ServedModel:
    return ServedModel.load(path, name=name, device="cpu", max_batch_size=max_batch_size)


class GatedModel(ServedModel):
    """A real tiny model whose forward passes wait for `gate` (to hold requests in flight)."""

    def __init__(self, base: ServedModel):  # noqa: super().__init__ would load the weights a second time
        self.__dict__.update(base.__dict__)
        self.gate = threading.Event()
        self.entered = threading.Event()

    def run_batch(self, payloads):
        self.entered.set()
        if not self.gate.wait(30):
            raise TimeoutError("test gate never opened")
        return super().run_batch(payloads)


def start_server(models, *, max_batch_size=32, max_delay_ms=2.0, max_queue=256, grace=5.0, loader=None,
                 loaded_from_dir=None, **kw) -> BackgroundServer:
    models = models if isinstance(models, dict) else {m.name: m for m in models}
    opts = ServeOptions(port=0, metrics_port=0, grace=grace,
                        batching=BatchingOptions(max_batch_size, max_delay_ms / 1e3, max_queue), **kw)
    return BackgroundServer(models, opts, loader=loader, loaded_from_dir=loaded_from_dir).start()


def random_obs(rng: np.random.Generator, n_points: int = 64, state_dim: int = 9):
    return (rng.uniform(-1, 1, (n_points, 3)).astype(np.float32),
            rng.uniform(0, 1, (state_dim,)).astype(np.float32))


def health_status(address: str, service: str = "", credentials: grpc.ChannelCredentials | None = None) -> str:
    ch = grpc.secure_channel(address, credentials) if credentials else grpc.insecure_channel(address)
    with ch:
        resp = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=service), timeout=5)
    return health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)


def scrape(metrics_port: int) -> str:
    with urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5) as r:
        return r.read().decode()


def metric_value(text: str, name: str, **labels) -> float | None:
    """The value of one sample in Prometheus text, matching all given labels."""
    for line in text.splitlines():
        if not line.startswith(name + "{") and not line.startswith(name + " "):
            continue
        head, _, value = line.rpartition(" ")
        if all(f'{k}="{v}"' in head for k, v in labels.items()):
            return float(value)
    return None


def wait_until(predicate, timeout: float = 10.0, what: str = "condition"):
    """Poll `predicate` until truthy (returns its value) or fail after `timeout` seconds."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout}s waiting for {what}")
        time.sleep(0.02)


def fp_serve(args: list[str], **popen) -> subprocess.Popen:
    """fp-serve in a child process (same interpreter), stderr/stdout captured."""
    return subprocess.Popen([sys.executable, "-m", "flowpolicy.server.cli", *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)


def wait_ready_file(path: Path, proc: subprocess.Popen, timeout: float = 60.0) -> dict:
    def ready():
        if proc.poll() is not None:
            raise AssertionError(f"fp-serve exited {proc.returncode}: {proc.stderr.read()}")
        return path.exists() and json.loads(path.read_text())
    return wait_until(ready, timeout, "fp-serve ready file")


def make_certs(d: Path) -> dict[str, Path]:
    """A CA, a server certificate for 127.0.0.1/localhost and a client certificate (openssl)."""
    def run(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=d)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=test-ca",
        "-keyout", "ca.key", "-out", "ca.pem")
    for who, ext in (("server", "subjectAltName=IP:127.0.0.1,DNS:localhost"), ("client", "extendedKeyUsage=clientAuth")):
        run("req", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN={who}", "-keyout", f"{who}.key", "-out", f"{who}.csr")
        (d / f"{who}.ext").write_text(ext + "\n")
        run("x509", "-req", "-in", f"{who}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-days", "2",
            "-extfile", f"{who}.ext", "-out", f"{who}.pem")
    # A second, unrelated CA: certificates it signs must be refused.
    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", "/CN=other-ca",
        "-keyout", "other.key", "-out", "other.pem")
    return {k: d / f"{k}.pem" for k in ("ca", "server", "client", "other")} | {
        "server_key": d / "server.key", "client_key": d / "client.key", "other_key": d / "other.key"}
