"""fp-bench: benchmarks that print figures and write JSON, side by side in one run."""
from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time

import torch

from flowpolicy.policy.cpu_units import cpu_units
from flowpolicy.user_errors import fail

from .harness import ServerStartError


def _write(result: dict, path: str | None) -> None:
    text = json.dumps(result, indent=2, sort_keys=True)
    print(text)
    if path:
        with open(path, "w") as f:
            f.write(text + "\n")


def _machine() -> dict:
    return {"machine": platform.machine(), "processor": platform.processor(), "python": platform.python_version(),
            "cpu_units": cpu_units() or [],
            "torch": torch.__version__, "threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "date": time.strftime("%Y-%m-%d")}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fp-bench", description=__doc__)
    p.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's choice)")
    sub = p.add_subparsers(dest="cmd", required=True)

    nfe = sub.add_parser("nfe", help="one-step FlowPolicy vs DDIM-10, plain vs folded, batch 1")
    nfe.add_argument("--preset", default="paper", help="a preset, or several separated by commas (one run)")
    nfe.add_argument("--points", type=int, default=512)
    nfe.add_argument("--runs", type=int, default=30)
    nfe.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    nfe.add_argument("--json")

    gpu = sub.add_parser("gpu", help="paper-size net on CUDA: eager / folded / CUDA graph / bf16")
    gpu.add_argument("--preset", default="paper")
    gpu.add_argument("--points", type=int, default=512)
    gpu.add_argument("--runs", type=int, default=100)
    gpu.add_argument("--json")

    be = sub.add_parser("backends", help="CPU inference backends: eager / folded / onnx / bf16 / int8 / torch.compile")
    be.add_argument("--preset", default="paper")
    be.add_argument("--points", type=int, default=512)
    be.add_argument("--batches", default="1,32")
    be.add_argument("--runs", type=int, default=20)
    be.add_argument("--no-compile", action="store_true", help="skip torch.compile (needs a C++ compiler, ~1 min)")
    be.add_argument("--no-low-precision", action="store_true", help="skip the bf16 / int8 backends (OpenVINO)")
    be.add_argument("--candidates", action="store_true", help="also the low-precision designs not kept: ONNX "
                    "Runtime dynamic int8, torch bf16 autocast, OpenVINO fp32 and int4 weights")
    be.add_argument("--json")
    be.add_argument("--readme", help="rewrite the low-precision table of this README (between fp-bench-backends markers)")

    sv = sub.add_parser("serve", help="Act over gRPC vs in-process vs a bare gRPC ping-pong")
    sv.add_argument("--preset", default="paper")
    sv.add_argument("--points", type=int, default=512)
    sv.add_argument("--server-threads", type=int, default=2)
    sv.add_argument("--requests", type=int, default=300)
    sv.add_argument("--serve-flags", default="", help="more fp-serve flags for every fp-serve it starts, one string "
                    "(e.g. \"--gil-switch-ms 5\")")
    sv.add_argument("--json")

    tp = sub.add_parser("throughput", help="served actions/s vs concurrent streams, batching on/off")
    tp.add_argument("--preset", default="paper")
    tp.add_argument("--points", type=int, default=512)
    tp.add_argument("--server-threads", type=int, default=2)
    tp.add_argument("--streams", default="1,8,32,64")
    tp.add_argument("--duration", type=float, default=6.0, help="seconds measured per point (over all rounds)")
    tp.add_argument("--plot", default="throughput.png")
    tp.add_argument("--serve-flags", default="", help="more fp-serve flags for its servers, one string "
                    "(e.g. \"--gil-switch-ms 5\")")
    tp.add_argument("--json")

    sw = sub.add_parser("swap", help="new model versions dropped into fp-serve --models-dir under load")
    sw.add_argument("--preset", default="cpu-small")
    sw.add_argument("--points", type=int, default=512)
    sw.add_argument("--streams", type=int, default=32, help="client sessions running episodes")
    sw.add_argument("--swaps", type=int, default=20)
    sw.add_argument("--interval", type=float, default=3.0, help="seconds between new versions")
    sw.add_argument("--episode-steps", type=int, default=20, help="Act calls per episode")
    sw.add_argument("--server-threads", type=int, default=1)
    sw.add_argument("--json")
    ov = sub.add_parser("overload", help="goodput of one fp-serve under overload, with and without short budgets")
    ov.add_argument("--preset", default="tiny")
    ov.add_argument("--points", type=int, default=64)
    ov.add_argument("--server-threads", type=int, default=1)
    ov.add_argument("--streams", type=int, default=128)
    ov.add_argument("--channels", type=int, default=8)
    ov.add_argument("--in-flight", type=int, default=4, help="requests pipelined on each stream")
    ov.add_argument("--duration", type=float, default=60.0, help="seconds per phase (over all rounds)")
    ov.add_argument("--budget-ms", type=int, default=5, help="timeout_ms of the short-budget streams")
    ov.add_argument("--short-fraction", type=float, default=0.25, help="share of streams with the short budget")
    ov.add_argument("--rounds", type=int, default=2, help="the two phases alternate this many times")
    ov.add_argument("--max-queue", type=int, help="the server's --max-queue (default: fp-serve's, 256)")
    ov.add_argument("--serve-flags", default="", help="more fp-serve flags, one string (e.g. \"--gil-switch-ms 1\")")
    ov.add_argument("--json")

    pl = sub.add_parser("pipeline", help="observation pipeline cost per step at 84 and 128")
    pl.add_argument("--task", default="button-press-wall")
    pl.add_argument("--sizes", default="84,128")
    pl.add_argument("--steps", type=int, default=200)
    pl.add_argument("--json")

    al = sub.add_parser("all", help="every benchmark in one run, one JSON")
    al.add_argument("--quick", action="store_true", help="small settings: a few minutes on a 2-core CPU")
    al.add_argument("--preset", help="network for every benchmark (default paper; cpu-small with --quick)")
    al.add_argument("--server-threads", type=int, default=2, help="torch threads of the servers and in-process references")
    al.add_argument("--plot", default="throughput.png")
    al.add_argument("--json")
    al.add_argument("--readme", help="rewrite the performance table of this README (between fp-bench markers)")

    sub.add_parser("results", help="train/evaluate the results matrix and rebuild docs/RESULTS.md "
                   "(fp-bench results --help)", add_help=False)

    sub.add_parser("probe", help="train one setting on one task and score it on the validation layouts "
                   "(fp-bench probe --help)", add_help=False)

    sub.add_parser("replay", help="a candidate checkpoint's chunks against those served in fp-serve --record "
                   "episodes (fp-bench replay --help)", add_help=False)

    sub.add_parser("grasp", help="where the gripper closes against the object, in an fp-eval --trace and in the "
                   "demos (fp-bench grasp --help)", add_help=False)

    sub.add_parser("pooled", help="whether a checkpoint's point encoder sees the object: its share of the max-pooled "
                   "channels and the change without its points (fp-bench pooled --help)", add_help=False)

    sub.add_parser("sight", help="what the policy's cloud shows of a Metaworld task's object and goal, layout by "
                   "layout (fp-bench sight --help)", add_help=False)

    tr = sub.add_parser("train", help="training-loop steps/s and held-out MSE of the training candidates")
    tr.add_argument("--presets", default="cpu-small")
    tr.add_argument("--points", type=int, default=512)
    tr.add_argument("--batch-size", type=int, default=64)
    tr.add_argument("--steps", type=int, default=20)
    tr.add_argument("--methods", default="flowpolicy")
    tr.add_argument("--candidates", default="reference,fast,fast-bf16",
                    help="comma-separated, the first is the baseline of the ratios: reference, fast, fast-bf16, "
                         "fast-bf16-compiled, ... (an unknown name lists them all; bench/train_speed.py says what "
                         "each is)")
    tr.add_argument("--data", help="a demo dataset (fp-collect output): real held-out MSE (default: generated data)")
    tr.add_argument("--eval-every", type=int, help="steps between held-out MSE points (default: once, at the end)")
    tr.add_argument("--lr", type=float, default=1e-3)
    tr.add_argument("--rounds", type=int, default=3, help="interleaved speed rounds per candidate (median)")
    tr.add_argument("--round-steps", type=int, default=20, help="steps per speed round")
    tr.add_argument("--json")
    return p


def run_all(quick: bool, preset: str | None, plot: str | None, threads: int = 2) -> dict:
    from . import backends, nfe, obs_pipeline, serving, throughput, train_speed
    preset = preset or ("cpu-small" if quick else "paper")
    q = quick
    return {
        "quick": q, "preset": preset,
        "nfe": nfe.run(preset, 512, 5 if q else 30),
        "backends": backends.run(preset, 512, (1, 32), 5 if q else 20, compile=False),
        "serve": serving.serve(preset, 512, threads, 60 if q else 300, 2 if q else 3),
        "throughput": throughput.run(preset, 512, threads, (1, 8, 32) if q else (1, 8, 32, 64), 1.5 if q else 6.0,
                                     1 if q else 2, plot),
        "pipeline": obs_pipeline.run(steps=30 if q else 200),
        "train": train_speed.run(("cpu-small",) if q else ("cpu-small", "cpu-base"), steps=3 if q else 20,
                                 candidates=("fast",), rounds=1, round_steps=3 if q else 20),
    }


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except ServerStartError as e:
        return fail("fp-bench", str(e))
    except BrokenPipeError:
        # the reader went away (`fp-bench probe --list | head`): stop quietly; point stdout at devnull so
        # that the interpreter's final flush does not raise again
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


def _main(argv: list[str] | None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["results"]:  # the results pipeline has its own, larger argument parser
        from . import results
        return results.main(argv[1:])
    if argv[:1] == ["probe"]:    # passes the arguments after `--` on to fp-train
        from . import probe
        return probe.main(argv[1:])
    if argv[:1] == ["replay"]:
        from . import replay
        return replay.main(argv[1:])
    if argv[:1] == ["grasp"]:
        from . import grasp
        return grasp.main(argv[1:])
    if argv[:1] == ["pooled"]:
        from . import pooled
        return pooled.main(argv[1:])
    if argv[:1] == ["sight"]:
        from . import sight
        return sight.main(argv[1:])
    args = build_parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    wants_cuda = getattr(args, "device", "cpu") == "cuda" or args.cmd == "gpu"
    if wants_cuda and not torch.cuda.is_available():
        return fail("fp-bench", "CUDA requested but no CUDA device is available")
    if args.cmd == "nfe":
        from . import nfe
        presets = args.preset.split(",")
        if len(presets) == 1:
            result = nfe.run(presets[0], args.points, args.runs, args.device)
        else:
            result = {"presets": [nfe.run(p, args.points, args.runs, args.device) for p in presets]}
    elif args.cmd == "gpu":
        from . import gpu
        result = gpu.run(args.preset, args.points, args.runs)
    elif args.cmd == "backends":
        from . import backends
        result = backends.run(args.preset, args.points, tuple(int(x) for x in args.batches.split(",")), args.runs,
                              compile=not args.no_compile, low_precision=not args.no_low_precision,
                              candidates=args.candidates)
    elif args.cmd == "serve":
        from . import serving
        result = serving.serve(args.preset, args.points, args.server_threads, args.requests,
                               server_args=tuple(shlex.split(args.serve_flags)))
    elif args.cmd == "throughput":
        from . import throughput
        result = throughput.run(args.preset, args.points, args.server_threads,
                                [int(x) for x in args.streams.split(",")], args.duration, plot=args.plot,
                                server_args=tuple(shlex.split(args.serve_flags)))
    elif args.cmd == "swap":
        from . import swap
        result = swap.run(args.preset, args.points, args.streams, args.swaps, args.interval,
                          episode_steps=args.episode_steps, threads=args.server_threads)
    elif args.cmd == "overload":
        from . import overload
        result = overload.run(args.preset, args.points, args.server_threads, args.streams, args.channels,
                              args.in_flight, args.duration, args.budget_ms, args.short_fraction, args.rounds,
                              server_args=(("--max-queue", str(args.max_queue)) if args.max_queue else ())
                              + tuple(shlex.split(args.serve_flags)))
    elif args.cmd == "pipeline":
        from . import obs_pipeline
        result = obs_pipeline.run(args.task, [int(x) for x in args.sizes.split(",")], args.steps)
    elif args.cmd == "all":
        result = run_all(args.quick, args.preset, args.plot, args.server_threads)
    elif args.cmd == "train":
        from flowpolicy.policy.dataset import DatasetError

        from . import train_speed
        try:
            result = train_speed.run(args.presets.split(","), args.points, args.batch_size, args.steps,
                                     args.methods.split(","), args.candidates.split(","), args.data, args.eval_every,
                                     args.lr, args.rounds, args.round_steps)
        except (ValueError, DatasetError) as e:
            return fail("fp-bench train", str(e))
    else:  # pragma: no cover - argparse enforces the choices
        raise AssertionError(args.cmd)
    result["machine"] = _machine()
    _write(result, args.json)
    if args.cmd == "all" and args.readme:
        from .report import render, update_readme
        update_readme(args.readme, render(result, "fp-bench " + " ".join(argv)))
    if args.cmd == "backends" and args.readme:
        from .report import BACKENDS_END, BACKENDS_START, render_backends, update_readme
        update_readme(args.readme, render_backends(result, "fp-bench " + " ".join(argv), result["machine"]),
                      BACKENDS_START, BACKENDS_END)
    return 0


if __name__ == "__main__":
    sys.exit(main())
