"""DP3 observation encoder: a per-point MLP with max-pooling, plus a small state MLP.

Per observation step the encoder produces `point_out_dim + state_dims[-1]` features (64 + 64 = 128 in the
paper preset); the U-Net is conditioned on the features of all `n_obs_steps` steps, flattened in step order.
"""
from __future__ import annotations

import torch
from torch import nn

from .config import NetworkConfig


class PointEncoder(nn.Module):
    """xyz (B, N, 3) -> (B, point_out_dim). Max-pooling makes it invariant to point order and count."""

    def __init__(self, point_dims: tuple[int, ...], out_dim: int):
        super().__init__()
        layers: list[nn.Module] = []
        d_in = 3
        for d in point_dims:
            layers += [nn.Linear(d_in, d), nn.LayerNorm(d), nn.ReLU()]
            d_in = d
        self.mlp = nn.Sequential(*layers)
        self.projection = nn.Sequential(nn.Linear(d_in, out_dim), nn.LayerNorm(out_dim))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        # max with indices, as DP3's torch.max(x, 1)[0]: its backward scatters the gradient to the arg-max
        # points, where amax's compares the whole (B, N, C) activation with the maximum again (eq, mul, sum):
        # ~1/4 of the encoder's forward+backward, ~1/6 of a cpu-small training step. Same forward; the same
        # gradient except at exact ties of positive activations (ties at 0 get no gradient through the ReLU).
        return self.projection(self.mlp(points).max(dim=-2).values)


class StateEncoder(nn.Module):
    """agent_pos (B, Ds) -> (B, state_dims[-1]); no activation after the last layer, as DP3."""

    def __init__(self, state_dim: int, state_dims: tuple[int, ...]):
        super().__init__()
        layers: list[nn.Module] = []
        d_in = state_dim
        for i, d in enumerate(state_dims):
            layers.append(nn.Linear(d_in, d))
            if i < len(state_dims) - 1:
                layers.append(nn.ReLU())
            d_in = d
        self.mlp = nn.Sequential(*layers)

    def forward(self, agent_pos: torch.Tensor) -> torch.Tensor:
        return self.mlp(agent_pos)


class ObsEncoder(nn.Module):
    """(points (B, To, N, 3), agent_pos (B, To, Ds)) -> global condition (B, To * feature_dim)."""

    def __init__(self, net: NetworkConfig, state_dim: int):
        super().__init__()
        self.points = PointEncoder(net.point_dims, net.point_out_dim)
        self.state = StateEncoder(state_dim, net.state_dims)
        self.feature_dim = net.obs_feature_dim

    def forward(self, points: torch.Tensor, agent_pos: torch.Tensor) -> torch.Tensor:
        b, to = points.shape[:2]
        pf = self.points(points.reshape(b * to, *points.shape[2:]))
        sf = self.state(agent_pos.reshape(b * to, -1))
        return torch.cat([pf, sf], dim=-1).reshape(b, to * self.feature_dim)
