"""fp-eval: evaluate a checkpoint in-process (no server) on fresh evaluation layouts.

    fp-eval --ckpt model.pt --task door-open --episodes 20 --seeds 0,1,2 --json out.json

--seeds are environment seeds: episode i under seed s gets the layout of (s, i) on the evaluation
stream, so two runs with the same seeds see the same layouts, and never the demo layouts. --layouts
validation draws from a third stream, for choosing settings without touching the evaluation episodes.
"""

from __future__ import annotations

import argparse
import sys

from flowpolicy.sim_worker.cli_common import add_obs_args, write_json
from flowpolicy.sim_worker.seeding import LAYOUTS
from flowpolicy.user_errors import fail, user_errors
from flowpolicy.v1.spec import ModelSpec

BACKENDS = ("auto", "onnx", "folded", "eager", "bf16", "int8")  # flowpolicy.policy.backends.BACKENDS (no torch here)



def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fp-eval", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--ckpt", required=True, help="FlowPolicy checkpoint (.pt, safetensors)")
    p.add_argument("--task", help="task to run (default: the checkpoint's task)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per seed (default 20)")
    p.add_argument("--seeds", default="0,1,2",
                   help="environment seeds, e.g. 0,1,2 or 0-4 (default 0,1,2: 60 episodes, the results table's)")
    p.add_argument("--json", help="write the summary here")
    p.add_argument("--record", help="write a video (.mp4 or .gif) of the first episode(s), or a .png contact sheet of them")
    p.add_argument("--record-episodes", type=int, default=1, help="episodes to put in the video (default 1)")
    p.add_argument("--record-failures", action="store_true",
                   help="put only failed episodes in the video: the first --record-episodes of them")
    p.add_argument("--trace", metavar="PATH.npz",
                   help="write every step's simulator state and executed action here (flowpolicy.sim_worker.trace), "
                        "to read what the policy did offline, e.g. fp-bench grasp")
    p.add_argument("--max-steps", type=int, help="steps per episode (default: the task family's)")
    p.add_argument("--full-episodes", action="store_true", help="run every episode to max steps (default: stop at success)")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    p.add_argument("--backend", default="eager", choices=BACKENDS,
                   help="what runs the forward pass, as fp-serve's --backend (default eager: the network as "
                        "trained); bf16 / int8 fall back to fp32 unless they pass the accuracy gate")
    p.add_argument("--flow-steps", type=int, metavar="N",
                   help="FlowPolicy only: network evaluations per action chunk (default: the checkpoint's, 1, "
                        "the paper's one step); N > 1 integrates the same field in N Euler steps, to measure "
                        "what sampling in one step costs (backends eager and folded, which run the torch network)")
    p.add_argument("--action-steps", type=int, metavar="N",
                   help="actions executed per call: the first N of the checkpoint's (default: all it was trained "
                        "to execute, fp-train --n-action-steps); fewer re-plan from a fresh observation more often")
    p.add_argument("--threads", type=int, default=1,
                   help="torch intra-op threads (default 1: rendering and inference alternate in this process, "
                        "and spinning OpenMP threads on a busy CPU cost more than they give for small nets)")
    p.add_argument("--noise-seed", type=int, default=0, help="seed of the sampler's noise (default 0)")
    p.add_argument("--layouts", choices=sorted(LAYOUTS), default="eval",
                   help="layout stream: eval (default; what results report), validation (for choosing settings), "
                        "demo (the training layouts)")
    p.add_argument("--demo-layouts", dest="layouts", action="store_const", const="demo", help="same as --layouts demo")
    p.add_argument("--history", choices=["consecutive", "per-call"], default="consecutive",
                   help="frames in the policy's history: the steps just before each call (as in training "
                        "windows, default) or one per call (what a policy server sees)")
    p.add_argument("--allow-mismatch", action="store_true", help="run although the pipeline differs from the training data")
    p.add_argument("--no-progress", action="store_true")
    add_obs_args(p)
    return p


class PerCallHistory:
    """The same policy without ``observe``: its history gets one frame per call, as on a server."""

    def __init__(self, policy):
        self.policy, self.n_obs_steps = policy, policy.n_obs_steps

    def reset(self):
        self.policy.reset()

    def act(self, points, agent_pos):
        return self.policy.act(points, agent_pos)

    def describe(self) -> dict:
        return self.policy.describe()


def print_summary(s: dict, prefix: str = "") -> None:
    lat = s["latency_ms"]
    per_seed = ", ".join(f"seed {k}: {v:.2f}" for k, v in s["per_seed_success_rate"].items() if v is not None)
    print(f"{prefix}{s['task']}: success {s['success_rate']:.3f} over {s['n_episodes']} episodes ({per_seed}); "
          f"policy latency p50 {lat['p50']} ms, p90 {lat['p90']} ms, p99 {lat['p99']} ms; {s['steps_per_s']} steps/s")
    if "recorded_episodes" in s:
        eps = ", ".join(f"seed {e['seed']} episode {e['episode']}" for e in s["recorded_episodes"]) or "none (no failure)"
        print(f"{prefix}recorded in {s['record'] or '(nothing written)'}: {eps}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    with user_errors("fp-eval"):
        from flowpolicy.sim_worker.cli_common import obs_overrides
        from flowpolicy.sim_worker.model_fit import pipeline_for_model, require_fit
        from flowpolicy.sim_worker.local_policy import LocalPolicy
        from flowpolicy.sim_worker.runner import run_episodes
        from flowpolicy.sim_worker.seeding import parse_seeds
        from flowpolicy.sim_worker.tasks import resolve_task

        import torch

        torch.set_num_threads(max(1, args.threads))
        seeds = parse_seeds(args.seeds)
        if args.episodes < 1:
            return fail("fp-eval", "--episodes must be >= 1")
        if args.record_failures and not args.record:
            return fail("fp-eval", "--record-failures needs --record PATH (.mp4, .gif or .png)")
        policy = LocalPolicy(args.ckpt, device=args.device, noise_seed=args.noise_seed, backend=args.backend,
                             flow_steps=args.flow_steps, action_steps=args.action_steps)
        task = resolve_task(args.task or policy.ckpt.task)
        s = policy.spec
        model = ModelSpec.from_policy(s, name=policy.ckpt.name, task=policy.ckpt.task, obs_meta=policy.obs_meta)
        cfg = pipeline_for_model(task, model, obs_overrides(args))
        from flowpolicy.sim_worker.envs import make_env
        env = make_env(task)
        dims = (env.state_dim, env.action_dim)
        env.close()
        for w in require_fit(cfg, task, *dims, model, allow_mismatch=args.allow_mismatch):
            print(f"fp-eval: warning: {w}", file=sys.stderr)
        if args.history == "per-call":
            policy = PerCallHistory(policy)
        summary = run_episodes(task, policy, seeds=seeds, episodes=args.episodes, obs=cfg,
                               layouts=args.layouts, max_steps=args.max_steps,
                               stop_on_success=not args.full_episodes, record=args.record,
                               record_episodes=args.record_episodes, record_failures=args.record_failures,
                               progress=not args.no_progress, trace=args.trace)
        print_summary(summary)
        write_json(args.json, summary)
        return 0


if __name__ == "__main__":
    sys.exit(main())
