"""A FlowPolicy checkpoint run in-process, as a policy for the episode runner (fp-eval, and the rollouts
of fp-train --rollout-episodes, which pass the policy being trained as an in-memory Checkpoint).

Keeps the episode's observation history itself (``ObservationHistory``: the last n_obs_steps frames,
the first frame repeated after a reset) and supports ``observe`` so the runner can feed it the
consecutive frames training windows are made of.
"""

from __future__ import annotations

import numpy as np


class LocalPolicy:
    def __init__(self, ckpt, device: str = "cpu", noise_seed: int | None = 0, backend: str = "eager",
                 flow_steps: int | None = None, action_steps: int | None = None):
        """`ckpt`: a checkpoint path, or an already loaded `flowpolicy.policy.checkpoint.Checkpoint`.
        backend: as fp-serve's (flowpolicy.policy.backends); "eager" runs the checkpoint's network as is.
        flow_steps: FlowPolicy only, network evaluations per action chunk (None: the checkpoint's, 1);
        N > 1 integrates the same velocity field in N Euler steps, to measure what one step costs.
        action_steps: actions executed per call, the first N of the checkpoint's executed slice (None: all of
        it); fewer re-plan from a fresh observation more often with the same trained network."""
        import dataclasses

        import torch

        from flowpolicy.policy.backends import build_backend
        from flowpolicy.policy.checkpoint import Checkpoint, load_checkpoint
        from flowpolicy.policy.history import ObservationHistory

        self._torch = torch
        if isinstance(ckpt, Checkpoint):
            self.ckpt, self.path = ckpt, f"<in-memory {ckpt.name}>"
        else:
            self.ckpt, self.path = load_checkpoint(ckpt, device=device), str(ckpt)
        self.device = device
        self.spec = self.ckpt.spec
        if action_steps is not None:
            if not 1 <= action_steps <= self.spec.executed_steps:
                raise ValueError(f"action steps must be between 1 and the {self.spec.executed_steps} actions "
                                 f"{self.path} executes per call, got {action_steps}")
            self.spec = dataclasses.replace(self.spec, n_action_steps=action_steps)
        if flow_steps is not None and self.ckpt.method != "flowpolicy":
            raise ValueError(f"flow steps apply to FlowPolicy checkpoints; {self.path} is {self.ckpt.method}")
        if flow_steps is not None and flow_steps < 1:
            raise ValueError(f"flow steps must be >= 1, got {flow_steps}")
        self.backend = build_backend(self.ckpt.policy, backend, device, name=self.ckpt.name)
        if flow_steps is not None and self.backend.runtime is not None:
            raise ValueError(f"backend {self.backend.name} runs the exported one-step network; "
                             "flow steps need the torch network (backend eager or folded)")
        self.flow_steps = flow_steps
        self.n_obs_steps = self.spec.n_obs_steps
        self.history = ObservationHistory(self.spec.n_obs_steps)
        self.generator = None
        if noise_seed is not None:
            self.generator = torch.Generator(device=device).manual_seed(int(noise_seed))

    @property
    def obs_meta(self) -> dict:
        return dict(self.ckpt.obs_meta or {})

    def reset(self) -> None:
        self.history.reset()

    def observe(self, points: np.ndarray, agent_pos: np.ndarray) -> None:
        self.history.push(points, agent_pos)

    def act(self, points: np.ndarray, agent_pos: np.ndarray) -> np.ndarray:
        """(N, 3), (Ds,) -> executed actions (executed_steps, Da) float32."""
        torch = self._torch
        self.history.push(points, agent_pos)
        pts, pos = self.history.stacked()                       # (To, N, 3), (To, Ds)
        if self.backend.runtime is not None:  # the same noise draw as predict_action's
            noise = torch.randn((1, self.spec.horizon, self.spec.action_dim), generator=self.generator)
            return self.backend.runtime.run(pts[None], pos[None], noise.numpy())[0][:self.spec.executed_steps]
        with torch.inference_mode():
            out = self.backend.policy.predict_action(
                torch.from_numpy(pts)[None].to(self.device), torch.from_numpy(pos)[None].to(self.device),
                generator=self.generator, num_steps=self.flow_steps)  # (1, the checkpoint's executed_steps, Da)
        return out[0, :self.spec.executed_steps].float().cpu().numpy()

    def _network_evaluations(self) -> int:
        cfg = self.ckpt.policy.config
        if self.ckpt.method == "ddim":
            return cfg.ddim.num_inference_steps
        return self.flow_steps or cfg.consistency.num_inference_steps

    def describe(self) -> dict:
        s = self.spec
        return {"kind": "local", "ckpt": self.path, "name": self.ckpt.name, "task": self.ckpt.task,
                "method": self.ckpt.method, "device": self.device,
                "backend": self.backend.name, "precision": self.backend.precision, "n_points": s.n_points,
                "network_evaluations": self._network_evaluations(),
                "state_dim": s.state_dim, "action_dim": s.action_dim, "n_obs_steps": s.n_obs_steps,
                "executed_steps": s.executed_steps, "trained_executed_steps": self.ckpt.spec.executed_steps}
