"""fp-train: policy/train_cli's training command plus in-training simulator rollouts (the paper's
top-5 protocol figure, sim_worker/train_rollouts.py)."""
from __future__ import annotations

import argparse
import sys

from flowpolicy.policy import train_cli
from flowpolicy.sim_worker.train_rollouts import ROLLOUT_LAYOUTS, rollout_hook
from flowpolicy.user_errors import user_errors


def build_parser() -> argparse.ArgumentParser:
    p = train_cli.build_parser()
    g = p.add_argument_group("in-training rollouts (simulator)")
    g.add_argument("--rollout-episodes", type=int, default=0,
                   help="at each --eval-every point, also run this many simulator episodes of the task with the EMA "
                        "policy and record the success rate (the paper's top-5 protocol figure; default 0: off)")
    g.add_argument("--rollout-seed", type=int, default=0, help="environment seed of those episodes (default 0)")
    g.add_argument("--rollout-max-steps", type=int, help="steps per rollout episode (default: the task family's)")
    g.add_argument("--rollout-layouts", choices=ROLLOUT_LAYOUTS, default="eval",
                   help="layout stream of those episodes: eval (default, the paper's protocol) or validation "
                        "(a stream of its own, for choosing settings without touching the evaluation episodes)")
    return p


def make_on_eval(args, task: str, obs_meta: dict, spec):
    """The rollout hook for `policy.train.train`, or None without --rollout-episodes. Checks the task and the
    data's pipeline against the policy's spec now, so a mismatch is one line before training starts."""
    if not args.rollout_episodes:
        return None
    with user_errors("fp-train"):
        return rollout_hook(task, obs_meta, spec, episodes=args.rollout_episodes, seed=args.rollout_seed,
                            max_steps=args.rollout_max_steps, layouts=args.rollout_layouts)


def main(argv: list[str] | None = None) -> int:
    return train_cli.main(argv, parser=build_parser(), make_on_eval=make_on_eval)


if __name__ == "__main__":
    sys.exit(main())
