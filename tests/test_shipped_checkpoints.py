"""Every checkpoint shipped in checkpoints/: it loads, its spec fits the observation pipeline of its task,
its provenance matches the committed result JSON, and one episode runs through a real fp-serve on port 0."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SHIPPED = sorted((REPO / "checkpoints").glob("*.pt"))


def test_some_checkpoint_is_shipped():
    assert SHIPPED, "checkpoints/ holds no .pt file"


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_loads_small_and_with_provenance(path):
    from flowpolicy.policy.checkpoint import load_checkpoint, read_header
    assert path.stat().st_size <= 20 * 2**20
    header, tensors = read_header(path)
    assert all(k.startswith("ema/") for k in tensors)          # inference weights only
    ck = load_checkpoint(path)
    prov = ck.provenance
    for key in ("data_hash", "steps", "steps_done", "train_seconds", "seed", "source_sha256", "commands", "run"):
        assert key in prov, key
    assert prov["steps_done"] == prov["steps"]
    task, method, seed = prov["run"].split("/")
    rec = json.loads((REPO / "docs" / "results" / f"{task}__{method}__{seed}.json").read_text())
    assert rec["checkpoint"]["sha256"] == prov["source_sha256"] and rec["commands"] == prov["commands"]
    assert ck.task == task and ck.method == method


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_spec_fits_the_observation_pipeline(path):
    import torch

    from flowpolicy.policy.checkpoint import load_checkpoint
    from flowpolicy.sim_worker.model_fit import pipeline_for_model, require_fit
    from flowpolicy.v1.spec import ModelSpec
    from flowpolicy.sim_worker.envs import make_env
    from flowpolicy.sim_worker.observation import ObservationPipeline
    from flowpolicy.sim_worker.seeding import layout_seed
    from flowpolicy.sim_worker.tasks import resolve_task

    ck = load_checkpoint(path)
    s = ck.spec
    task = resolve_task(ck.task)
    model = ModelSpec.from_policy(s, name=ck.name, task=ck.task, obs_meta=ck.obs_meta)
    cfg = pipeline_for_model(task, model)
    env = make_env(task)
    try:
        assert require_fit(cfg, task, env.state_dim, env.action_dim, model) == []
        pipe = ObservationPipeline(env, cfg)
        try:
            env.reset(layout_seed(0, 0, "eval"))
            obs = pipe.observe()
        finally:
            pipe.close()
    finally:
        env.close()
    assert obs.points.shape == (s.n_points, 3) and obs.agent_pos.shape == (s.state_dim,)
    To = s.n_obs_steps
    with torch.inference_mode():
        actions = ck.policy.predict_action(torch.from_numpy(np.stack([obs.points] * To))[None],
                                           torch.from_numpy(np.stack([obs.agent_pos] * To))[None])
    assert actions.shape == (1, s.executed_steps, s.action_dim) and torch.isfinite(actions).all()


def _start_server(ckpt: Path, tmp: Path) -> tuple[subprocess.Popen, int]:
    ready = tmp / "ready.json"
    log = open(tmp / "fp-serve.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "flowpolicy.server.cli", "--ckpt", str(ckpt), "--port", "0",
                             "--metrics-port", "-1", "--ready-file", str(ready), "--log-level", "WARNING"],
                            stdout=log, stderr=subprocess.STDOUT, env=dict(os.environ, OMP_NUM_THREADS="1"))
    log.close()
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        if ready.exists() and ready.stat().st_size:
            try:
                return proc, json.loads(ready.read_text())["port"]
            except json.JSONDecodeError:
                pass                                              # being renamed into place
        time.sleep(0.05)
    proc.kill()
    proc.wait()
    pytest.fail(f"fp-serve did not become ready: {(tmp / 'fp-serve.log').read_text()[-2000:]}")


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_one_episode_through_a_real_server(path, tmp_path):
    from flowpolicy.policy.checkpoint import load_checkpoint
    task = load_checkpoint(path).task
    proc, port = _start_server(path, tmp_path)
    try:
        out = tmp_path / "summary.json"
        r = subprocess.run([sys.executable, "-m", "flowpolicy.sim_worker.cli", "--task", task, "--server",
                            f"127.0.0.1:{port}", "--episodes", "1", "--json", str(out)],
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=60)
    assert rc == 0
    s = json.loads(out.read_text())
    (ep,) = s["episodes"]
    assert ep["policy_calls"] >= 1 and ep["length"] >= 1
    assert ep["success"] == (ep["first_success_step"] is not None)
    assert s["policy"]["kind"] == "remote" and s["latency_ms"]["n"] == ep["policy_calls"]
