"""A real fp-serve for the deploy tests: start it on ports 0, wait on its ready file, send Act
traffic through flowpolicy.client and keep count of what was sent."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from tests.deploy.deploy_support import REPO


@dataclass
class Served:
    """A running fp-serve and what was sent to it."""
    port: int
    metrics_port: int
    model: str
    ok: int = 0  # requests answered OK
    bad: int = 0  # requests answered INVALID_ARGUMENT
    client_latencies_s: list[float] = field(default_factory=list)

    @property
    def address(self) -> str:
        return f"127.0.0.1:{self.port}"


def start_fp_serve(ckpt: Path, tmp: Path, *extra: str) -> tuple[subprocess.Popen, dict]:
    """Start fp-serve on ports 0 and wait (bounded) for its ready file."""
    ready = tmp / "ready.json"
    log = open(tmp / "fp-serve.log", "w")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "flowpolicy.server.cli", "--ckpt", str(ckpt), "--port", "0",
         "--metrics-port", "0", "--ready-file", str(ready), *extra],
        cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=env)
    log.close()  # the child holds its own descriptor
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        if ready.exists() and ready.stat().st_size:
            try:
                return proc, json.loads(ready.read_text())
            except json.JSONDecodeError:
                pass  # being written
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    stop(proc)
    pytest.fail(f"fp-serve did not become ready:\n{(tmp / 'fp-serve.log').read_text()[-3000:]}")


def stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def send_traffic(served: Served, n_ok: int, n_bad: int) -> None:
    """n_ok good Act requests (latency measured) and n_bad wrong-shape ones, on one session."""
    from flowpolicy.client import PolicyClient, PolicyError

    rng = np.random.default_rng(0)
    client = PolicyClient(served.address, timeout_s=10.0)
    try:
        info = client.model_info(served.model)
        session = client.session(served.model)
        for _ in range(n_ok):
            points = rng.standard_normal((info.n_points, 3)).astype(np.float32)
            agent_pos = rng.standard_normal(info.state_dim).astype(np.float32)
            t0 = time.perf_counter()
            actions = session.act(points, agent_pos)
            served.client_latencies_s.append(time.perf_counter() - t0)
            assert actions.shape == (info.executed_steps, info.action_dim)
            served.ok += 1
        for _ in range(n_bad):
            wrong = np.zeros((info.n_points + 1, 3), np.float32)  # one point too many
            with pytest.raises(PolicyError) as err:
                session.act(wrong, np.zeros(info.state_dim, np.float32))
            assert getattr(err.value.code, "name", err.value.code) == "INVALID_ARGUMENT", err.value
            served.bad += 1
        session.close()
    finally:
        client.close()
