"""Simulator rollouts of the policy being trained (fp-train --rollout-episodes N).

At each of fp-train's evaluation points the EMA policy runs N episodes of the task on the evaluation layout
stream (never the demo layouts) through the same observation pipeline and episode runner as fp-eval, and the
success rate goes into the training history. The paper reports, per training seed, the mean of the top-5 of
these in-training evaluations (`top_k_mean`); a fixed final checkpoint evaluated on fresh episodes is the
honest figure, and the results report shows both, labelled. With layouts="validation" the episodes come from
a stream of their own, a success signal for choosing settings that never sees an evaluation episode.
"""

from __future__ import annotations

from typing import Callable

from flowpolicy.v1.spec import ModelSpec


def top_k_mean(history: list[dict], k: int = 5) -> float | None:
    """Mean of the k best in-training success rates (fewer if fewer were recorded); None if there are none."""
    rates = sorted((r["success"] for r in history if r.get("success") is not None), reverse=True)
    return sum(rates[:k]) / len(rates[:k]) if rates else None


ROLLOUT_LAYOUTS = ("eval", "validation")


def rollout_hook(task_name: str, obs_meta: dict, spec, *, episodes: int, seed: int = 0, noise_seed: int = 0,
                 max_steps: int | None = None, layouts: str = "eval") -> Callable:
    """-> on_eval(step, policy) for `policy.train.train`, returning {"success": rate} of `episodes` episodes
    of env seed `seed` on the `layouts` stream. Checks before training starts that the task and the data's
    pipeline fit `spec` (a PolicySpec), so a mismatch fails at once rather than at the first evaluation point."""
    if episodes < 1:
        raise ValueError(f"rollout episodes must be >= 1, got {episodes}")
    if layouts not in ROLLOUT_LAYOUTS:
        raise ValueError(f"rollout layouts must be one of {', '.join(ROLLOUT_LAYOUTS)}, got {layouts!r}")
    from flowpolicy.sim_worker.model_fit import pipeline_for_model, require_fit
    from flowpolicy.sim_worker.envs import make_env
    from flowpolicy.sim_worker.tasks import resolve_task

    task = resolve_task(task_name)
    model = ModelSpec.from_policy(spec, name="trained policy", task=task.name, obs_meta=obs_meta)
    cfg = pipeline_for_model(task, model)
    env = make_env(task)
    try:
        require_fit(cfg, task, env.state_dim, env.action_dim, model)
    finally:
        env.close()

    def on_eval(step: int, policy) -> dict:
        from flowpolicy.policy.checkpoint import Checkpoint
        from flowpolicy.sim_worker.local_policy import LocalPolicy
        from flowpolicy.sim_worker.runner import run_episodes

        ckpt = Checkpoint(policy=policy, config=policy.config, task=task.name, obs_meta=obs_meta, name=f"step-{step}")
        device = str(next(policy.parameters()).device)
        summary = run_episodes(task, LocalPolicy(ckpt, device=device, noise_seed=noise_seed), seeds=[seed],
                               episodes=episodes, obs=cfg, max_steps=max_steps, layouts=layouts)
        return {"success": summary["success_rate"]}

    return on_eval
