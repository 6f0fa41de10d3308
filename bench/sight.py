"""fp-bench sight: what the policy's cloud shows of a Metaworld task's object and goal, layout by layout.

    fp-bench sight --tasks hand-insert,pick-place --layouts validation --episodes 5 --json sight.json

A policy can aim only at what its observation carries: the cloud (the task's crop, sampled to its point count)
and the robot state, which holds no goal. Per task and layout (the object's centre is the simulator state's 4:7,
the goal its last three entries): the points of the cloud within --radius cm of each, on the frame after reset
and on the frame after one step with a zero action, and how far each moves between layouts (max - min per axis,
cm). Metaworld moves its goal marker (the site "goal") to the goal in each step, so on the frame after reset the
marker can stand elsewhere: `marker_off_cm` is its distance from the goal on that frame (None without the site).
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

OBJECT, GOAL = slice(4, 7), slice(-3, None)


def near(points: np.ndarray, centre: np.ndarray, radius_m: float) -> int:
    """Points (N, 3) within radius_m of centre (3,)."""
    return int((np.linalg.norm(points - centre, axis=1) < radius_m).sum())


def marker_off_cm(env) -> float | None:
    """The goal marker's distance from the goal, cm; None where the scene has no "goal" site."""
    try:
        site = env.data.site("goal").xpos
    except KeyError:
        return None
    return round(100 * float(np.linalg.norm(site - env.full_state()[GOAL])), 1)


def layout_row(env, pipeline, radius_m: float) -> dict:
    """One layout, the env just reset: the figures of the frame after reset and of the frame after one step."""
    first, state = pipeline.observe().points, env.full_state()
    row = {"object": [round(float(v), 4) for v in state[OBJECT]], "goal": [round(float(v), 4) for v in state[GOAL]],
           "object_points": near(first, state[OBJECT], radius_m), "goal_points": near(first, state[GOAL], radius_m),
           "marker_off_cm": marker_off_cm(env)}
    env.step(np.zeros(env.action_dim, np.float32))
    stepped, state = pipeline.observe().points, env.full_state()
    row.update(goal_points_after_step=near(stepped, state[GOAL], radius_m), marker_off_cm_after_step=marker_off_cm(env))
    return row


def moves_cm(rows: list[dict], key: str) -> list[float]:
    xyz = np.array([r[key] for r in rows])
    return [round(float(v), 1) for v in 100 * (xyz.max(0) - xyz.min(0))]


def run(task_names: list[str], layouts: str, seeds: list[int], episodes: int, radius_m: float) -> dict:
    from flowpolicy.sim_worker.envs import make_env
    from flowpolicy.sim_worker.observation import ObsConfig, ObservationPipeline
    from flowpolicy.sim_worker.seeding import layout_seed
    from flowpolicy.sim_worker.tasks import resolve_task

    tasks = [resolve_task(name) for name in task_names]
    for t in tasks:
        if t.kind != "metaworld":
            raise ValueError(f"{t.name}: sight reads Metaworld's simulator state (the object at 4:7, the goal last)")
    out = {}
    for task in tasks:
        env = make_env(task)
        pipeline = ObservationPipeline(env, ObsConfig.for_task(task))
        rows = []
        try:
            for s in seeds:
                for i in range(episodes):
                    env.reset(layout_seed(s, i, layouts))
                    rows.append({"seed": s, "episode": i, **layout_row(env, pipeline, radius_m)})
        finally:
            pipeline.close()
            env.close()
        out[task.name] = {"n_points": task.family.n_points, "object_moves_cm": moves_cm(rows, "object"),
                          "goal_moves_cm": moves_cm(rows, "goal"),
                          **{k: [r[k] for r in rows] for k in ("object_points", "goal_points",
                                                               "goal_points_after_step", "marker_off_cm")},
                          "layouts": rows}
    return {"layout_stream": layouts, "seeds": seeds, "radius_cm": 100 * radius_m, "tasks": out}


def summary_lines(result: dict) -> list[str]:
    lines = []
    for name, t in result["tasks"].items():
        off = [v for v in t["marker_off_cm"] if v is not None]
        lines.append(f"{name}: object moves {t['object_moves_cm']} cm, points near it {t['object_points']}; goal "
                     f"moves {t['goal_moves_cm']} cm, points near it {t['goal_points']} after reset, "
                     f"{t['goal_points_after_step']} after one step"
                     + (f"; goal marker {min(off)}-{max(off)} cm off the goal after reset" if off else ""))
    return lines


def build_parser() -> argparse.ArgumentParser:
    from flowpolicy.sim_worker.seeding import LAYOUTS
    p = argparse.ArgumentParser(prog="fp-bench sight", description=__doc__.split("\n\n")[0],
                                epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", required=True, help="comma-separated Metaworld tasks")
    p.add_argument("--layouts", choices=sorted(LAYOUTS), default="validation")
    p.add_argument("--seeds", default="0", help="environment seeds, e.g. 0,1 (default 0)")
    p.add_argument("--episodes", type=int, default=5, help="layouts per seed (default 5)")
    p.add_argument("--radius", type=float, default=3.0, help="cm around the object's centre and the goal (default 3)")
    p.add_argument("--json")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from flowpolicy.sim_worker.cli_common import write_json
    from flowpolicy.sim_worker.seeding import parse_seeds
    from flowpolicy.user_errors import user_errors
    with user_errors("fp-bench sight"):
        if args.episodes < 1:
            raise ValueError("--episodes must be >= 1")
        result = run([t for t in args.tasks.split(",") if t], args.layouts, parse_seeds(args.seeds), args.episodes,
                     args.radius / 100)
        print("\n".join(summary_lines(result)))
        write_json(args.json, result)
        return 0


if __name__ == "__main__":
    sys.exit(main())
