"""fp-collect: scripted-expert demos -> DP3-layout zarr, or validate / import a DP3-format dataset.

    fp-collect --task door-open --out data/door-open.zarr
    fp-collect --check data/adroit-door.zarr [--task adroit-door]
    fp-collect --import-dp3 dp3/adroit_door_expert.zarr --task adroit-door --out data/adroit-door.zarr
"""

from __future__ import annotations

import argparse
import sys

from flowpolicy.sim_worker.cli_common import add_obs_args, obs_config_from_args
from flowpolicy.user_errors import fail, user_errors


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fp-collect", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--task", help="Metaworld task (door-open, assembly-v3, ...) or Adroit task (adroit-door, ...)")
    p.add_argument("--episodes", type=int, default=11,
                   help="demos to keep (default 11: fp-train trains on 10 and holds one out, as the results table)")
    p.add_argument("--out", help="output dataset folder (.zarr)")
    p.add_argument("--seed", type=int, default=0, help="run seed: episode i gets the demo layout of (seed, i)")
    p.add_argument("--max-steps", type=int, help="steps per episode (default: the task family's, 200 for Metaworld)")
    p.add_argument("--max-tries", type=int, help="give up after this many episodes (default 3 x --episodes)")
    p.add_argument("--min-success-steps", type=int, default=5, help="keep an episode if success held this many steps")
    p.add_argument("--depth", action="store_true", help="also store data/depth (T, H, W) metres")
    p.add_argument("--rgb", action="store_true", help="also store data/img (T, H, W, 3)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_obs_args(p)
    g = p.add_mutually_exclusive_group()
    g.add_argument("--check", metavar="ZARR", help="validate a DP3-format dataset and print its shapes")
    g.add_argument("--import-dp3", metavar="ZARR", help="validate a DP3-format dataset and copy it to --out")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    with user_errors("fp-collect"):
        if args.check:
            from flowpolicy.sim_worker.dp3_import import validate

            summary, _ = validate(args.check, args.task)
            print(f"ok: {summary.line()}")
            return 0
        if not args.task or not args.out:
            return fail("fp-collect", "--task and --out are required")
        if args.import_dp3:
            from flowpolicy.sim_worker.dp3_import import import_dp3

            summary = import_dp3(args.import_dp3, args.out, args.task)
            print(f"imported {summary.line()} -> {args.out}")
            return 0
        if args.episodes < 1:
            return fail("fp-collect", "--episodes must be >= 1")
        from flowpolicy.sim_worker.collect import collect

        cfg = obs_config_from_args(args, args.task)
        r = collect(args.task, args.episodes, args.out, seed=args.seed, obs=cfg, max_steps=args.max_steps,
                    max_tries=args.max_tries, min_success_steps=args.min_success_steps, depth=args.depth,
                    rgb=args.rgb, progress=not args.no_progress)
        state = "interrupted: " if r.interrupted else ""
        print(f"{state}kept {r.kept}/{r.tried} episodes (mean length {r.mean_length:.1f} steps) -> {r.out}")
        if r.interrupted:
            return 130
        return 0 if r.kept == args.episodes else 1  # the run fell short; not a usage error


if __name__ == "__main__":
    sys.exit(main())
