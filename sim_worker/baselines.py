"""Reference "policies" for the episode runner: the scripted expert and uniform random actions.

They check that the runner's success flag is real (the expert reaches it, random actions do not)
and give the expert's success rate on evaluation layouts (``expert_check``).
"""

from __future__ import annotations

import numpy as np


class ExpertPolicy:
    """Metaworld's scripted expert, reading the env's state (it ignores the point cloud)."""

    n_obs_steps = 1

    def __init__(self, env):
        if not env.has_expert:
            raise ValueError(f"no scripted expert for {env.task.name}")
        self.env = env

    def reset(self) -> None:
        pass

    def act(self, points: np.ndarray, agent_pos: np.ndarray) -> np.ndarray:
        return self.env.expert_action()[None]      # (1, Da)

    def describe(self) -> dict:
        return {"kind": "scripted-expert", "task": self.env.task.name}


class RandomPolicy:
    """Uniform actions in [-1, 1]^Da, ``chunk`` at a time, from a seeded generator."""

    n_obs_steps = 1

    def __init__(self, action_dim: int, chunk: int = 3, seed: int = 0):
        self.action_dim, self.chunk = action_dim, chunk
        self.rng = np.random.default_rng(seed)

    def reset(self) -> None:
        pass

    def act(self, points: np.ndarray, agent_pos: np.ndarray) -> np.ndarray:
        return self.rng.uniform(-1, 1, (self.chunk, self.action_dim)).astype(np.float32)

    def describe(self) -> dict:
        return {"kind": "random", "chunk": self.chunk}
