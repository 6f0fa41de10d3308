"""fp-bench results: run whatever is missing of the declared run matrix, then rebuild docs/RESULTS.md.

    fp-bench results                      # every declared run, resumable; rebuilds the report
    fp-bench results --list               # the matrix and what is done / pending
    fp-bench results --runs door-open/flowpolicy/s0 --runs door-open/ddim/s0
    fp-bench results --report-only        # rebuild docs/RESULTS.md and its plot from docs/results/*.json

Each stage calls the project's own command (fp-collect, fp-train, fp-eval, expert_check) with the argv
that docs/RESULTS.md prints, and is skipped when its output already exists; an interrupted training
run continues from its .state file. Success figures are the env's success flags on the evaluation
layouts of seeds 0, 1, 2 (disjoint from the demo layouts); nothing is tuned on them.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import sys
import time
from pathlib import Path

from .results_matrix import (DECLARED, SHIPPED, Layout, Run, Settings, collect_argv, eval_argv, expert_argv,
                             parse_run, shell, train_argv, with_overrides)

PROG = "fp-bench results"


class ResultsError(Exception):
    """A problem the user can fix (stale files, a failed stage); str() is one line."""


def machine() -> dict:
    import torch
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "os": platform.platform(terse=True),
            "python": platform.python_version(), "torch": torch.__version__,
            "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "load_avg_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None}


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _stage(name: str, fn, argv: list[str], log) -> None:
    log(f"  $ {shell(name, argv)}")
    try:
        rc = fn(argv)
    except SystemExit as e:                       # the CLIs' user_errors exits with a status
        rc = e.code if isinstance(e.code, int) else 1
    if rc not in (0, None):
        raise ResultsError(f"{name} exited with status {rc} (command above)")


def _per_seed_stats(per_seed: dict) -> tuple[float, float]:
    import numpy as np
    vals = np.array([v for v in per_seed.values() if v is not None], dtype=np.float64)
    return float(vals.mean()), float(vals.std())      # std over evaluation seeds (population, ddof=0)


def ensure_dataset(task: str, s: Settings, lay: Layout, log) -> None:
    from flowpolicy.sim_worker import collect_cli
    if (lay.dataset(task) / "meta").exists() or (lay.dataset(task) / "zarr.json").exists():
        return
    log(f"collect {task}: {s.demos} demos + 1 held-out episode")
    _stage("fp-collect", collect_cli.main, collect_argv(task, s, lay), log)


def _ckpt_provenance(path: Path) -> dict:
    from flowpolicy.policy.checkpoint import read_header
    header, _ = read_header(path)
    return header


def ensure_trained(run: Run, s: Settings, lay: Layout, log) -> dict:
    """Trains (or resumes) until the checkpoint holds `s.steps` steps; -> its header."""
    from flowpolicy.policy import train_cli
    ckpt = lay.ckpt(run)
    if ckpt.exists():
        header = _ckpt_provenance(ckpt)
        prov = header.get("provenance", {})
        if prov.get("steps") != s.steps or header.get("method") != run.method or prov.get("seed") != run.seed:
            raise ResultsError(f"{ckpt}: trained with other settings (steps {prov.get('steps')}, method "
                               f"{header.get('method')}, seed {prov.get('seed')}); move it away to retrain")
        if prov.get("steps_done") == s.steps:
            return header
    log(f"train {run.label}: {s.preset}, {s.steps} steps, batch {s.batch_size}, {s.n_points} points")
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    _stage("fp-train", train_cli.main, train_argv(run, s, lay), log)
    return _ckpt_provenance(ckpt)


def training_history(ckpt: Path) -> list[dict]:
    """The learning curve fp-train kept in <ckpt>.state: [{step, seconds, loss, val_mse}, ...]."""
    import torch
    state = ckpt.with_name(ckpt.name + ".state")
    if not state.exists():
        return []
    st = torch.load(state, map_location="cpu", weights_only=True)
    return [{k: r[k] for k in ("step", "seconds", "loss", "val_mse") if k in r} for r in json.loads(st["history"])]


def ensure_evaluated(run: Run, s: Settings, lay: Layout, log) -> dict:
    from flowpolicy.sim_worker import eval_cli
    out = lay.eval_json(run)
    if not out.exists() or out.stat().st_mtime < lay.ckpt(run).stat().st_mtime:
        log(f"eval {run.label}: {s.episodes} episodes x seeds {list(s.eval_seeds)}")
        _stage("fp-eval", eval_cli.main, eval_argv(run, s, lay), log)
    return json.loads(out.read_text())


def record_run(run: Run, s: Settings, lay: Layout, header: dict, summary: dict) -> dict:
    ckpt = lay.ckpt(run)
    prov = header["provenance"]
    cfg = header["config"]
    nfe = cfg["ddim" if run.method == "ddim" else "consistency"]["num_inference_steps"]
    mean, std = _per_seed_stats(summary["per_seed_success_rate"])
    eps = summary["episodes"]
    if len(eps) != s.episodes * len(s.eval_seeds):
        raise ResultsError(f"{lay.eval_json(run)}: {len(eps)} episodes, expected {s.episodes * len(s.eval_seeds)}")
    result = {
        "task": run.task, "method": run.method, "train_seed": run.seed, "preset": s.preset, "nfe": nfe,
        "steps": prov["steps_done"], "batch_size": s.batch_size, "n_points": s.n_points,
        "demos": prov.get("train_episodes"), "train_seconds": prov["train_seconds"],
        "success_per_seed": summary["per_seed_success_rate"], "success_mean": mean, "success_std": std,
        "successes": sum(bool(e["success"]) for e in eps), "episodes": len(eps),
        "eval_seeds": list(s.eval_seeds), "layout_stream": summary["layout_stream"],
        "inference_ms": {k: summary["latency_ms"][k] for k in ("p50", "p90", "p99", "mean")},
        "history": training_history(ckpt),
        "checkpoint": {"path": str(ckpt), "bytes": ckpt.stat().st_size, "sha256": sha256(ckpt),
                       "data_hash": prov.get("data_hash"), "finished": prov.get("finished")},
        "commands": {"collect": shell("fp-collect", collect_argv(run.task, s, lay)),
                     "train": shell("fp-train", train_argv(run, s, lay)),
                     "eval": shell("fp-eval", eval_argv(run, s, lay))},
        "settings": s.to_dict(), "machine": machine(),
    }
    _write_json(lay.result(run), result)
    return result


def ensure_expert(task: str, s: Settings, lay: Layout, log) -> dict:
    """The scripted expert on exactly the evaluation episodes of the runs (seeds x episodes)."""
    from flowpolicy.sim_worker import expert_check
    path = lay.expert_result(task)
    if path.exists():
        rec = json.loads(path.read_text())
        if rec.get("settings", {}).get("eval_seeds") == list(s.eval_seeds) and rec.get("episodes") == s.episodes * len(s.eval_seeds):
            return rec
    per_seed, commands, n = {}, [], 0
    for seed in s.eval_seeds:
        out = lay.expert_eval_json(task, seed)
        out.parent.mkdir(parents=True, exist_ok=True)
        argv = expert_argv(task, seed, s, lay)
        if not out.exists():
            log(f"expert {task} seed {seed}: {s.episodes} episodes")
            _stage("python -m flowpolicy.sim_worker.expert_check", expert_check.main, argv, log)
        summary = next(iter(json.loads(out.read_text()).values()))
        per_seed[str(seed)] = summary["per_seed_success_rate"][str(seed)]
        n += summary["n_episodes"]
        commands.append(shell("python -m flowpolicy.sim_worker.expert_check", argv))
    mean, std = _per_seed_stats(per_seed)
    rec = {"task": task, "method": "expert", "success_per_seed": per_seed, "success_mean": mean, "success_std": std,
           "episodes": n, "commands": {"eval": commands}, "settings": s.to_dict()}
    _write_json(path, rec)
    return rec


def ship(run: Run, dest: Path, lay: Layout, log) -> None:
    """Writes the run's EMA weights alone (no raw weights: half the size) with its provenance extended."""
    from flowpolicy.policy.checkpoint import load_checkpoint, save_checkpoint
    src, result = lay.ckpt(run), json.loads(lay.result(run).read_text())
    if dest.exists() and _ckpt_provenance(dest)["provenance"].get("source_sha256") == result["checkpoint"]["sha256"]:
        return
    ck = load_checkpoint(src)
    prov = dict(ck.provenance, source_sha256=result["checkpoint"]["sha256"], run=run.label,
                commands=result["commands"], eval={"success_per_seed": result["success_per_seed"],
                                                   "episodes": result["episodes"], "eval_seeds": result["eval_seeds"]})
    save_checkpoint(dest, ck.policy, task=ck.task, obs_meta=ck.obs_meta, provenance=prov)
    mb = dest.stat().st_size / 2**20
    if mb > 20:
        raise ResultsError(f"{dest}: {mb:.1f} MB exceeds the 20 MB limit for shipped checkpoints")
    log(f"shipped {run.label} -> {dest} ({mb:.1f} MB)")


def _write_json(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--runs", action="append", type=parse_run, metavar="TASK/METHOD/sSEED",
                   help="run only these (repeatable; default: the declared matrix)")
    p.add_argument("--list", action="store_true", help="print the matrix and each run's status, run nothing")
    p.add_argument("--report-only", action="store_true", help="only rebuild the report from the result JSONs")
    p.add_argument("--no-train-after", metavar="HH:MM", help="start no training stage after this UTC time")
    p.add_argument("--work", default="runs/results", help="datasets, checkpoints, eval logs (default runs/results)")
    p.add_argument("--docs", default="docs/results", help="result JSONs (default docs/results)")
    p.add_argument("--report", default="docs/RESULTS.md", help="report to rebuild (default docs/RESULTS.md)")
    p.add_argument("--ship", action="append", metavar="TASK/METHOD/sSEED=PATH",
                   help="export a finished run's checkpoint to PATH (default: the declared shipped ones; 'none')")
    g = p.add_argument_group("settings (default: the declared matrix's; a changed setting needs fresh --work/--docs)")
    g.add_argument("--preset"); g.add_argument("--steps", type=int); g.add_argument("--batch-size", type=int)
    g.add_argument("--n-points", type=int); g.add_argument("--demos", type=int); g.add_argument("--episodes", type=int)
    g.add_argument("--eval-seeds", help="e.g. 0,1,2"); g.add_argument("--max-steps", type=int)
    g.add_argument("--eval-every", type=int); g.add_argument("--threads", type=int)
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


def status(run: Run, lay: Layout) -> str:
    if lay.result(run).exists():
        return "done"
    if lay.ckpt(run).exists():
        return "trained" if _ckpt_provenance(lay.ckpt(run))["provenance"].get("steps_done") else "training"
    return "pending"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    log = lambda msg: print(msg, flush=True)  # noqa: E731
    try:
        seeds = tuple(int(x) for x in args.eval_seeds.split(",")) if args.eval_seeds else None
        s = with_overrides(Settings(), preset=args.preset, steps=args.steps, batch_size=args.batch_size,
                           n_points=args.n_points, demos=args.demos, episodes=args.episodes, eval_seeds=seeds,
                           max_steps=args.max_steps, eval_every=args.eval_every, threads=args.threads)
        lay = Layout(Path(args.work), Path(args.docs), Path(args.report))
        runs = list(dict.fromkeys(args.runs or DECLARED))
        ships = _ships(args)
        from . import results_report
        if args.list:
            for r in runs:
                log(f"{r.label:36s} {status(r, lay)}")
            return 0
        if not args.report_only:
            for r in runs:
                if lay.result(r).exists():
                    continue
                if not lay.ckpt(r).exists() or _ckpt_provenance(lay.ckpt(r))["provenance"].get("steps_done") != s.steps:
                    if _after(args.no_train_after):
                        log(f"{r.label}: not started (past --no-train-after {args.no_train_after}); pending")
                        continue
                log(f"== {r.label}")
                ensure_dataset(r.task, s, lay, log)
                header = ensure_trained(r, s, lay, log)
                summary = ensure_evaluated(r, s, lay, log)
                res = record_run(r, s, lay, header, summary)
                log(f"{r.label}: success {res['success_mean']:.3f} +- {res['success_std']:.3f} "
                    f"({res['successes']}/{res['episodes']}), {res['train_seconds']:.0f} s training")
                ensure_expert(r.task, s, lay, log)
            for r, dest in ships.items():
                if lay.result(r).exists():
                    ship(r, dest, lay, log)
        results_report.build(lay, runs, s, shipped={r: str(p) for r, p in ships.items()})
        log(f"report: {lay.report}")
        return 0
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    except (ResultsError, ValueError, OSError) as e:
        print(f"{PROG}: error: {str(e).splitlines()[0] if str(e) else type(e).__name__}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
