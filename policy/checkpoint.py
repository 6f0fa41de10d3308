"""Checkpoint format: one safetensors file, loadable without executing any code.

Layout: tensors `ema/<param>` (the weights used for inference) and optionally `raw/<param>` (the trained
weights, for fine-tuning); the safetensors metadata holds `format` = "flowpolicy", `format_version` and a
JSON `header` with the config, task, method, observation spec and pipeline settings, and provenance.
Nothing in the file is ever unpickled, so a malicious file cannot run code on load.

Nothing is allocated from what the header declares before the declaration is checked: every size is
bounded (`LIMITS`), the network is first built on the meta device (shapes only, no memory) and its
parameter shapes and dtypes are compared with the tensors stored in the file, whose byte sizes must fit
in the file. A header that lies (huge `n_points` or `down_dims` over small weights) is refused in one
line, and loading costs memory in proportion to the file, not to the header.
"""
from __future__ import annotations

import json
import math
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

# Upper bounds on the sizes a header may declare that no stored tensor's shape confirms (the point
# encoder works on any point count, the U-Net on any horizon its levels divide, DDIM builds its schedule
# from a count).
# Far above any real policy (DP3 uses 512-4096 points, 2 frames, horizons of 4-16), low enough that the
# buffers and activations a server preallocates for them stay bounded.
LIMITS = {
    "spec.n_points": 8192,
    "spec.n_obs_steps": 16,
    "spec.n_obs_steps * spec.n_points": 16384,  # points per request, what the encoder's activations scale with
    "spec.horizon": 256,
    "spec.n_action_steps": 256,
    "spec.state_dim": 4096,
    "spec.action_dim": 4096,
    "ddim.num_train_timesteps": 10_000,
    "consistency.num_inference_steps": 1000,
    "consistency.num_segments": 1000,
}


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


def _stored(path: Path) -> tuple[dict, dict[str, tuple[tuple[int, ...], str]]]:
    """-> (metadata, {name: (shape, dtype)}) from the file's own header; reads no tensor data."""
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            stored = {}
            for k in f.keys():
                sl = f.get_slice(k)
                stored[k] = (tuple(int(d) for d in sl.get_shape()), str(sl.get_dtype()))
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: corrupt or truncated checkpoint ({str(e).splitlines()[0][:120]})") from None
    return meta, stored


def _check_byte_sizes(path: Path, stored: dict[str, tuple[tuple[int, ...], str]]) -> None:
    """The stored tensors must fit in the file (safetensors checks this too; this is cheap insurance)."""
    total = 0
    for shape, dtype in stored.values():
        size = _DTYPE_BYTES.get(dtype)
        if size is None:
            raise CheckpointError(f"{path}: tensor dtype {dtype[:20]} is not one a FlowPolicy checkpoint holds")
        total += math.prod(shape) * size
    if total > path.stat().st_size:
        raise CheckpointError(f"{path}: its tensors declare {total} bytes, more than the file's "
                              f"{path.stat().st_size}: corrupt")


_FLOATS = {"F64", "F32", "F16", "BF16"}
_DTYPE_BYTES = {"F64": 8, "F32": 4, "F16": 2, "BF16": 2, "I64": 8, "I32": 4, "I16": 2, "I8": 1, "U8": 1,
                "BOOL": 1}


def read_header(path: str | os.PathLike) -> tuple[dict, dict[str, torch.Tensor]]:
    """-> (header dict, tensors) after checking format and version (memory: about the file's size)."""
    path = Path(path)
    header, _ = _read_meta(path)
    return header, _load_tensors(path)


def _load_tensors(path: Path) -> dict[str, torch.Tensor]:
    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path}: corrupt or truncated checkpoint ({str(e).splitlines()[0][:120]})") from None


def _read_meta(path: Path) -> tuple[dict, dict[str, tuple[tuple[int, ...], str]]]:
    """-> (header dict, stored tensor shapes and dtypes) after checking format, version and byte sizes."""
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    _sniff(path)
    meta, stored = _stored(path)
    _check_byte_sizes(path, stored)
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
    if not isinstance(header, dict):
        raise CheckpointError(f"{path}: checkpoint header is not a JSON object")
    return header, stored


def check_limits(config: PolicyConfig) -> None:
    """ValueError naming the first size of `config` beyond LIMITS."""
    for name, limit in LIMITS.items():
        value = math.prod(_field(config, part) for part in name.split(" * "))
        if value > limit:
            raise ValueError(f"{name} = {value} is beyond this release's limit of {limit}")


def _field(config: PolicyConfig, dotted: str) -> int:
    section, attr = dotted.split(".")
    return int(getattr(getattr(config, section), attr))


def expected_shapes(config: PolicyConfig) -> dict[str, tuple[tuple[int, ...], str]]:
    """{parameter / buffer name: (shape, safetensors dtype)} of Policy(config), built on the meta device
    (no memory for the weights). Call check_limits first: DDIM's schedule is built eagerly."""
    with torch.device("meta"):
        model = Policy(config)
    names = {torch.float32: "F32", torch.float64: "F64", torch.float16: "F16", torch.bfloat16: "BF16",
             torch.int64: "I64", torch.int32: "I32", torch.bool: "BOOL"}
    return {k: (tuple(v.shape), names.get(v.dtype, str(v.dtype))) for k, v in model.state_dict().items()}


def _check_weights(path: Path, config: PolicyConfig, stored: dict[str, tuple[tuple[int, ...], str]]) -> None:
    """Every ema/ (and raw/, when present) tensor must be exactly what the config declares."""
    want = expected_shapes(config)
    for prefix in ("ema/", "raw/"):
        have = {k[len(prefix):]: v for k, v in stored.items() if k.startswith(prefix)}
        if prefix == "raw/" and not have:
            continue
        missing = sorted(set(want) - set(have))
        extra = sorted(set(have) - set(want))
        if missing or extra:
            what = f"missing {prefix}{missing[0]}" if missing else f"unexpected {prefix}{extra[0][:80]}"
            raise CheckpointError(f"{path}: weights do not match the config ({what})")
        for k, (shape, dtype) in want.items():
            got_shape, got_dtype = have[k]
            # floating weights may be stored at a lower precision (shipped checkpoints hold float16): what
            # must match is the shape, and that a float stays a float
            same_kind = got_dtype == dtype or (dtype in _FLOATS and got_dtype in _FLOATS)
            if got_shape != shape or not same_kind:
                raise CheckpointError(
                    f"{path}: weights do not match the config ({prefix}{k}: the header's config needs "
                    f"{dtype} {list(shape)}, the file holds {got_dtype} {list(got_shape)[:8]})")


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu", name: str | None = None) -> Checkpoint:
    """A ready-to-run policy (EMA weights, eval mode) plus everything recorded with it."""
    path = Path(path)
    header, stored = _read_meta(path)
    try:
        config = PolicyConfig.from_json(json.dumps(header["config"]))
        check_limits(config)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise CheckpointError(f"{path}: invalid config in checkpoint ({str(e)[:200]})") from None
    _check_weights(path, config, stored)  # before anything is allocated from the config
    tensors = _load_tensors(path)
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
