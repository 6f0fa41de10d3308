"""Convolutions over the few positions of a short action chunk, as one matrix multiply of the live taps.

At horizon 4 the U-Net runs at lengths 4, 2 and 1, so most kernel-5 taps only ever multiply zero padding
(at length 1 only the centre tap touches data). `live_taps` says which taps can reach real input;
`LiveTapConv1d` is an `nn.Conv1d` (same parameters, same state dict) whose training forward multiplies only
those taps, over every output's window at once (im2col), with autograd through the weight slice: the CPU
runs that far faster than a convolution over 1 to 4 positions, forward and backward (docs/training.md has the
figures). Outside training it is the stock convolution, so evaluation, export and `fold.py` see plain convs.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def live_taps(length: int, kernel: int, stride: int, padding: int) -> tuple[int, int, int]:
    """-> (first live tap, last live tap, output length) of a Conv1d on inputs of `length` positions."""
    out_len = (length + 2 * padding - kernel) // stride + 1
    live = [m for m in range(kernel) if any(0 <= j * stride + m - padding < length for j in range(out_len))]
    return live[0], live[-1], out_len


class LiveTapConv1d(nn.Conv1d):
    """x (B, Ci, L) -> (B, Co, Lo); in training, one addmm over the live taps' windows."""

    live = True   # False: the stock convolution in training too (fp-bench train's reference)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training and self.live) or self.groups != 1 or self.dilation != (1,) or self.padding_mode != "zeros":
            return super().forward(x)
        b, ci, length = x.shape
        (k,), (s,), (p,) = self.kernel_size, self.stride, self.padding
        lo, hi, out_len = live_taps(length, k, s, p)
        taps = hi - lo + 1
        weight = self.weight[:, :, lo : hi + 1].reshape(self.out_channels, ci * taps)   # (Co, Ci * k')
        if taps == 1 and s == 1 and out_len == length and p == lo:
            cols = x.transpose(1, 2).reshape(b * length, ci)                             # a 1x1 convolution
        else:
            # Explicit padding that keeps the kept taps at their original positions; window m of output j
            # is xp[..., j * s + m] (unfold's view), laid out for every output at once: (B * Lo, Ci * k').
            xp = F.pad(x, (p - lo, max(0, (out_len - 1) * s + taps - (length + p - lo))))
            cols = xp.unfold(2, taps, s).permute(0, 2, 1, 3).reshape(b * out_len, ci * taps)
        out = cols @ weight.t() if self.bias is None else torch.addmm(self.bias, cols, weight.t())
        # contiguous (B, Co, Lo), as a convolution's output: what follows (GroupNorm) would copy it anyway
        return out.reshape(b, out_len, self.out_channels).transpose(1, 2).contiguous()
