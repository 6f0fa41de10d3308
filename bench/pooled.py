"""fp-bench pooled: whether a checkpoint's point encoder sees the object at all, on the first frame of each layout.

    fp-bench pooled --ckpt bin-picking.pt --task bin-picking --layouts validation --episodes 10 --json pooled.json

The DP3 encoder max-pools a per-point MLP over the cloud, so a point shapes the condition only where it is some
channel's maximum (with `fp-train --point-pooling max+mean`, every point also shapes the mean-pooled copies of
those channels). Per layout (Metaworld; the object's centre is the simulator state's 4:7): the cloud's points
within --radius cm of the object, the share of the max-pooled channels whose maximum is one of them, and what the
policy does without them: each replaced by a copy of another point of the cloud (the same cloud size), the
largest change of the executed actions (same noise) and of the pooled features (relative to their norm).
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np

OBJECT = slice(4, 7)


def without_object(points: np.ndarray, near: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 3): the `near` points replaced by copies of the others, in order."""
    out, others = points.copy(), np.flatnonzero(~near)
    if len(others):
        out[near] = points[others[np.arange(near.sum()) % len(others)]]
    return out


def layout_figures(policy, points: np.ndarray, agent_pos: np.ndarray, obj: np.ndarray, radius_m: float) -> dict:
    """One frame's figures: points (N, 3), agent_pos (Ds,), the object's centre (3,)."""
    import torch
    near = np.linalg.norm(points - obj, axis=1) < radius_m
    enc, to = policy.encoder.points, policy.spec.n_obs_steps
    clouds = torch.from_numpy(np.stack([points, without_object(points, near)]))            # (2, N, 3)
    pos = torch.from_numpy(agent_pos)[None, None].expand(1, to, -1)
    with torch.inference_mode():
        seen = policy.encoder_points(clouds, torch.from_numpy(agent_pos))        # the encoder's input (2, N, 3)
        # the training's own arg-max search: before the last ReLU, so a channel clipped to 0 still names one point
        arg = enc._arg_max_points(seen[:1])[0].numpy()                                       # (C,)
        feats = enc(seen)                                                                    # (2, F)
        acts = [policy.predict_action(c[None, None].expand(1, to, -1, -1), pos,
                                      generator=torch.Generator().manual_seed(0)) for c in clouds]
    return {"object_points": int(near.sum()), "channels_won": round(float(near[arg].mean()), 4),
            "action_change": round(float((acts[0] - acts[1]).abs().max()), 5),
            "feature_change": round(float((feats[0] - feats[1]).norm() / feats[0].norm()), 5)}


def run(ckpt_path: str, task_name: str | None, layouts: str, seeds: list[int], episodes: int, radius_m: float) -> dict:
    import torch

    from flowpolicy.policy.checkpoint import load_checkpoint
    from flowpolicy.sim_worker.envs import make_env
    from flowpolicy.sim_worker.model_fit import pipeline_for_model
    from flowpolicy.sim_worker.observation import ObservationPipeline
    from flowpolicy.sim_worker.seeding import layout_seed
    from flowpolicy.sim_worker.tasks import resolve_task
    from flowpolicy.v1.spec import ModelSpec

    ckpt = load_checkpoint(ckpt_path)
    task = resolve_task(task_name or ckpt.task)
    if task.kind != "metaworld":
        raise ValueError(f"{task.name}: pooled reads Metaworld's simulator state (the object's centre at 4:7)")
    policy = ckpt.policy.eval()
    model = ModelSpec.from_policy(ckpt.spec, name=ckpt.name, task=ckpt.task, obs_meta=ckpt.obs_meta)
    env = make_env(task)
    pipeline = ObservationPipeline(env, pipeline_for_model(task, model))
    rows = []
    try:
        for s in seeds:
            for i in range(episodes):
                env.reset(layout_seed(s, i, layouts))
                o = pipeline.observe()
                rows.append({"seed": s, "episode": i, **layout_figures(policy, o.points, o.agent_pos,
                                                                         env.full_state()[OBJECT], radius_m)})
    finally:
        pipeline.close()
        env.close()
    med = {k: float(np.median([r[k] for r in rows])) for k in ("object_points", "channels_won", "action_change",
                                                               "feature_change")}
    return {"ckpt": ckpt_path, "task": task.name, "method": ckpt.method, "layout_stream": layouts, "seeds": seeds,
            "radius_cm": 100 * radius_m, "channels": ckpt.config.network.point_dims[-1],
            "pooling": ckpt.config.network.point_pooling, "encoding": ckpt.config.network.point_encoding,
            "median": med, "layouts_with_object_in_any_channel": sum(r["channels_won"] > 0 for r in rows),
            "layouts": rows, "torch_threads": torch.get_num_threads()}


def build_parser() -> argparse.ArgumentParser:
    from flowpolicy.sim_worker.seeding import LAYOUTS
    p = argparse.ArgumentParser(prog="fp-bench pooled", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True)
    p.add_argument("--task", help="default: the checkpoint's")
    p.add_argument("--layouts", choices=sorted(LAYOUTS), default="validation")
    p.add_argument("--seeds", default="0", help="environment seeds, e.g. 0,1 (default 0)")
    p.add_argument("--episodes", type=int, default=10, help="layouts per seed (default 10)")
    p.add_argument("--radius", type=float, default=3.0, help="cm around the object's centre (default 3)")
    p.add_argument("--json")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from flowpolicy.sim_worker.seeding import parse_seeds
    from flowpolicy.user_errors import user_errors
    with user_errors("fp-bench pooled"):
        if args.episodes < 1:
            raise ValueError("--episodes must be >= 1")
        result = run(args.ckpt, args.task, args.layouts, parse_seeds(args.seeds), args.episodes, args.radius / 100)
        text = json.dumps(result, indent=2)
        print(json.dumps({k: v for k, v in result.items() if k != "layouts"}, indent=2))
        if args.json:
            with open(args.json, "w") as f:
                f.write(text + "\n")
        return 0


if __name__ == "__main__":
    sys.exit(main())
