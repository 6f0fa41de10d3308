"""The stages of a results run and the types they share: a run, a matrix's settings and folders, the argv of each
stage (the command lines its JSON records), and the stages: collect, train (resumable), evaluate, record, and the
scripted expert on the same episodes. Each runs a program of `commands` (the project CLIs' main(), or fakes in
tests) and is skipped when its output exists.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import shlex
import shutil
from dataclasses import asdict, dataclass, make_dataclass
from pathlib import Path
from typing import Callable, NamedTuple

from flowpolicy.policy.cpu_units import first_processor

from . import results_matrix

EXPERT = "python -m flowpolicy.sim_worker.expert_check"
Commands = dict[str, Callable[[list[str]], "int | None"]]     # program name -> its main(argv)


class ResultsError(Exception):
    """A problem the user can fix (stale files, a failed stage, a corrupt record); str() is one line."""


class Run(NamedTuple):
    task: str
    method: str
    seed: int = 0

    @property
    def label(self) -> str:
        return f"{self.task}/{self.method}/s{self.seed}"


def parse_run(text: str, data=results_matrix) -> Run:
    """"door-open/flowpolicy/s0", "door-open/ddim/1" or "door-open/ddim" (seed 0) -> Run on a task of `data`."""
    parts = text.strip().split("/")
    seed = parts[2].removeprefix("s") if len(parts) == 3 else "0"
    if len(parts) not in (2, 3) or not all(parts) or not seed.isdigit():
        raise ValueError(f"bad run {text!r}: use TASK/METHOD[/sSEED], e.g. door-open/flowpolicy/s0")
    if parts[0] not in {**data.DEV_TASKS, **data.TEST_TASKS}:
        raise ValueError(f"unknown task {parts[0]!r}: not in DEV_TASKS or TEST_TASKS of bench/results_matrix.py")
    if parts[1] not in data.METHODS:
        raise ValueError(f"unknown method {parts[1]!r}: use one of {', '.join(data.METHODS)}")
    return Run(parts[0], parts[1], int(seed))


def _check(s) -> None:
    """Refuses what a stage would refuse only after the demos were collected."""
    from flowpolicy.policy.config import ConsistencyConfig
    bad = [k for k in ("steps", "batch_size", "n_points", "demos", "episodes", "eval_every", "threads")
           if getattr(s, k) < 1] + [k for k in ("warmup", "rollout_episodes") if getattr(s, k) < 0]
    if bad or not s.lr > 0 or not s.eval_seeds:
        raise ValueError("bad settings: " + ", ".join(f"{k} {getattr(s, k)}" for k in bad or ("lr", "eval_seeds")))
    ConsistencyConfig(delta_t=s.delta_t)     # the policy's own check of its range
    from flowpolicy.policy.train import FP_TRAIN_PRECISIONS
    if s.precision not in FP_TRAIN_PRECISIONS:
        raise ValueError(f"bad settings: precision {s.precision!r} ({' or '.join(FP_TRAIN_PRECISIONS)})")
    if not s.augment_shift >= 0:
        raise ValueError(f"bad settings: augment_shift {s.augment_shift} (metres, >= 0)")
    from flowpolicy.policy.config import POINT_ENCODINGS
    if s.point_encoding not in POINT_ENCODINGS:
        raise ValueError(f"bad settings: point_encoding {s.point_encoding!r} ({' or '.join(POINT_ENCODINGS)})")
    if s.fourier_octaves < 1 or (s.fourier_octaves != results_matrix.SETTINGS["fourier_octaves"]
                                 and s.point_encoding != "fourier"):
        raise ValueError(f"bad settings: fourier_octaves {s.fourier_octaves} (>= 1, and only with point_encoding "
                         "fourier)")


# What every run of a matrix shares: the fields of SETTINGS in bench/results_matrix.py, which says what each means.
Settings = make_dataclass("Settings", [(k, type(v)) for k, v in results_matrix.SETTINGS.items()], frozen=True,
                          namespace={"__post_init__": _check,
                                     "to_dict": lambda s: {**asdict(s), "eval_seeds": list(s.eval_seeds)}})


# Settings a record made before the field existed was run with.
ADDED_LATER = {"precision": "fp32", "augment_shift": 0.0, "point_encoding": "xyz", "fourier_octaves": 6,
               "compile_search": False}


def record_settings(rec: dict) -> dict:
    """A result record's settings, with the fields added after it was written at the value it ran with."""
    return {**ADDED_LATER, **rec["settings"]}


@dataclass(frozen=True)
class Matrix:
    """Runs that share settings, and where their files go: `work` (large, not committed), `docs` (results)."""
    runs: tuple[Run, ...]
    settings: Settings
    work: Path
    docs: Path
    report: Path
    shipped: dict                      # Run -> Path of its exported checkpoint
    command: str = "fp-bench results"  # what runs this matrix; the report prints it beside the pending runs
    tables: str = ""                   # the suffix of its report tables' markers (a second test-set table)
    beside: Path | None = None         # another test table's records, set side by side with this one's by seed
    against: Path | None = None        # the records of the table a later recipe's are set against (declared beside it)
    against_label: str = "the test recipe"   # what the report calls the recipe of `against`

    def dataset(self, task: str) -> Path:
        return self.work / "data" / f"{task}.zarr"

    def ckpt(self, run: Run, suffix: str = ".pt") -> Path:
        return self.work / run.task / f"{run.method}-s{run.seed}{suffix}"

    def result(self, run: Run) -> Path:
        return self.docs / f"{run.task}__{run.method}__s{run.seed}.json"


def _max_steps(s: Settings, flag: str = "--max-steps") -> list[str]:
    return [flag, str(s.max_steps)] if s.max_steps else []


def collect_argv(task: str, s: Settings, data: Path) -> list[str]:
    return ["--task", task, "--episodes", str(s.demos + 1), "--out", str(data), "--seed", str(s.demo_seed),
            "--n-points", str(s.n_points), "--no-progress", *_max_steps(s)]


def train_argv(run: Run, s: Settings, data: Path, ckpt: Path) -> list[str]:
    # --val-episodes 1: the last collected episode is held out, so exactly `demos` episodes are trained on;
    # in-training rollouts run env seed 0 of the evaluation stream, so every run is scored on the same layouts
    rollouts = ["--rollout-episodes", str(s.rollout_episodes), *_max_steps(s, "--rollout-max-steps")]
    return ["--data", str(data), "--out", str(ckpt), "--preset", s.preset, "--method", run.method, "--steps",
            str(s.steps), "--batch-size", str(s.batch_size), "--seed", str(run.seed), "--n-points", str(s.n_points),
            "--val-episodes", "1", "--eval-every", str(s.eval_every), "--threads", str(s.threads), "--lr", f"{s.lr:g}",
            "--warmup", str(s.warmup), "--no-progress", "--resume", *(rollouts if s.rollout_episodes else []),
            *(["--delta-t", f"{s.delta_t:g}"] if run.method == "flowpolicy" else []),
            *(["--precision", s.precision] if s.precision != "fp32" else []),
            *(["--augment-shift", f"{s.augment_shift:g}"] if s.augment_shift else []),
            *(["--point-encoding", s.point_encoding] if s.point_encoding != "xyz" else []),
            *(["--fourier-octaves", str(s.fourier_octaves)]
              if s.fourier_octaves != results_matrix.SETTINGS["fourier_octaves"] else []),
            *(["--compile-search"] if s.compile_search else [])]


def eval_argv(run: Run, s: Settings, ckpt: Path, out: Path) -> list[str]:
    return ["--ckpt", str(ckpt), "--task", run.task, "--episodes", str(s.episodes), "--seeds",
            ",".join(map(str, s.eval_seeds)), "--json", str(out), "--no-progress", *_max_steps(s)]


def shell(prog: str, argv: list[str]) -> str:
    """The command line a user would type for one stage."""
    return " ".join(shlex.quote(x) for x in [*prog.split(), *argv])


def run_stage(prog: str, argv: list[str], out: Path, commands: Commands, log) -> None:
    """Runs `prog argv`, which writes `out`; a failure is one ResultsError."""
    log(f"  $ {shell(prog, argv)}")
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        rc = commands[prog](argv)
    except SystemExit as e:                       # the CLIs' user errors exit with a status
        rc = e.code if isinstance(e.code, int) or e.code is None else 1
    if rc not in (0, None):
        raise ResultsError(f"{prog} exited with status {rc} (command above)")


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ResultsError(f"{path}: not valid JSON ({e.msg}, line {e.lineno}); delete it to redo it") from None


def write_json(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# CPU features that tell machines apart by speed: two 2-core "Intel Xeon Processor" machines, one with AMX and
# one a Skylake-SP (AVX-512 only), trained the same cpu-small step in 0.5 and 1.0 s.
SPEED_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_int8")


def machine() -> dict:
    """Where a record was made: CPU name, x86 family-model-stepping and its SPEED_FLAGS, cores, software."""
    import torch
    info = first_processor() or {}
    ident = [info.get(k) for k in ("cpu family", "model", "stepping")]
    return {"cpu": info.get("model name") or platform.processor() or platform.machine(),
            "cpu_id": "-".join(ident) if all(ident) else None,
            "cpu_flags": [f for f in SPEED_FLAGS if f in info.get("flags", "").split()], "cores": os.cpu_count(),
            "os": platform.platform(terse=True), "python": platform.python_version(), "torch": torch.__version__,
            "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "load_avg_1m": round(os.getloadavg()[0], 2)}


def success(per_seed: dict, episodes: list[dict] | None = None) -> dict:
    """Success rates per env seed -> those, their mean +- std over the seeds (ddof 0) and the episode counts."""
    import numpy as np
    vals = np.array([v for v in per_seed.values() if v is not None], dtype=np.float64)
    counts = {} if episodes is None else {"successes": sum(bool(e["success"]) for e in episodes),
                                          "episodes": len(episodes)}
    return {"success_per_seed": per_seed, "success_mean": float(vals.mean()), "success_std": float(vals.std()),
            **counts}


def read_header(ckpt: Path) -> dict:
    from flowpolicy.policy.checkpoint import CheckpointError, read_header
    try:
        return read_header(ckpt)[0]
    except CheckpointError as e:
        raise ResultsError(f"{e}; move it away to redo it") from None


FLOW_FIELDS = ("delta_t", "target", "prediction", "num_segments", "pair_limit", "alpha")   # FlowPolicy's own settings


def flow_settings(cfg: dict) -> dict:
    """A checkpoint config's consistency settings; a field written before it existed reads as the default."""
    from flowpolicy.policy.config import ConsistencyConfig
    return {k: cfg["consistency"].get(k, getattr(ConsistencyConfig, k)) for k in FLOW_FIELDS}


def differences(header: dict, train: list[str]) -> str:
    """What a checkpoint was trained with that the fp-train argv `train` would not, e.g. "lr 0.001 != 0.0003"."""
    from flowpolicy.cli.train import build_parser      # fp-train's own parser (with the rollout options)
    from flowpolicy.policy.train_cli import fourier_octaves_of
    a, prov, tc = build_parser().parse_args(train), header["provenance"], header["provenance"]["train"]
    had = {"method": header.get("method"), "preset": header["config"].get("preset"), "steps": prov.get("steps"),
           "batch_size": tc["batch_size"], "lr": tc["lr"], "warmup": tc["warmup_steps"], "seed": prov.get("seed"),
           "precision": tc.get("precision", "fp32"), "augment_shift": tc.get("augment_shift", 0.0),
           "point_encoding": header["config"]["network"].get("point_encoding", "xyz"),
           "fourier_octaves": header["config"]["network"].get("fourier_octaves", ADDED_LATER["fourier_octaves"]),
           "compile_search": tc.get("compile_search", False)}
    want = {"method": a.method, "preset": a.preset, "steps": a.steps, "batch_size": a.batch_size, "lr": a.lr,
            "warmup": min(a.warmup, a.steps), "seed": a.seed, "precision": a.precision,
            "augment_shift": a.augment_shift, "point_encoding": a.point_encoding,
            "fourier_octaves": fourier_octaves_of(a), "compile_search": a.compile_search}
    if a.method == "flowpolicy":             # DDIM has no consistency pairs
        had.update(flow_settings(header["config"]))
        want.update({k: getattr(a, k) for k in FLOW_FIELDS})
    return ", ".join(f"{k} {had[k]} != {want[k]}" for k in want if had[k] != want[k])


def partial_path(data: Path) -> Path:
    """Where a dataset is collected before it takes its name (zarr writes its metadata first)."""
    return data.with_name(data.name + ".partial")


def collect_into(data: Path, argv: list[str], commands: Commands, log) -> None:
    """Runs fp-collect `argv` (writing partial_path(data)) and gives the finished dataset its name, so that
    an interrupted collection never passes for a complete dataset; what one left behind is removed first."""
    partial = partial_path(data)
    shutil.rmtree(partial, ignore_errors=True)
    run_stage("fp-collect", argv, partial, commands, log)
    os.replace(partial, data)


def ensure_trained(task: str, s: Settings, data: Path, ckpt: Path, train: list[str], commands: Commands, log,
                   hint: str = "move it away to retrain") -> dict:
    """Collects the demos if needed and trains (or resumes) `ckpt` with the fp-train argv `train` until it holds
    every step; -> its header. A checkpoint trained with other settings is refused, never trained over."""
    header = read_header(ckpt) if ckpt.exists() else None
    if header is not None and (differs := differences(header, train)):
        raise ResultsError(f"{ckpt}: trained with other settings ({differs}); {hint}")
    if header is None or header["provenance"].get("steps_done") != header["provenance"].get("steps"):
        if not ((data / "meta").exists() or (data / "zarr.json").exists()):     # zarr format 2 or 3, complete
            collect_into(data, collect_argv(task, s, partial_path(data)), commands, log)
        run_stage("fp-train", train, ckpt, commands, log)
        header = read_header(ckpt)
    return header


def ensure_evaluated(ckpt: Path, out: Path, argv: list[str], commands: Commands, log) -> dict:
    """Evaluates `ckpt` with the fp-eval argv unless `out` is newer than it; -> the summary."""
    if not out.exists() or out.stat().st_mtime < ckpt.stat().st_mtime:
        run_stage("fp-eval", argv, out, commands, log)
    return read_json(out)


def training_history(ckpt: Path) -> list[dict]:
    """The learning curve fp-train kept in <ckpt>.state: [{step, seconds, loss, val_mse[, success]}, ...]."""
    import torch
    state = ckpt.with_name(ckpt.name + ".state")
    if not state.exists():
        return []
    rows = json.loads(torch.load(state, map_location="cpu", weights_only=True)["history"])
    return [{k: r[k] for k in ("step", "seconds", "loss", "val_mse", "success") if k in r} for r in rows]


def record_run(run: Run, m: Matrix, commands: Commands, log) -> dict:
    """Trains, evaluates and records one run -> its result JSON's content."""
    from flowpolicy.sim_worker.train_rollouts import top_k_mean
    s, ckpt, data, out = m.settings, m.ckpt(run), m.dataset(run.task), m.ckpt(run, ".eval.json")
    train, evaluate = train_argv(run, s, data, ckpt), eval_argv(run, s, ckpt, out)
    header = ensure_trained(run.task, s, data, ckpt, train, commands, log)
    summary = ensure_evaluated(ckpt, out, evaluate, commands, log)
    if len(summary["episodes"]) != s.episodes * len(s.eval_seeds):
        raise ResultsError(f"{out}: {len(summary['episodes'])} episodes, not {s.episodes * len(s.eval_seeds)}; "
                           "delete it to evaluate again")
    prov, cfg, history = header["provenance"], header["config"], training_history(ckpt)
    rec = {"task": run.task, "method": run.method, "train_seed": run.seed, "preset": s.preset,
           "nfe": cfg["ddim" if run.method == "ddim" else "consistency"]["num_inference_steps"],
           "steps": prov["steps_done"], "batch_size": s.batch_size, "n_points": s.n_points,
           "crop": (header.get("obs_meta") or {}).get("crop"), "demos": prov.get("train_episodes"),
           "train_seconds": prov["train_seconds"], **success(summary["per_seed_success_rate"], summary["episodes"]),
           "eval_seeds": list(s.eval_seeds), "layout_stream": summary["layout_stream"], "history": history,
           "inference_ms": {k: summary["latency_ms"][k] for k in ("p50", "p90", "p99", "mean")},
           "protocol_top5": top_k_mean(history),     # the paper's figure: top-5 in-training rollouts (optimistic)
           "checkpoint": {"path": str(ckpt), "bytes": ckpt.stat().st_size, "sha256": sha256(ckpt),
                          "data_hash": prov.get("data_hash"), "finished": prov.get("finished"),
                          "argmax_search": prov.get("argmax_search")},
           "commands": {"collect": shell("fp-collect", collect_argv(run.task, s, data)),
                        "train": shell("fp-train", train), "eval": shell("fp-eval", evaluate)},
           "settings": s.to_dict(), "machine": machine()}
    write_json(m.result(run), rec)
    return rec


def ensure_expert(task: str, m: Matrix, commands: Commands, log) -> None:
    """The scripted expert on exactly the runs' evaluation episodes -> <docs>/<task>__expert.json."""
    s, path = m.settings, m.docs / f"{task}__expert.json"
    rec, n = read_json(path) if path.exists() else {}, s.episodes * len(s.eval_seeds)
    if (rec.get("settings", {}).get("eval_seeds"), rec.get("episodes")) == (list(s.eval_seeds), n):
        return
    per_seed, argvs, n = {}, [], 0
    for seed in s.eval_seeds:
        out = m.work / task / f"expert-seed{seed}.eval.json"
        argvs.append(["--tasks", task, "--episodes", str(s.episodes), "--seed", str(seed), "--json", str(out),
                      *_max_steps(s)])
        if not out.exists():
            run_stage(EXPERT, argvs[-1], out, commands, log)
        summary = next(iter(read_json(out).values()))
        per_seed[str(seed)], n = summary["per_seed_success_rate"][str(seed)], n + summary["n_episodes"]
    write_json(path, {"task": task, "method": "expert", **success(per_seed), "episodes": n, "settings": s.to_dict(),
                      "commands": {"eval": [shell(EXPERT, a) for a in argvs]}})
