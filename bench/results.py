"""fp-bench results: run whatever is missing of the declared run matrix, then rebuild docs/RESULTS.md.

    fp-bench results                      # every declared run, resumable; rebuilds the report
    fp-bench results --list               # the matrix and what is done / pending
    fp-bench results --runs door-open/flowpolicy/s0 --runs door-open/ddim/s0
    fp-bench results --report-only        # rebuild docs/RESULTS.md and its plot from docs/results/*.json
    fp-bench results --next               # the same for the next matrix (NEXT, when one is declared), beside it

Each stage calls the project's own command (fp-collect, fp-train, fp-eval, expert_check) with the argv
that docs/RESULTS.md prints, and is skipped when its output already exists; an interrupted training
run continues from its .state file. Success figures are the env's success flags on the evaluation
layouts of seeds 0, 1, 2 (disjoint from the demo layouts); nothing is tuned on them.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import fields
from pathlib import Path

from .results_matrix import DECLARED, NEXT, SHIPPED, Layout, Run, Settings, parse_run, with_overrides
from .results_stages import (ResultsError, RunLock, ensure_evaluated, ensure_expert, ensure_per_call,
                             ensure_trained, read_ckpt_header, record_run, ship)

PROG = "fp-bench results"
WORK, DOCS, REPORT = "runs/results", "docs/results", "docs/RESULTS.md"
# The settings that have a flag of their own (the demo seed has none): argparse dests = Settings field names.
SETTINGS = tuple(f.name for f in fields(Settings) if f.name != "demo_seed")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--runs", action="append", type=parse_run, metavar="TASK/METHOD/sSEED",
                   help="run only these (repeatable; default: the declared matrix)")
    p.add_argument("--list", action="store_true", help="print the matrix and each run's status, run nothing")
    p.add_argument("--report-only", action="store_true", help="only rebuild the report from the result JSONs")
    p.add_argument("--no-train-after", metavar="HH:MM", help="start no training stage after this UTC time")
    p.add_argument("--next", action="store_true",
                   help="the next matrix instead (NEXT in bench/results_matrix.py: its own folders and settings); "
                        "docs/RESULTS.md is rebuilt too, it summarises the next matrix")
    p.add_argument("--work", help=f"datasets, checkpoints, eval logs (default {WORK})")
    p.add_argument("--docs", help=f"result JSONs (default {DOCS})")
    p.add_argument("--report", help=f"report to rebuild (default {REPORT})")
    p.add_argument("--ship", action="append", metavar="TASK/METHOD/sSEED=PATH",
                   help="export a finished run's checkpoint to PATH (default: the declared shipped ones; 'none')")
    g = p.add_argument_group("settings (default: the declared matrix's; a changed setting needs fresh --work/--docs)")
    g.add_argument("--preset"); g.add_argument("--steps", type=int); g.add_argument("--batch-size", type=int)
    g.add_argument("--n-points", type=int); g.add_argument("--demos", type=int); g.add_argument("--episodes", type=int)
    g.add_argument("--eval-seeds", help="e.g. 0,1,2"); g.add_argument("--max-steps", type=int)
    g.add_argument("--eval-every", type=int); g.add_argument("--threads", type=int); g.add_argument("--lr", type=float)
    g.add_argument("--warmup", type=int)
    g.add_argument("--rollout-episodes", type=int, help="in-training simulator episodes per eval point (0: none)")
    g.add_argument("--delta-t", type=float, help="FlowPolicy's consistency time gap")
    return p


def _after(hhmm: str | None) -> bool:
    if not hhmm:
        return False
    h, m = (int(x) for x in hhmm.split(":"))
    now = time.gmtime()
    return (now.tm_hour, now.tm_min) >= (h, m)


def _ships(args) -> dict[Run, Path]:
    if not args.ship:
        return {r: Path(p) for r, p in SHIPPED.items()}
    out = {}
    for item in args.ship:
        if item == "none":
            continue
        run, sep, path = item.partition("=")
        if not sep or not path:
            raise ValueError(f"bad --ship {item!r}: use TASK/METHOD/sSEED=PATH")
        out[parse_run(run)] = Path(path)
    return out


def status(run: Run, s: Settings, lay: Layout) -> str:
    if lay.result(run).exists():
        return "done"
    running = " (a process is on it)" if RunLock(lay.ckpt(run)).busy() else ""
    if lay.ckpt(run).exists():
        done = read_ckpt_header(lay.ckpt(run))["provenance"].get("steps_done", 0)
        return ("trained, not evaluated" if done == s.steps else f"training: step {done}/{s.steps} saved") + running
    return "pending" + running


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = lambda msg: print(msg, flush=True)  # noqa: E731
    try:
        if args.eval_seeds:
            args.eval_seeds = tuple(int(x) for x in args.eval_seeds.split(","))
        overrides = {k: getattr(args, k) for k in SETTINGS}
        main_lay = Layout(Path(args.work or WORK), Path(args.docs or DOCS), Path(args.report or REPORT))
        if args.next:
            if NEXT is None:
                raise ValueError("no next matrix is declared (NEXT in bench/results_matrix.py is None); "
                                 "the declared matrix runs without --next")
            given = [f"--{k.replace('_', '-')}" for k in ("work", "docs", "report", "ship", *SETTINGS)
                     if getattr(args, k) is not None]
            if given:
                raise ValueError(f"--next runs the next matrix with its own folders and settings (NEXT in "
                                 f"bench/results_matrix.py); drop {' '.join(given)}")
            s, lay, ships = NEXT.settings(), NEXT.layout(main_lay.docs), {}
        else:
            s, lay, ships = with_overrides(Settings(), **overrides), main_lay, _ships(args)
        runs = list(dict.fromkeys(args.runs or DECLARED))
        from . import results_report
        if args.list:
            for r in runs:
                log(f"{r.label:36s} {status(r, s, lay)}")
            return 0
        if not args.report_only:
            for r in runs:
                if lay.result(r).exists():
                    continue
                if not lay.ckpt(r).exists() or read_ckpt_header(lay.ckpt(r))["provenance"].get("steps_done") != s.steps:
                    if _after(args.no_train_after):
                        log(f"{r.label}: not started (past --no-train-after {args.no_train_after}); pending")
                        continue
                lock = RunLock(lay.ckpt(r))
                if not lock.acquire():
                    log(f"{r.label}: another process is working on it ({lock.path}); skipped")
                    continue
                try:
                    # The wall clock in the log says how long a whole run takes (collect, train, evaluate).
                    log(f"== {r.label} (started {time.strftime('%H:%M', time.gmtime())} UTC)")
                    t0 = time.monotonic()
                    header = ensure_trained(r, s, lay, log)
                    summary = ensure_evaluated(r, s, lay, log)
                    res = record_run(r, s, lay, header, summary)
                    log(f"{r.label}: success {res['success_mean']:.3f} +- {res['success_std']:.3f} "
                        f"({res['successes']}/{res['episodes']}), {res['train_seconds']:.0f} s training, "
                        f"{(time.monotonic() - t0) / 60:.1f} min in all")
                finally:
                    lock.release()
                expert_lock = RunLock(lay.expert_result(r.task))
                if expert_lock.acquire():
                    try:
                        ensure_expert(r.task, s, lay, log)
                    finally:
                        expert_lock.release()
            for r, dest in ships.items():
                if lay.result(r).exists():
                    ship(r, dest, lay, log)
                    ensure_per_call(r, s, lay, dest, log)
        # The report always covers the whole declared matrix (so unrun rows show as pending) plus any extra runs.
        results_report.build(lay, list(dict.fromkeys([*DECLARED, *runs])), s,
                             shipped={r: str(p) for r, p in ships.items()},
                             command=f"{PROG} --next" if args.next else PROG)
        log(f"report: {lay.report}")
        if args.next:           # the declared report summarises the next matrix
            results_report.build(main_lay, list(DECLARED), Settings(), shipped={r: str(p) for r, p in SHIPPED.items()})
            log(f"report: {main_lay.report}")
        return 0
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    except (ResultsError, ValueError, OSError) as e:
        print(f"{PROG}: error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
