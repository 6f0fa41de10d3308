"""fp-train: dataset (DP3 zarr) -> FlowPolicy (or DDIM baseline) checkpoint."""
from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable

import torch

from flowpolicy.user_errors import INTERRUPTED, fail

from .allocator import retain_freed_memory
from .augment import check_state_xyz
from .config import (DEFAULT_PRESET, PAIR_LIMITS, POINT_ENCODINGS, POINT_FRAMES, POINT_POOLINGS, PREDICTIONS, PRESETS,
                     RECIPES, TARGETS, ConsistencyConfig, NetworkConfig, PolicySpec, make_config)
from .cpu_units import bf16_emulated
from .dataset import DatasetError, read_dataset
from .windows import window_indices
from .train import FP_TRAIN_PRECISIONS, TrainConfig, split_episodes, train


def resolve_device(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda requested but no CUDA device is available")
    return name


def recipes_epilog() -> str:
    """The effective defaults of every preset, for --help."""
    lines = ["defaults per preset (flags given on the command line override them):"]
    for name, r in RECIPES.items():
        budget = f"--steps {r.steps}" if r.steps else f"--epochs {r.epochs}"
        lines.append(f"  {name:<10} {budget} --batch-size {r.batch_size} --lr {r.lr:g} --warmup {r.warmup} "
                     f"--delta-t {r.delta_t:g}")
    lines.append("The CPU presets' settings are the results table's (docs/training.md); paper's are the reference's.")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fp-train", description=__doc__, epilog=recipes_epilog(),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="DP3-layout zarr dataset (fp-collect output or imported)")
    p.add_argument("--out", required=True, help="checkpoint to write, e.g. door-open.pt")
    p.add_argument("--only-successful", action="store_true",
                   help="train on the episodes whose attrs say success true (a directory of fp-serve --record "
                        "episodes: --data DIR)")
    p.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(PRESETS),
                   help="network size and its training defaults (below; default %(default)s)")
    p.add_argument("--method", default="flowpolicy", choices=["flowpolicy", "ddim"])
    p.add_argument("--target", default="live", choices=TARGETS, help="consistency target branch (flowpolicy only)")
    p.add_argument("--delta-t", type=float,
                   help="time gap of the consistency pairs (flowpolicy only; default: the preset's): "
                        "the data term of the loss scales with it")
    p.add_argument("--num-segments", type=int, default=ConsistencyConfig.num_segments,
                   help="time segments of the consistency loss (flowpolicy only; default %(default)d, the paper's): "
                        "only pairs in the last one reach the data itself, the others meet their segment's end by consistency "
                        "(or, with --pair-limit segment, at its end point)")
    p.add_argument("--alpha", type=float, default=ConsistencyConfig.alpha,
                   help="weight of the velocity term of the consistency loss, |v(t) - v(t + delta_t)|^2 (flowpolicy "
                        "only; default %(default)g, the reference's; docs/training.md)")
    p.add_argument("--pair-limit", default=ConsistencyConfig.pair_limit, choices=PAIR_LIMITS,
                   help="how far a consistency pair's later time t + delta_t may reach (flowpolicy only): the end "
                        "of the flow (default, the reference code's) or the end of t's own segment (the paper's "
                        "text), where the pair then meets the segment's end point")
    s = p.add_argument_group("observation history and action chunk (the reference's: 2, 4, 4)")
    s.add_argument("--n-obs-steps", type=int, default=PolicySpec.n_obs_steps,
                   help="observations the policy conditions on, the newest last (default %(default)s)")
    s.add_argument("--horizon", type=int, default=PolicySpec.horizon,
                   help="actions the network predicts per call; a multiple of 2^(U-Net levels - 1) "
                        "(default %(default)s)")
    s.add_argument("--n-action-steps", type=int, default=PolicySpec.n_action_steps,
                   help="actions executed per call, from index n_obs_steps - 1 of the prediction, clipped to the "
                        "horizon (default %(default)s: 3 with the other two defaults)")
    p.add_argument("--prediction", default=ConsistencyConfig.prediction, choices=PREDICTIONS,
                   help="what the network outputs (flowpolicy only): the velocity (reference) or the clean "
                        "action chunk, from which the velocity is derived")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--steps", type=int, help="optimizer steps (default: the preset's)")
    g.add_argument("--epochs", type=int, help="passes over the training windows")
    p.add_argument("--batch-size", type=int, help="windows per step (default: the preset's)")
    p.add_argument("--lr", type=float, help="peak AdamW learning rate (default: the preset's)")
    p.add_argument("--warmup", type=int, help="linear warm-up steps before the cosine decay (default: the preset's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n-points", type=int, help="points per cloud (default: the dataset's)")
    p.add_argument("--val-episodes", type=int, default=1, help="episodes held out for the sample-MSE signal")
    p.add_argument("--eval-every", type=int, default=250)
    p.add_argument("--ckpt-every", type=int, default=500)
    p.add_argument("--task", help="task name stored in the checkpoint (default: the dataset's)")
    p.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    p.add_argument("--threads", type=int, help="torch intra-op threads")
    p.add_argument("--precision", default="fp32", choices=FP_TRAIN_PRECISIONS,
                   help="bf16: the point encoder finds each channel's maximum point in bfloat16, faster on CPUs "
                        "with AMX or AVX512-BF16 and as fast as fp32 on others, where the same bf16 values come "
                        "from fp32 arithmetic (values, gradients, weights and optimizer state stay fp32)")
    p.add_argument("--compile-search", action="store_true",
                   help="compile the point encoder's arg-max search (torch.compile; needs a C++ compiler, else it "
                        "runs eagerly with a warning): the same points, found faster (docs/training.md)")
    p.add_argument("--point-pooling", default=NetworkConfig.point_pooling, choices=POINT_POOLINGS,
                   help="how the point encoder pools its per-point channels: max (DP3's; only each channel's "
                        "maximum point shapes the condition) or max+mean (the mean beside it: every point does; "
                        "its gradient is drawn from 64 points per cloud; docs/training.md)")
    p.add_argument("--point-encoding", default=NetworkConfig.point_encoding, choices=POINT_ENCODINGS,
                   help="what the per-point MLP sees: xyz (DP3's) or fourier (xyz and sin/cos of pi 2^k xyz, "
                        "k < 6, so that a channel can answer to one place in the scene; docs/training.md)")
    p.add_argument("--fourier-octaves", type=int, default=None, metavar="K",
                   help="with --point-encoding fourier: the octaves k < K of its sin/cos of the normalized "
                        f"points (default {NetworkConfig.fourier_octaves}: wavelengths down to 1/32 of the data's "
                        "range on each axis, 2-3 cm on Metaworld's clouds; fewer give smoother features)")
    p.add_argument("--point-frame", choices=POINT_FRAMES, default="world",
                   help="where the point encoder sees the cloud from: world (DP3's) or hand (each point relative "
                        "to the hand, the first of the dataset's state_xyz, which fp-collect writes for Metaworld; "
                        "docs/training.md)")
    p.add_argument("--augment-shift", type=float, default=0.0, metavar="METRES",
                   help="move each training window's cloud and state positions by one random horizontal offset "
                        "of up to this many metres (default 0: off; needs the dataset's state_xyz, which "
                        "fp-collect writes for Metaworld)")
    p.add_argument("--resume", action="store_true", help="continue from <out>.state if present")
    p.add_argument("--no-progress", action="store_true")
    return p


def fourier_octaves_of(args: argparse.Namespace) -> int:
    """--fourier-octaves, or the default; ValueError where it is given without Fourier features."""
    if args.fourier_octaves is None:
        return NetworkConfig.fourier_octaves
    if args.point_encoding != "fourier":
        raise ValueError("--fourier-octaves needs --point-encoding fourier")
    return args.fourier_octaves


def state_xyz_of(data, path: str, flag: str = "--augment-shift") -> tuple:
    """The dataset's state_xyz attribute (state dims holding world-frame x, y, z), ValueError if it has none."""
    if not data.attrs.get("state_xyz"):
        raise ValueError(f"{path}: {flag} needs to know which state dims are world-frame positions, and "
                         f"this dataset's attrs have no state_xyz (fp-collect writes it for Metaworld tasks: "
                         f"collect the demos again)")
    return check_state_xyz(data.attrs["state_xyz"], data.data["state"].shape[1])


def hand_xyz_of(args: argparse.Namespace, data) -> tuple[int, ...]:
    """--point-frame hand: the hand's state dims, the first entry of the dataset's state_xyz; () for world."""
    if args.point_frame == "world":
        return ()
    return state_xyz_of(data, args.data, "--point-frame hand")[0]


def main(argv: list[str] | None = None, *, parser: argparse.ArgumentParser | None = None,
         make_on_eval: Callable | None = None) -> int:
    """fp-train without simulator rollouts; flowpolicy.cli.train passes its larger `parser` and
    `make_on_eval(args, task, obs_meta, spec) -> on_eval or None` (the rollouts)."""
    args = (parser or build_parser()).parse_args(argv)
    retain_freed_memory()   # the process is ours: reuse freed activations instead of faulting them in again
    try:
        if args.threads:
            torch.set_num_threads(args.threads)
        data = read_dataset(args.data, only_successful=args.only_successful)
        n_data_points = data.data["point_cloud"].shape[1]
        n_points = args.n_points or n_data_points
        if n_points > n_data_points:
            raise ValueError(f"--n-points {n_points} exceeds the dataset's {n_data_points} points per cloud")
        recipe = RECIPES[args.preset]
        batch_size = args.batch_size if args.batch_size is not None else recipe.batch_size
        lr = args.lr if args.lr is not None else recipe.lr
        warmup = args.warmup if args.warmup is not None else recipe.warmup
        delta_t = args.delta_t if args.delta_t is not None else recipe.delta_t
        config = make_config(args.preset, n_points=n_points, state_dim=data.data["state"].shape[1],
                             action_dim=data.data["action"].shape[1], method=args.method, target=args.target,
                             delta_t=delta_t, prediction=args.prediction, num_segments=args.num_segments,
                             pair_limit=args.pair_limit, alpha=args.alpha, horizon=args.horizon,
                             n_obs_steps=args.n_obs_steps, n_action_steps=args.n_action_steps,
                             point_pooling=args.point_pooling, point_encoding=args.point_encoding,
                             fourier_octaves=fourier_octaves_of(args), hand_xyz=hand_xyz_of(args, data))
        given = args.steps is not None or args.epochs is not None
        epochs = args.epochs if given else recipe.epochs
        steps = args.steps if given else recipe.steps
        if epochs is not None:
            train_eps, _ = split_episodes(data.n_episodes, args.val_episodes)
            n_windows = len(window_indices(data.episode_ends, config.spec, train_eps))
            steps = epochs * max(1, n_windows // max(1, min(batch_size, n_windows)))
        state_xyz = state_xyz_of(data, args.data) if args.augment_shift > 0 else ()
        tc = TrainConfig(steps=steps, batch_size=batch_size, lr=lr, warmup_steps=min(warmup, steps),
                         seed=args.seed, ckpt_every=min(args.ckpt_every, steps), eval_every=min(args.eval_every, steps),
                         val_episodes=args.val_episodes, device=resolve_device(args.device), precision=args.precision,
                         augment_shift=args.augment_shift, state_xyz=state_xyz, compile_search=args.compile_search)
    except (DatasetError, ValueError) as e:
        return fail("fp-train", str(e))
    if tc.precision == "bf16" and tc.device == "cpu" and bf16_emulated():
        print("fp-train: note: this CPU has no AVX512-BF16 or AMX-BF16 units, so --precision bf16 finds the "
              "arg-max points in fp32 arithmetic on bf16-rounded values (the same values; docs/training.md)",
              file=sys.stderr)
    task = args.task or data.attrs.get("task", "unknown")
    obs_meta = data.attrs.get("observation", {})
    on_eval = make_on_eval(args, task, obs_meta, config.spec) if make_on_eval else None
    try:
        result = train(data, config, tc, args.out, task=task, obs_meta=obs_meta, resume=args.resume,
                       progress=not args.no_progress, on_eval=on_eval)
    except KeyboardInterrupt:
        print("fp-train: interrupted; resume with the same command plus --resume", file=sys.stderr)
        return INTERRUPTED
    val = f"{result.val_mse:.4g}" if result.val_mse is not None and not math.isnan(result.val_mse) else "n/a"
    print(f"fp-train: {task} {args.method} preset={args.preset} steps={result.steps} "
          f"time={result.seconds:.0f}s ({result.steps / max(result.seconds, 1e-9):.2f} steps/s) "
          f"loss={result.final_loss:.3g} held-out action MSE={val} -> {result.path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
