"""Cost of one observation step, stage by stage: env step, depth render, back-projection, crop, FPS.

    python -m flowpolicy.bench.obs_pipeline --task button-press-wall --sizes 84,128 --steps 200

The env is driven by its scripted expert (Metaworld) or random actions (Adroit) so the scene changes
as in a real episode. Reports medians over the steps (after 10 warm-up steps) and optionally JSON.
`fp-bench pipeline` is `run()`: the same at 84x84 and 128x128, in fp-bench's JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from flowpolicy.user_errors import user_errors

PROG = "python -m flowpolicy.bench.obs_pipeline"


def measure(task: str, size: int, steps: int, n_points: int | None = None, seed: int = 0) -> dict:
    """Per-stage medians (ms) of `steps` observation steps at size x size."""
    from flowpolicy.sim_worker.envs import make_env
    from flowpolicy.sim_worker.observation import ObsConfig, ObservationPipeline

    env = make_env(task)
    cfg = ObsConfig.for_task(env.task, image_size=size, n_points=n_points)
    pipe = ObservationPipeline(env, cfg)
    rng = np.random.default_rng(seed)
    rows, kept = [], []
    try:
        for ep in range(1000):
            env.reset(ep)
            for t in range(env.task.family.max_steps):
                a = env.expert_action() if env.has_expert else rng.uniform(-1, 1, env.action_dim)
                t0 = time.perf_counter()
                env.step(a)
                step_ms = (time.perf_counter() - t0) * 1e3
                t1 = time.perf_counter()
                o = pipe.observe()
                total = (time.perf_counter() - t1) * 1e3 + step_ms
                rows.append({"step": step_ms, **o.timings_ms, "total": total})
                kept.append(o.n_cropped)
                if len(rows) >= steps + 10:
                    break
            if len(rows) >= steps + 10:
                break
    finally:
        pipe.close()
        env.close()
    rows = rows[10:]
    med = {k: round(float(np.median([r[k] for r in rows])), 3) for k in rows[0]}
    return {"task": env.task.name, "image_size": size, "n_points": cfg.n_points, "steps": len(rows),
            "median_ms": med, "median_points_after_crop": int(np.median(kept[10:]))}


def run(task: str = "button-press-wall", sizes=(84, 128), steps: int = 200) -> dict:
    """fp-bench pipeline: {"task", "<size>": {"<stage>_ms", "total_ms", "points_after_crop", ...}}."""
    out: dict = {"task": task}
    for size in sizes:
        r = measure(task, size, steps)
        m = r["median_ms"]
        out[str(size)] = {**{f"{k}_ms": v for k, v in m.items() if k != "total"}, "total_ms": m["total"],
                          "points_after_crop": r["median_points_after_crop"], "n_points": r["n_points"],
                          "steps": r["steps"]}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--task", default="button-press-wall")
    p.add_argument("--sizes", default="84,128")
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--n-points", type=int)
    p.add_argument("--json")
    args = p.parse_args(argv)
    out = []
    with user_errors(PROG):  # an unknown task or missing GL: one line, no traceback
        for size in [int(s) for s in args.sizes.split(",")]:
            r = measure(args.task, size, args.steps, args.n_points)
            m = r["median_ms"]
            print(f"{r['task']} {size}x{size} -> {r['n_points']} points ({r['median_points_after_crop']} after crop), "
                  f"median over {r['steps']} steps: step {m['step']} + render {m['render']} + cloud {m['cloud']} "
                  f"+ crop {m['crop']} + fps {m['fps']} = {m['total']} ms", flush=True)
            out.append(r)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
