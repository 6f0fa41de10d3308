"""Whether a model fits this worker's task and observation pipeline, checked before the first step.

A model (its ModelSpec, from a local checkpoint or a server's ModelInfo) states the point count, state and action sizes
it takes, the task it was trained on and the pipeline settings of its training data (obs_meta).
The pipeline follows obs_meta where it is known (camera, image size, crop), takes the model's point
count, and every remaining difference is an error unless explicitly allowed.
"""

from __future__ import annotations

from dataclasses import replace

from flowpolicy.sim_worker.observation import ObsConfig
from flowpolicy.sim_worker.tasks import Task, TaskError, resolve_task
from flowpolicy.v1.spec import ModelSpec


class SpecMismatchError(ValueError):
    """The model does not fit this pipeline / task; str() is one line listing every difference."""


def pipeline_for_model(task: Task, model: ModelSpec, overrides: dict | None = None) -> ObsConfig:
    """Task defaults, then the model's recorded pipeline (same env kind, world frame), then user flags;
    the point count is the model's unless the user forces another (reported by ``check_model``)."""
    cfg = ObsConfig.for_task(task)
    meta = model.obs_meta or {}
    if meta.get("env_kind") == task.kind and meta.get("frame", "world") == "world":
        try:
            cfg = ObsConfig.from_dict({**cfg.to_dict(), **meta})
        except (ValueError, TypeError):
            pass  # unreadable settings: check_model reports the differences
    return replace(cfg, n_points=int(model.n_points)).with_overrides(**(overrides or {}))


def check_model(cfg: ObsConfig, task: Task, state_dim: int, action_dim: int, model: ModelSpec) -> list[str]:
    """Every difference between (pipeline, env) and the model, as short phrases; [] when it fits."""
    problems = []
    if cfg.n_points != model.n_points:
        problems.append(f"n_points: pipeline {cfg.n_points}, model takes {model.n_points}")
    if state_dim != model.state_dim:
        problems.append(f"state_dim: {task.name} gives {state_dim}, model takes {model.state_dim}")
    if action_dim != model.action_dim:
        problems.append(f"action_dim: {task.name} takes {action_dim}, model gives {model.action_dim}")
    if model.task:
        try:
            trained = resolve_task(model.task).name
        except TaskError:
            trained = model.task
        if trained != task.name:
            problems.append(f"task: running {task.name}, model trained on {model.task}")
    problems += cfg.mismatches(model.obs_meta or {})
    return problems


def require_fit(cfg: ObsConfig, task: Task, state_dim: int, action_dim: int, model: ModelSpec,
                allow_mismatch: bool = False) -> list[str]:
    """Raise SpecMismatchError unless the model fits; with allow_mismatch only the sizes are fatal
    (those would fail on the first step anyway) and the rest is returned as warnings."""
    problems = check_model(cfg, task, state_dim, action_dim, model)
    sizes = ("n_points", "state_dim", "action_dim")
    fatal = [p for p in problems if p.split(":")[0] in sizes] if allow_mismatch else problems
    if fatal:
        label = f"model {model.name!r}" if model.name else "model"
        raise SpecMismatchError(f"{label} does not fit this pipeline: " + "; ".join(fatal)
                                + ("" if allow_mismatch else " (--allow-mismatch to run anyway)"))
    return problems
