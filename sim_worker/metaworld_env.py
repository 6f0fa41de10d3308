"""Metaworld v3 tasks with a layout that is a function of the seed alone, and their scripted experts.

metaworld 3.1.1 ignores ``reset(seed=...)``, and its MT1 wrapper replays a fixed list of 50 layouts
in reset order, so "seed 3" would mean "whatever the 4th reset drew". Here the goal-observable env
class is used directly and every reset re-seeds the env's own RNG and asks it for a fresh random
vector (``seeded_rand_vec``): the layout depends on ``layout_seed`` and nothing else.
"""

from __future__ import annotations

import warnings

import numpy as np

from flowpolicy.sim_worker.envs import SimEnv, StepResult
from flowpolicy.sim_worker.tasks import Task


class MetaworldEnv(SimEnv):
    """One Metaworld task; agent state 9-D as DP3: hand xyz + right and left end-effector sites."""

    has_expert = True
    state_dim = 9
    action_dim = 4
    state_xyz = ((0, 1, 2), (3, 4, 5), (6, 7, 8))   # every state dim is a world-frame position

    def __init__(self, task: Task, max_steps: int | None = None):
        from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
        from metaworld.policies import ENV_POLICY_MAP

        self.task = task
        cls = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task.env_id}-goal-observable"]
        # The constructor resets once from a seeded global RNG (and restores the global state).
        self.env = cls(seed=0)
        self.max_steps = max_steps or task.family.max_steps
        # Metaworld raises once curr_path_length reaches max_path_length (500); allow longer runs.
        self.env.max_path_length = max(self.env.max_path_length, self.max_steps + 1)
        self.model, self.data = self.env.model, self.env.data
        self._expert = ENV_POLICY_MAP[task.env_id]()
        self._obs: np.ndarray | None = None
        self._right = self.data.site("rightEndEffector")
        self._left = self.data.site("leftEndEffector")

    def reset(self, layout_seed: int) -> None:
        env = self.env
        env.seed(int(layout_seed))          # the env's own RNG, not np.random
        env._freeze_rand_vec = False        # draw a new layout on this reset ...
        env.seeded_rand_vec = True          # ... from that RNG
        obs, _ = env.reset()
        self._obs = np.asarray(obs, dtype=np.float64)

    def step(self, action: np.ndarray) -> StepResult:
        a = self.clip(action)
        obs, reward, _, _, info = self.env.step(a)
        self._obs = np.asarray(obs, dtype=np.float64)
        return StepResult(bool(info.get("success", 0.0) > 0.5), a, float(reward))

    def agent_pos(self) -> np.ndarray:
        return np.concatenate([self._obs[0:3], self._right.xpos, self._left.xpos]).astype(np.float32)

    def full_state(self) -> np.ndarray:
        return self._obs.astype(np.float32)

    def layout(self) -> np.ndarray:
        return np.array(self.env._last_rand_vec, dtype=np.float64)

    def expert_action(self) -> np.ndarray:
        """The scripted policy's action (4,) float32, unclipped (it emits values outside [-1, 1])."""
        with warnings.catch_warnings():
            # metaworld warns on every out-of-range action; step() clips and demos store the clipped one
            warnings.filterwarnings("ignore", message=r"Constant\(s\) may be too high")
            return np.asarray(self._expert.get_action(self._obs), dtype=np.float32)

    def close(self) -> None:
        self.env.close()
