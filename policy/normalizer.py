"""Per-channel min/max normalization to [-1, 1] (DP3's "limits" mode).

Stored as buffers so that the statistics travel inside the checkpoint with the weights.
"""
from __future__ import annotations

import torch
from torch import nn

RANGE_EPS = 1e-4


class RangeNormalizer(nn.Module):
    """x_norm = x * scale + offset, per channel (last dimension)."""

    def __init__(self, dim: int):
        super().__init__()
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("offset", torch.zeros(dim))
        self.register_buffer("data_min", torch.zeros(dim))
        self.register_buffer("data_max", torch.zeros(dim))

    @torch.no_grad()
    def fit(self, data: torch.Tensor) -> "RangeNormalizer":
        """data (..., C): statistics pooled over every leading dimension."""
        flat = data.reshape(-1, data.shape[-1]).float()
        lo, hi = flat.amin(0), flat.amax(0)
        rng = hi - lo
        constant = rng < RANGE_EPS
        # A constant channel maps to 0 instead of dividing by ~0.
        scale = torch.where(constant, torch.ones_like(rng), 2.0 / rng.clamp_min(RANGE_EPS))
        offset = torch.where(constant, -lo, -1.0 - scale * lo)
        for name, v in (("scale", scale), ("offset", offset), ("data_min", lo), ("data_max", hi)):
            getattr(self, name).copy_(v)
        return self

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.offset

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.offset) / self.scale
