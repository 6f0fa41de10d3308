"""Exponential moving average of the weights, with DP3's warm-up decay schedule."""
from __future__ import annotations

import copy

import torch
from torch import nn


def ema_decay(step: int, power: float = 0.75, max_decay: float = 0.9999) -> float:
    """decay = 1 - (1 + k) ** -power with k = step - 1, clamped to [0, max_decay].

    `step` counts the updates made before this one; as in DP3 the first two updates copy the weights.
    """
    k = step - 1
    if k <= 0:
        return 0.0
    return min(max(1.0 - (1.0 + k) ** -power, 0.0), max_decay)


class EMA:
    """Keeps `self.model`, an averaged copy of a module; buffers (e.g. normalizer stats) are copied as-is."""

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_decay = power, max_decay
        self.step = 0

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        decay = ema_decay(self.step, self.power, self.max_decay)
        self.step += 1
        ema_params = list(self.model.parameters())
        params = [p.detach() for p in model.parameters()]
        # One fused update over every tensor (a loop of per-tensor ops costs more than the arithmetic)
        if decay == 0.0:
            torch._foreach_copy_(ema_params, params)
        else:
            torch._foreach_lerp_(ema_params, params, 1.0 - decay)
        for ema_b, b in zip(self.model.buffers(), model.buffers()):
            ema_b.copy_(b)
