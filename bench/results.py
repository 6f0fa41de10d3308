"""fp-bench results: run whatever is missing of the declared run matrix, then rebuild the tables of docs/RESULTS.md.

    fp-bench results                      # every declared run, resumable; rebuilds the report's tables
    fp-bench results --list               # the matrix and what is done / pending
    fp-bench results --runs door-open/flowpolicy/s0 --runs door-open/ddim/s0
    fp-bench results --report-only        # only rebuild the tables from docs/results/*.json
    fp-bench results --next               # the next matrix instead (NEXT in bench/results_matrix.py)
    fp-bench results --test               # the test set (TEST in bench/results_matrix.py): the test-set table
    fp-bench results --test --demos 20    # the test set with 20 demos (TEST_MORE_DEMOS): its own table beside it
    fp-bench results --test --train-seed 1  # a second training seed (TEST_MORE_SEEDS): its table, seeds side by side
    fp-bench results --test --recipe shift2cm  # the test set at a later recipe (TEST_MORE_RECIPES): its own table
    fp-bench results --test --recipe fourier2-shift2cm --train-seed 1  # a recipe's second training seed
                                          # (TEST_MORE_RECIPE_SEEDS): its table, the recipe's seeds side by side
    fp-bench results --next --recipe shift2cm  # the development tasks at that recipe (NEXT_MORE_RECIPES)

The matrix is data: bench/results_matrix.py. A run's stages, each skipped when its output exists (so the matrix
resumes after an interruption, on another day or another machine):
    collect  fp-collect -> <work>/data/<task>.zarr           (demos + 1 held-out episode, shared by a task's runs)
    train    fp-train   -> <work>/<task>/<method>-s<seed>.pt  (resumes from its .state file)
    eval     fp-eval    -> <work>/<task>/<method>-s<seed>.eval.json
    record              -> <docs>/<task>__<method>__s<seed>.json, with the exact command of each stage
and once per task the scripted expert on the same episodes -> <docs>/<task>__expert.json. Success figures are the
env's success flags on the evaluation layouts of the eval seeds (disjoint from the demo layouts); nothing is tuned
on them. A rebuild rewrites only the report's tables, between their markers: its prose is written by people.
"""
from __future__ import annotations

import argparse
import fcntl
import importlib
import sys
import time
from contextlib import contextmanager
from dataclasses import fields, replace
from pathlib import Path

from . import results_matrix
from .results_report import build, build_test, wilson
from .results_stages import (EXPERT, Commands, Matrix, ResultsError, Run, Settings, ensure_evaluated, ensure_expert,
                             eval_argv, parse_run, read_header, read_json, record_run, sha256, shell, success,
                             write_json)

PROG = "fp-bench results"
WORK, DOCS, REPORT = "runs/results", "docs/results", "docs/RESULTS.md"
FLAGS = tuple(f.name for f in fields(Settings) if f.name != "demo_seed")    # the settings with a flag of their own
HELP = {"rollout_episodes": "in-training simulator episodes per eval point (0: none)",
        "delta_t": "FlowPolicy's consistency time gap", "eval_seeds": "e.g. 0,1,2",
        "point_encoding": "what the point encoder's MLP sees: xyz or fourier (fp-train --point-encoding)",
        "compile_search": "the encoder's arg-max search as one compiled graph (fp-train --compile-search)"}


def hhmm(text: str) -> tuple[int, int]:
    return tuple(time.strptime(text, "%H:%M")[3:5])


def seeds(text: str) -> tuple[int, ...]:
    from flowpolicy.sim_worker.seeding import parse_seeds
    try:
        return tuple(parse_seeds(text))
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


class Parser(argparse.ArgumentParser):
    def error(self, message: str):      # one line, not the usage block
        self.exit(2, f"{self.prog}: error: {message}\n")


def build_parser(data=results_matrix) -> argparse.ArgumentParser:
    p = Parser(prog=PROG, description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
               formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", action="append", metavar="TASK/METHOD/sSEED",
                   help="run only these (repeatable; default: the declared matrix)")
    p.add_argument("--list", action="store_true", help="print the matrix and each run's status, run nothing")
    p.add_argument("--report-only", action="store_true", help="only rebuild the report from the result JSONs")
    p.add_argument("--no-train-after", metavar="HH:MM", type=hhmm,
                   help="start no training stage once the UTC clock next reads this (tomorrow's if today's has passed)")
    p.add_argument("--next", action="store_true", help="the next matrix instead (NEXT in bench/results_matrix.py): "
                   "its own folders, settings and report")
    p.add_argument("--test", action="store_true", help="the test set instead (TEST in bench/results_matrix.py): "
                   "test tasks, never tuned on; its own folders and settings, the report's test-set table")
    p.add_argument("--train-seed", type=int, metavar="N",
                   help="with --test: the test table of training seed N (TEST_MORE_SEEDS; with --recipe, "
                   "TEST_MORE_RECIPE_SEEDS; default 0)")
    p.add_argument("--recipe", metavar="NAME",
                   help="with --test: the test table at the recipe declared under NAME (TEST_MORE_RECIPES); "
                   "with --next: the development tasks at it (NEXT_MORE_RECIPES)")
    p.add_argument("--work", help=f"datasets, checkpoints, eval logs (default {WORK})")
    p.add_argument("--docs", help=f"result JSONs (default {DOCS})")
    p.add_argument("--report", help=f"report whose tables to rebuild (default {REPORT})")
    p.add_argument("--ship", action="append", metavar="TASK/METHOD/sSEED=PATH",
                   help="export a finished run's checkpoint to PATH (default: the declared shipped ones; 'none')")
    g = p.add_argument_group("settings (default: the declared matrix's; a changed setting needs fresh --work/--docs)")
    for name in FLAGS:
        default = data.SETTINGS[name]
        if isinstance(default, bool):
            g.add_argument("--" + name.replace("_", "-"), action=argparse.BooleanOptionalAction, help=HELP.get(name))
            continue
        kind = int if default is None else {int: int, float: float, tuple: seeds}.get(type(default), str)
        g.add_argument("--" + name.replace("_", "-"), type=kind, help=HELP.get(name))
    return p


def shipped(args, data) -> dict:
    """--ship TASK/METHOD/sSEED=PATH (repeatable, 'none': nothing), else the declared shipped checkpoints."""
    if not args.ship:
        return {parse_run(r, data): Path(p) for r, p in data.SHIPPED.items()}
    pairs = [item.partition("=") for item in args.ship if item != "none"]
    if any(not sep or not path for _, sep, path in pairs):
        raise ValueError("bad --ship: use TASK/METHOD/sSEED=PATH or none")
    return {parse_run(r, data): Path(path) for r, _, path in pairs}


def matrix(args, data=results_matrix) -> Matrix:
    """The matrix the arguments name: the declared one (with their folders and settings) or the next one."""
    runs, defaults = tuple(parse_run(r, data) for r in data.RUNS), Settings(**data.SETTINGS)
    if args.next and args.test:
        raise ValueError("--next and --test name different matrices; give one")
    if args.test:
        decl, command = declared_test(args, data)
        return _own_matrix(args, decl, defaults, tuple(parse_run(r, data) for r in decl["runs"]), command, "--test")
    if not args.next:
        given = {k: getattr(args, k) for k in FLAGS if getattr(args, k) is not None}
        return Matrix(runs, replace(defaults, **given), Path(args.work or WORK), Path(args.docs or DOCS),
                      Path(args.report or REPORT), shipped(args, data))
    if args.recipe is not None:
        decl = declared_recipe(data, "NEXT_MORE_RECIPES", args.recipe, "next matrix")
        return _own_matrix(args, decl, defaults, tuple(parse_run(r, data) for r in decl["runs"]),
                           f"{PROG} --next --recipe {args.recipe}", "--next")
    if data.NEXT is None:
        raise ValueError("no next matrix is declared (NEXT in bench/results_matrix.py is None); "
                         "the declared matrix runs without --next")
    own_runs = tuple(parse_run(r, data) for r in data.NEXT["runs"]) if "runs" in data.NEXT else runs
    return _own_matrix(args, data.NEXT, defaults, own_runs, f"{PROG} --next", "--next")


def declared_recipe(data, table: str, recipe: str, what: str) -> dict:
    """The matrix declared under `recipe` in data.<table> (TEST_MORE_RECIPES or NEXT_MORE_RECIPES)."""
    more = getattr(data, table, {})
    if recipe not in more:
        raise ValueError(f"no {what} is declared at recipe {recipe!r} (declared: "
                         f"{', '.join(sorted(more)) or 'none'}; {table} in bench/results_matrix.py)")
    return more[recipe]


def declared_test(args, data) -> tuple[dict, str]:
    """-> the test table that --test (with --demos N: the one declared at N demos; with --train-seed N: the one
    declared at training seed N; with --recipe NAME: the one declared at that recipe, and with --train-seed N
    too, that recipe's at training seed N) names, and its command."""
    if args.recipe is not None:
        if args.demos is not None and args.demos != data.SETTINGS["demos"]:
            raise ValueError("--recipe and --demos name different test tables; give one")
        decl = declared_recipe(data, "TEST_MORE_RECIPES", args.recipe, "test table")
        if not args.train_seed:
            return decl, f"{PROG} --test --recipe {args.recipe}"
        more = getattr(data, "TEST_MORE_RECIPE_SEEDS", {})
        if (args.recipe, args.train_seed) not in more:
            seeds = ", ".join(str(n) for n in sorted({0, *(n for r, n in more if r == args.recipe)}))
            raise ValueError(f"no test table is declared at recipe {args.recipe!r} and training seed "
                             f"{args.train_seed} (declared seeds: {seeds}; TEST_MORE_RECIPE_SEEDS in "
                             "bench/results_matrix.py)")
        return more[(args.recipe, args.train_seed)], \
            f"{PROG} --test --recipe {args.recipe} --train-seed {args.train_seed}"
    if args.train_seed:
        more = getattr(data, "TEST_MORE_SEEDS", {})
        if args.demos is not None and args.demos != data.SETTINGS["demos"]:
            raise ValueError("--demos and --train-seed name different test tables; give one")
        if args.train_seed not in more:
            seeds = ", ".join(str(n) for n in sorted({0, *more}))
            raise ValueError(f"no test table is declared at training seed {args.train_seed} (declared: {seeds}; "
                             "TEST_MORE_SEEDS in bench/results_matrix.py)")
        return more[args.train_seed], f"{PROG} --test --train-seed {args.train_seed}"
    if args.demos is None or args.demos == data.SETTINGS["demos"]:
        return data.TEST, f"{PROG} --test"
    more = getattr(data, "TEST_MORE_DEMOS", {})
    if args.demos not in more:
        counts = ", ".join(str(n) for n in sorted({data.SETTINGS["demos"], *more}))
        raise ValueError(f"no test table is declared at {args.demos} demos (declared: {counts}; "
                         "TEST_MORE_DEMOS in bench/results_matrix.py)")
    return more[args.demos], f"{PROG} --test --demos {args.demos}"


def _own_matrix(args, decl: dict, defaults: Settings, runs: tuple, command: str, flag: str) -> Matrix:
    """A matrix declared with its own folders and settings (NEXT or TEST); the folder and setting flags would
    mix its files with another's, so they are refused (but --test --demos N, which names a test table)."""
    given = [f"--{k.replace('_', '-')}" for k in ("work", "docs", "report", "ship", *FLAGS)
             if getattr(args, k) is not None and not (flag == "--test" and k == "demos")]
    if given:
        raise ValueError(f"{flag} runs its matrix with its own folders and settings (bench/results_matrix.py); "
                         f"drop {' '.join(given)}")
    beside, against = (Path(DOCS) / decl[k] if k in decl else None for k in ("beside", "against"))
    return Matrix(runs, replace(defaults, **decl["settings"]), Path(decl["work"]), Path(DOCS) / decl["folder"],
                  Path(decl.get("report", REPORT)), {}, command, decl.get("tables", ""), beside, against,
                  decl.get("against_label", "the test set" if flag == "--test" else "the test recipe"))


# The module whose main() each program of the recorded command lines is (pyproject's console scripts): the
# stages run in this process what a user pasting the recorded command would run.
PROGRAMS = {"fp-collect": "sim_worker.collect_cli", "fp-train": "cli.train", "fp-eval": "sim_worker.eval_cli",
            EXPERT: "sim_worker.expert_check"}


def project_commands() -> Commands:
    """The project CLIs the stages run, by the program name their recorded command lines start with."""
    def main_of(module: str):
        return lambda argv: importlib.import_module(f"flowpolicy.{module}").main(argv)
    return {prog: main_of(module) for prog, module in PROGRAMS.items()}


@contextmanager
def run_lock(path: Path, peek: bool = False):
    """-> whether this process holds <path>.lock for the block: two `fp-bench results` never work on one run at
    once (both would resume its .state file). The OS drops the lock when its process ends, however it ends;
    `peek`: only look (no lock file is made)."""
    lock = path.with_name(path.name + ".lock")
    if peek and not lock.exists():
        yield True
        return
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a") as f:          # closing the file releases the lock
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        yield True


HALF_MIN_NUMEL = 4096   # weight tensors at least this large are stored as float16 in a shipped checkpoint


def ship(run: Run, dest: Path, m: Matrix, commands: Commands, log) -> None:
    """Exports a finished run's EMA weights alone to `dest` (the large ones as float16; the loader casts them
    back), then scores the file with one history frame per call, as fp-serve + sim_worker see it."""
    import copy

    from flowpolicy.policy.checkpoint import load_checkpoint, save_checkpoint
    rec = read_json(m.result(run))
    if not dest.exists() or read_header(dest)["provenance"].get("source_sha256") != rec["checkpoint"]["sha256"]:
        if not m.ckpt(run).exists():
            raise ResultsError(f"{m.ckpt(run)}: not there, and shipping {run.label} to {dest} exports it")
        ck = load_checkpoint(m.ckpt(run))
        half = copy.deepcopy(ck.policy)
        for p in half.parameters():                     # normalizer statistics are buffers: they stay float32
            if p.numel() >= HALF_MIN_NUMEL:
                p.data = p.data.half()
        prov = dict(ck.provenance, source_sha256=rec["checkpoint"]["sha256"], run=run.label, commands=rec["commands"],
                    storage=f"float16 for weight tensors >= {HALF_MIN_NUMEL} elements",
                    eval={k: rec[k] for k in ("success_per_seed", "episodes", "eval_seeds")})
        save_checkpoint(dest, half, task=ck.task, obs_meta=ck.obs_meta, provenance=prov)
        if dest.stat().st_size > 20 * 2**20:
            dest.unlink()
            raise ResultsError(f"{dest}: over the 20 MB limit for shipped checkpoints")
        log(f"shipped {run.label} -> {dest} ({dest.stat().st_size / 2**20:.1f} MB)")
    if rec.get("per_call", {}).get("shipped_sha256") != sha256(dest):
        out = m.ckpt(run, ".eval-per-call.json")
        argv = eval_argv(run, m.settings, dest, out) + ["--history", "per-call"]
        summary = ensure_evaluated(dest, out, argv, commands, log)
        rec["per_call"] = {**success(summary["per_seed_success_rate"], summary["episodes"]),
                           "command": shell("fp-eval", argv), "ckpt": str(dest), "shipped_sha256": sha256(dest)}
        write_json(m.result(run), rec)


def steps_done(run, m: Matrix) -> int:
    return read_header(m.ckpt(run))["provenance"].get("steps_done", 0) if m.ckpt(run).exists() else 0


def status(run, m: Matrix) -> str:
    if m.result(run).exists():
        return "done"
    with run_lock(m.ckpt(run), peek=True) as free:
        busy = "" if free else " (a process is on it)"
    done, steps = steps_done(run, m), m.settings.steps
    return ("pending" if not m.ckpt(run).exists() else "trained, not evaluated" if done == steps
            else f"training: step {done}/{steps} saved") + busy


def deadline(hm: tuple[int, int], now: float) -> float:
    """The epoch second of the first UTC HH:MM after `now`: a cutoff before the current time of day is the
    next day's, so that a run started late in the evening may stop after midnight."""
    day = now - now % 86400
    at = day + hm[0] * 3600 + hm[1] * 60
    return at if at > now else at + 86400


def run_all(m: Matrix, runs: list, commands: Commands, log, no_train_after: tuple[int, int] | None = None) -> None:
    """Runs, records and ships what is missing of `runs`; a run that another process is on is skipped."""
    stop_at = deadline(no_train_after, time.time()) if no_train_after else None
    for r in runs:
        if m.result(r).exists():
            continue
        if stop_at and time.time() >= stop_at and steps_done(r, m) != m.settings.steps:
            log(f"{r.label}: not started (past --no-train-after {'%02d:%02d' % no_train_after}); pending")
            continue
        with run_lock(m.ckpt(r)) as held:
            if not held:
                log(f"{r.label}: another process is working on it; skipped")
                continue
            # the wall clock in the log says how long a whole run takes (collect, train, evaluate)
            log(f"== {r.label} (started {time.strftime('%H:%M', time.gmtime())} UTC)")
            t0 = time.monotonic()
            rec = record_run(r, m, commands, log)
            lo, hi = wilson(rec["successes"], rec["episodes"])
            log(f"{r.label}: success {rec['success_mean']:.3f} ({rec['successes']}/{rec['episodes']}, 95% CI "
                f"{lo:.2f}-{hi:.2f}; std over env seeds {rec['success_std']:.3f}), {rec['train_seconds']:.0f} s "
                f"training, {(time.monotonic() - t0) / 60:.1f} min in all")
        with run_lock(m.docs / f"{r.task}__expert.json") as held:
            if held:
                ensure_expert(r.task, m, commands, log)
    for r, dest in m.shipped.items():
        if m.result(r).exists():
            ship(r, dest, m, commands, log)


def main(argv: list[str] | None = None, *, commands: Commands | None = None, data=results_matrix) -> int:
    """`commands`: the programs the stages run (default: the project CLIs); `data`: the matrix, as
    bench/results_matrix.py declares it."""
    args = build_parser(data).parse_args(argv)
    log = lambda msg: print(msg, flush=True)  # noqa: E731
    try:
        m = matrix(args, data)
        runs = list(dict.fromkeys(parse_run(r, data) for r in args.runs)) if args.runs else list(m.runs)
        if args.train_seed is not None and not args.test:
            raise ValueError("--train-seed names a test table; give it with --test")
        if args.recipe is not None and not (args.test or args.next):
            raise ValueError("--recipe names a test table or a next matrix; give it with --test or --next")
        strays = [r.label for r in runs if (r.task in data.TEST_TASKS) != args.test]
        if strays:
            raise ValueError(f"{strays[0]}: " + ("a development task; the test set (--test) runs test tasks only"
                                                 if args.test else "a test task: it runs with --test only"))
        off_seed = [r.label for r in runs if args.test and r.seed not in {d.seed for d in m.runs}]
        if off_seed:
            raise ValueError(f"{off_seed[0]}: not a run of this test table (its training seed: "
                             f"{', '.join(sorted({f's{d.seed}' for d in m.runs}))}; --train-seed names another)")
        if args.list:
            for r in runs:
                log(f"{r.label:36s} {status(r, m)}")
            return 0
        if not args.report_only:
            run_all(m, runs, commands or project_commands(), log, args.no_train_after)
        # the report covers the whole declared matrix (unrun rows show as pending) plus any extra runs
        if args.test:
            build_test(m.report, m.docs, list(m.runs), m.command, data, m.tables, m.beside, m.against,
                       m.against_label)
        else:
            build(m.report, m.docs, list(dict.fromkeys([*m.runs, *runs])), m.command, m.tables, m.against,
                  data.DEV_TASKS, m.against_label)
        log(f"report: {m.report}")
        return 0
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:
        raise                       # the reader went away: fp-bench's own handler ends quietly
    except (ResultsError, ValueError, OSError) as e:
        print(f"{PROG}: error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
