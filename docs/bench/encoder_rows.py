"""Where the point encoder's training pass spends its time, xyz against Fourier features, on trained bin-picking
checkpoints and 128 clouds of the demos (512 points): how many points per cloud are some channel's arg-max (the
rows that run again with autograd), and the median ms of the no-grad search over the whole cloud, the rows'
forward with autograd, and the backward (projection included), 10 passes after 2 warm-ups, bf16-rounded search
as fp-train --precision bf16 on a CPU without bf16 units. Needs the two probes' checkpoints (docs/RESULTS.md,
"Fourier features of the points on bin-picking"). Prints JSON (docs/training.md, --point-encoding).

    python docs/bench/encoder_rows.py > docs/bench/encoder-rows-fourier-avx2.json
"""
import json
import statistics
import time

import numpy as np
import torch

from flowpolicy.policy.checkpoint import load_checkpoint
from flowpolicy.policy.dataset import read_dataset

CHECKPOINTS = {"xyz": "runs/probes/shift2cm-steps4000-bf16/bin-picking/flowpolicy-s0.pt",
               "fourier": "runs/probes/fourier-shift2cm-steps4000-bf16/bin-picking/flowpolicy-s0.pt"}

torch.set_num_threads(2)
demos = read_dataset("runs/results/data/bin-picking.zarr").data
clouds_all = torch.from_numpy(np.asarray(demos["point_cloud"]))
pick = torch.randint(0, clouds_all.shape[0], (128,), generator=torch.Generator().manual_seed(0))
clouds = clouds_all[pick][:, :512, :3].float().contiguous()                   # (128, 512, 3)
states = torch.from_numpy(np.asarray(demos["state"]))[pick].float()           # (128, Ds)
offset = 512 * torch.arange(128).unsqueeze(1)
out = {}
for name, path in CHECKPOINTS.items():
    policy = load_checkpoint(path).policy
    enc, seen = policy.encoder.points, policy.encoder_points(clouds, states)         # as Policy.encode feeds it
    enc.train()
    enc.requires_grad_(True)
    enc.argmax_search = "bf16-rounded"
    times = {"search": [], "rows_forward": [], "backward": [], "total": []}
    for _ in range(12):
        t0 = time.perf_counter()
        with torch.no_grad():
            arg = torch.cat([enc._search(c, False)[0] for c in seen.split(enc.ARGMAX_CHUNK)])     # (128, C)
            rows, where = torch.unique(arg + offset, return_inverse=True)
        t1 = time.perf_counter()
        h = enc.mlp(enc.embed(seen.reshape(-1, 3)[rows]))
        loss = enc.projection(h.gather(0, where)).sum()
        t2 = time.perf_counter()
        loss.backward()
        t3 = time.perf_counter()
        for k, v in zip(times, (t1 - t0, t2 - t1, t3 - t2, t3 - t0)):
            times[k].append(1000 * v)
    out[name] = {"argmax_points_per_cloud_median": statistics.median(len(torch.unique(a)) for a in arg),
                 "rows": len(rows), **{k + "_ms": round(statistics.median(v[2:]), 1) for k, v in times.items()}}
print(json.dumps(out, indent=1))
