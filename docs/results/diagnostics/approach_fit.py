"""Does a checkpoint's plan depend on the scene where its demos' does? At each step t of the approach (0 to
--steps - 1), on every demo of a dataset, the policy's first executed action given that demo's own observations
at t (the same noise for every demo and step, so that only the observations differ) beside the demo's action at t; per step, over the demos, the spread (std) of the x and y
actions of both and their correlation (null where either does not vary). A step where the demos' actions
spread and the policy's do not is one where the policy plans the same move for different scenes. Prints JSON.

    python docs/results/diagnostics/approach_fit.py --ckpt C.pt --data D.zarr [--steps 25] > fit.json
"""
import argparse
import json

import numpy as np
import torch
import zarr

from flowpolicy.policy.checkpoint import load_checkpoint


def spread_and_correlation(policy_xy: np.ndarray, demo_xy: np.ndarray) -> dict:
    """(E, 2) actions of one step over E demos -> the std of each and their correlation per axis."""
    out = {}
    for i, axis in enumerate("xy"):
        p, d = policy_xy[:, i], demo_xy[:, i]
        varies = p.std() > 1e-6 and d.std() > 1e-6
        out[axis] = {"demo_std": round(float(d.std()), 4), "policy_std": round(float(p.std()), 4),
                     "correlation": round(float(np.corrcoef(p, d)[0, 1]), 3) if varies else None}
    return out


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--ckpt", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--steps", type=int, default=25)
    args = p.parse_args()
    policy = load_checkpoint(args.ckpt).policy.eval()
    spec = policy.spec
    g = zarr.open_group(args.data, mode="r")
    cloud, state, action = (np.asarray(g["data"][k]) for k in ("point_cloud", "state", "action"))
    starts = np.r_[0, g["meta"]["episode_ends"][:-1]]
    noise = torch.randn(1, spec.horizon, spec.action_dim, generator=torch.Generator().manual_seed(0))
    steps = []
    for t in range(args.steps):
        frames = starts[:, None] + np.clip(t + np.arange(1 - spec.n_obs_steps, 1), 0, None)[None, :]   # (E, To)
        with torch.inference_mode():
            planned = policy.predict_action(torch.from_numpy(cloud[frames][..., :spec.n_points, :]).float(),
                                            torch.from_numpy(state[frames]).float(),
                                            noise=noise.expand(len(starts), -1, -1))                       # (E, k, Da)
        steps.append({"step": t, **spread_and_correlation(planned[:, 0, :2].numpy(), action[starts + t, :2])})
    print(json.dumps({"ckpt": args.ckpt, "data": args.data, "n_obs_steps": spec.n_obs_steps,
                      "demos": len(starts), "steps": steps}, indent=1))


if __name__ == "__main__":
    main()
