"""The training loop (FlowPolicy and the DDIM baseline): AdamW, cosine schedule with warm-up, EMA,
periodic resumable checkpoints, and a held-out signal that shows learning.

The consistency loss is ~1e-5 by construction (t and r are 0.01 apart), so progress is also reported as the
action MSE of one-step (or DDIM) samples of the EMA policy on held-out episodes.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from .augment import check_state_xyz, shift_scene
from .checkpoint import save_checkpoint
from .config import PolicyConfig
from .dataset import ReplayData
from .ema import EMA
from .cpu_units import bf16_emulated
from .encoder import PointEncoder
from .live_conv import LiveTapConv1d
from .policy import Policy
from .windows import window_indices


FP_TRAIN_PRECISIONS = ("fp32", "bf16")                   # fp-train --precision
# and fp-bench train's: "bf16" with its arg-max search fixed to one way, and the rejected whole-step autocast
PRECISIONS = (*FP_TRAIN_PRECISIONS, "bf16-native", "bf16-rounded", "bf16-autocast")


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 3000
    batch_size: int = 64
    lr: float = 1e-4
    betas: tuple[float, float] = (0.95, 0.999)
    weight_decay: float = 1e-6
    warmup_steps: int = 500
    seed: int = 0
    ckpt_every: int = 500
    eval_every: int = 250
    val_episodes: int = 1
    device: str = "cpu"
    # "bf16": the point encoder finds its arg-max points in bfloat16 (everything else stays fp32), in bf16
    # kernels where the device has bf16 units and in fp32 arithmetic on bf16-rounded values where the CPU
    # lacks them ("bf16-native" / "bf16-rounded": one way on any machine; argmax_search);
    # "bf16-autocast": every forward pass under bfloat16 autocast (slower on the CPU: docs/training.md).
    precision: str = "fp32"
    # "reference": autograd through every point, stock convolutions and AdamW, for fp-bench train's
    # side-by-side figure; "fast" computes the same gradients for less (docs/training.md).
    kernels: str = "fast"
    # With "fast": the arg-max search as one compiled graph (PointEncoder.compile_search; docs/training.md).
    compile_search: bool = False
    # Each training window's cloud and state positions move by one random horizontal offset of up to this many
    # metres (0: off); state_xyz names the state dims that hold world-frame x, y, z (policy/augment.py).
    augment_shift: float = 0.0
    state_xyz: tuple[tuple[int, int, int], ...] = ()

    def __post_init__(self) -> None:
        if self.precision not in PRECISIONS:
            raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}")
        if self.kernels not in ("fast", "reference"):
            raise ValueError(f"kernels must be 'fast' or 'reference', got {self.kernels!r}")
        if self.compile_search and self.kernels != "fast":
            raise ValueError("compile_search needs kernels 'fast': the reference kernels have no arg-max search")
        for name in ("steps", "batch_size", "ckpt_every", "eval_every"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if self.lr <= 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        if self.warmup_steps < 0 or self.val_episodes < 0:
            raise ValueError("warmup_steps and val_episodes must be >= 0")
        if not self.augment_shift >= 0:
            raise ValueError(f"augment_shift must be >= 0 metres, got {self.augment_shift}")
        if self.augment_shift > 0 and not self.state_xyz:
            raise ValueError("augment_shift needs state_xyz: which state dims are world-frame positions, which "
                             "move with the cloud")


@dataclass
class TrainResult:
    path: Path
    steps: int
    seconds: float
    final_loss: float
    val_mse: float | None
    history: list[dict] = field(default_factory=list)
    # Of `seconds`, those of this call's first step, where anything compiled is compiled (fp-bench train
    # times the steps after it).
    first_step_seconds: float = 0.0


def cosine_with_warmup(step: int, warmup: int, total: int) -> float:
    """LR multiplier: linear warm-up to 1, then half a cosine to 0 (diffusers' "cosine" schedule)."""
    if step < warmup:
        return step / max(1, warmup)
    progress = (step - warmup) / max(1, total - warmup)
    return max(0.0, 0.5 * (1.0 + math.cos(math.pi * progress)))


class Windows:
    """Raw training windows as tensors: points (W, H, N, 3), agent_pos (W, H, Ds), action (W, H, Da)."""

    def __init__(self, data: ReplayData, config: PolicyConfig, episodes: list[int]):
        idx = window_indices(data.episode_ends, config.spec, episodes)
        n = config.spec.n_points
        to = config.spec.n_obs_steps
        # Only the first n_obs_steps frames of a window are observed; only xyz of the first n points is used
        # (FPS order: a prefix of a farthest-point sample is a farthest-point sample of fewer points).
        self.points = torch.from_numpy(np.ascontiguousarray(data.data["point_cloud"][:, :n, :3]))[torch.from_numpy(idx[:, :to])]
        self.agent_pos = torch.from_numpy(data.data["state"].astype(np.float32))[torch.from_numpy(idx[:, :to])]
        self.action = torch.from_numpy(data.data["action"].astype(np.float32))[torch.from_numpy(idx)]

    def __len__(self) -> int:
        return len(self.action)

    def batch(self, rows: torch.Tensor, device: torch.device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.points[rows].to(device), self.agent_pos[rows].to(device), self.action[rows].to(device)


def split_episodes(n_episodes: int, val_episodes: int) -> tuple[list[int], list[int]]:
    """The last `val_episodes` episodes are held out (none if that would leave no training data)."""
    k = val_episodes if n_episodes > val_episodes else 0
    return list(range(n_episodes - k)), list(range(n_episodes - k, n_episodes))


@torch.inference_mode()
def held_out_mse(policy: Policy, val: Windows, device: torch.device, seed: int, limit: int = 256) -> float:
    """Mean squared error of sampled vs demonstrated executed actions on held-out windows."""
    rows = torch.arange(min(len(val), limit))
    points, agent_pos, action = val.batch(rows, device)
    g = torch.Generator().manual_seed(seed)
    pred = policy.predict_action(points, agent_pos, noise=policy.sample_noise(len(rows), g))
    start = policy.spec.n_obs_steps - 1
    return float(((pred - action[:, start : start + pred.shape[1]]) ** 2).mean())


def train(
    data: ReplayData,
    config: PolicyConfig,
    tc: TrainConfig,
    out: str | Path,
    *,
    task: str,
    obs_meta: dict | None = None,
    resume: bool = False,
    progress: bool = True,
    on_eval: Callable[[int, Policy], dict | None] | None = None,
) -> TrainResult:
    """Trains `config` on `data` for tc.steps optimizer steps and writes the final checkpoint to `out`."""
    out = Path(out)
    device = torch.device(tc.device)
    torch.manual_seed(tc.seed)
    g = torch.Generator().manual_seed(tc.seed)
    train_eps, val_eps = split_episodes(data.n_episodes, tc.val_episodes)
    state_xyz = check_state_xyz(tc.state_xyz, config.spec.state_dim)
    windows = Windows(data, config, train_eps)
    val = Windows(data, config, val_eps) if val_eps else None

    policy = Policy(config)
    policy.fit_normalizers(torch.from_numpy(data.data["point_cloud"][..., :3]),
                           torch.from_numpy(data.data["state"]), torch.from_numpy(data.data["action"]))
    policy.to(device).train()
    search = argmax_search(tc.precision, device.type)
    _use_kernels(policy, tc.kernels, search, tc.compile_search)
    ema = EMA(policy)
    opt = torch.optim.AdamW(policy.parameters(), lr=tc.lr, betas=tc.betas, weight_decay=tc.weight_decay,
                            fused=tc.kernels == "fast" or None)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: cosine_with_warmup(s, tc.warmup_steps, tc.steps))
    step, elapsed, history = 0, 0.0, []
    state_path = out.with_name(out.name + ".state")
    if resume and state_path.exists():
        st = torch.load(state_path, map_location="cpu", weights_only=True)
        if st.get("config") != config.to_json():
            raise ValueError(f"{state_path}: saved with a different config (preset/method/spec); cannot resume")
        policy.load_state_dict(st["raw"]); ema.model.load_state_dict(st["ema"]); ema.step = st["ema_step"]
        opt.load_state_dict(st["opt"]); sched.load_state_dict(st["sched"]); g.set_state(st["rng"])
        torch.set_rng_state(st["torch_rng"])
        step, elapsed, history = st["step"], st["elapsed"], json.loads(st["history"])

    provenance = {
        "steps": tc.steps, "seed": tc.seed, "data_hash": data.content_hash(), "train": asdict(tc),
        "episodes": data.n_episodes, "train_episodes": len(train_eps), "windows": len(windows),
        "torch": torch.__version__, "argmax_search": search,
    }

    def save_state() -> None:
        torch.save({"config": config.to_json(), "raw": policy.state_dict(), "ema": ema.model.state_dict(), "ema_step": ema.step,
                    "opt": opt.state_dict(), "sched": sched.state_dict(), "rng": g.get_state(),
                    "torch_rng": torch.get_rng_state(), "step": step, "elapsed": elapsed,
                    "history": json.dumps(history)}, state_path)

    def save_model() -> None:
        prov = dict(provenance, steps_done=step, train_seconds=round(elapsed, 1),
                    finished=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
        save_checkpoint(out, policy, task=task, obs_meta=obs_meta, provenance=prov, ema_state=ema.model.state_dict())

    bar = _progress(tc.steps, step, progress)
    loss_avg = None
    t0 = time.perf_counter() - elapsed
    start, resumed_at, first_step_seconds = step, elapsed, 0.0
    while step < tc.steps:
        rows = _batch_rows(step, len(windows), tc.batch_size, tc.seed)
        points, agent_pos, action = windows.batch(rows, device)
        if tc.augment_shift > 0:
            points, agent_pos = shift_scene(points, agent_pos, tc.augment_shift, state_xyz, g)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=tc.precision == "bf16-autocast"):
            terms = policy.compute_loss(points, agent_pos, action, generator=g, ema_policy=ema.model)
        opt.zero_grad(set_to_none=True)
        terms.loss.backward()
        opt.step(); sched.step(); ema.update(policy)
        step += 1
        loss = terms.loss.item()
        loss_avg = loss if loss_avg is None else 0.98 * loss_avg + 0.02 * loss
        elapsed = time.perf_counter() - t0
        if step == start + 1:
            first_step_seconds = elapsed - resumed_at
        if step % tc.eval_every == 0 or step == tc.steps:
            rec = {"step": step, "loss": loss_avg, "lr": sched.get_last_lr()[0], "seconds": round(elapsed, 2)}
            if val is not None:
                rec["val_mse"] = held_out_mse(ema.model, val, device, tc.seed)
            if on_eval is not None:
                paused = time.perf_counter()
                rec.update(on_eval(step, ema.model) or {})
                t0 += time.perf_counter() - paused      # training seconds exclude the hook's (rollouts') time
            history.append(rec)
            bar.set_postfix({k: f"{v:.3g}" for k, v in rec.items() if k in ("loss", "val_mse", "success")})
        if step % tc.ckpt_every == 0 or step == tc.steps:
            save_model(); save_state()
        bar.update(1)
    bar.close()
    val_mse = history[-1].get("val_mse") if history else None
    return TrainResult(path=out, steps=step, seconds=elapsed, final_loss=loss_avg or 0.0, val_mse=val_mse,
                       history=history, first_step_seconds=first_step_seconds)


def argmax_search(precision: str, device: str) -> str:
    """The point encoder's arg-max search (PointEncoder.argmax_search) at a training precision on a device:
    emulated bf16 kernels cost a CPU without bf16 units more than fp32 does (docs/training.md), so there "bf16"
    computes the same bf16 values in fp32 arithmetic."""
    if precision == "bf16":
        precision = "bf16-rounded" if device == "cpu" and bf16_emulated() else "bf16-native"
    return {"bf16-native": "bf16-kernels", "bf16-rounded": "bf16-rounded"}.get(precision, "fp32")


def _use_kernels(policy: Policy, kernels: str, search: str, compile_search: bool) -> None:
    for m in policy.modules():
        if isinstance(m, PointEncoder):
            m.argmax_backward = kernels == "fast"
            m.argmax_search = search
            m.compile_search = compile_search
        elif isinstance(m, LiveTapConv1d):
            m.live = kernels == "fast"


def _batch_rows(step: int, n: int, batch_size: int, seed: int) -> torch.Tensor:
    """Row indices of optimizer step `step`: shuffled epochs, a pure function of (step, seed) so that a
    resumed run sees exactly the batches the uninterrupted run would have seen."""
    if n == 0:
        raise ValueError("no training windows: the dataset is empty")
    b = min(batch_size, n)
    per_epoch = n // b
    epoch, i = divmod(step, per_epoch)
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(seed * 1_000_003 + epoch))
    return perm[i * b : (i + 1) * b]


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, disable=not enabled, desc="train", unit="step", dynamic_ncols=True)
