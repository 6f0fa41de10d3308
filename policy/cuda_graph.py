"""CUDA-graph replay of the one-step policy for fixed batch sizes (GPU only).

A captured graph replays the whole forward pass (encoder, one U-Net evaluation, un-normalization) with one
launch, which removes the per-kernel launch overhead that dominates batch-1 latency on a fast GPU. Inputs
are copied into static buffers before each replay; the output buffer is reused, so callers copy it out.
"""
from __future__ import annotations

import torch

from .policy import Policy


class GraphedPolicy:
    def __init__(self, policy: Policy, batch_size: int, dtype: torch.dtype = torch.float32, warmup: int = 3):
        device = next(policy.parameters()).device
        if device.type != "cuda":
            raise ValueError("CUDA graphs need a policy on a CUDA device")
        s = policy.spec
        self.policy, self.batch_size, self.dtype = policy, batch_size, dtype
        self.points = torch.zeros(batch_size, s.n_obs_steps, s.n_points, 3, device=device, dtype=dtype)
        self.agent_pos = torch.zeros(batch_size, s.n_obs_steps, s.state_dim, device=device, dtype=dtype)
        self.noise = torch.zeros(batch_size, s.horizon, s.action_dim, device=device, dtype=dtype)
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream), torch.inference_mode():
            for _ in range(warmup):  # warm-up outside the graph, on a side stream, as the CUDA docs require
                policy.predict_action(self.points, self.agent_pos, noise=self.noise)
        torch.cuda.current_stream().wait_stream(stream)
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph), torch.inference_mode():
            self.out = policy.predict_action(self.points, self.agent_pos, noise=self.noise)

    @torch.inference_mode()
    def __call__(self, points: torch.Tensor, agent_pos: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """(B, To, N, 3), (B, To, Ds), (B, horizon, Da) with B == batch_size -> (B, executed_steps, Da)."""
        if points.shape[0] != self.batch_size:
            raise ValueError(f"graph captured for batch {self.batch_size}, got {points.shape[0]}")
        self.points.copy_(points)
        self.agent_pos.copy_(agent_pos)
        self.noise.copy_(noise)
        self.graph.replay()
        return self.out
