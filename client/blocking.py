"""The blocking sessions' shared shell (gRPC, zenoh): act(), observe() and end_episode() drive the sans-IO
core's steps (client/session.py), and each transport performs one step in _perform()."""

from __future__ import annotations

from typing import TypeVar

import numpy as np

from flowpolicy.client.session import SessionCore, Step, run_steps

_Session = TypeVar("_Session", bound="BlockingSession")


class BlockingSession(SessionCore):
    """act() and observe() of the blocking sessions (gRPC, zenoh); each performs one step in _perform()."""

    def act(self, points: np.ndarray, agent_pos: np.ndarray, *, noise_seed: int | None = None,
            timeout_s: float | None = None) -> np.ndarray:
        """points (N, 3), agent_pos (Ds,) -> actions (executed_steps, Da) float32."""
        return run_steps(self.call(points, agent_pos, noise_seed=noise_seed, timeout_s=timeout_s), self._perform)

    def observe(self, points: np.ndarray, agent_pos: np.ndarray, *, timeout_s: float | None = None) -> None:
        """Push a frame into this session's history on the server without inference: the frames of the
        steps between two act() calls, so that the policy sees consecutive frames as in training."""
        run_steps(self.call(points, agent_pos, timeout_s=timeout_s, observe_only=True), self._perform)

    def end_episode(self, success: bool | None = None, *, timeout_s: float | None = None) -> bool:
        """Tell the server this episode is over (success: its outcome, None if unknown); the next act()
        starts a new history. -> whether the server took it (False, with one warning per session, from a
        server that does not know episode ends: the episode goes on as if reset() was called)."""
        return run_steps(self.episode_end(success, timeout_s=timeout_s), self._perform)

    def _perform(self, step: Step):
        """Send -> (reply, sent_at); DROP_STREAM and Pause -> None."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self: _Session) -> _Session:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
