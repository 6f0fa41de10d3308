"""Flow-matching sampler and the two-segment consistency flow matching loss.

Convention: t = 0 is noise (x_0), t = 1 is data (x_1); the straight path is x_t = t x_1 + (1 - t) x_0 and
its velocity is x_1 - x_0. The network sees time scaled by FLOW_TIME_SCALE.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from .config import FLOW_TIME_SCALE, ConsistencyConfig

Field = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (x_t (B,T,Da), t (B,) in [0,1]) -> v (B,T,Da)


def euler_sample(field: Field, x_0: torch.Tensor, num_steps: int, eps: float) -> torch.Tensor:
    """Integrates dx/dt = v from x_0 (B, T, Da) in `num_steps` evaluations, as the reference does.

    Step i evaluates at tau = i / N * (1 - eps) + eps with step size 1 / N, so N = 1 is a single evaluation
    x_1 = x_0 + v(x_0, eps).
    """
    x = x_0
    for i in range(num_steps):
        tau = i / num_steps * (1 - eps) + eps
        x = x + field(x, torch.full((x.shape[0],), tau, device=x.device, dtype=x.dtype)) / num_steps
    return x


@dataclass
class ConsistencyTerms:
    loss: torch.Tensor  # () scalar to minimise
    loss_f: torch.Tensor  # () consistency of the segment end points
    loss_v: torch.Tensor  # () velocity consistency (weighted by alpha in `loss`)


def consistency_fm_loss(
    field: Field,
    target_field: Field | None,
    x_1: torch.Tensor,
    cfg: ConsistencyConfig,
    generator: torch.Generator | None = None,
    paired_field: Callable[[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor], tuple] | None = None,
) -> ConsistencyTerms:
    """Consistency-FM loss of the reference code on a batch of normalized actions x_1 (B, T, Da).

    `field` is the trained network; `target_field` evaluates v_r (the same network for target "live",
    under no_grad for "stopgrad", the EMA network for "ema"). `paired_field(x_t, t, x_r, r)`, when
    given, evaluates both branches in one batched call (only valid for target "live").
    """
    b = x_1.shape[0]
    shape = (b, 1, 1)
    x_0 = torch.randn(x_1.shape, generator=generator, device=x_1.device, dtype=x_1.dtype)
    t = torch.rand(b, generator=generator, device=x_1.device, dtype=x_1.dtype) * (1 - cfg.eps) + cfg.eps
    segments = torch.linspace(0, 1, cfg.num_segments + 1, device=x_1.device, dtype=x_1.dtype)
    s = segments[torch.searchsorted(segments, t, side="left").clamp(min=1)]
    # At r = s, f_r below is x_s itself: with pair_limit "segment" every segment's pairs meet its end point.
    r = torch.minimum(t + cfg.delta_t, s) if cfg.pair_limit == "segment" else (t + cfg.delta_t).clamp(max=1.0)
    t3, r3, s3 = t.view(shape), r.view(shape), s.view(shape)
    x_t = t3 * x_1 + (1 - t3) * x_0
    x_r = r3 * x_1 + (1 - r3) * x_0
    x_s = s3 * x_1 + (1 - s3) * x_0

    if paired_field is not None:
        v_t, v_r = paired_field(x_t, t, x_r, r)
    else:
        v_t = field(x_t, t)
        v_r = target_field(x_r, r)
    v_r = torch.nan_to_num(v_r)

    f_t = x_t + (s3 - t3) * v_t
    f_r = torch.where(r3 < cfg.boundary, x_r + (s3 - r3) * v_r, x_s)
    mask_v = ((t3 < 1) & ((s3 - t3) > 1.01 * cfg.delta_t)).to(x_1.dtype)
    loss_f = ((f_t - f_r) ** 2).mean(dim=(1, 2))
    loss_v = (mask_v * (v_t - v_r) ** 2).mean(dim=(1, 2))
    loss = (loss_f + cfg.alpha * loss_v).mean()
    return ConsistencyTerms(loss=loss, loss_f=loss_f.mean().detach(), loss_v=loss_v.mean().detach())


def network_time(t: torch.Tensor) -> torch.Tensor:
    """Flow time in [0, 1] -> the time value the network is fed."""
    return t * FLOW_TIME_SCALE
