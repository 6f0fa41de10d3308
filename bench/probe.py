"""fp-bench probe: try one training setting on one task and score it on the validation layouts.

    fp-bench probe --task drawer-open --method flowpolicy --name b16 -- --batch-size 16 --steps 4000

Settings are chosen on these probes, never on the evaluation episodes of the results table: the probe trains
on the matrix's own dataset (the same 10 demos) with the matrix's settings, overridden by the fp-train
arguments after `--`, then runs `fp-eval --layouts validation` (a layout stream disjoint from both the demo
and the evaluation layouts). Each finished probe writes a small JSON under docs/results/probes/, which
the results report lists, with commands that repeat it exactly (its `probe` command names every fp-train
setting, not only the changed ones); a second call with the same name reuses the checkpoint and the evaluation.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from flowpolicy.policy.config import ConsistencyConfig
from flowpolicy.sim_worker.tasks import keeps_table

from .results_matrix import DEV_TASKS, METHODS, TEST_TASKS, Run, Settings, collect_argv, eval_argv, shell, train_argv
from .results_stages import (ResultsError, ensure_dataset, machine, per_seed_stats, run_stage, write_json,
                             read_ckpt_header, recorded_crop, sha256, training_history)

NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")
FLOW_FIELDS = ("delta_t", "target", "prediction", "num_segments", "pair_limit")   # FlowPolicy's probed settings
REFERENCE = ConsistencyConfig()


def flow_settings(cfg: dict) -> dict:
    """A checkpoint config's consistency settings; a field written before it existed reads as the default."""
    return {k: cfg["consistency"].get(k, getattr(REFERENCE, k)) for k in FLOW_FIELDS}


@dataclass(frozen=True)
class ProbeLayout:
    """The probe's files: the matrix's dataset (shared), its own checkpoint and evaluation, its JSON."""
    data_work: Path      # the results matrix's work folder, whose data/ holds the datasets
    work: Path
    docs: Path
    name: str

    def dataset(self, task: str) -> Path:
        return self.data_work / "data" / f"{task}.zarr"

    def ckpt(self, run: Run) -> Path:
        return self.work / self.name / run.task / f"{run.method}-s{run.seed}.pt"

    def eval_json(self, run: Run) -> Path:
        return self.work / self.name / run.task / f"{run.method}-s{run.seed}.validation.json"

    def result(self, run: Run) -> Path:
        return self.docs / f"{run.key}__{self.name}.json"


def override(base: list[str], extra: list[str]) -> list[str]:
    """`base` argv with the options of `extra` put in: "--steps 4000" replaces base's "--steps 1000" in place,
    options base lacks are appended, so the recorded command names each option once."""
    out, rest, i = list(base), [], 0
    while i < len(extra):
        takes_value = i + 1 < len(extra) and not extra[i + 1].startswith("--")
        j = out.index(extra[i]) if extra[i] in out else -1
        if takes_value and 0 <= j < len(out) - 1 and not out[j + 1].startswith("--"):
            out[j + 1] = extra[i + 1]
        elif j < 0:
            rest += extra[i:i + 1 + takes_value]
        i += 1 + takes_value
    return out + rest


def probe_settings(train: list[str]) -> list[str]:
    """fp-train argv less what the probe's own options set (--data, --out, --method, --seed): after
    `fp-bench probe --`, every setting of this probe, so its recorded command repeats it even after the
    matrix's settings change."""
    out, i = [], 0
    while i < len(train):
        if train[i] in ("--data", "--out", "--method", "--seed"):
            i += 2
            continue
        out.append(train[i])
        i += 1
    return out


def probe_argvs(run: Run, s: Settings, lay: ProbeLayout, extra: list[str]) -> tuple[list[str], list[str]]:
    """-> (fp-train argv, fp-eval argv): the matrix's training command with the extra fp-train arguments."""
    train = override(train_argv(run, replace(s, rollout_episodes=0), lay), extra)
    return train, eval_argv(run, s, lay) + ["--layouts", "validation"]


def _differences(header: dict, targs: argparse.Namespace) -> str:
    """What a finished (or interrupted) probe checkpoint was trained with that this probe's fp-train argv
    would not, e.g. "batch_size 64 != 16"; "" when they agree."""
    prov, cfg = header["provenance"], header["config"]
    recorded = {"method": header.get("method"), "preset": cfg.get("preset"), "steps": prov.get("steps"),
                "batch_size": prov["train"]["batch_size"], "lr": prov["train"]["lr"],
                "warmup": prov["train"]["warmup_steps"], "seed": prov.get("seed"), **flow_settings(cfg)}
    wanted = {"method": targs.method, "preset": targs.preset, "steps": targs.steps, "batch_size": targs.batch_size,
              "lr": targs.lr, "warmup": min(targs.warmup, targs.steps), "seed": targs.seed,
              **{k: getattr(targs, k) for k in FLOW_FIELDS}}
    return ", ".join(f"{k} {recorded[k]} != {wanted[k]}" for k in wanted if recorded[k] != wanted[k])


def run_probe(run: Run, s: Settings, lay: ProbeLayout, extra: list[str], log=print) -> dict:
    from flowpolicy.policy import train_cli
    from flowpolicy.sim_worker import eval_cli

    train, evaluate = probe_argvs(run, s, lay, extra)
    ckpt, out = lay.ckpt(run), lay.eval_json(run)
    ensure_dataset(run.task, s, lay, log)
    header = read_ckpt_header(ckpt) if ckpt.exists() else None
    if header is not None:
        differs = _differences(header, train_cli.build_parser().parse_args(train))
        if differs:
            raise ResultsError(f"{ckpt}: probe {lay.name!r} was trained with other settings ({differs}); "
                               "choose another --name or delete that folder")
    if header is None or header["provenance"].get("steps_done") != header["provenance"].get("steps"):
        ckpt.parent.mkdir(parents=True, exist_ok=True)
        log(f"probe {lay.name}: train {run.label}")
        run_stage("fp-train", train_cli.main, train, log)
        header = read_ckpt_header(ckpt)
    if not out.exists() or out.stat().st_mtime < ckpt.stat().st_mtime:
        log(f"probe {lay.name}: {s.episodes} validation episodes x seeds {list(s.eval_seeds)}")
        run_stage("fp-eval", eval_cli.main, evaluate, log)
    summary = json.loads(out.read_text())
    if summary.get("layout_stream") != "validation":
        raise ResultsError(f"{out}: not an evaluation on the validation layouts; delete it to rerun")
    prov, cfg = header["provenance"], header["config"]
    mean, std = per_seed_stats(summary["per_seed_success_rate"])
    history = training_history(ckpt)
    rec = {
        "name": lay.name, "task": run.task, "method": run.method, "train_seed": run.seed,
        "steps": prov["steps_done"], "batch_size": prov["train"]["batch_size"], "lr": prov["train"]["lr"],
        "warmup": prov["train"]["warmup_steps"], **flow_settings(cfg), "crop": recorded_crop(header),
        "train_seconds": prov["train_seconds"],
        "final_val_mse": next((r["val_mse"] for r in reversed(history) if r.get("val_mse") is not None), None),
        "validation": {"success_per_seed": summary["per_seed_success_rate"], "success_mean": mean,
                       "success_std": std, "successes": sum(bool(e["success"]) for e in summary["episodes"]),
                       "episodes": len(summary["episodes"]), "layout_stream": "validation"},
        "inference_ms_p50": summary["latency_ms"]["p50"], "history": history,
        "checkpoint": {"path": str(ckpt), "sha256": sha256(ckpt), "data_hash": prov.get("data_hash")},
        "commands": {"collect": shell("fp-collect", collect_argv(run.task, s, lay)), "train": shell("fp-train", train),
                     "eval": shell("fp-eval", evaluate),
                     "probe": shell("fp-bench probe", ["--task", run.task, "--method", run.method, "--seed",
                                                       str(run.seed), "--name", lay.name, "--data-work",
                                                       str(lay.data_work), "--",
                                                       *probe_settings(train)])},
        "machine": machine(), "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    write_json(lay.result(run), rec)
    return rec


def load_probes(docs: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(docs.glob("*__*__s*__*.json"))] if docs.is_dir() else []


def _table_in_cloud(probe: dict) -> str:
    """Whether the crop's floor is below the table top (z = 0); "-" where the dataset recorded no crop."""
    crop = probe.get("crop")
    return "-" if not crop else "yes" if keeps_table(crop) else "no"


def probe_lines(probes: list[dict]) -> list[str]:
    """Markdown table of recorded probes, grouped by task."""
    out = ["| task | method | probe | table in cloud | train seed | steps | batch | lr | delta_t | "
           "validation success % (per env seed) | held-out action MSE (last) | training time |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for p in sorted(probes, key=lambda p: (p["task"], p["method"], p["name"], p["train_seed"])):
        v = p["validation"]
        seeds = ", ".join(f"{100 * x:.0f}" for x in v["success_per_seed"].values() if x is not None)
        mse = f"{p['final_val_mse']:.4f}" if p.get("final_val_mse") is not None else "-"
        dt = "-"
        if p["method"] == "flowpolicy":     # the consistency settings that differ from the reference's
            f = {k: p.get(k, getattr(REFERENCE, k)) for k in FLOW_FIELDS}
            dt = f"{f['delta_t']:g}"
            if f["target"] != REFERENCE.target:
                dt += f", target {f['target']}"
            if f["prediction"] != REFERENCE.prediction:
                dt += f", predicts the {f['prediction']}"
            if f["num_segments"] != REFERENCE.num_segments:
                dt += f", {f['num_segments']} segment" + ("s" if f["num_segments"] != 1 else "")
            if f["pair_limit"] != REFERENCE.pair_limit:
                dt += f", pairs within their {f['pair_limit']}"
        out.append(f"| {p['task']} | {p['method']} | {p['name']} | {_table_in_cloud(p)} | {p['train_seed']} | {p['steps']} | {p['batch_size']} | {p['lr']:g} | "
                   f"{dt} | {100 * v['success_mean']:.1f} ({seeds}; {v['successes']}/{v['episodes']}) | {mse} | "
                   f"{p['train_seconds'] / 60:.1f} min |")
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fp-bench probe", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--task", help="task (its dataset is the results matrix's)")
    p.add_argument("--method", choices=METHODS, default="flowpolicy")
    p.add_argument("--seed", type=int, default=0, help="training seed (default 0)")
    p.add_argument("--name", help="probe name, e.g. b16-dt0.1 (letters, digits, . _ -)")
    p.add_argument("--episodes", type=int, default=20, help="validation episodes per seed (default 20)")
    p.add_argument("--val-seeds", default="0,1", help="validation environment seeds (default 0,1)")
    p.add_argument("--data-work", default="runs/results", help="the results matrix's work folder (datasets)")
    p.add_argument("--work", default="runs/probes", help="probe checkpoints and evaluations")
    p.add_argument("--docs", default="docs/results/probes", help="probe JSONs")
    p.add_argument("--list", action="store_true", help="print the recorded probes as a table, run nothing")
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    ours, extra = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (argv, [])
    args = build_parser().parse_args(ours)
    if args.list:
        print("\n".join(probe_lines(load_probes(Path(args.docs)))))
        return 0
    try:
        from flowpolicy.sim_worker.seeding import parse_seeds
        if not args.task or not args.name:
            raise ValueError("--task and --name are required (or --list)")
        if not NAME.match(args.name):
            raise ValueError(f"bad probe name {args.name!r}: use letters, digits, '.', '_' or '-'")
        if args.task in TEST_TASKS:
            raise ValueError(f"{args.task} is a test task (bench/results_matrix.py TEST_TASKS): settings are chosen "
                             f"on development tasks only ({', '.join(DEV_TASKS)})")
        run = Run(args.task, args.method, args.seed)
        s = Settings(episodes=args.episodes, eval_seeds=tuple(parse_seeds(args.val_seeds)))
        lay = ProbeLayout(Path(args.data_work), Path(args.work), Path(args.docs), args.name)
        rec = run_probe(run, s, lay, extra)
    except (ValueError, ResultsError) as e:
        print(f"fp-bench probe: error: {e}", file=sys.stderr)
        return 2
    v = rec["validation"]
    print(f"fp-bench probe: {rec['task']} {rec['method']} {rec['name']}: validation success "
          f"{100 * v['success_mean']:.1f}% ({v['successes']}/{v['episodes']}) -> {lay.result(run)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
