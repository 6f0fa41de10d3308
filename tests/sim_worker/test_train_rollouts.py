"""fp-train --rollout-episodes: simulator evaluations of the policy being trained (the top-5 protocol)."""

import pytest

from flowpolicy.policy.checkpoint import load_checkpoint
from flowpolicy.policy.config import PolicySpec
from flowpolicy.sim_worker.local_policy import LocalPolicy
from flowpolicy.sim_worker.runner import run_episodes
from flowpolicy.sim_worker.train_rollouts import rollout_hook, top_k_mean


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
                       layouts="validation")
    assert calls[0]["layouts"] == "validation" and got == {"success": ref["success_rate"]}
    with pytest.raises(ValueError, match="rollout layouts"):
        rollout_hook("door-open", ck.obs_meta, ck.spec, episodes=1, layouts="demo")


def test_the_hook_refuses_a_policy_that_does_not_fit_the_task(tiny_checkpoint):
    ck = load_checkpoint(tiny_checkpoint)
    with pytest.raises(ValueError, match="state_dim"):
        rollout_hook("door-open", ck.obs_meta, PolicySpec(n_points=64, state_dim=7, action_dim=4), episodes=1)
    with pytest.raises(ValueError, match="episodes"):
        rollout_hook("door-open", ck.obs_meta, ck.spec, episodes=0)
