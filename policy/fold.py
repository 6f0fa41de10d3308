"""Inference-time folding of the U-Net's convolutions for a fixed horizon.

At horizon 4 the U-Net runs at lengths 4, 2 and 1, so most kernel-5 taps only ever multiply zero padding
(at length 1 only the centre tap touches data). For a known input length every convolution is exactly a
smaller one: this module records each conv's input length with one traced forward pass, keeps only the
taps that can touch real input, and runs each as a single matrix multiply over the live window (im2col),
which the CPU handles far better than a convolution over 1 to 4 positions. The result equals the plain
network up to float rounding; `fold_policy` checks that on a random input before returning.
"""
from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

from .live_conv import live_taps
from .policy import Policy


class FoldedConv1d(nn.Module):
    """A Conv1d specialised to one input length: x (B, Ci, L) -> (B, Co, Lo) as one matmul."""

    def __init__(self, conv: nn.Conv1d, length: int):
        super().__init__()
        (k,), (s,), (p,) = conv.kernel_size, conv.stride, conv.padding
        if conv.groups != 1 or conv.dilation != (1,):
            raise ValueError("only plain convolutions can be folded")
        lo, hi, self.out_len = live_taps(length, k, s, p)
        self.length, self.stride, self.k = length, s, hi - lo + 1
        # Explicit (left, right) padding that reproduces the original positions of the kept taps.
        self.pad = (p - lo, max(0, (self.out_len - 1) * s + self.k - (length + p - lo)))
        w = conv.weight.detach()[:, :, lo : hi + 1]  # (Co, Ci, k')
        # Flattened window index = ci * k' + m, matching unfold's layout.
        self.register_buffer("weight", w.reshape(w.shape[0], -1).t().contiguous())  # (Ci * k', Co)
        self.register_buffer("bias", conv.bias.detach().clone() if conv.bias is not None else torch.zeros(w.shape[0]))
        # Positions of the padded input that output j's window reads, windows concatenated: (Lo * k',).
        windows = torch.arange(self.out_len)[:, None] * s + torch.arange(self.k)[None, :]
        self.register_buffer("windows", windows.reshape(-1), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, ci, length = x.shape
        if length != self.length:
            raise RuntimeError(f"folded conv built for length {self.length}, got {length}")
        if self.out_len == 1 and self.pad == (0, 0) and self.k == length:
            cols = x.reshape(b, 1, ci * length)
        else:
            xp = F.pad(x, self.pad) if any(self.pad) else x
            # Window m of output j is xp[..., j * stride + m]: one gather of every window's positions, (B, Ci, Lo * k').
            # Same values as Tensor.unfold, but exportable to ONNX (unfold of a padded tensor is not), and one
            # operator where k' strided slices and a stack were several (docs/serving.md, Low precision).
            cols = xp[:, :, self.windows].reshape(b, ci, self.out_len, self.k)
            cols = cols.permute(0, 2, 1, 3).reshape(b, self.out_len, ci * self.k)
        return torch.addmm(self.bias, cols.reshape(-1, cols.shape[-1]), self.weight).reshape(b, self.out_len, -1).transpose(1, 2)


class FoldedConvTranspose1d(nn.Module):
    """A ConvTranspose1d specialised to one input length, as one matmul per input position set."""

    def __init__(self, conv: nn.ConvTranspose1d, length: int):
        super().__init__()
        (k,), (s,), (p,) = conv.kernel_size, conv.stride, conv.padding
        if conv.groups != 1 or conv.dilation != (1,) or conv.output_padding != (0,):
            raise ValueError("only plain transposed convolutions can be folded")
        self.length = length
        self.out_len = (length - 1) * s - 2 * p + k
        w = conv.weight.detach()  # (Ci, Co, k)
        ci, co = w.shape[:2]
        # Dense map from the flattened input (Ci * L) to the flattened output (Co * Lo): exact and small here.
        dense = torch.zeros(ci, length, co, self.out_len, dtype=w.dtype)
        for i in range(length):
            for o in range(self.out_len):
                m = o + p - i * s
                if 0 <= m < k:
                    dense[:, i, :, o] = w[:, :, m]
        self.register_buffer("weight", dense.reshape(ci * length, co * self.out_len).contiguous())
        bias = conv.bias.detach() if conv.bias is not None else torch.zeros(co)
        self.register_buffer("bias", bias[:, None].expand(co, self.out_len).reshape(-1).clone())
        self.co = co

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b = x.shape[0]
        if x.shape[2] != self.length:
            raise RuntimeError(f"folded transposed conv built for length {self.length}, got {x.shape[2]}")
        return torch.addmm(self.bias, x.reshape(b, -1), self.weight).reshape(b, self.co, self.out_len)


def _input_lengths(policy: Policy) -> dict[str, int]:
    """Runs one forward pass at the policy's horizon and records every conv's input length."""
    lengths: dict[str, int] = {}
    hooks = []

    def record(name: str):
        def hook(_mod, inputs, _out) -> None:
            lengths.setdefault(name, inputs[0].shape[-1])
        return hook

    for name, mod in policy.unet.named_modules():
        if isinstance(mod, (nn.Conv1d, nn.ConvTranspose1d)):
            hooks.append(mod.register_forward_hook(record(name)))
    spec = policy.spec
    p = next(policy.parameters())
    with torch.inference_mode():
        policy.unet(torch.zeros(1, spec.horizon, spec.action_dim, device=p.device), torch.zeros(1, device=p.device),
                    torch.zeros(1, _cond_dim(policy), device=p.device))
    for h in hooks:
        h.remove()
    return lengths


def _cond_dim(policy: Policy) -> int:
    return policy.spec.n_obs_steps * policy.encoder.feature_dim


def _set_submodule(root: nn.Module, name: str, new: nn.Module) -> None:
    parent_name, _, child = name.rpartition(".")
    parent = root.get_submodule(parent_name) if parent_name else root
    setattr(parent, child, new)


def fold_policy(policy: Policy, check: bool = True, atol: float = 1e-4) -> Policy:
    """A copy of `policy` whose U-Net convolutions are folded for its horizon (inference only)."""
    folded = copy.deepcopy(policy).eval().requires_grad_(False)
    for name, length in _input_lengths(folded).items():
        mod = folded.unet.get_submodule(name)
        new = FoldedConvTranspose1d(mod, length) if isinstance(mod, nn.ConvTranspose1d) else FoldedConv1d(mod, length)
        _set_submodule(folded.unet, name, new)
    if check:
        _check_equal(policy, folded, atol)
    return folded


def _check_equal(plain: Policy, folded: Policy, atol: float) -> None:
    spec = plain.spec
    p = next(plain.parameters())
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, spec.horizon, spec.action_dim, generator=g).to(p.device)
    t = torch.tensor([3.0, 60.0], device=p.device)
    cond = torch.randn(2, _cond_dim(plain), generator=g).to(p.device)
    with torch.inference_mode():
        diff = (plain.unet(x, t, cond) - folded.unet(x, t, cond)).abs().max().item()
    if not diff <= atol:
        raise RuntimeError(f"folded network differs from the plain one by {diff:.3g} (> {atol})")


def count_weights(module: nn.Module) -> int:
    """Weights the module's convolutions (folded or not) actually multiply."""
    total = 0
    for m in module.modules():
        if isinstance(m, (nn.Conv1d, nn.ConvTranspose1d)):
            total += m.weight.numel()
        elif isinstance(m, (FoldedConv1d, FoldedConvTranspose1d)):
            total += m.weight.numel()
    return total
