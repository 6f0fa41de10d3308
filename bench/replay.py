"""fp-bench replay: how far a candidate checkpoint's action chunks are from those served in recorded episodes.

    fp-bench replay --data DIR --ckpt candidate.pt [--json out.json] [--noise-seed S]

DIR: fp-serve --record's directory (or one of its episode zarrs). For each episode the observation history
the server had is rebuilt (reset at the episode's start, every recorded frame pushed in order, observe-only
ones too), and at every acted frame that was served the candidate predicts a chunk from the same initial
noise: the recorded seed's (the server's rule, torch.randn from Generator(seed)), or for a request that had
none, draws from Generator(--noise-seed) made at the episode's start. Its distance to the served chunk, per
episode and overall: mean and max absolute difference, and RMS, over every action component compared.
The served model itself replays at ~0 (float rounding of its backend); 0 needs the seeds the client sent.

JSON on stdout (and --json):
    {"data", "ckpt", "noise_seed", "candidate": {name, task, method, n_points, state_dim, action_dim,
     n_obs_steps, executed_steps},
     "episodes": [{"episode", "model", "version", "task", "success", "frames", "acted", "compared", "seeded",
                   "steps", "mean_abs", "max_abs", "rms"}],
     "overall": {"episodes", "compared", "seeded", "mean_abs", "max_abs", "rms"}}
compared: served chunks compared; steps: actions per chunk compared (the shorter of served and candidate);
the distances are null where nothing was compared.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import zarr

from flowpolicy.policy.checkpoint import Checkpoint, load_checkpoint
from flowpolicy.policy.dataset import DatasetError, episode_paths, is_zarr_group
from flowpolicy.policy.history import ObservationHistory
from flowpolicy.server.models import noise_for_seed
from flowpolicy.user_errors import user_errors

BATCH = 64  # acted frames per forward pass


@dataclass
class Episode:
    """One recorded episode: every frame the client sent, and what was served at its acted frames."""

    name: str
    attrs: dict
    points: np.ndarray      # (F, N, 3) float32
    agent_pos: np.ndarray   # (F, Ds) float32
    act_frame: np.ndarray   # (A,) int64
    chunk: np.ndarray       # (A, k, Da) float32, NaN where none was served
    served: np.ndarray      # (A,) bool
    noise_seed: np.ndarray  # (A,) int64, -1 for none


def load_episode(path: Path) -> Episode:
    """An fp-serve --record episode zarr -> Episode; DatasetError (one line) for anything else."""
    try:
        root = zarr.open_group(str(path), mode="r")
        rec, data = root["record"], root["data"]
        rows = np.asarray(rec["frame_row"][:])
        points = np.empty((len(rows), *data["point_cloud"].shape[1:]), np.float32)
        agent_pos = np.empty((len(rows), *data["state"].shape[1:]), np.float32)
        kept = rows >= 0
        points[kept], agent_pos[kept] = data["point_cloud"][:][rows[kept]], data["state"][:][rows[kept]]
        points[~kept], agent_pos[~kept] = rec["unlabelled_point_cloud"][:], rec["unlabelled_state"][:]
        return Episode(path.name, dict(root.attrs), points, agent_pos, np.asarray(rec["act_frame"][:]),
                       np.asarray(rec["chunk"][:], np.float32), np.asarray(rec["served"][:], bool),
                       np.asarray(rec["noise_seed"][:], np.int64))
    except Exception as e:  # zarr raises several types for a missing group or array
        raise DatasetError(f"{path}: not an fp-serve --record episode ({type(e).__name__}: {e})") from None


def recorded_episodes(data: Path) -> list[Path]:
    if not data.exists():
        raise DatasetError(f"{data}: no such recording")
    paths = [data] if is_zarr_group(data) else episode_paths(data) if data.is_dir() else []
    if not paths:
        raise DatasetError(f"{data}: neither an episode zarr nor a directory of them")
    return paths


def check_fit(ckpt: Checkpoint, ckpt_path: str, ep: Episode) -> None:
    """ValueError (one line) when the candidate cannot take this recording's observations or actions."""
    s = ckpt.spec
    have = {"n_points": ep.points.shape[1], "state_dim": ep.agent_pos.shape[1], "action_dim": ep.chunk.shape[2]}
    for field, n in have.items():
        if getattr(s, field) != n:
            raise ValueError(f"candidate {ckpt_path} does not fit the recording {ep.name}: {field}: recording {n}, "
                             f"candidate {getattr(s, field)}")


def candidate_chunks(ckpt: Checkpoint, ep: Episode, noise_seed: int, device: str) -> np.ndarray:
    """-> the candidate's chunk (A, executed_steps, Da) at every served acted frame (NaN elsewhere)."""
    s = ckpt.spec
    hist = ObservationHistory(s.n_obs_steps)
    hist.reset()
    unseeded = torch.Generator().manual_seed(noise_seed)
    acted = {int(f): a for a, f in enumerate(ep.act_frame)}
    inputs = []   # (acted index, points (To, N, 3), agent_pos (To, Ds), x_0 (horizon, Da))
    for f in range(len(ep.points)):
        hist.push(ep.points[f], ep.agent_pos[f])
        a = acted.get(f)
        if a is None or not ep.served[a]:
            continue
        seed = int(ep.noise_seed[a])
        if seed == -1:
            x_0 = torch.randn((s.horizon, s.action_dim), generator=unseeded, dtype=torch.float32)
        else:   # stored as int64: a seed >= 2**63 reads negative
            x_0 = noise_for_seed(seed + (1 << 64 if seed < 0 else 0), s.horizon, s.action_dim)
        inputs.append((a, *hist.stacked(), x_0))
    out = np.full((len(ep.act_frame), s.executed_steps, s.action_dim), np.nan, np.float32)
    for i in range(0, len(inputs), BATCH):
        part = inputs[i : i + BATCH]
        with torch.inference_mode():
            pred = ckpt.policy.predict_action(
                torch.from_numpy(np.stack([p[1] for p in part])).to(device),
                torch.from_numpy(np.stack([p[2] for p in part])).to(device),
                noise=torch.stack([p[3] for p in part]).to(device))
        out[[p[0] for p in part]] = pred.float().cpu().numpy()
    return out


def distances(diffs: list[np.ndarray]) -> dict:
    d = np.concatenate([x.ravel() for x in diffs]) if diffs else np.zeros(0)
    if not d.size:
        return {"mean_abs": None, "max_abs": None, "rms": None}
    return {"mean_abs": float(np.abs(d).mean()), "max_abs": float(np.abs(d).max()), "rms": float(np.sqrt((d ** 2).mean()))}


def replay(data: str | Path, ckpt_path: str, *, noise_seed: int = 0, device: str = "cpu") -> dict:
    paths = recorded_episodes(Path(data))
    ckpt = load_checkpoint(ckpt_path, device=device)
    s = ckpt.spec
    episodes, every = [], []
    for path in paths:
        ep = load_episode(path)
        check_fit(ckpt, ckpt_path, ep)
        pred = candidate_chunks(ckpt, ep, noise_seed, device)
        steps = min(pred.shape[1], ep.chunk.shape[1])
        diffs = [pred[a, :steps] - ep.chunk[a, :steps] for a in np.flatnonzero(ep.served)]
        diffs = [d[np.isfinite(d)] for d in diffs]   # a shorter chunk within a NaN-padded episode
        every += diffs
        seeded = int(((ep.noise_seed != -1) & ep.served).sum())
        episodes.append({"episode": ep.name, "model": ep.attrs.get("model"), "version": ep.attrs.get("version"),
                         "task": ep.attrs.get("task"), "success": ep.attrs.get("success"),
                         "frames": len(ep.points), "acted": len(ep.act_frame), "compared": len(diffs),
                         "seeded": seeded, "steps": steps, **distances(diffs)})
    return {"data": str(data), "ckpt": str(ckpt_path), "noise_seed": noise_seed,
            "candidate": {"name": ckpt.name, "task": ckpt.task, "method": ckpt.method, "n_points": s.n_points,
                          "state_dim": s.state_dim, "action_dim": s.action_dim, "n_obs_steps": s.n_obs_steps,
                          "executed_steps": s.executed_steps},
            "episodes": episodes,
            "overall": {"episodes": len(episodes), "compared": sum(e["compared"] for e in episodes),
                        "seeded": sum(e["seeded"] for e in episodes), **distances(every)}}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fp-bench replay", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="fp-serve --record directory, or one episode zarr of it")
    p.add_argument("--ckpt", required=True, help="candidate checkpoint")
    p.add_argument("--noise-seed", type=int, default=0,
                   help="seed of the noise for requests recorded without one (default %(default)s)")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--threads", type=int, help="torch intra-op threads")
    p.add_argument("--json", help="also write the report here")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    with user_errors("fp-bench replay"):
        if args.device == "cuda" and not torch.cuda.is_available():
            raise ValueError("--device cuda: no CUDA device is available")
        if args.threads:
            torch.set_num_threads(args.threads)
        result = replay(args.data, args.ckpt, noise_seed=args.noise_seed, device=args.device)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
