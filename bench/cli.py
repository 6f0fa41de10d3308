"""fp-bench: benchmarks that print figures and write JSON, side by side in one run."""
from __future__ import annotations

import argparse
import json
import platform
import sys
import time

import torch


def _write(result: dict, path: str | None) -> None:
    text = json.dumps(result, indent=2, sort_keys=True)
    print(text)
    if path:
        with open(path, "w") as f:
            f.write(text + "\n")


def _machine() -> dict:
    return {"machine": platform.machine(), "processor": platform.processor(), "python": platform.python_version(),
            "torch": torch.__version__, "threads": torch.get_num_threads(),
            "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
            "date": time.strftime("%Y-%m-%d")}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fp-bench", description=__doc__)
    p.add_argument("--threads", type=int, help="torch intra-op threads (default: torch's choice)")
    sub = p.add_subparsers(dest="cmd", required=True)

    nfe = sub.add_parser("nfe", help="one-step FlowPolicy vs DDIM-10, plain vs folded, batch 1")
    nfe.add_argument("--preset", default="paper")
    nfe.add_argument("--points", type=int, default=512)
    nfe.add_argument("--runs", type=int, default=30)
    nfe.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    nfe.add_argument("--json")

    gpu = sub.add_parser("gpu", help="paper-size net on CUDA: eager / folded / CUDA graph / bf16")
    gpu.add_argument("--preset", default="paper")
    gpu.add_argument("--points", type=int, default=512)
    gpu.add_argument("--runs", type=int, default=100)
    gpu.add_argument("--json")

    tr = sub.add_parser("train", help="training-loop steps/s of the CPU presets")
    tr.add_argument("--presets", default="cpu-small,cpu-base")
    tr.add_argument("--points", type=int, default=512)
    tr.add_argument("--batch-size", type=int, default=64)
    tr.add_argument("--steps", type=int, default=20)
    tr.add_argument("--methods", default="flowpolicy")
    tr.add_argument("--json")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    wants_cuda = getattr(args, "device", "cpu") == "cuda" or args.cmd == "gpu"
    if wants_cuda and not torch.cuda.is_available():
        print("fp-bench: error: CUDA requested but no CUDA device is available", file=sys.stderr)
        return 2
    if args.cmd == "nfe":
        from . import nfe
        result = nfe.run(args.preset, args.points, args.runs, args.device)
    elif args.cmd == "gpu":
        from . import gpu
        result = gpu.run(args.preset, args.points, args.runs)
    elif args.cmd == "train":
        from . import train_speed
        result = train_speed.run(args.presets.split(","), args.points, args.batch_size, args.steps,
                                 args.methods.split(","))
    else:  # pragma: no cover - argparse enforces the choices
        raise AssertionError(args.cmd)
    result["machine"] = _machine()
    _write(result, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
