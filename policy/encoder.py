"""DP3 observation encoder: a per-point MLP with max-pooling (optionally mean-pooling beside it, optionally on
Fourier features of the points), plus a small state MLP.

Per observation step the encoder produces `point_out_dim + state_dims[-1]` features (64 + 64 = 128 in the
paper preset); the U-Net is conditioned on the features of all `n_obs_steps` steps, flattened in step order.
"""
from __future__ import annotations

import warnings

import torch
from torch import nn

from .config import NetworkConfig


class FourierFeatures(nn.Module):
    """xyz (..., 3) -> (..., 3 + 6 * octaves): the coordinates, then sin and cos of pi * 2^k times each, k <
    octaves (wavelengths from 2 down to 2^(2 - octaves) in the input's units; in the policy those are the point
    normalizer's, each axis mapped to [-1, 1] over the data's range).

    Computed in float32 whatever the network's dtype, returned in the input's: angles reach about 100 rad
    (2^5 pi rad / m), where bfloat16's spacing is half a radian.
    """

    def __init__(self, octaves: int):
        super().__init__()
        self.octaves = octaves
        self.out_dim = 3 + 6 * octaves

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        frequencies = torch.pi * 2.0 ** torch.arange(self.octaves, device=xyz.device, dtype=torch.float32)
        angles = (xyz.float().unsqueeze(-1) * frequencies).flatten(-2)     # (..., 3 * octaves), xyz-major
        return torch.cat([xyz.float(), angles.sin(), angles.cos()], dim=-1).to(xyz.dtype)


class PointEncoder(nn.Module):
    """xyz (B, N, 3) -> (B, point_out_dim). Pooling over the points makes it invariant to their order.

    pooling "max": DP3's, the C = point_dims[-1] channels max-pooled. "max+mean": those and the same channels
    mean-pooled, 2C features into the projection. encoding "xyz": the MLP sees the coordinates (DP3's);
    "fourier": FourierFeatures of them, with `fourier_octaves` octaves.
    """

    ARGMAX_CHUNK = 16   # clouds per forward pass when finding the arg-max points (docs/training.md)
    MEAN_GRAD_POINTS = 64   # points per cloud whose gradient stands for the mean's in training (docs/training.md)

    def __init__(self, point_dims: tuple[int, ...], out_dim: int, pooling: str = "max", encoding: str = "xyz",
                 fourier_octaves: int = NetworkConfig.fourier_octaves):
        super().__init__()
        self.pooling = pooling
        self.embed = FourierFeatures(fourier_octaves) if encoding == "fourier" else nn.Identity()
        layers: list[nn.Module] = []
        d_in = self.embed.out_dim if encoding == "fourier" else 3
        for d in point_dims:
            layers += [nn.Linear(d_in, d), nn.LayerNorm(d), nn.ReLU()]
            d_in = d
        self.mlp = nn.Sequential(*layers)
        pooled = 2 * d_in if pooling == "max+mean" else d_in
        self.projection = nn.Sequential(nn.Linear(pooled, out_dim), nn.LayerNorm(out_dim))
        self.argmax_backward = True   # False: autograd through the whole cloud (fp-bench train's reference)
        # How the arg-max points are found (their values and gradients stay fp32): "fp32"; "bf16-kernels", in
        # bfloat16 kernels; "bf16-rounded", the same bfloat16 values from fp32 arithmetic on bf16-rounded
        # operands, each Linear and LayerNorm output rounded to bf16 (equal up to the order of summation, and
        # faster where the CPU has no bf16 units). With either bf16 search a channel may take a point within bf16
        # rounding of its true maximum (fp-train --precision bf16; docs/training.md).
        self.argmax_search = "fp32"
        # True: the search runs as one torch.compile'd graph, which fuses its per-level passes (Linear, rounding,
        # LayerNorm, ReLU) and so takes fewer trips through memory; the casts to bf16 are kept as written
        # (emulate_precision_casts), so it finds the points the eager search does, up to the order of summation.
        # Falls back to the eager search, with a warning, where it cannot compile (no C++ compiler: fp-train
        # --compile-search; docs/training.md).
        self.compile_search = False
        self._compiled_search = None

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if self.training and self.argmax_backward and torch.is_grad_enabled():
            return self.projection(self._pooled_for_training(points))
        h = self.mlp(self.embed(points))
        # max with indices, as DP3's torch.max(x, 1)[0] (amax's backward compares the whole activation again).
        pooled = h.max(dim=-2).values
        if self.pooling == "max+mean":
            pooled = torch.cat([pooled, h.mean(dim=-2)], dim=-1)
        return self.projection(pooled)

    def _pooled_for_training(self, points: torch.Tensor) -> torch.Tensor:
        """The pooled features (B, C) or, with max+mean, (B, 2C) of points (B, N, 3), with autograd through a
        few points per cloud only.

        The MLP is per point, so only the points that are some channel's maximum receive any gradient from the
        max (a small part of the cloud: docs/training.md). The whole cloud runs forward without autograd to find
        them; only those points (unique per cloud) run again with autograd, and each channel takes its value
        from its own arg-max point. Values and gradients are those of max-pooling the whole cloud, ties aside as
        with any max; the backward touches only those points' activations.

        The mean's value is the whole cloud's, from the same pass; its gradient is that of the mean over
        MEAN_GRAD_POINTS points drawn at random per cloud and step (torch's global generator), which is the whole
        mean's gradient in expectation at a fraction of the backward's cost (docs/training.md).
        """
        b, n = points.shape[:2]
        with_mean = self.pooling == "max+mean"
        with torch.no_grad():
            autocast = self.argmax_search == "bf16-kernels"
            with torch.autocast(points.device.type, dtype=torch.bfloat16, enabled=autocast):
                found = self._search_chunks(points, with_mean)
            arg = torch.cat([a for a, _ in found])                                    # (B, C)
            offset = n * torch.arange(b, device=points.device).unsqueeze(1)
            key = arg + offset                                                        # (B, C) row of (B*N, 3)
            if with_mean:
                drawn = torch.rand(b, n, device=points.device).argsort(dim=1)[:, :self.MEAN_GRAD_POINTS]
                key = torch.cat([key, drawn + offset], dim=1)                         # (B, C + m)
            rows, where = torch.unique(key, return_inverse=True)                      # (M,), (B, C [+ m]) into rows
        h = self.mlp(self.embed(points.reshape(b * n, -1)[rows]))                     # (M, C)
        c = h.shape[1]
        pooled = h.gather(0, where[:, :c])                                            # (B, C)
        if not with_mean:
            return pooled
        drawn_mean = h[where[:, c:]].mean(dim=1)                                      # (B, m, C) -> (B, C)
        mean = torch.cat([m for _, m in found]).float() + drawn_mean - drawn_mean.detach()
        return torch.cat([pooled, mean], dim=-1)

    def _search_chunks(self, points: torch.Tensor, with_mean: bool) -> list[tuple[torch.Tensor, torch.Tensor | None]]:
        """_search of points (B, N, 3) a few clouds at a time (so that each level's activations stay in the CPU's
        cache), compiled where compile_search asks for it."""
        chunks = points.split(self.ARGMAX_CHUNK)
        if self.compile_search:
            if self._compiled_search is None:
                self._compiled_search = torch.compile(self._search, dynamic=False,
                                                      options={"emulate_precision_casts": True})
            try:
                return [self._compiled_search(chunk, with_mean) for chunk in chunks]
            except Exception as e:   # the compiler's failures have no common type; the eager search is the same
                reason = (str(e).strip().splitlines() or [""])[0]
                warnings.warn(f"the point encoder's arg-max search could not be compiled, so it runs eagerly "
                              f"({type(e).__name__}: {reason})", RuntimeWarning, stacklevel=2)
                self.compile_search, self._compiled_search = False, None
        return [self._search(chunk, with_mean) for chunk in chunks]

    def _search(self, points: torch.Tensor, with_mean: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        """points (b, N, 3) -> each channel's arg-max point (b, C) and, with_mean, the channels' mean over the
        points (b, C), without autograd."""
        h = self._last_level(points)
        return h.max(dim=-2).indices, (h.relu().mean(dim=-2) if with_mean else None)

    def _arg_max_points(self, points: torch.Tensor) -> torch.Tensor:
        """points (b, N, 3) -> (b, C): the index of each channel's maximum point, without autograd."""
        return self._last_level(points).max(dim=-2).indices

    def _last_level(self, points: torch.Tensor) -> torch.Tensor:
        """points (b, N, 3) -> (b, N, C): the MLP's output before its last ReLU, at the search's precision (the
        last ReLU moves no arg-max), without autograd."""
        h, layers = self.embed(points), list(self.mlp)
        rounded = self.argmax_search == "bf16-rounded"
        for i in range(0, len(layers), 3):                 # (Linear, LayerNorm, ReLU) per level
            if rounded:
                h = _bf16(layers[i + 1](_bf16_linear(layers[i], h)))
            else:
                h = layers[i + 1](layers[i](h))
            if i + 3 < len(layers):
                h = h.relu_()
        return h


def _bf16(x: torch.Tensor) -> torch.Tensor:
    """x rounded to the nearest bfloat16, kept in fp32."""
    return x.bfloat16().float()


def _bf16_linear(linear: nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """What a bfloat16 Linear kernel gives, in fp32: the products of two bf16 values are exact in fp32, whose
    sums such kernels accumulate in fp32 too, and the output is rounded to bf16 once."""
    return _bf16(nn.functional.linear(_bf16(x), _bf16(linear.weight), _bf16(linear.bias)))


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
        self.points = PointEncoder(net.point_dims, net.point_out_dim, net.point_pooling, net.point_encoding,
                                   net.fourier_octaves)
        self.state = StateEncoder(state_dim, net.state_dims)
        self.feature_dim = net.obs_feature_dim

    def forward(self, points: torch.Tensor, agent_pos: torch.Tensor) -> torch.Tensor:
        b, to = points.shape[:2]
        pf = self.points(points.reshape(b * to, *points.shape[2:]))
        sf = self.state(agent_pos.reshape(b * to, -1))
        return torch.cat([pf, sf], dim=-1).reshape(b, to * self.feature_dim)
