"""Checkpoint format: one safetensors file, loadable without executing any code.

Layout: tensors `ema/<param>` (the weights used for inference) and optionally `raw/<param>` (the trained
weights, for fine-tuning); the safetensors metadata holds `format` = "flowpolicy", `format_version` and a
JSON `header` with the config, task, method, observation spec and pipeline settings, and provenance.
Nothing in the file is ever unpickled, so a malicious file cannot run code on load.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from .config import PolicyConfig, PolicySpec
from .policy import Policy

FORMAT = "flowpolicy"
FORMAT_VERSION = 1


class CheckpointError(Exception):
    """A checkpoint that cannot be used; str() is one line naming the file and the reason."""


@dataclass
class Checkpoint:
    policy: Policy
    config: PolicyConfig
    task: str
    provenance: dict = field(default_factory=dict)
    obs_meta: dict = field(default_factory=dict)
    format_version: int = FORMAT_VERSION
    name: str = ""
    raw_state: dict | None = None

    @property
    def spec(self) -> PolicySpec:
        return self.config.spec

    @property
    def method(self) -> str:
        return self.config.method


def save_checkpoint(
    path: str | os.PathLike,
    policy: Policy,
    *,
    task: str,
    obs_meta: dict | None = None,
    provenance: dict | None = None,
    ema_state: dict[str, torch.Tensor] | None = None,
) -> Path:
    """Writes atomically (temp file + rename). `ema_state` defaults to the policy's own weights."""
    path = Path(path)
    raw = {k: v.detach().cpu().contiguous() for k, v in policy.state_dict().items()}
    ema = {k: v.detach().cpu().contiguous() for k, v in (ema_state or policy.state_dict()).items()}
    tensors = {f"ema/{k}": v for k, v in ema.items()}
    if ema_state is not None:
        tensors.update({f"raw/{k}": v for k, v in raw.items()})
    header = {
        "config": json.loads(policy.config.to_json()),
        "task": task,
        "method": policy.config.method,
        "spec": policy.spec.to_dict(),
        "obs_meta": obs_meta or {},
        "provenance": provenance or {},
    }
    meta = {"format": FORMAT, "format_version": str(FORMAT_VERSION), "header": json.dumps(header, sort_keys=True)}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=meta)
    os.replace(tmp, path)
    return path


def _sniff(path: Path) -> None:
    """Names the likely kind of a foreign file (pickle, torch zip) instead of a parser error.

    A safetensors file starts with a little-endian u64 header length followed by a JSON object.
    """
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(9)
    if not head:
        raise CheckpointError(f"{path}: empty file, not a FlowPolicy checkpoint")
    if len(head) == 9 and int.from_bytes(head[:8], "little") + 8 <= size and head[8:9] == b"{":
        return
    if (head[:1] == b"\x80" and head[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05")) or head[:2] == b"PK":
        raise CheckpointError(
            f"{path}: a pickle / torch.save file, not a FlowPolicy checkpoint; refusing to unpickle it "
            "(pickles can run code)"
        )


def read_header(path: str | os.PathLike) -> tuple[dict, dict[str, torch.Tensor]]:
    """-> (header dict, tensors) after checking format and version."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    _sniff(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: corrupt or truncated checkpoint ({str(e).splitlines()[0][:120]})") from None
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: a safetensors file but not a FlowPolicy checkpoint (no '{FORMAT}' format tag)")
    version = meta.get("format_version")
    if version != str(FORMAT_VERSION):
        raise CheckpointError(
            f"{path}: checkpoint format version {version!r}; this release reads version {FORMAT_VERSION}"
        )
    try:
        header = json.loads(meta["header"])
    except (KeyError, json.JSONDecodeError):
        raise CheckpointError(f"{path}: checkpoint header is missing or not valid JSON") from None
    return header, tensors


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu", name: str | None = None) -> Checkpoint:
    """A ready-to-run policy (EMA weights, eval mode) plus everything recorded with it."""
    path = Path(path)
    header, tensors = read_header(path)
    try:
        config = PolicyConfig.from_json(json.dumps(header["config"]))
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: invalid config in checkpoint ({e})") from None
    policy = Policy(config)
    ema = {k[4:]: v for k, v in tensors.items() if k.startswith("ema/")}
    raw = {k[4:]: v for k, v in tensors.items() if k.startswith("raw/")} or None
    try:
        policy.load_state_dict(ema, strict=True)
    except RuntimeError as e:
        first = str(e).splitlines()[0] if str(e) else "mismatch"
        raise CheckpointError(f"{path}: weights do not match the config ({first[:160]})") from None
    bad = [k for k, v in ema.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise CheckpointError(f"{path}: non-finite weights in {bad[0]}")
    policy.to(device).eval().requires_grad_(False)
    return Checkpoint(
        policy=policy, config=config, task=header.get("task", ""),
        provenance=header.get("provenance", {}), obs_meta=header.get("obs_meta", {}),
        format_version=FORMAT_VERSION, name=name or path.stem, raw_state=raw,
    )
