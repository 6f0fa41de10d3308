"""fp-serve as a process: startup errors, readiness, and SIGTERM drain with exit 0."""

from __future__ import annotations

import signal

import grpc
import numpy as np
import pytest

from flowpolicy.v1 import policy_pb2_grpc as pb_grpc
from tests.server.serving_helpers import fp_serve, health_status, metric_value, scrape, wait_ready_file, wait_until
from tests.server.test_server_act import act_request


def run_fails(args, timeout=60) -> str:
    p = fp_serve(args)
    out, err = p.communicate(timeout=timeout)
    assert p.returncode == 2, (p.returncode, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fp-serve: error: "), err
    assert "Traceback" not in err
    return lines[0]


def test_missing_checkpoint_path_is_one_line_exit_2(tmp_path):
    line = run_fails(["--ckpt", str(tmp_path / "nope.pt"), "--port", "0"])
    assert "no such checkpoint file" in line and "nope.pt" in line


@pytest.mark.parametrize("content, expected", [
    (b"", "empty file"),
    (b"\x80\x04\x95 pickled", "refusing to unpickle"),
    (b"garbage that is not a checkpoint at all", "corrupt or truncated"),
])
def test_bad_checkpoint_file_is_one_line_exit_2(tmp_path, content, expected):
    f = tmp_path / "bad.pt"
    f.write_bytes(content)
    line = run_fails(["--ckpt", str(f), "--port", "0", "--metrics-port", "-1"])
    assert expected in line and "bad.pt" in line


def test_duplicate_model_names_and_bad_token_file(tmp_path, tiny_checkpoint):
    line = run_fails(["--ckpt", tiny_checkpoint, "--ckpt", tiny_checkpoint, "--port", "0"])
    assert "already served" in line
    line = run_fails(["--ckpt", tiny_checkpoint, "--auth-token-file", str(tmp_path / "none"), "--port", "0"])
    assert "no such token file" in line


def test_serves_then_drains_on_sigterm_and_exits_0(tmp_path, tiny_checkpoint):
    ready = tmp_path / "ready.json"
    p = fp_serve(["--ckpt", f"{tiny_checkpoint}=door", "--port", "0", "--metrics-port", "0",
                  "--ready-file", str(ready), "--max-batch-size", "1", "--grace", "20"])
    try:
        info = wait_ready_file(ready, p)
        addr = f"127.0.0.1:{info['port']}"
        assert health_status(addr) == "SERVING"
        assert "flowpolicy_model_info" in scrape(info["metrics_port"])
        rng = np.random.default_rng(0)
        reqs = [act_request(f"r{i}", rng.uniform(-1, 1, (64, 3)), rng.uniform(0, 1, 9), model="door")
                for i in range(2000)]
        with grpc.insecure_channel(addr) as ch:
            call = pb_grpc.PolicyServiceStub(ch).Act(iter(reqs), timeout=60)
            first = next(call)
            # SIGTERM once requests are queued behind this one (a tiny model answers fast: look, don't guess)
            wait_until(lambda: (metric_value(scrape(info["metrics_port"]), "flowpolicy_queue_depth", model="door")
                                or 0) >= 4, what="queued requests")
            p.send_signal(signal.SIGTERM)
            rest, status = [], None
            try:
                for r in call:
                    rest.append(r)
            except grpc.RpcError as e:
                status = e.code()
        answered = [first] + rest
        assert [r.request_id for r in answered] == [f"r{i}" for i in range(len(answered))]  # in order, none lost
        ok = [r for r in answered if r.status.code == 0]
        assert len(ok) > 1, "no in-flight request was answered after SIGTERM"
        assert all(r.status.code in (0, grpc.StatusCode.UNAVAILABLE.value[0]) for r in answered)
        assert status in (None, grpc.StatusCode.UNAVAILABLE)
        assert p.wait(30) == 0
        assert not ready.exists()  # readiness withdrawn
        out = p.stdout.read()
        assert f"serving door on 127.0.0.1:{info['port']}" in out
    finally:
        if p.poll() is None:
            p.kill()
