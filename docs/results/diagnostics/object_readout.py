"""Can a point encoder read where the object is? For --layouts layouts of a task (the validation stream), the
first frame's cloud from the observation pipeline and the object's xy from the simulator's state (Metaworld's
obs[4:6]); each encoder (cpu-small's per-point MLP widths, pooled over the points, then a linear head) is
trained to regress the object's xy from the cloud alone on the first layouts and scored on the rest (held-out
RMSE in cm beside the spread of the xy itself, which predicting the mean scores). The encoder is the policy's
PointEncoder with its projection to 64 features, trained as fp-train trains it (fp32 arg-max search), on the
clouds as the policy's encoder sees them with --frame normalized (each axis mapped to [-1, 1] over the training
clouds' range, as Policy.encode's point normalizer does; the default), so that an octave count means what
fp-train's does, or in metres with --frame metres. An encoder that cannot do this when told to cannot condition
a policy on it. Prints JSON.

    MUJOCO_GL=egl python docs/results/diagnostics/object_readout.py --task bin-picking [--layouts 400] > r.json

Encoders: "xyz-max" (DP3's: MLP on xyz, max-pooled), "xyz-max+mean", "fourier-max" (fp-train --point-encoding
fourier: the MLP on xyz and sin/cos(2^k pi xyz), k < 6, max-pooled), "fourierK-max" (k < K, fp-train
--fourier-octaves K). With --layouts 110 --heldout 100 the head learns from ten scenes, as a policy from ten demos.
"""
import argparse
import json
import time

import numpy as np
import torch
from torch import nn

from flowpolicy.policy.config import PRESETS
from flowpolicy.policy.encoder import PointEncoder
from flowpolicy.policy.normalizer import RangeNormalizer
from flowpolicy.sim_worker.envs import make_env
from flowpolicy.sim_worker.observation import ObsConfig, ObservationPipeline
from flowpolicy.sim_worker.seeding import layout_seed

NET = PRESETS["cpu-small"]


def readout(encoding: str, pooling: str) -> nn.Module:
    """points (B, N, 3) -> object xy (B, 2), standardised: the policy's point encoder, then a linear head."""
    base = encoding.rstrip("0123456789")                                   # "fourier4" -> fourier, 4 octaves
    octaves = int(encoding[len(base):] or NET.fourier_octaves)
    return nn.Sequential(PointEncoder(NET.point_dims, NET.point_out_dim, pooling, base, octaves),
                         nn.Linear(NET.point_out_dim, 2))


def first_frames(task: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n layouts of the validation stream -> clouds (n, N, 3) and the object's xy (n, 2)."""
    env = make_env(task)
    pipeline = ObservationPipeline(env, ObsConfig.for_task(task))
    clouds, xy = [], []
    for i in range(n):
        env.reset(layout_seed(0, i, "validation"))
        clouds.append(pipeline.observe().points)
        xy.append(env.full_state()[4:6])
    pipeline.close()
    env.close()
    return np.stack(clouds).astype(np.float32), np.stack(xy).astype(np.float32)


def fit(name: str, clouds: torch.Tensor, xy: torch.Tensor, n_train: int, steps: int, seed: int = 0) -> dict:
    encoding, pooling = name.split("-")
    torch.manual_seed(seed)                                                # weights and batches
    model = readout(encoding, pooling)
    mean, std = xy[:n_train].mean(0), xy[:n_train].std(0)
    target = (xy - mean) / std
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    t0 = time.perf_counter()
    for _ in range(steps):
        batch = torch.randint(0, n_train, (32,))
        loss = nn.functional.mse_loss(model(clouds[batch]), target[batch])
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        predicted = model(clouds) * std + mean
    err = (predicted - xy).square().sum(-1)                                # (n,) squared metres
    return {"encoder": name, "train_rmse_cm": round(100 * err[:n_train].mean().sqrt().item(), 2),
            "heldout_rmse_cm": round(100 * err[n_train:].mean().sqrt().item(), 2),
            "fit_s": round(time.perf_counter() - t0, 1)}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--task", default="bin-picking")
    p.add_argument("--layouts", type=int, default=400)
    p.add_argument("--heldout", type=int, default=100)
    p.add_argument("--steps", type=int, default=1500)
    p.add_argument("--encoders", default="xyz-max,xyz-max+mean,fourier-max")
    p.add_argument("--seed", type=int, default=0, help="the fits' torch seed (the layouts stay the same)")
    p.add_argument("--frame", choices=("normalized", "metres"), default="normalized",
                   help="the encoders' input: the policy's normalized coordinates (default) or metres")
    args = p.parse_args()
    torch.set_num_threads(2)
    clouds, xy = first_frames(args.task, args.layouts)
    n_train = args.layouts - args.heldout
    if not (xy[:n_train].std(0) > 0).all():
        raise SystemExit(f"object_readout: {args.task}'s object x-y (obs[4:6]) does not vary over these layouts; "
                         "nothing to read out")
    spread = 100 * float(np.sqrt(((xy[n_train:] - xy[:n_train].mean(0)) ** 2).sum(-1).mean()))
    seen = torch.from_numpy(clouds)
    if args.frame == "normalized":
        seen = RangeNormalizer(3).fit(seen[:n_train]).normalize(seen)
    results = [fit(name, seen, torch.from_numpy(xy), n_train, args.steps, args.seed)
               for name in args.encoders.split(",")]
    print(json.dumps({"task": args.task, "layouts": args.layouts, "heldout": args.heldout, "steps": args.steps,
                      "seed": args.seed, "frame": args.frame,
                      "points": int(clouds.shape[1]),
                      "predict_the_mean_rmse_cm": round(spread, 2), "encoders": results}, indent=1))


if __name__ == "__main__":
    main()
