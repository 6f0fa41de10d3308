"""The scripted expert's success on evaluation layouts, through the episode runner.

    python -m flowpolicy.sim_worker.expert_check --tasks door-open,assembly,button-press-wall,drawer-open,hammer --episodes 10

Runs the full observation pipeline every step (as a policy run would), so it also checks that the
runner's success flag is reachable on each task. Prints one line per task and optionally JSON.
"""

from __future__ import annotations

import argparse
import sys

from flowpolicy.sim_worker.cli_common import write_json
from flowpolicy.user_errors import user_errors

DEFAULT_TASKS = "door-open,assembly,button-press-wall,drawer-open,hammer"


def check(task: str, episodes: int, seed: int, layouts: str = "eval", max_steps: int | None = None) -> dict:
    from flowpolicy.sim_worker.baselines import ExpertPolicy
    from flowpolicy.sim_worker.runner import EpisodeRunner, summarize

    runner = EpisodeRunner(task, max_steps=max_steps)
    try:
        policy = ExpertPolicy(runner.env)
        results = [runner.run_episode(policy, seed, i, layouts=layouts) for i in range(episodes)]
    finally:
        runner.close()
    return summarize(runner, results, policy, seeds=[seed], layouts=layouts, record=None)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="expert_check", description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default=DEFAULT_TASKS, help=f"comma-separated tasks (default {DEFAULT_TASKS})")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--demo-layouts", action="store_true", help="use the demo layout stream instead of evaluation's")
    p.add_argument("--max-steps", type=int)
    p.add_argument("--json", help="write {task: summary} here")
    args = p.parse_args(argv)
    out = {}
    with user_errors("expert_check"):
        for task in [t for t in args.tasks.split(",") if t.strip()]:
            s = check(task.strip(), args.episodes, args.seed, "demo" if args.demo_layouts else "eval", args.max_steps)
            firsts = [e["first_success_step"] for e in s["episodes"] if e["success"]]
            span = f", first success at steps {min(firsts)}-{max(firsts)}" if firsts else ""
            print(f"{s['task']}: {sum(e['success'] for e in s['episodes'])}/{s['n_episodes']} successful{span}; "
                  f"observation {s['obs_ms']['p50']} ms median", flush=True)
            out[s["task"]] = s
        write_json(args.json, out)
        return 0


if __name__ == "__main__":
    sys.exit(main())
