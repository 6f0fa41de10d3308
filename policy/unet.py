"""Conditional 1D U-Net (the Diffusion Policy / DP3 `ConditionalUnet1D`) used as the velocity field.

Input and output are action sequences (B, T, Da). The condition is a time embedding concatenated with the
global observation features and enters every residual block through FiLM (out = scale * out + bias).
With horizon 4 the levels run at lengths 4 -> 2 -> 1 -> 2 -> 4.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from .config import NetworkConfig
from .live_conv import LiveTapConv1d


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        """t (B,) -> (B, dim): float32, or t's dtype when t is a floating type (a bf16 network gets bf16). The
        angles are computed in fp32 either way: bf16 cannot place sin / cos of angles up to the time scale."""
        half = self.dim // 2
        freqs = torch.exp(torch.arange(half, device=t.device, dtype=torch.float32) * (-math.log(10000) / (half - 1)))
        angles = t.float()[:, None] * freqs[None, :]
        emb = torch.cat([angles.sin(), angles.cos()], dim=-1)
        return emb.to(t.dtype) if t.is_floating_point() else emb  # DDIM's timesteps are integers


class Conv1dBlock(nn.Sequential):
    """Conv1d -> GroupNorm -> Mish on (B, C, T)."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, n_groups: int):
        super().__init__(
            LiveTapConv1d(c_in, c_out, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, c_out),
            nn.Mish(),
        )


class ConditionalResidualBlock1D(nn.Module):
    def __init__(self, c_in: int, c_out: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.blocks = nn.ModuleList([
            Conv1dBlock(c_in, c_out, kernel_size, n_groups),
            Conv1dBlock(c_out, c_out, kernel_size, n_groups),
        ])
        self.out_channels = c_out
        # FiLM: predicts a per-channel scale and bias from the condition.
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * c_out))
        self.residual_conv = LiveTapConv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (B, c_in, T), cond (B, cond_dim) -> (B, c_out, T)."""
        out = self.blocks[0](x)
        film = self.cond_encoder(cond).reshape(-1, 2, self.out_channels, 1)
        out = film[:, 0] * out + film[:, 1]
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, action_dim: int, global_cond_dim: int, net: NetworkConfig):
        super().__init__()
        dims = [action_dim, *net.down_dims]
        k, g, dt = net.kernel_size, net.n_groups, net.time_embed_dim
        self.time_encoder = nn.Sequential(
            SinusoidalPosEmb(dt), nn.Linear(dt, 4 * dt), nn.Mish(), nn.Linear(4 * dt, dt)
        )
        cond_dim = dt + global_cond_dim
        in_out = list(zip(dims[:-1], dims[1:]))

        self.down_modules = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(in_out):
            last = i == len(in_out) - 1
            self.down_modules.append(nn.ModuleList([
                ConditionalResidualBlock1D(c_in, c_out, cond_dim, k, g),
                ConditionalResidualBlock1D(c_out, c_out, cond_dim, k, g),
                LiveTapConv1d(c_out, c_out, 3, 2, 1) if not last else nn.Identity(),
            ]))
        mid = dims[-1]
        self.mid_modules = nn.ModuleList([
            ConditionalResidualBlock1D(mid, mid, cond_dim, k, g),
            ConditionalResidualBlock1D(mid, mid, cond_dim, k, g),
        ])
        self.up_modules = nn.ModuleList()
        for c_in, c_out in reversed(in_out[1:]):
            self.up_modules.append(nn.ModuleList([
                ConditionalResidualBlock1D(2 * c_out, c_in, cond_dim, k, g),
                ConditionalResidualBlock1D(c_in, c_in, cond_dim, k, g),
                nn.ConvTranspose1d(c_in, c_in, 4, 2, 1),
            ]))
        start = net.down_dims[0]
        self.final_conv = nn.Sequential(Conv1dBlock(start, start, k, g), LiveTapConv1d(start, action_dim, 1))

    def forward(self, sample: torch.Tensor, timestep: torch.Tensor, global_cond: torch.Tensor) -> torch.Tensor:
        """sample (B, T, Da), timestep (B,) network time, global_cond (B, Dc) -> (B, T, Da)."""
        x = sample.transpose(1, 2)
        cond = torch.cat([self.time_encoder(timestep), global_cond], dim=-1)
        skips = []
        for res1, res2, down in self.down_modules:
            x = res2(res1(x, cond), cond)
            skips.append(x)
            x = down(x)
        for res in self.mid_modules:
            x = res(x, cond)
        for res1, res2, up in self.up_modules:
            x = torch.cat([x, skips.pop()], dim=1)
            x = up(res2(res1(x, cond), cond))
        return self.final_conv(x).transpose(1, 2)
