"""The stages of one results run and their records: collect, train (resumable), evaluate, record the
result JSON, the scripted expert on the same episodes, and the export of a shipped checkpoint.

Each stage calls a project CLI's main() with the argv `results_matrix` builds (the same command lines the
report prints) and is skipped when its output already exists.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
from pathlib import Path

from flowpolicy.sim_worker.train_rollouts import top_k_mean

from .results_matrix import (Layout, Run, Settings, collect_argv, eval_argv, expert_argv, per_call_eval_argv, shell,
                             train_argv)

class ResultsError(Exception):
    """A problem the user can fix (stale files, a failed stage); str() is one line."""


# CPU features that tell machines apart by speed: two 2-core "Intel Xeon Processor" machines here, one with AMX
# and one a Skylake-SP (6-85-4, AVX-512 only), trained the same cpu-small step in 0.5 and 1.0 s.
SPEED_FLAGS = ("avx2", "avx512f", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_int8")


def machine() -> dict:
    """Where a record was made: CPU name, x86 family/model/stepping and the SPEED_FLAGS it has, cores, software."""
    import torch
    cpu, ident, flags = platform.processor() or platform.machine(), {}, set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = (part.strip() for part in line.partition(":"))
            if key == "model name":
                cpu = value
            elif key in ("cpu family", "model", "stepping"):
                ident[key.replace("cpu ", "")] = value
            elif key == "flags":
                flags = set(value.split())
                break               # the first processor's block is enough
    except OSError:
        pass
    return {"cpu": cpu, "cpu_id": "-".join(ident.get(k, "?") for k in ("family", "model", "stepping")) if ident else None,
            "cpu_flags": [f for f in SPEED_FLAGS if f in flags], "cores": os.cpu_count(),
            "os": platform.platform(terse=True),
            "python": platform.python_version(), "torch": torch.__version__,
            "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "load_avg_1m": round(os.getloadavg()[0], 2) if hasattr(os, "getloadavg") else None}


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def run_stage(name: str, fn, argv: list[str], log) -> None:
    log(f"  $ {shell(name, argv)}")
    try:
        rc = fn(argv)
    except SystemExit as e:                       # the CLIs' user_errors exits with a status
        rc = e.code if isinstance(e.code, int) else 1
    if rc not in (0, None):
        raise ResultsError(f"{name} exited with status {rc} (command above)")


def per_seed_stats(per_seed: dict) -> tuple[float, float]:
    import numpy as np
    vals = np.array([v for v in per_seed.values() if v is not None], dtype=np.float64)
    return float(vals.mean()), float(vals.std())      # std over evaluation seeds (population, ddof=0)


def ensure_dataset(task: str, s: Settings, lay: Layout, log) -> None:
    from flowpolicy.sim_worker import collect_cli
    if (lay.dataset(task) / "meta").exists() or (lay.dataset(task) / "zarr.json").exists():
        return
    log(f"collect {task}: {s.demos} demos + 1 held-out episode")
    run_stage("fp-collect", collect_cli.main, collect_argv(task, s, lay), log)


def read_ckpt_header(path: Path) -> dict:
    from flowpolicy.policy.checkpoint import read_header
    header, _ = read_header(path)
    return header


def recorded_crop(header: dict) -> list[float] | None:
    """The workspace crop of the dataset a checkpoint was trained on (its observation settings)."""
    return (header.get("obs_meta") or {}).get("crop")


def ensure_trained(run: Run, s: Settings, lay: Layout, log) -> dict:
    """Trains (or resumes) until the checkpoint holds `s.steps` steps; -> its header."""
    from flowpolicy.policy import train_cli
    ckpt = lay.ckpt(run)
    if ckpt.exists():
        header = read_ckpt_header(ckpt)
        prov = header.get("provenance", {})
        tc = prov.get("train", {})
        delta_t = header["config"]["consistency"]["delta_t"] if run.method == "flowpolicy" else s.delta_t
        if (prov.get("steps") != s.steps or header.get("method") != run.method or prov.get("seed") != run.seed
                or tc.get("lr") != s.lr or tc.get("warmup_steps") != min(s.warmup, s.steps) or delta_t != s.delta_t):
            raise ResultsError(f"{ckpt}: trained with other settings (steps {prov.get('steps')}, method "
                               f"{header.get('method')}, seed {prov.get('seed')}, lr {tc.get('lr')}, warm-up "
                               f"{tc.get('warmup_steps')}, delta_t {delta_t}); move it away to retrain")
        if prov.get("steps_done") == s.steps:
            return header
    ensure_dataset(run.task, s, lay, log)
    log(f"train {run.label}: {s.preset}, {s.steps} steps, batch {s.batch_size}, {s.n_points} points")
    ckpt.parent.mkdir(parents=True, exist_ok=True)
    run_stage("fp-train", train_cli.main, train_argv(run, s, lay), log)
    return read_ckpt_header(ckpt)


def training_history(ckpt: Path) -> list[dict]:
    """The learning curve fp-train kept in <ckpt>.state: [{step, seconds, loss, val_mse[, success]}, ...]."""
    import torch
    state = ckpt.with_name(ckpt.name + ".state")
    if not state.exists():
        return []
    st = torch.load(state, map_location="cpu", weights_only=True)
    return [{k: r[k] for k in ("step", "seconds", "loss", "val_mse", "success") if k in r} for r in json.loads(st["history"])]


def ensure_evaluated(run: Run, s: Settings, lay: Layout, log) -> dict:
    from flowpolicy.sim_worker import eval_cli
    out = lay.eval_json(run)
    if not out.exists() or out.stat().st_mtime < lay.ckpt(run).stat().st_mtime:
        log(f"eval {run.label}: {s.episodes} episodes x seeds {list(s.eval_seeds)}")
        run_stage("fp-eval", eval_cli.main, eval_argv(run, s, lay), log)
    return json.loads(out.read_text())


def record_run(run: Run, s: Settings, lay: Layout, header: dict, summary: dict) -> dict:
    ckpt = lay.ckpt(run)
    prov = header["provenance"]
    cfg = header["config"]
    nfe = cfg["ddim" if run.method == "ddim" else "consistency"]["num_inference_steps"]
    mean, std = per_seed_stats(summary["per_seed_success_rate"])
    history = training_history(ckpt)
    eps = summary["episodes"]
    if len(eps) != s.episodes * len(s.eval_seeds):
        raise ResultsError(f"{lay.eval_json(run)}: {len(eps)} episodes, expected {s.episodes * len(s.eval_seeds)}")
    result = {
        "task": run.task, "method": run.method, "train_seed": run.seed, "preset": s.preset, "nfe": nfe,
        "steps": prov["steps_done"], "batch_size": s.batch_size, "n_points": s.n_points,
        "crop": recorded_crop(header),
        "demos": prov.get("train_episodes"), "train_seconds": prov["train_seconds"],
        "success_per_seed": summary["per_seed_success_rate"], "success_mean": mean, "success_std": std,
        "successes": sum(bool(e["success"]) for e in eps), "episodes": len(eps),
        "eval_seeds": list(s.eval_seeds), "layout_stream": summary["layout_stream"],
        "inference_ms": {k: summary["latency_ms"][k] for k in ("p50", "p90", "p99", "mean")},
        "history": history,
        # The paper's protocol figure: mean of the top-5 in-training rollout evaluations (optimistic by design).
        "protocol_top5": top_k_mean(history),
        "checkpoint": {"path": str(ckpt), "bytes": ckpt.stat().st_size, "sha256": sha256(ckpt),
                       "data_hash": prov.get("data_hash"), "finished": prov.get("finished")},
        "commands": {"collect": shell("fp-collect", collect_argv(run.task, s, lay)),
                     "train": shell("fp-train", train_argv(run, s, lay)),
                     "eval": shell("fp-eval", eval_argv(run, s, lay))},
        "settings": s.to_dict(), "machine": machine(),
    }
    write_json(lay.result(run), result)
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
            run_stage("python -m flowpolicy.sim_worker.expert_check", expert_check.main, argv, log)
        summary = next(iter(json.loads(out.read_text()).values()))
        per_seed[str(seed)] = summary["per_seed_success_rate"][str(seed)]
        n += summary["n_episodes"]
        commands.append(shell("python -m flowpolicy.sim_worker.expert_check", argv))
    mean, std = per_seed_stats(per_seed)
    rec = {"task": task, "method": "expert", "success_per_seed": per_seed, "success_mean": mean, "success_std": std,
           "episodes": n, "commands": {"eval": commands}, "settings": s.to_dict()}
    write_json(path, rec)
    return rec


def ensure_per_call(run: Run, s: Settings, lay: Layout, shipped: Path, log) -> dict:
    """Adds to the run's record the success of its shipped file with a per-call history (what fp-serve +
    sim_worker see)."""
    from flowpolicy.sim_worker import eval_cli
    path = lay.result(run)
    rec = json.loads(path.read_text())
    if "per_call" in rec and rec["per_call"].get("shipped_sha256") == sha256(shipped):
        return rec
    out = lay.per_call_eval_json(run)
    argv = per_call_eval_argv(run, s, lay, shipped)
    if not out.exists() or out.stat().st_mtime < shipped.stat().st_mtime:
        log(f"eval {run.label} with a per-call history (as served)")
        run_stage("fp-eval", eval_cli.main, argv, log)
    summary = json.loads(out.read_text())
    mean, std = per_seed_stats(summary["per_seed_success_rate"])
    rec["per_call"] = {"success_per_seed": summary["per_seed_success_rate"], "success_mean": mean, "success_std": std,
                       "successes": sum(bool(e["success"]) for e in summary["episodes"]),
                       "episodes": len(summary["episodes"]), "command": shell("fp-eval", argv),
                       "ckpt": str(shipped), "shipped_sha256": sha256(shipped)}
    write_json(path, rec)
    return rec


HALF_MIN_NUMEL = 4096   # weight tensors at least this large are stored as float16 in a shipped checkpoint


def ship(run: Run, dest: Path, lay: Layout, log) -> None:
    """Writes the run's EMA weights alone, the large ones as float16 (the loader casts them back to float32),
    with its provenance extended; checks the size limit and how far the shipped policy's actions move."""
    import copy

    import torch

    from flowpolicy.policy.checkpoint import load_checkpoint, save_checkpoint
    src, result = lay.ckpt(run), json.loads(lay.result(run).read_text())
    if dest.exists() and read_ckpt_header(dest)["provenance"].get("source_sha256") == result["checkpoint"]["sha256"]:
        return
    ck = load_checkpoint(src)
    half = copy.deepcopy(ck.policy)
    for p in half.parameters():                     # normalizer statistics are buffers: they stay float32
        if p.numel() >= HALF_MIN_NUMEL:
            p.data = p.data.half()
    prov = dict(ck.provenance, source_sha256=result["checkpoint"]["sha256"], run=run.label,
                commands=result["commands"], storage=f"float16 for weight tensors >= {HALF_MIN_NUMEL} elements",
                eval={"success_per_seed": result["success_per_seed"], "episodes": result["episodes"],
                      "eval_seeds": result["eval_seeds"]})
    save_checkpoint(dest, half, task=ck.task, obs_meta=ck.obs_meta, provenance=prov)
    mb = dest.stat().st_size / 2**20
    if mb > 20:
        dest.unlink()
        raise ResultsError(f"{dest}: {mb:.1f} MB exceeds the 20 MB limit for shipped checkpoints")
    # The same noise through both: the difference is the float16 rounding of the weights alone.
    s = ck.spec
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(16, s.n_obs_steps, s.n_points, 3, generator=g) * 0.3
    pos = torch.randn(16, s.n_obs_steps, s.state_dim, generator=g) * 0.3
    noise = ck.policy.sample_noise(16, g)
    shipped = load_checkpoint(dest)
    with torch.inference_mode():
        diff = (ck.policy.predict_action(pts, pos, noise=noise) - shipped.policy.predict_action(pts, pos, noise=noise)).abs().max()
    log(f"shipped {run.label} -> {dest} ({mb:.1f} MB; max |action difference| vs float32 {float(diff):.2e})")


class RunLock:
    """<path>.lock holding our pid: two `fp-bench results` processes never work on the same run at once
    (both would resume the same .state file). A lock whose process is gone is taken over."""

    def __init__(self, path: Path):
        self.path = path.with_name(path.name + ".lock")
        self.held = False

    def acquire(self) -> bool:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        # The pid is written first and the file linked into place, so a lock file is never seen empty.
        tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
        tmp.write_text(str(os.getpid()))
        try:
            for _ in range(2):
                try:
                    os.link(tmp, self.path)
                except FileExistsError:
                    if self.busy():
                        return False                               # alive: someone else is on it
                    self.path.unlink(missing_ok=True)              # stale: its process is gone
                    continue
                self.held = True
                return True
            return False
        finally:
            tmp.unlink(missing_ok=True)

    def _pid(self) -> int:
        pid = int(self.path.read_text().strip())                  # ValueError when empty or garbled: stale
        if pid <= 0:
            raise ValueError(pid)                                  # never signal a process group
        return pid

    def busy(self) -> bool:
        """Held by a live process (without taking it)."""
        try:
            os.kill(self._pid(), 0)
            return True
        except (FileNotFoundError, ProcessLookupError, ValueError):
            return False
        except PermissionError:
            return True

    def release(self) -> None:
        if self.held:
            self.path.unlink(missing_ok=True)
            self.held = False


def write_json(path: Path, obj: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)
