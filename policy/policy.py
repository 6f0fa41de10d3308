"""The FlowPolicy: normalizers + observation encoder + U-Net velocity field, and its two heads.

method "flowpolicy": consistency flow matching, one network evaluation per action chunk.
method "ddim": the DP3 baseline on the same network class (10 DDIM steps).
"""
from __future__ import annotations

import torch
from torch import nn

from .config import PolicyConfig, PolicySpec
from .ddim import DDIM
from .encoder import ObsEncoder
from .flow import ConsistencyTerms, consistency_fm_loss, euler_sample, network_time
from .normalizer import RangeNormalizer
from .unet import ConditionalUnet1D

# Floor of 1 - t when the velocity is derived from a predicted sample (prediction "sample").
SAMPLE_MIN_GAP = 1e-3


class Policy(nn.Module):
    def __init__(self, config: PolicyConfig):
        super().__init__()
        self.config = config
        spec = config.spec
        self.point_normalizer = RangeNormalizer(3)
        self.state_normalizer = RangeNormalizer(spec.state_dim)
        self.action_normalizer = RangeNormalizer(spec.action_dim)
        self.encoder = ObsEncoder(config.network, spec.state_dim)
        self.unet = ConditionalUnet1D(spec.action_dim, spec.n_obs_steps * self.encoder.feature_dim, config.network)
        self.ddim = DDIM(config.ddim)

    @property
    def spec(self) -> PolicySpec:
        return self.config.spec

    @property
    def method(self) -> str:
        return self.config.method

    def fit_normalizers(self, points: torch.Tensor, agent_pos: torch.Tensor, action: torch.Tensor) -> None:
        """Statistics over all frames: points (..., 3) and agent_pos (..., Ds), or with a hand frame each frame's
        cloud points (T, N, 3) beside its agent_pos (T, Ds); action (..., Da)."""
        if self.config.network.hand_xyz:
            if points.dim() != 3 or agent_pos.shape[:1] != points.shape[:1]:
                raise ValueError(f"a hand frame's normalizer needs each frame's cloud (T, N, 3) beside its state "
                                 f"(T, Ds), got {tuple(points.shape)} and {tuple(agent_pos.shape)}")
            points = self.in_frame(points[..., :3], agent_pos)
        self.point_normalizer.fit(points[..., :3])
        self.state_normalizer.fit(agent_pos)
        self.action_normalizer.fit(action)

    def in_frame(self, points: torch.Tensor, agent_pos: torch.Tensor) -> torch.Tensor:
        """World-frame points (..., N, 3) with their frame's agent_pos (..., Ds) -> the points in the encoder's
        frame, before the normalizer: relative to the hand where the network has hand_xyz, else as given."""
        hand = self.config.network.hand_xyz
        if not hand:
            return points
        return points - agent_pos[..., list(hand)].unsqueeze(-2).to(points.dtype)

    def encoder_points(self, points: torch.Tensor, agent_pos: torch.Tensor) -> torch.Tensor:
        """Raw points (..., N, 3) and agent_pos (..., Ds) -> what the point encoder sees (..., N, 3)."""
        return self.point_normalizer.normalize(self.in_frame(points[..., :3], agent_pos))

    def encode(self, points: torch.Tensor, agent_pos: torch.Tensor) -> torch.Tensor:
        """Raw observations (B, To, N, 3), (B, To, Ds) -> global condition (B, To * F)."""
        return self.encoder(self.encoder_points(points, agent_pos), self.state_normalizer.normalize(agent_pos))

    def velocity(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Flow velocity at x (B, T, Da), flow time t (B,) in [0, 1].

        With prediction "sample" the network outputs the clean chunk and the velocity is the straight path's
        towards it; the gap 1 - t is floored so that r = 1 (whose velocity the loss never uses) stays finite.
        """
        out = self.unet(x, network_time(t), cond)
        if self.config.consistency.prediction == "velocity":
            return out
        return (out - x) / (1 - t).clamp(min=SAMPLE_MIN_GAP).view(-1, 1, 1)

    def sample_noise(self, batch: int, generator: torch.Generator | None = None) -> torch.Tensor:
        p = next(self.parameters())
        shape = (batch, self.spec.horizon, self.spec.action_dim)
        return torch.randn(shape, generator=generator, dtype=p.dtype).to(p.device)

    def sample_normalized(self, cond: torch.Tensor, noise: torch.Tensor, num_steps: int | None = None) -> torch.Tensor:
        """Normalized action sequence (B, horizon, Da) from noise (B, horizon, Da)."""
        if self.method == "ddim":
            return self.ddim.sample(lambda x, ts: self.unet(x, ts, cond), noise)
        cc = self.config.consistency
        steps = num_steps or cc.num_inference_steps
        return euler_sample(lambda x, t: self.velocity(x, t, cond), noise, steps, cc.eps)

    def predict_action(
        self,
        points: torch.Tensor,
        agent_pos: torch.Tensor,
        *,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        num_steps: int | None = None,
    ) -> torch.Tensor:
        """(B, To, N, 3), (B, To, Ds) -> executed actions (B, executed_steps, Da), un-normalized."""
        spec = self.spec
        if noise is None:
            noise = self.sample_noise(points.shape[0], generator)
        cond = self.encode(points, agent_pos)
        actions = self.action_normalizer.unnormalize(self.sample_normalized(cond, noise, num_steps))
        start = spec.n_obs_steps - 1
        return actions[:, start : start + spec.executed_steps]

    def compute_loss(
        self,
        points: torch.Tensor,
        agent_pos: torch.Tensor,
        action: torch.Tensor,
        *,
        generator: torch.Generator | None = None,
        ema_policy: "Policy | None" = None,
    ) -> ConsistencyTerms:
        """Training loss on raw windows: points (B, To, N, 3), agent_pos (B, To, Ds), action (B, horizon, Da).

        The observation is encoded once; both branches of the consistency loss reuse it (their gradients
        add up in the encoder), which halves the encoder cost that dominates small-network training.
        """
        cond = self.encode(points[:, : self.spec.n_obs_steps], agent_pos[:, : self.spec.n_obs_steps])
        x_1 = self.action_normalizer.normalize(action)
        if self.method == "ddim":
            return self._ddim_loss(cond, x_1, generator)
        cc = self.config.consistency
        field = lambda x, t: self.velocity(x, t, cond)  # noqa: E731
        if cc.target == "live":
            # Both branches in one batched U-Net call (GroupNorm is per sample, so this equals two calls).
            def paired(x_t, t, x_r, r):
                v = self.velocity(torch.cat([x_t, x_r]), torch.cat([t, r]), torch.cat([cond, cond]))
                return v.chunk(2)
            return consistency_fm_loss(field, None, x_1, cc, generator, paired_field=paired)
        if cc.target == "stopgrad":
            def target(x, t):
                with torch.no_grad():
                    return self.velocity(x, t, cond)
        else:
            if ema_policy is None:
                raise ValueError("target 'ema' needs ema_policy")
            def target(x, t):
                with torch.no_grad():
                    ema_cond = ema_policy.encode(points[:, : self.spec.n_obs_steps], agent_pos[:, : self.spec.n_obs_steps])
                    return ema_policy.velocity(x, t, ema_cond)
        return consistency_fm_loss(field, target, x_1, cc, generator)

    def _ddim_loss(self, cond: torch.Tensor, x_1: torch.Tensor, generator: torch.Generator | None) -> ConsistencyTerms:
        noise = torch.randn(x_1.shape, generator=generator, dtype=x_1.dtype).to(x_1.device)
        ts = torch.randint(0, self.config.ddim.num_train_timesteps, (x_1.shape[0],), generator=generator).to(x_1.device)
        pred = self.unet(self.ddim.add_noise(x_1, noise, ts), ts.float(), cond)
        loss = ((pred - self.ddim.target(x_1, noise)) ** 2).mean()
        zero = torch.zeros((), device=x_1.device)
        return ConsistencyTerms(loss=loss, loss_f=loss.detach(), loss_v=zero)
