"""A served model: a loaded checkpoint, its batch forward pass and its public description.

`ServedModel.run_batch(payloads)` is what the model's batcher calls on its worker thread: it
writes each payload's history frames straight into preallocated (max_batch_size, ...) buffers (one
copy per frame: the history is never stacked on its own first), runs one forward pass of the chosen
backend (an ONNX Runtime or OpenVINO runtime reading numpy views of those buffers, or `Policy.predict_action`
under `torch.inference_mode()`) and returns one (executed_steps, Da) float32 array per payload.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from flowpolicy.policy.checkpoint import Checkpoint, load_checkpoint
from flowpolicy.policy.backends import BACKENDS, build_backend  # noqa: F401 (BACKENDS: fp-serve's choices)
from flowpolicy.policy.precision_gate import DEFAULT_TOLERANCE
from flowpolicy.v1.spec import ModelSpec

@dataclass(frozen=True)
class Payload:
    """One request's input to a forward pass: its history, oldest frame first, and optional noise seed.

    points / agent_pos: a (To, N, 3) / (To, Ds) float32 array, or a sequence of To frames (N, 3) /
    (Ds,) (the engine hands over the history's own read-only frames, not a stacked copy)."""

    points: Sequence[np.ndarray] | np.ndarray
    agent_pos: Sequence[np.ndarray] | np.ndarray
    noise_seed: int | None


def noise_for_seed(seed: int, horizon: int, action_dim: int) -> torch.Tensor:
    """x_0 (horizon, Da) float32 for ActRequest.noise_seed: torch.randn from Generator(seed)."""
    g = torch.Generator().manual_seed(int(seed))
    return torch.randn((horizon, action_dim), generator=g, dtype=torch.float32)


def file_version(path: str | Path) -> str:
    """Content hash of a checkpoint file: the model version clients see (12 hex digits)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:12]


def resolve_device(device: str) -> str:
    """'auto' -> 'cuda' when a GPU is visible, else 'cpu'; other values pass through checked."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"--device {device}: no CUDA device is available")
    return device


class ServedModel:
    def __init__(self, ckpt: Checkpoint, *, version: str, device: str, max_batch_size: int, seed: int = 0,
                 backend: str = "auto", gate_tolerance: float = DEFAULT_TOLERANCE, gate_data: str | None = None):
        self.ckpt = ckpt
        chosen = build_backend(ckpt.policy, backend, device, name=ckpt.name, max_batch_size=max_batch_size,
                               gate_tolerance=gate_tolerance, gate_data=gate_data)
        self.backend, self.precision, self.gate = chosen.name, chosen.precision, chosen.gate
        self.runtime, self.policy = chosen.runtime, chosen.policy
        # Serve one copy of the weights: the unfolded network (~1 GB for paper) is freed, and with a runtime
        # the torch copy too (the runtime holds its own).
        ckpt.policy = self.policy
        self.spec = ckpt.spec
        self.name = ckpt.name
        self.device = torch.device(device)
        self.max_batch_size = max_batch_size
        s = self.spec
        # Preallocated host buffers: a batch is written row by row, then viewed [:B] (no concat).
        self._points = torch.empty((max_batch_size, s.n_obs_steps, s.n_points, 3), dtype=torch.float32)
        self._agent = torch.empty((max_batch_size, s.n_obs_steps, s.state_dim), dtype=torch.float32)
        self._noise = torch.empty((max_batch_size, s.horizon, s.action_dim), dtype=torch.float32)
        if self.device.type == "cuda":  # pinned memory makes the host->device copy asynchronous
            self._points, self._agent, self._noise = (t.pin_memory() for t in (self._points, self._agent, self._noise))
        # numpy views of the same memory: rows are written with numpy's copy (no torch op per row)
        self._points_np, self._agent_np, self._noise_np = (t.numpy() for t in (self._points, self._agent, self._noise))
        self._rng = torch.Generator().manual_seed(seed)  # noise for requests without a seed
        self.description = ModelSpec.from_policy(
            s, name=self.name, task=ckpt.task, obs_meta=ckpt.obs_meta, method=ckpt.method, version=version,
            device=str(self.device), max_batch_size=max_batch_size, precision=self.precision)

    @classmethod
    def load(cls, path: str | Path, *, name: str | None, device: str, max_batch_size: int,
             backend: str = "auto", **gate) -> "ServedModel":
        """Load and validate a checkpoint (CheckpointError: one clear line). gate: gate_tolerance, gate_data."""
        ckpt = load_checkpoint(path, device=device, name=name or Path(path).stem)
        return cls(ckpt, version=file_version(path), device=device, max_batch_size=max_batch_size, backend=backend,
                   **gate)

    def run_batch(self, payloads: Sequence[Payload]) -> list[np.ndarray]:
        """B payloads -> B arrays (executed_steps, Da) float32, one forward pass."""
        b = len(payloads)
        s = self.spec
        pts, agent, noise = self._points_np, self._agent_np, self._noise_np
        self._noise[:b].normal_(generator=self._rng)  # one draw for the batch; seeded rows overwritten below
        for i, p in enumerate(payloads):
            for t, frame in enumerate(p.points):
                pts[i, t] = frame
            for t, frame in enumerate(p.agent_pos):
                agent[i, t] = frame
            if p.noise_seed is not None:
                self._noise[i].copy_(noise_for_seed(p.noise_seed, s.horizon, s.action_dim))
        if self.runtime is not None:  # numpy views of the buffers go straight to the runtime (no copy)
            out = self.runtime.run(pts[:b], agent[:b], noise[:b])
            return [out[i] for i in range(b)]
        dev = self.device
        nb = dev.type == "cuda"
        with torch.inference_mode():
            out = self.policy.predict_action(
                self._points[:b].to(dev, non_blocking=nb),
                self._agent[:b].to(dev, non_blocking=nb),
                noise=self._noise[:b].to(dev, non_blocking=nb),
            )
            out = out.to("cpu", dtype=torch.float32).numpy()
        return [out[i] for i in range(b)]

    def warm_up(self) -> float:
        """Run batch 1, 2 and the largest batch once (allocators, kernels; 2 stands for the sizes between, which
        the bf16 / int8 runtimes run on their dynamic-batch model); returns seconds; raises on NaN."""
        s = self.spec
        t0 = time.monotonic()
        for b in sorted({1, min(2, self.max_batch_size), self.max_batch_size}):
            payload = Payload(np.zeros((s.n_obs_steps, s.n_points, 3), np.float32),
                              np.zeros((s.n_obs_steps, s.state_dim), np.float32), noise_seed=0)
            outs = self.run_batch([payload] * b)
            if outs[0].shape != (s.executed_steps, s.action_dim) or not np.isfinite(outs[0]).all():
                raise ValueError(f"model {self.name}: warm-up produced {outs[0].shape} / non-finite actions")
        return time.monotonic() - t0

    def obs_meta_json(self) -> str:
        return json.dumps(self.description.obs_meta, sort_keys=True)
