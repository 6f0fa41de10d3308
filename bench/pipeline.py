"""fp-bench pipeline: per-step cost of the observation pipeline (env step, depth render, back-projection,
crop, FPS) at 84x84 and 128x128, from flowpolicy.sim_worker.obs_bench."""
from __future__ import annotations


def run(task: str = "button-press-wall", sizes=(84, 128), steps: int = 200) -> dict:
    from flowpolicy.sim_worker.obs_bench import bench
    out: dict = {"task": task}
    for size in sizes:
        r = bench(task, size, steps)
        m = r["median_ms"]
        out[str(size)] = {**{f"{k}_ms": v for k, v in m.items() if k != "total"}, "total_ms": m["total"],
                          "points_after_crop": r["median_points_after_crop"], "n_points": r["n_points"],
                          "steps": r["steps"]}
    return out
