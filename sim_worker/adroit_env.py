"""Adroit hand tasks (gymnasium-robotics AdroitHand{Door,Hammer,Pen,Relocate}-v1).

No scripted expert exists for Adroit (the reference experts are RL checkpoints that are not
distributed): Adroit demos come from imported DP3-format datasets. The agent state is the 24 hand
joint positions (wrist and fingers) as in DP3, read from the model by joint name; the arm joints and
objects are left out, so the state has the same meaning in all four tasks.
"""

from __future__ import annotations

import numpy as np

from flowpolicy.sim_worker.envs import SimEnv, StepResult
from flowpolicy.sim_worker.tasks import Task

_HAND_PREFIXES = ("WRJ", "FFJ", "MFJ", "RFJ", "LFJ", "THJ")


class AdroitEnv(SimEnv):
    def __init__(self, task: Task):
        import gymnasium as gym
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        self.task = task
        # unwrapped: the runner enforces the episode length itself (no TimeLimit / checker wrappers)
        self.env = gym.make(task.env_id).unwrapped
        self.model, self.data = self.env.model, self.env.data
        names = [self.model.joint(i).name for i in range(self.model.njnt)]
        hand = [i for i, n in enumerate(names) if n.startswith(_HAND_PREFIXES)]
        self._hand_qpos = self.model.jnt_qposadr[hand]
        self.state_dim = len(hand)
        self.action_dim = int(self.env.action_space.shape[0])
        self._obs: np.ndarray | None = None

    def reset(self, layout_seed: int) -> None:
        import mujoco

        obs, _ = self.env.reset(seed=int(layout_seed))   # gymnasium seeds np_random; reset_model draws the layout
        mujoco.mj_forward(self.model, self.data)
        self._obs = np.asarray(obs, dtype=np.float64)
        self._layout = self._layout_vector()

    def step(self, action: np.ndarray) -> StepResult:
        import mujoco

        a = self.clip(action)
        obs, reward, _, _, info = self.env.step(a)
        # mj_step leaves body poses at the start of the last substep: refresh them before rendering.
        mujoco.mj_forward(self.model, self.data)
        self._obs = np.asarray(obs, dtype=np.float64)
        return StepResult(bool(info.get("success", False)), a, float(reward))

    def agent_pos(self) -> np.ndarray:
        return self.data.qpos[self._hand_qpos].astype(np.float32)

    def full_state(self) -> np.ndarray:
        return self._obs.astype(np.float32)

    def _layout_vector(self) -> np.ndarray:
        # What reset_model randomises differs per task (door / board / goal / object and target
        # positions, target orientation); model body poses, site positions and qpos capture all of them.
        m = self.model
        return np.concatenate([m.body_pos.ravel(), m.body_quat.ravel(), m.site_pos.ravel(), self.data.qpos]).astype(float)

    def layout(self) -> np.ndarray:
        return self._layout

    def close(self) -> None:
        self.env.close()
