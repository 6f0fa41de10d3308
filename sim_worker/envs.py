"""The simulator interface the observation pipeline, collection and the runner share.

An environment holds a MuJoCo (model, data) pair that the camera renders, resets to the layout of a
given seed, steps with one action and reports the task's success flag. ``make_env`` builds the right
one for a task name.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from flowpolicy.sim_worker.tasks import Task, resolve_task


@dataclass
class StepResult:
    success: bool                # the task's success flag after this step
    action: np.ndarray           # (Da,) float32: the action actually executed (clipped to the box)
    reward: float


class SimEnv:
    """Base class. Subclasses set ``task``, ``model``, ``data``, ``action_dim``, ``state_dim``."""

    task: Task
    action_dim: int
    state_dim: int
    has_expert: bool = False
    # (x, y, z) state dims of each world-frame position in the state: fp-train --augment-shift moves them with
    # the cloud; none for a state of joint angles (Adroit).
    state_xyz: tuple[tuple[int, int, int], ...] = ()

    def reset(self, layout_seed: int) -> None:
        """Reset to the object/goal layout determined by ``layout_seed`` alone."""
        raise NotImplementedError

    def step(self, action: np.ndarray) -> StepResult:
        raise NotImplementedError

    def agent_pos(self) -> np.ndarray:
        """Proprioceptive state (Ds,) float32."""
        raise NotImplementedError

    def full_state(self) -> np.ndarray:
        """The simulator's low-dimensional observation (Metaworld: the 39-D vector), float32."""
        raise NotImplementedError

    def layout(self) -> np.ndarray:
        """A vector that identifies the current layout (object / goal positions), float64."""
        raise NotImplementedError

    def expert_action(self) -> np.ndarray:
        raise NotImplementedError(f"no scripted expert for {self.task.name}: import DP3-format demos instead")

    def clip(self, action: np.ndarray) -> np.ndarray:
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (self.action_dim,):
            raise ValueError(f"action must have shape ({self.action_dim},), got {tuple(np.shape(action))}")
        return np.clip(a, -1.0, 1.0)

    def close(self) -> None:
        pass


def make_env(task: str | Task, max_steps: int | None = None) -> SimEnv:
    """Build the environment of a task name ("door-open", "adroit-pen") or resolved Task."""
    t = resolve_task(task) if isinstance(task, str) else task
    if t.kind == "metaworld":
        from flowpolicy.sim_worker.metaworld_env import MetaworldEnv
        return MetaworldEnv(t, max_steps=max_steps)
    from flowpolicy.sim_worker.adroit_env import AdroitEnv
    return AdroitEnv(t)
