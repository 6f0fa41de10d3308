"""A policy served by fp-serve, as a policy for the episode runner (sim_worker).

One episode = one Act stream session; the observation history lives on the server (a new history at
every reset). The client keeps deadlines, reconnects on UNAVAILABLE and raises typed PolicyErrors.
Every frame of an episode goes to the server (observe_only between chunk boundaries), and its end
with the outcome (episode_end), so that fp-serve --record can keep the episode as training data.
"""

from __future__ import annotations

import numpy as np


class RemotePolicy:
    def __init__(self, client, info, *, timeout_s: float | None = None):
        self.client, self.info = client, info
        self.n_obs_steps = int(info.n_obs_steps)
        self.timeout_s = timeout_s
        self.session = client.session(info.name)
        self.history_restarts = 0
        self.observe_every_frame = False
        if hasattr(self.session, "observe"):
            # a server that can take a frame without inference gets consecutive-frame histories; one that
            # records gets every frame the robot saw (each recorded frame is labelled with its action)
            self.observe = self.session.observe
            self.observe_every_frame = bool(getattr(info, "recording", False))

    def reset(self) -> None:
        self.session.reset()

    def act(self, points: np.ndarray, agent_pos: np.ndarray) -> np.ndarray:
        """(N, 3), (Ds,) -> (executed_steps, Da) float32, computed by the server."""
        actions = self.session.act(points, agent_pos, timeout_s=self.timeout_s)
        if getattr(self.session, "history_restarted", False):
            self.history_restarts += 1
        return actions

    def end_episode(self, success: bool | None) -> None:
        """The episode is over: the server hears its outcome (a server that predates episode ends refuses
        it, which the session logs once; the episode is not failed for that)."""
        end = getattr(self.session, "end_episode", None)
        if callable(end):
            end(success, timeout_s=self.timeout_s)

    def describe(self) -> dict:
        i = self.info
        return {"kind": "remote", "server": self.client.target, "model": i.name, "version": i.version,
                "method": i.method, "device": i.device, "precision": i.precision, "n_points": i.n_points, "state_dim": i.state_dim,
                "action_dim": i.action_dim, "n_obs_steps": i.n_obs_steps, "executed_steps": i.executed_steps,
                "reconnects": int(getattr(self.session, "reconnects", 0)), "history_restarts": self.history_restarts}

    def close(self) -> None:
        self.session.close()
