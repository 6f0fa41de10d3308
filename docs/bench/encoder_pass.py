"""The point encoder's training pass (forward + backward) on 128 clouds of 512 points, cpu-small widths, side by
side: max-pooling; max+mean with the drawn mean's rows gathered as (B, m, C) (kept: its backward scatters) or
summed by cloud with index_add (its backward a gather); max+mean with autograd through the whole cloud; max on
Fourier features of the points. Prints the median ms of 30 interleaved passes as JSON (docs/training.md,
--point-pooling and --point-encoding).

    python docs/bench/encoder_pass.py > docs/bench/encoder-pass-fourier-avx2.json   (encoder-pass-avx2.json: before
                                                                                  the Fourier row)
"""
import json
import statistics
import time

import torch

from flowpolicy.policy.encoder import PointEncoder


class IndexAdd(PointEncoder):
    """max+mean, the drawn rows summed by cloud: each row belongs to one cloud and is drawn at most once."""

    def _pooled_for_training(self, points):
        b, n = points.shape[:2]
        with torch.no_grad():
            found = [self._search(c, True) for c in points.split(self.ARGMAX_CHUNK)]
            offset = n * torch.arange(b).unsqueeze(1)
            drawn = torch.rand(b, n).argsort(dim=1)[:, :self.MEAN_GRAD_POINTS]
            key = torch.cat([torch.cat([a for a, _ in found]) + offset, drawn + offset], dim=1)
            rows, where = torch.unique(key, return_inverse=True)
        h = self.mlp(points.reshape(b * n, -1)[rows])
        c = h.shape[1]
        weight = torch.zeros(len(rows), 1)
        weight[where[:, c:].flatten()] = 1.0 / where[:, c:].shape[1]
        dm = h.new_zeros(b, c).index_add_(0, torch.div(rows, n, rounding_mode="floor"), h * weight)
        mean = torch.cat([m for _, m in found]) + dm - dm.detach()
        return torch.cat([h.gather(0, where[:, :c]), mean], dim=-1)


torch.manual_seed(0)
x = torch.rand(128, 512, 3) * 0.5
whole = PointEncoder((64, 128, 256), 64, "max+mean")
whole.argmax_backward = False
encoders = {"max": PointEncoder((64, 128, 256), 64),
            "max+mean drawn, gathered (kept)": PointEncoder((64, 128, 256), 64, "max+mean"),
            "max+mean drawn, index_add": IndexAdd((64, 128, 256), 64, "max+mean"),
            "max+mean, autograd through the whole cloud": whole,
            "max, fourier features": PointEncoder((64, 128, 256), 64, encoding="fourier")}
times = {k: [] for k in encoders}
for r in range(32):
    for k, e in encoders.items():
        e.train()
        t = time.perf_counter()
        e(x).sum().backward()
        times[k].append(1000 * (time.perf_counter() - t))
print(json.dumps({k: round(statistics.median(v[2:]), 1) for k, v in times.items()}, indent=1))
