"""A Node.js client (@grpc/grpc-js + @grpc/proto-loader) lists models and runs an Act stream,
and its results equal the Python client's for the same observations and noise seeds."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from flowpolicy.client import PolicyClient
from tests.server.serving_helpers import load_model, start_server

NODE_DIR = Path(__file__).resolve().parents[2] / "clients" / "node"


@pytest.fixture(scope="module")
def node_client() -> list[str]:
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node/npm are not installed: the Node.js client cannot run here")
    if not (NODE_DIR / "node_modules" / "@grpc" / "grpc-js").is_dir():
        cmd = [npm, "ci" if (NODE_DIR / "package-lock.json").exists() else "install", "--no-audit", "--no-fund"]
        out = subprocess.run(cmd, cwd=NODE_DIR, capture_output=True, text=True, timeout=600)
        assert out.returncode == 0, f"{' '.join(cmd)} failed:\n{out.stderr[-2000:]}"
    return [node, str(NODE_DIR / "act_client.js")]


def test_node_client_lists_models_and_acts_like_the_python_client(node_client, tiny_checkpoint):
    srv = start_server([load_model(tiny_checkpoint)])
    try:
        out = subprocess.run([*node_client, "--server", srv.address, "--steps", "4", "--seed", "7",
                              "--with-bad-request"], capture_output=True, text=True, timeout=120)
        assert out.returncode == 0, out.stderr
        report = json.loads(out.stdout)
        assert report["models"] == ["door-open"]
        assert report["info"]["n_points"] == 64 and report["info"]["executed_steps"] == 3
        ids = [r["request_id"] for r in report["responses"]]
        assert ids == ["node-7-0", "node-bad", "node-7-1", "node-7-2", "node-7-3"]
        bad = report["responses"][1]
        assert bad["code"] == 3 and "observation.points.shape: expected (64, 3)" in bad["message"]
        good = [r for r in report["responses"] if r["request_id"] != "node-bad"]
        assert all(r["code"] == 0 and r["actions"]["shape"] == [3, 4] for r in good)
        assert good[0]["history_reset"] and not any(r["history_reset"] for r in good[1:])
        # Replay the same stream from Python: the same history and seeds give the same chunks.
        with PolicyClient(srv.address) as c:
            s = c.session()
            for step, resp in zip(report["steps"], good):
                pts = np.asarray(step["points"], np.float32).reshape(64, 3)
                ap = np.asarray(step["agent_pos"], np.float32)
                mine = s.act(pts, ap, noise_seed=step["noise_seed"])
                np.testing.assert_allclose(np.asarray(resp["actions"]["rows"], np.float32), mine, rtol=1e-6, atol=1e-7)
    finally:
        srv.stop(grace=1)


def test_node_client_reports_a_dead_server_in_one_line(node_client):
    import socket
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    out = subprocess.run([*node_client, "--server", f"127.0.0.1:{port}"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert out.stderr.startswith("flowpolicy-act: error:") and len(out.stderr.strip().splitlines()) == 1
