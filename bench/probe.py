"""fp-bench probe: try one training setting on one task and score it on the validation layouts.

    fp-bench probe --task drawer-open --method flowpolicy --name b16 -- --batch-size 16 --steps 4000
    fp-bench probe --task pick-place-wall --name demos20 --demos 20 -- --steps 4000 --precision bf16
    fp-bench probe --task bin-picking --name b16 --action-steps 1 -- --batch-size 16 --steps 4000

Settings are chosen on these probes, never on the evaluation episodes of the results table: the probe trains
on the matrix's own dataset (the same 10 demos; another --demos or fp-train --n-points collects its own, the
same layouts first) with the matrix's settings, overridden by the fp-train arguments after `--`, then runs
`fp-eval --layouts validation` (a layout stream disjoint from both the demo and the evaluation layouts) with a
--trace of its episodes, whose grasps (fp-bench grasp: where the gripper first closes) the record sums up. Each
finished probe writes a small JSON under docs/results/probes/, which the results report lists, with commands that
repeat it exactly (its `probe` command names every fp-train setting, not only the changed ones); a second call
with the same name reuses the checkpoint and the evaluation. --action-steps N scores the same checkpoint executing
only the first N actions of each call (an evaluation setting: its record is <name>-act<N>, beside <name>'s).
Only development tasks are probed (DEV_TASKS in bench/results_matrix.py).
"""
from __future__ import annotations

import argparse
import re
import sys
import time
from dataclasses import replace
from pathlib import Path

from . import results_matrix
from .results import Parser, project_commands, seeds
from .results_report import SPEC_FIELDS, load_probes, probe_table
from .results_stages import (Commands, ResultsError, Run, Settings, collect_argv, ensure_evaluated, ensure_trained,
                             eval_argv, flow_settings, machine, parse_run, sha256, shell, success, train_argv,
                             training_history, write_json)

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
# fp-train options that the probe's own options set: the rest of its fp-train argv, after `fp-bench probe --`, is
# every setting of the probe, so that its recorded command repeats it even after the matrix's settings change
OWN = ("--data", "--out", "--method", "--seed")


def positive(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}")
    return int(text)


def without(argv: list[str], options) -> list[str]:
    """`argv` less the `options` and their values."""
    out, i = [], 0
    while i < len(argv):
        n = 2 if i + 1 < len(argv) and not argv[i + 1].startswith("--") else 1
        out += [] if argv[i] in options else argv[i:i + n]
        i += n
    return out


def override(base: list[str], extra: list[str]) -> list[str]:
    """`base` argv with the options of `extra` instead of its own, so the recorded command names each once."""
    return without(base, {a for a in extra if a.startswith("--")}) + extra


def dataset_points(data: Path) -> int | None:
    """How many points per frame a collected dataset holds (its observation attrs); None if not collected."""
    if not data.exists():
        return None
    import zarr
    return int(zarr.open_group(str(data), mode="r").attrs["observation"]["n_points"])


def probe_argvs(run: Run, s: Settings, data: Path, ckpt: Path, out: Path, extra: list[str]) -> tuple[list, list]:
    """-> (fp-train argv, fp-eval argv): the matrix's training command with the extra fp-train arguments."""
    train = override(train_argv(run, replace(s, rollout_episodes=0), data, ckpt), extra)
    return train, eval_argv(run, s, ckpt, out) + ["--layouts", "validation", "--trace", str(trace_path(out))]


def trace_path(out: Path) -> Path:
    return out.with_suffix(".trace.npz")


def grasp_figures(trace: Path, data: Path) -> dict | None:
    """fp-bench grasp's summaries of the probe's episodes and of its demos; None without a Metaworld trace
    (an evaluation written before probes kept one)."""
    from .grasp import demo_rows, summarize, trace_rows
    lift = 0.02
    try:
        out = {"lift_cm": 100 * lift, "policy": summarize(trace_rows(str(trace), lift))}
    except ValueError:
        return None
    try:
        out["demos"] = summarize(demo_rows(str(data), lift))
    except ValueError:
        pass
    return out


def probe_data(task: str, s: Settings, data_work: Path, extra: list[str], demos: int | None) -> tuple[Settings, Path]:
    """-> (the probe's settings, its dataset): the matrix's <data_work>/data/<task>.zarr, or, for another point
    count (`--n-points` in `extra`) or number of demos than it holds, demos collected for the probe with the same
    demo seed (the same layouts first) in <task>-<n>pts.zarr, <task>-<d>demos.zarr or <task>-<n>pts-<d>demos.zarr."""
    data = data_work / "data" / f"{task}.zarr"
    n_points = int(extra[extra.index("--n-points") + 1]) if "--n-points" in extra[:-1] else s.n_points
    suffix = ""
    if n_points != (dataset_points(data) or s.n_points):
        s, suffix = replace(s, n_points=n_points), f"-{n_points}pts"
    if demos is not None and demos != s.demos:
        s, suffix = replace(s, demos=demos), f"{suffix}-{demos}demos"
    return s, data.with_name(f"{task}{suffix}.zarr")


def run_probe(run: Run, s: Settings, name: str, data_work: Path, work: Path, docs: Path, extra: list[str],
              commands: Commands, log=print, demos: int | None = None,
              action_steps: int | None = None) -> tuple[dict, Path]:
    """Trains and scores one probe -> (its record, <docs>/<task>__<method>__s<seed>__<name>.json, where it is),
    on the dataset of `probe_data` (`demos`: training demos, default the matrix's); `action_steps`: fp-eval
    --action-steps, the record then <name>-act<N>."""
    from flowpolicy.policy.config import NetworkConfig
    ckpt = work / name / run.task / f"{run.method}-s{run.seed}.pt"
    s, data = probe_data(run.task, s, data_work, extra, demos)
    act = "" if action_steps is None else f"-act{action_steps}"
    out = ckpt.with_suffix(f".validation{act}.json")
    train, evaluate = probe_argvs(run, s, data, ckpt, out, extra)
    evaluate += [] if action_steps is None else ["--action-steps", str(action_steps)]
    header = ensure_trained(run.task, s, data, ckpt, train, commands, log,
                            hint="choose another --name or delete that folder")
    summary = ensure_evaluated(ckpt, out, evaluate, commands, log)
    if summary.get("layout_stream") != "validation":
        raise ResultsError(f"{out}: not an evaluation on the validation layouts; delete it to rerun")
    prov, tc, history = header["provenance"], header["provenance"]["train"], training_history(ckpt)
    probe = ["--task", run.task, "--method", run.method, "--seed", str(run.seed), "--name", name, "--data-work",
             str(data_work), *(["--demos", str(s.demos)] if demos is not None else []),
             *(["--action-steps", str(action_steps)] if action_steps is not None else []), "--", *without(train, OWN)]
    rec = {"name": name + act, "task": run.task, "method": run.method, "train_seed": run.seed,
           "steps": prov["steps_done"],
           "batch_size": tc["batch_size"], "lr": tc["lr"], "warmup": tc["warmup_steps"],
           "demos": prov.get("train_episodes"),
           **flow_settings(header["config"]), "crop": (header.get("obs_meta") or {}).get("crop"),
           **{k: header["config"]["spec"][k] for k in SPEC_FIELDS},
           "train_seconds": prov["train_seconds"], "precision": tc.get("precision", "fp32"),
           "augment_shift": tc.get("augment_shift", 0.0),
           "point_pooling": header["config"]["network"].get("point_pooling", "max"),
           "point_encoding": header["config"]["network"].get("point_encoding", "xyz"),
           "fourier_octaves": header["config"]["network"].get("fourier_octaves", NetworkConfig.fourier_octaves),
           "compile_search": tc.get("compile_search", False),
           "point_frame": "hand" if header["config"]["network"].get("hand_xyz") else "world",
           "final_val_mse": next((r["val_mse"] for r in reversed(history) if r.get("val_mse") is not None), None),
           "validation": {**success(summary["per_seed_success_rate"], summary["episodes"]),
                          "layout_stream": "validation"},
           "inference_ms_p50": summary["latency_ms"]["p50"], "history": history,
           **({} if action_steps is None else {"action_steps": summary["policy"]["executed_steps"]}),
           "grasp": grasp_figures(trace_path(out), data),
           "checkpoint": {"path": str(ckpt), "sha256": sha256(ckpt), "data_hash": prov.get("data_hash"),
                          "argmax_search": prov.get("argmax_search")},
           "commands": {"collect": shell("fp-collect", collect_argv(run.task, s, data)),
                        "train": shell("fp-train", train), "eval": shell("fp-eval", evaluate),
                        "probe": shell("fp-bench probe", probe)},
           "machine": machine(), "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    path = docs / f"{run.task}__{run.method}__s{run.seed}__{name}{act}.json"
    write_json(path, rec)
    return rec, path


def build_parser(data=results_matrix) -> Parser:
    p = Parser(prog="fp-bench probe", description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
               formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--task", help="a development task (its dataset is the results matrix's)")
    p.add_argument("--method", choices=data.METHODS, default="flowpolicy")
    p.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    p.add_argument("--name", help="probe name, e.g. b16-dt0.1 (letters, digits, . _ -)")
    p.add_argument("--demos", type=positive, help="training demos (default: the matrix's; another number trains on "
                                                  "demos collected for it, the matrix's layouts first)")
    p.add_argument("--action-steps", type=positive, metavar="N",
                   help="score the checkpoint executing the first N actions of each call (fp-eval --action-steps)")
    p.add_argument("--episodes", type=int, default=20, help="validation episodes per seed (default 20)")
    p.add_argument("--val-seeds", type=seeds, default=(0, 1), help="validation environment seeds (default 0,1)")
    p.add_argument("--data-work", default="runs/results", help="the results matrix's work folder (datasets)")
    p.add_argument("--work", default="runs/probes", help="probe checkpoints and evaluations")
    p.add_argument("--docs", default="docs/results/probes", help="probe JSONs")
    p.add_argument("--list", action="store_true", help="print the recorded probes as a table, run nothing")
    return p


def main(argv: list[str] | None = None, *, commands: Commands | None = None, data=results_matrix) -> int:
    """`commands`: the programs the stages run (default: the project CLIs); `data`: the matrix's data module."""
    argv = sys.argv[1:] if argv is None else list(argv)
    ours, extra = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    args = build_parser(data).parse_args(ours)
    try:
        if args.list:
            lines = probe_table(load_probes(Path(args.docs)))
        elif not args.task or not args.name:
            raise ValueError("--task and --name are required (or --list)")
        elif not NAME.match(args.name):
            raise ValueError(f"bad probe name {args.name!r}: use letters, digits, '.', '_' or '-'")
        elif args.task in data.TEST_TASKS:
            raise ValueError(f"{args.task} is a test task (TEST_TASKS in bench/results_matrix.py): settings are "
                             f"chosen on development tasks only ({', '.join(data.DEV_TASKS)})")
        else:
            run = parse_run(f"{args.task}/{args.method}/s{args.seed}", data)
            s = Settings(**{**data.SETTINGS, "episodes": args.episodes, "eval_seeds": args.val_seeds})
            rec, path = run_probe(run, s, args.name, Path(args.data_work), Path(args.work), Path(args.docs), extra,
                                  commands or project_commands(), demos=args.demos, action_steps=args.action_steps)
            v = rec["validation"]
            lines = [f"fp-bench probe: {rec['task']} {rec['method']} {rec['name']}: validation success "
                     f"{100 * v['success_mean']:.1f}% ({v['successes']}/{v['episodes']}) -> {path}"]
    except (ValueError, ResultsError, OSError) as e:
        print(f"fp-bench probe: error: {e}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
