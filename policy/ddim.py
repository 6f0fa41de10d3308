"""DDIM noise schedule, training target and sampler: the DP3 baseline head.

Matches diffusers' DDIMScheduler as DP3 configures it: squaredcos_cap_v2 betas, set_alpha_to_one,
steps_offset 0, eta 0, clip_sample to [-1, 1], prediction of the clean sample.
"""
from __future__ import annotations

import math
from typing import Callable

import torch

from .config import DDIMConfig

Field = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (x (B,T,Da), timestep (B,)) -> (B,T,Da)


def cosine_alphas_cumprod(n: int, max_beta: float = 0.999) -> torch.Tensor:
    """squaredcos_cap_v2 (Nichol & Dhariwal): (n,) cumulative products of 1 - beta, float64."""
    def alpha_bar(t: float) -> float:
        return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = [min(1 - alpha_bar((i + 1) / n) / alpha_bar(i / n), max_beta) for i in range(n)]
    return torch.cumprod(1.0 - torch.tensor(betas, dtype=torch.float64), dim=0)


class DDIM:
    def __init__(self, cfg: DDIMConfig):
        self.cfg = cfg
        self.alphas_cumprod = cosine_alphas_cumprod(cfg.num_train_timesteps)
        step = cfg.num_train_timesteps // cfg.num_inference_steps
        self.timesteps = [i * step for i in reversed(range(cfg.num_inference_steps))]  # 90, 80, ..., 0
        self.step_ratio = step

    def add_noise(self, x_1: torch.Tensor, noise: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        """Forward process q(x_t | x_1): x_1, noise (B, T, Da), integer timesteps (B,)."""
        ac = self.alphas_cumprod.to(x_1.device)[timesteps].to(x_1.dtype)[:, None, None]
        return ac.sqrt() * x_1 + (1 - ac).sqrt() * noise

    def target(self, x_1: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        return x_1 if self.cfg.prediction_type == "sample" else noise

    def sample(self, field: Field, x: torch.Tensor) -> torch.Tensor:
        """Runs `num_inference_steps` network evaluations from noise x (B, T, Da)."""
        ac = self.alphas_cumprod.tolist()
        for t in self.timesteps:
            out = field(x, torch.full((x.shape[0],), float(t), device=x.device))
            a_t = ac[t]
            prev = t - self.step_ratio
            a_prev = ac[prev] if prev >= 0 else 1.0
            if self.cfg.prediction_type == "sample":
                x0, eps = out, (x - math.sqrt(a_t) * out) / math.sqrt(1 - a_t)
            else:
                x0, eps = (x - math.sqrt(1 - a_t) * out) / math.sqrt(a_t), out
            if self.cfg.clip_sample:
                x0 = x0.clamp(-1.0, 1.0)
            x = math.sqrt(a_prev) * x0 + math.sqrt(1 - a_prev) * eps
        return x
