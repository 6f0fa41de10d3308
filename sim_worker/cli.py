"""sim_worker: run episodes against a policy server and report success and latency.

    sim_worker --task assembly --server host:50051 [--model NAME] [--episodes 20] [--workers 4]
               [--seed 0] [--json out.json] [--record out.mp4]

Each worker is its own process with its own Act stream (one stream per episode session). Before the
first step every worker checks the server's model spec (points, state and action sizes, task,
pipeline settings) against its own observation pipeline. Episode i gets the evaluation layout of
(--seed, i) whichever worker runs it, so results do not depend on --workers.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

# A worker starts ffmpeg (the --record video) while its gRPC channel is open; with gRPC's fork handlers on,
# the ffmpeg pipe broke in some runs. A worker forks nothing that uses gRPC, so they are turned off before
# grpc is first imported (a user's own setting wins).
os.environ.setdefault("GRPC_ENABLE_FORK_SUPPORT", "0")

from flowpolicy.sim_worker.cli_common import add_obs_args, obs_overrides, write_json  # noqa: E402
from flowpolicy.user_errors import fail, user_errors  # noqa: E402

PROG = "sim_worker"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--task", required=True, help="Metaworld or Adroit task (assembly, door-open-v3, adroit-pen, ...)")
    p.add_argument("--server", default="127.0.0.1:50051",
                   help="policy server: host:port (gRPC, default 127.0.0.1:50051) or zenoh/<endpoint>, "
                        "e.g. zenoh/tcp/127.0.0.1:7447")
    p.add_argument("--model", help="model name on the server (default: the only one served)")
    p.add_argument("--episodes", type=int, default=20, help="episodes in total (default 20)")
    p.add_argument("--workers", type=int, default=1, help="worker processes, each with its own stream (default 1)")
    p.add_argument("--seed", type=int, default=0, help="environment seed: episode i gets the layout of (seed, i)")
    p.add_argument("--json", help="write the summary here")
    p.add_argument("--record", help="video (.mp4 / .gif) or .png contact sheet of the first episode (worker 0)")
    p.add_argument("--max-steps", type=int, help="steps per episode (default: the task family's)")
    p.add_argument("--full-episodes", action="store_true", help="run every episode to max steps (default: stop at success)")
    p.add_argument("--timeout", type=float, default=5.0, help="deadline per call in seconds (default 5)")
    p.add_argument("--token-file", help="file holding the bearer token the server requires")
    p.add_argument("--tls-ca", help="PEM CA bundle: connect with TLS and verify the server against it")
    p.add_argument("--allow-mismatch", action="store_true", help="run although the pipeline differs from the model's")
    add_obs_args(p)
    # internal: a worker process runs one shard and writes its raw summary
    p.add_argument("--shard", help=argparse.SUPPRESS)
    p.add_argument("--raw-json", help=argparse.SUPPRESS)
    return p


def _connect(args):
    from flowpolicy.client import connect

    token = None
    if args.token_file:
        with open(args.token_file) as f:
            token = f.read().strip()
    ca = None
    if args.tls_ca:
        with open(args.tls_ca, "rb") as f:
            ca = f.read()
    return connect(args.server, token=token, root_certificates=ca, timeout_s=args.timeout)


def _prepare(args, client):
    """Model spec from the server, this worker's pipeline, and the check of one against the other."""
    from flowpolicy.sim_worker.envs import make_env
    from flowpolicy.sim_worker.model_fit import pipeline_for_model, require_fit
    from flowpolicy.sim_worker.tasks import resolve_task

    task = resolve_task(args.task)
    info = client.model_info(args.model)
    cfg = pipeline_for_model(task, info, obs_overrides(args))
    env = make_env(task)
    dims = (env.state_dim, env.action_dim)
    env.close()
    warnings = require_fit(cfg, task, *dims, info, allow_mismatch=args.allow_mismatch)
    return task, info, cfg, warnings


def _episode_ids(args) -> list[tuple[int, int]]:
    return [(args.seed, i) for i in range(args.episodes)]


def run_shard(args, shard: int, n_shards: int, record: str | None) -> dict:
    """This process's share of the episodes (every n_shards-th), over its own stream."""
    from flowpolicy.sim_worker.remote_policy import RemotePolicy
    from flowpolicy.sim_worker.runner import run_episodes

    client = _connect(args)
    try:
        task, info, cfg, warnings = _prepare(args, client)
        if shard == 0:
            for w in warnings:
                print(f"{PROG}: warning: {w}", file=sys.stderr)
        policy = RemotePolicy(client, info, timeout_s=args.timeout)
        try:
            return run_episodes(task, policy, seeds=[args.seed], episodes=args.episodes, obs=cfg,
                                max_steps=args.max_steps, stop_on_success=not args.full_episodes, record=record,
                                episode_ids=_episode_ids(args)[shard::n_shards], raw=True)
        finally:
            policy.close()
    finally:
        client.close()


def _child_argv(args, shard: int, raw_path: str) -> list[str]:
    argv = [sys.executable, "-m", "flowpolicy.sim_worker.cli", "--task", args.task, "--server", args.server,
            "--episodes", str(args.episodes), "--seed", str(args.seed), "--timeout", str(args.timeout),
            "--shard", f"{shard}/{args.workers}", "--raw-json", raw_path]
    for flag in ("model", "max_steps", "token_file", "tls_ca", "camera", "image_size", "crop", "n_points", "camera_pos"):
        value = getattr(args, flag)
        if value is not None:  # --flag=value: a crop such as -0.6,0.6,... must not read as an option
            argv.append(f"--{flag.replace('_', '-')}={value}")
    for flag in ("full_episodes", "allow_mismatch"):
        if getattr(args, flag):
            argv.append("--" + flag.replace("_", "-"))
    if shard == 0 and args.record:
        argv += ["--record", args.record]
    return argv


def run_workers(args) -> dict:
    """Start --workers processes, wait for all, merge their summaries (first failure: one line)."""
    with tempfile.TemporaryDirectory(prefix="sim_worker-") as tmp:
        procs = []
        for w in range(args.workers):
            raw = os.path.join(tmp, f"shard{w}.json")
            procs.append((subprocess.Popen(_child_argv(args, w, raw), stderr=subprocess.PIPE, text=True), raw))
        shards, errors = [], []
        for proc, raw in procs:
            _, err = proc.communicate()
            if proc.returncode != 0:
                lines = [ln for ln in err.strip().splitlines() if ln.strip()]
                errors.append(lines[-1] if lines else f"worker exited with status {proc.returncode}")
            else:
                with open(raw) as f:
                    shards.append(json.load(f))
                sys.stderr.write(err)
        if errors:
            raise WorkerError(errors[0].removeprefix(f"{PROG}: error: "))
    return merge(shards)


class WorkerError(RuntimeError):
    """A worker process failed; str() is its one-line error."""


def merge(shards: list[dict]) -> dict:
    """One summary from the workers' summaries (same keys as the episode runner's)."""
    from flowpolicy.sim_worker.runner import percentiles

    out = dict(shards[0])
    episodes = sorted((e for s in shards for e in s["episodes"]), key=lambda e: (e["seed"], e["episode"]))
    lat = [v for s in shards for v in s["raw"]["latency_ms"]]
    obs = [v for s in shards for v in s["raw"]["obs_ms"]]
    out.update(episodes=episodes, n_episodes=len(episodes),
               success_rate=sum(e["success"] for e in episodes) / len(episodes) if episodes else 0.0,
               latency_ms=percentiles(lat), obs_ms=percentiles(obs), steps=sum(s["steps"] for s in shards),
               per_worker_steps_per_s=[s["steps_per_s"] for s in shards])
    seeds = sorted({e["seed"] for e in episodes})
    out["per_seed_success_rate"] = {str(k): sum(e["success"] for e in episodes if e["seed"] == k)
                                    / max(1, sum(1 for e in episodes if e["seed"] == k)) for k in seeds}
    out["policy"] = dict(out["policy"], reconnects=sum(s["policy"].get("reconnects", 0) for s in shards))
    return out


def print_summary(s: dict) -> None:
    lat = s["latency_ms"]
    print(f"{s['task']}: success {s['success_rate']:.3f} ({sum(e['success'] for e in s['episodes'])}/{s['n_episodes']} "
          f"episodes, {s['workers']} worker(s)); Act latency p50 {lat['p50']} ms, p90 {lat['p90']} ms, "
          f"p99 {lat['p99']} ms; {s['steps_per_s']} steps/s")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    with user_errors(PROG):
        if args.episodes < 1 or args.workers < 1:
            return fail(PROG, "--episodes and --workers must be >= 1")
        from flowpolicy.sim_worker.tasks import resolve_task

        resolve_task(args.task)                          # a typo fails before any connection
        if args.shard:                                   # a worker process
            shard, n = (int(x) for x in args.shard.split("/"))
            summary = run_shard(args, shard, n, args.record)
            with open(args.raw_json, "w") as f:
                json.dump(summary, f)
            return 0
        workers = min(args.workers, args.episodes)
        args.workers = workers
        t0 = time.perf_counter()
        if workers == 1:
            summary = run_shard(args, 0, 1, args.record)
        else:
            # Fail fast in the parent (server down, spec mismatch) before starting any process.
            client = _connect(args)
            try:
                _prepare(args, client)
            finally:
                client.close()
            try:
                summary = run_workers(args)
            except WorkerError as e:
                return fail(PROG, str(e))
        summary.pop("raw", None)
        # steps/s: env steps per second of episode time, summed over the concurrently running workers
        rates = summary.pop("per_worker_steps_per_s", None) or [summary["steps_per_s"]]
        summary.update(workers=workers, server=args.server, wall_s=round(time.perf_counter() - t0, 3),
                       steps_per_s=round(sum(r for r in rates if r), 2), per_worker_steps_per_s=rates)
        print_summary(summary)
        write_json(args.json, summary)
        return 0


if __name__ == "__main__":
    sys.exit(main())
