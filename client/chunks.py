"""ActionChunkQueue: execute a policy's action chunks one control step at a time.

    q = ActionChunkQueue(session)
    for step in range(steps):
        action = q.next(points, agent_pos)   # asks the server only when the current chunk ran out
        obs = env.step(action)

Each act() returns `executed_steps` actions; this hands them out in order and requests the next
chunk with the observation of the step where the previous chunk ran out (the reference
evaluation's receding-horizon loop).
"""

from __future__ import annotations

from collections import deque

import numpy as np


class ActionChunkQueue:
    def __init__(self, session):
        self.session = session
        self._pending: deque[np.ndarray] = deque()
        self.requests = 0

    def next(self, points: np.ndarray, agent_pos: np.ndarray, **act_kwargs) -> np.ndarray:
        """-> one action (Da,). The observation (and act_kwargs) go out only when a chunk is needed."""
        if not self._pending:
            self._pending.extend(self.session.act(points, agent_pos, **act_kwargs))
            self.requests += 1
        return self._pending.popleft()

    def needs_observation(self) -> bool:
        """True when the next call will send the observation (callers may skip rendering otherwise)."""
        return not self._pending

    def end_episode(self, success: bool | None = None) -> bool:
        """The episode is over: drop the rest of the chunk and tell the server its outcome."""
        self._pending.clear()
        return self.session.end_episode(success)

    def reset(self) -> None:
        """New episode: drop the rest of the chunk and start a new history on the server."""
        self._pending.clear()
        self.session.reset()
