"""fp-train --rollout-episodes: simulator evaluations of the policy being trained (the top-5 protocol)."""

import json

import pytest
import torch

from flowpolicy.policy import train_cli
from flowpolicy.policy.checkpoint import load_checkpoint
from flowpolicy.policy.config import PolicySpec
from flowpolicy.sim_worker.local_policy import LocalPolicy
from flowpolicy.sim_worker.runner import run_episodes
from flowpolicy.sim_worker.train_rollouts import ROLLOUT_LAYOUTS, rollout_hook, top_k_mean
from tests.helpers import make_toy_dataset


def test_fp_train_offers_exactly_the_rollout_layout_streams():
    action = next(a for a in train_cli.build_parser()._actions if a.dest == "rollout_layouts")
    assert tuple(action.choices) == ROLLOUT_LAYOUTS and action.default in ROLLOUT_LAYOUTS


def test_top_k_mean_takes_the_best_k_recorded_rates():
    hist = [{"step": i, "success": s} for i, s in enumerate([0.1, 0.9, 0.5, 0.7, 0.3, 0.8, 0.2])]
    assert top_k_mean(hist) == pytest.approx((0.9 + 0.8 + 0.7 + 0.5 + 0.3) / 5)
    assert top_k_mean(hist[:2]) == pytest.approx(0.5)           # fewer than k: the mean of those there are
    assert top_k_mean([{"step": 1, "val_mse": 0.1}]) is None      # no rollouts recorded


def test_the_hook_runs_the_same_episodes_as_fp_eval(tiny_checkpoint):
    ck = load_checkpoint(tiny_checkpoint)
    hook = rollout_hook("door-open", ck.obs_meta, ck.spec, episodes=2, seed=1, max_steps=12)
    got = hook(7, ck.policy)
    ref = run_episodes("door-open", LocalPolicy(tiny_checkpoint), seeds=[1], episodes=2, max_steps=12)
    assert got == {"success": ref["success_rate"]}
    assert ref["n_episodes"] == 2 and ref["latency_ms"]["n"] == 2 * 4     # 12 steps, 3 actions per call


def test_validation_rollouts_run_the_validation_stream(tiny_checkpoint, monkeypatch):
    import flowpolicy.sim_worker.runner as runner
    calls = []
    real = runner.run_episodes
    monkeypatch.setattr(runner, "run_episodes", lambda *a, **k: calls.append(k) or real(*a, **k))
    ck = load_checkpoint(tiny_checkpoint)
    got = rollout_hook("door-open", ck.obs_meta, ck.spec, episodes=1, max_steps=6, layouts="validation")(3, ck.policy)
    ref = run_episodes("door-open", LocalPolicy(tiny_checkpoint), seeds=[0], episodes=1, max_steps=6,
                       purpose="validation")
    assert calls[0]["purpose"] == "validation" and got == {"success": ref["success_rate"]}
    with pytest.raises(ValueError, match="rollout layouts"):
        rollout_hook("door-open", ck.obs_meta, ck.spec, episodes=1, layouts="demo")


def test_the_hook_refuses_a_policy_that_does_not_fit_the_task(tiny_checkpoint):
    ck = load_checkpoint(tiny_checkpoint)
    with pytest.raises(ValueError, match="state_dim"):
        rollout_hook("door-open", ck.obs_meta, PolicySpec(n_points=64, state_dim=7, action_dim=4), episodes=1)
    with pytest.raises(ValueError, match="episodes"):
        rollout_hook("door-open", ck.obs_meta, ck.spec, episodes=0)


def test_fp_train_records_rollout_success_and_keeps_it_out_of_the_training_time(tmp_path, monkeypatch):
    data = make_toy_dataset(tmp_path / "toy.zarr", episodes=3, length=20, n_points=32, task="door-open")
    out = tmp_path / "m.pt"
    # A fake clock: every reading advances 1 ms, and a rollout takes 1000 s of it.
    import flowpolicy.sim_worker.train_rollouts as tr
    import flowpolicy.policy.train as train_mod
    clock = {"now": 0.0}

    def perf_counter():
        clock["now"] += 1e-3
        return clock["now"]

    real_hook = tr.rollout_hook

    def slow_hook(*a, **k):
        hook = real_hook(*a, **k)

        def timed(step, policy):
            clock["now"] += 1000.0
            return hook(step, policy)
        return timed

    monkeypatch.setattr(train_mod.time, "perf_counter", perf_counter)
    monkeypatch.setattr(tr, "rollout_hook", slow_hook)
    rc = train_cli.main(["--data", str(data), "--out", str(out), "--preset", "tiny", "--steps", "4",
                         "--batch-size", "8", "--eval-every", "2", "--rollout-episodes", "1", "--no-progress"])
    assert rc == 0
    st = torch.load(out.with_name(out.name + ".state"), weights_only=True)
    hist = json.loads(st["history"])
    assert [r["step"] for r in hist] == [2, 4]
    assert all(r["success"] in (0.0, 1.0) for r in hist)          # one real episode each
    assert load_checkpoint(out).provenance["train_seconds"] < 1000


def test_fp_train_refuses_rollouts_of_an_unknown_task_before_training(tmp_path, capsys):
    data = make_toy_dataset(tmp_path / "toy.zarr", episodes=2, length=10, n_points=32, task="no-such-task")
    out = tmp_path / "m.pt"
    with pytest.raises(SystemExit) as e:
        train_cli.main(["--data", str(data), "--out", str(out), "--preset", "tiny", "--steps", "2",
                        "--rollout-episodes", "1", "--no-progress"])
    assert e.value.code != 0
    err = capsys.readouterr().err.strip()
    assert err.startswith("fp-train: ") and "no-such-task" in err and len(err.splitlines()) == 1
    assert not out.exists()
