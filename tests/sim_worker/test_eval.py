"""fp-eval: a checkpoint evaluated in-process through the shared runner and pipeline."""

import json

import numpy as np
import pytest
import torch

from flowpolicy.sim_worker.eval_cli import main as eval_main
from flowpolicy.sim_worker.local_policy import LocalPolicy
from flowpolicy.sim_worker.observation import ObsConfig
from flowpolicy.sim_worker.seeding import layout_seed
from tests.helpers import make_tiny_checkpoint


def _exit_code(argv):
    try:
        return eval_main(argv)
    except SystemExit as e:
        return e.code


def test_local_policy_acts_from_its_history(tiny_checkpoint):
    a, b = LocalPolicy(tiny_checkpoint, noise_seed=5), LocalPolicy(tiny_checkpoint, noise_seed=5)
    rng = np.random.default_rng(0)
    frames = [(rng.uniform(-1, 1, (64, 3)).astype(np.float32), rng.uniform(0, 1, 9).astype(np.float32)) for _ in range(2)]
    a.observe(*frames[0])
    out = a.act(*frames[1])
    assert out.shape == (3, 4) and out.dtype == np.float32
    # the same two frames and noise stream through the core API directly give the same actions
    pts = torch.from_numpy(np.stack([f[0] for f in frames]))[None]
    pos = torch.from_numpy(np.stack([f[1] for f in frames]))[None]
    with torch.inference_mode():
        ref = b.ckpt.policy.predict_action(pts, pos, generator=torch.Generator().manual_seed(5))[0].numpy()
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6)
    a.reset()
    assert len(a.history) == 0


def test_fp_eval_writes_the_summary(tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "eval.json"
    assert _exit_code(["--ckpt", tiny_checkpoint, "--episodes", "1", "--seeds", "0,1", "--max-steps", "9",
                       "--json", str(out), "--no-progress"]) == 0
    s = json.loads(out.read_text())
    assert s["task"] == "door-open" and s["seeds"] == [0, 1] and s["n_episodes"] == 2
    assert [e["layout_seed"] for e in s["episodes"]] == [layout_seed(0, 0), layout_seed(1, 0)]
    assert s["history"] == "consecutive" and s["policy"]["kind"] == "local"
    assert s["latency_ms"]["n"] == 6 and s["observation"]["n_points"] == 64
    assert "door-open: success 0.000 over 2 episodes" in capsys.readouterr().out
    assert _exit_code(["--ckpt", tiny_checkpoint, "--episodes", "1", "--max-steps", "9", "--history", "per-call",
                       "--json", str(out), "--no-progress"]) == 0
    s = json.loads(out.read_text())
    assert s["history"] == "per-call"
    assert s["seeds"] == [0, 1, 2] and s["n_episodes"] == 3      # the default: the results table's env seeds
    for flag, stream in ((["--layouts", "validation"], "validation"), (["--demo-layouts"], "demo")):
        assert _exit_code(["--ckpt", tiny_checkpoint, "--episodes", "1", "--max-steps", "3", *flag,
                           "--json", str(out), "--no-progress"]) == 0
        s = json.loads(out.read_text())
        assert s["layout_stream"] == stream and s["episodes"][0]["layout_seed"] == layout_seed(0, 0, stream)


def test_pipeline_follows_the_checkpoint_and_refuses_mismatches(tmp_path, capsys):
    meta = ObsConfig.for_task("door-open", image_size=84, n_points=64).to_dict()
    ckpt = str(make_tiny_checkpoint(tmp_path / "door84.pt", obs_meta=meta))
    out = tmp_path / "e.json"
    assert _exit_code(["--ckpt", ckpt, "--episodes", "1", "--max-steps", "3", "--json", str(out), "--no-progress"]) == 0
    assert json.loads(out.read_text())["observation"]["image_size"] == 84
    capsys.readouterr()
    assert _exit_code(["--ckpt", ckpt, "--image-size", "128", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fp-eval: error: model 'door84' does not fit this pipeline: image_size: pipeline 128")
    assert "\n" not in err
    assert _exit_code(["--ckpt", ckpt, "--task", "drawer-open", "--episodes", "1"]) == 2
    assert "task: running drawer-open, model trained on door-open" in capsys.readouterr().err
    assert _exit_code(["--ckpt", ckpt, "--task", "drawer-open", "--allow-mismatch", "--episodes", "1",
                       "--max-steps", "3", "--no-progress"]) == 0
    assert "warning: task" in capsys.readouterr().err
    assert _exit_code(["--ckpt", ckpt, "--task", "adroit-door", "--allow-mismatch", "--episodes", "1"]) == 2
    assert "state_dim: adroit-door gives 24, model takes 9" in capsys.readouterr().err


def test_flow_steps_integrate_the_same_field(tiny_checkpoint, tmp_path):
    """--flow-steps N: N Euler steps of the checkpoint's field on the same noise; 1 is the default sampler."""
    rng = np.random.default_rng(2)
    frame = (rng.uniform(-1, 1, (64, 3)).astype(np.float32), rng.uniform(0, 1, 9).astype(np.float32))
    one, also_one, three = (LocalPolicy(tiny_checkpoint, noise_seed=4, flow_steps=n) for n in (None, 1, 3))
    a, b, c = one.act(*frame), also_one.act(*frame), three.act(*frame)
    np.testing.assert_array_equal(a, b)
    pts, pos = (torch.from_numpy(x)[None, None].repeat(1, 2, *([1] * x.ndim)) for x in frame)
    with torch.inference_mode():
        ref = three.ckpt.policy.predict_action(pts, pos, generator=torch.Generator().manual_seed(4), num_steps=3)
    np.testing.assert_allclose(c, ref[0].numpy(), rtol=1e-5, atol=1e-6)
    assert np.abs(a - c).max() > 1e-4
    assert (one.describe()["network_evaluations"], three.describe()["network_evaluations"]) == (1, 3)
    out = tmp_path / "e.json"
    assert _exit_code(["--ckpt", tiny_checkpoint, "--flow-steps", "2", "--episodes", "1", "--seeds", "0",
                       "--max-steps", "3", "--json", str(out), "--no-progress"]) == 0
    assert json.loads(out.read_text())["policy"]["network_evaluations"] == 2


def test_action_steps_execute_the_first_actions_of_the_same_chunk(tiny_checkpoint, tmp_path):
    """--action-steps N: the first N of the checkpoint's executed actions, on the same noise; the episode then
    calls the policy once per N steps."""
    rng = np.random.default_rng(3)
    frame = (rng.uniform(-1, 1, (64, 3)).astype(np.float32), rng.uniform(0, 1, 9).astype(np.float32))
    full, one = LocalPolicy(tiny_checkpoint, noise_seed=6), LocalPolicy(tiny_checkpoint, noise_seed=6, action_steps=1)
    a, b = full.act(*frame), one.act(*frame)
    assert a.shape == (3, 4) and b.shape == (1, 4)
    np.testing.assert_array_equal(b, a[:1])
    assert (one.describe()["executed_steps"], one.describe()["trained_executed_steps"]) == (1, 3)
    out = {n: tmp_path / f"a{n}.json" for n in (1, 3)}
    for n, path in out.items():
        assert _exit_code(["--ckpt", tiny_checkpoint, "--action-steps", str(n), "--episodes", "1", "--seeds", "0",
                           "--max-steps", "6", "--full-episodes", "--json", str(path), "--no-progress"]) == 0
    calls = {n: json.loads(p.read_text())["episodes"][0]["policy_calls"] for n, p in out.items()}
    assert calls == {1: 6, 3: 2}


@pytest.mark.parametrize("argv, message", [
    (["--ckpt", "/nonexistent/model.pt"], "fp-eval: error: /nonexistent/model.pt"),
    (["--flow-steps", "0"], "fp-eval: error: flow steps must be >= 1, got 0"),
    (["--flow-steps", "2", "--backend", "onnx"], "fp-eval: error: backend onnx runs the exported one-step network"),
    (["--action-steps", "0"], "fp-eval: error: action steps must be between 1 and the 3 actions"),
    (["--action-steps", "4"], "fp-eval: error: action steps must be between 1 and the 3 actions"),
    (["--seeds", "x"], "fp-eval: error: bad seed list 'x'"),
    (["--record-failures"], "fp-eval: error: --record-failures needs --record PATH"),
])
def test_fp_eval_errors_are_one_line(tiny_checkpoint, argv, message, capsys):
    if argv[0] != "--ckpt":
        argv = ["--ckpt", tiny_checkpoint] + argv
    assert _exit_code(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(message) and "\n" not in err


@pytest.mark.slow
def test_collect_train_evaluate(tmp_path):
    """fp-collect -> fp-train -> fp-eval: the pipeline settings travel from the dataset through the
    checkpoint's obs_meta back into the evaluation pipeline."""
    from flowpolicy.cli.train import main as train_main
    from flowpolicy.sim_worker.collect_cli import main as collect_main

    data, ckpt, out = tmp_path / "bpw.zarr", tmp_path / "bpw.pt", tmp_path / "e.json"
    assert collect_main(["--task", "button-press-wall", "--episodes", "2", "--max-steps", "80", "--out", str(data),
                         "--no-progress", "--image-size", "84"]) == 0
    train_main(["--data", str(data), "--out", str(ckpt), "--preset", "tiny", "--steps", "3", "--n-points", "256",
                "--val-episodes", "1", "--threads", "1", "--no-progress"])
    assert _exit_code(["--ckpt", str(ckpt), "--episodes", "1", "--max-steps", "6", "--json", str(out),
                       "--no-progress"]) == 0
    obs = json.loads(out.read_text())["observation"]
    assert (obs["image_size"], obs["n_points"], obs["camera"]) == (84, 256, "corner2")


def test_flow_steps_refuse_a_ddim_checkpoint(tmp_path, capsys):
    ckpt = str(make_tiny_checkpoint(tmp_path / "ddim.pt", method="ddim"))
    assert LocalPolicy(ckpt).describe()["network_evaluations"] == 10
    assert _exit_code(["--ckpt", ckpt, "--flow-steps", "2", "--episodes", "1"]) == 2
    assert "flow steps apply to FlowPolicy checkpoints" in capsys.readouterr().err


def test_fp_eval_backends_are_fp_serves():
    from flowpolicy.policy.backends import BACKENDS
    from flowpolicy.sim_worker import eval_cli
    assert eval_cli.BACKENDS == BACKENDS


@pytest.mark.parametrize("backend", ["onnx", "int8"])
def test_local_policy_runs_a_chosen_backend_on_the_same_noise(tiny_checkpoint, backend):
    if backend == "int8":
        pytest.importorskip("openvino")
    eager, other = LocalPolicy(tiny_checkpoint, noise_seed=3), LocalPolicy(tiny_checkpoint, noise_seed=3, backend=backend)
    assert other.describe()["backend"] == backend
    assert other.describe()["precision"] == ("fp32" if backend == "onnx" else "int8")
    rng = np.random.default_rng(1)
    for _ in range(3):
        frame = (rng.uniform(-1, 1, (64, 3)).astype(np.float32), rng.uniform(0, 1, 9).astype(np.float32))
        a, b = eager.act(*frame), other.act(*frame)
        assert b.shape == a.shape and b.dtype == np.float32
        assert np.abs(a - b).max() < (1e-4 if backend == "onnx" else 0.05)
