"""fp-serve as a process: startup errors, readiness, and SIGTERM drain with exit 0."""

from __future__ import annotations

import json
import signal

import grpc
import numpy as np
import pytest

from flowpolicy.v1 import policy_pb2 as pb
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


def test_lifecycle_flags_refuse_bad_values_in_one_line(tmp_path, tiny_checkpoint):
    assert "--ckpt PATH" in run_fails(["--port", "0"])
    assert "no such directory" in run_fails(["--models-dir", str(tmp_path / "nope"), "--port", "0"])
    (tmp_path / "t").write_text("shared\n")
    line = run_fails(["--ckpt", tiny_checkpoint, "--auth-token-file", str(tmp_path / "t"),
                      "--admin-token-file", str(tmp_path / "t"), "--port", "0"])
    assert "shares a token" in line



@pytest.mark.parametrize("flag, value", [("--gil-switch-ms", "0"), ("--gil-switch-ms", "x")])
def test_batching_flags_refuse_bad_values(tiny_checkpoint, flag, value):
    p = fp_serve(["--ckpt", tiny_checkpoint, flag, value, "--port", "0"])
    _, err = p.communicate(timeout=60)
    assert p.returncode == 2 and f"argument {flag}" in err.strip().splitlines()[-1] and "Traceback" not in err


def test_a_models_dir_is_served_and_a_bad_file_in_it_is_skipped(tmp_path, tiny_checkpoint):
    models = tmp_path / "models"
    models.mkdir()
    (models / "door-open.pt").write_bytes(open(tiny_checkpoint, "rb").read())
    (models / "broken.pt").write_bytes(b"not a checkpoint")
    ready = tmp_path / "ready.json"
    p = fp_serve(["--models-dir", str(models), "--port", "0", "--metrics-port", "-1", "--ready-file", str(ready)])
    try:
        wait_ready_file(ready, p)
        with grpc.insecure_channel(f"127.0.0.1:{json.loads(ready.read_text())['port']}") as ch:
            listed = pb_grpc.PolicyServiceStub(ch).ListModels(pb.ListModelsRequest(), timeout=10)
        assert [m.name for m in listed.models] == ["door-open"]
    finally:
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=60)
    assert p.returncode == 0 and "refused broken.pt" in err and "following" in out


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
