"""sim_worker against a real fp-serve process on a loopback port."""

import json
import os
import socket
import subprocess
import sys
import time

import pytest

from flowpolicy.sim_worker.cli import main as sim_main
from flowpolicy.sim_worker.seeding import layout_seed


def _exit_code(argv):
    try:
        return sim_main(argv)
    except SystemExit as e:
        return e.code


@pytest.fixture(scope="module")
def server(tiny_checkpoint, tmp_path_factory):
    """fp-serve on port 0; ready once it has written its ready file (models loaded and warmed up)."""
    ready = tmp_path_factory.mktemp("srv") / "ready.json"
    proc = subprocess.Popen([sys.executable, "-m", "flowpolicy.server.cli", "--ckpt", tiny_checkpoint, "--port", "0",
                             "--metrics-port", "-1", "--ready-file", str(ready)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not ready.exists():
        if proc.poll() is not None:
            pytest.fail(f"fp-serve exited: {proc.stderr.read()[-2000:]}")
        if time.monotonic() > deadline:
            proc.kill()
            pytest.fail("fp-serve not ready within 120 s")
        time.sleep(0.05)  # polling for the ready file, not a timed wait
    port = json.loads(ready.read_text())["port"]
    yield f"127.0.0.1:{port}"
    proc.terminate()
    proc.wait(timeout=30)


def test_runs_episodes_and_writes_json(server, tmp_path, capsys):
    out = tmp_path / "sw.json"
    assert _exit_code(["--task", "door-open", "--server", server, "--episodes", "2", "--max-steps", "9",
                       "--json", str(out)]) == 0
    s = json.loads(out.read_text())
    assert {"success_rate", "episodes", "latency_ms", "task", "seeds"} <= set(s)
    assert s["n_episodes"] == 2 and all(e["length"] == 9 for e in s["episodes"])
    assert s["latency_ms"]["n"] == 6 and s["latency_ms"]["p50"] > 0
    assert s["policy"]["kind"] == "remote" and s["policy"]["model"] == "door-open" and s["policy"]["precision"] == "fp32"
    assert s["history"] == "consecutive"  # the frames between calls go to the server as observe_only
    assert s["observation"]["n_points"] == 64 and s["workers"] == 1 and s["steps_per_s"] > 0
    line = capsys.readouterr().out.strip()
    assert line.startswith("door-open: success 0.000 (0/2 episodes, 1 worker(s)); Act latency p50")


def test_workers_share_the_episodes_with_the_same_layouts(server, tmp_path):
    out = tmp_path / "sw2.json"
    assert _exit_code(["--task", "door-open-v3", "--server", server, "--episodes", "3", "--workers", "2",
                       "--max-steps", "6", "--seed", "4", "--json", str(out),
                       "--crop=-0.5,0.5,0.3,1.0,-0.01,0.6"]) == 0     # forwarded to the worker processes
    s = json.loads(out.read_text())
    assert s["workers"] == 2 and len(s["per_worker_steps_per_s"]) == 2
    assert [(e["episode"], e["layout_seed"]) for e in s["episodes"]] == [(i, layout_seed(4, i)) for i in range(3)]
    assert s["latency_ms"]["n"] == 6 and s["steps"] == 18
    assert s["observation"]["crop"] == [-0.5, 0.5, 0.3, 1.0, -0.01, 0.6]


def test_spec_mismatch_is_refused_before_the_first_step(server, capsys):
    assert _exit_code(["--task", "door-open", "--server", server, "--n-points", "128", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("sim_worker: error: model 'door-open' does not fit this pipeline: n_points: pipeline 128, "
                   "model takes 64 (--allow-mismatch to run anyway)")
    assert _exit_code(["--task", "door-open", "--server", server, "--model", "nope", "--episodes", "1"]) == 2
    assert capsys.readouterr().err.strip().startswith("sim_worker: error: NOT_FOUND")


def test_dead_server_is_one_line_and_exit_1(capsys):
    with socket.socket() as sock:           # a port nothing listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    assert _exit_code(["--task", "door-open", "--server", f"127.0.0.1:{port}", "--timeout", "1", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("sim_worker: error: UNAVAILABLE: cannot reach policy server")


def test_console_script_exit_status(tmp_path):
    """The installed entry point behaves the same from a shell."""
    env = dict(os.environ)
    r = subprocess.run([sys.executable, "-m", "flowpolicy.sim_worker.cli", "--task", "nope", "--server", "127.0.0.1:1"],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 2 and r.stderr.strip().startswith("sim_worker: error: unknown task 'nope'")


def _free_port() -> int:
    with socket.socket() as sock:  # zenoh cannot listen on port 0 and report the port: pick a free one
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_runs_episodes_over_zenoh(tiny_checkpoint, tmp_path):
    zport = _free_port()
    ready = tmp_path / "ready.json"
    proc = subprocess.Popen([sys.executable, "-m", "flowpolicy.server.cli", "--ckpt", tiny_checkpoint, "--port", "0",
                             "--metrics-port", "-1", "--zenoh-listen", f"tcp/127.0.0.1:{zport}",
                             "--ready-file", str(ready)], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not ready.exists():
            assert proc.poll() is None, proc.stderr.read()[-2000:]
            assert time.monotonic() < deadline, "fp-serve not ready within 120 s"
            time.sleep(0.05)  # polling for the ready file, not a timed wait
        out = tmp_path / "z.json"
        assert _exit_code(["--task", "door-open", "--server", f"zenoh/tcp/127.0.0.1:{zport}", "--episodes", "1",
                           "--max-steps", "6", "--json", str(out)]) == 0
        s = json.loads(out.read_text())
        assert s["n_episodes"] == 1 and s["episodes"][0]["length"] == 6 and s["latency_ms"]["n"] == 2
    finally:
        proc.terminate()
        proc.wait(timeout=30)
