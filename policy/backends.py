"""Choosing what runs a policy's forward pass: one place for fp-serve and fp-eval.

    auto    onnx on the CPU when onnxruntime is installed and the export checks out, folded otherwise
            (and on a GPU)
    onnx    the folded policy in ONNX Runtime (CPU only)
    folded  the U-Net with every convolution reduced to the taps that touch real input at the horizon
            (policy/fold.py; exact)
    eager   the network as trained
    bf16 / int8
            the folded policy in OpenVINO at low precision (CPU only; policy/openvino_backend.py), kept
            only if its actions pass the accuracy gate against fp32 (policy/precision_gate.py); onnx fp32
            otherwise, with one log line saying why

    chosen = build_backend(policy, "int8", "cpu", name="door")
    chosen.runtime.run(points, agent_pos, noise)      # numpy in and out, when chosen.runtime is set
    chosen.policy.predict_action(...)                 # the torch policy otherwise
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import torch

from .fold import fold_policy
from .onnx_backend import OnnxExportError, OnnxPolicy
from .openvino_backend import PRECISIONS, LowPrecisionError, OpenVinoPolicy
from .policy import Policy
from .precision_gate import DEFAULT_TOLERANCE, GateResult, check, dataset_observations, synthetic_observations

BACKENDS = ("auto", "onnx", "folded", "eager", *PRECISIONS)

log = logging.getLogger(__name__)


@dataclass
class Backend:
    name: str                                   # what runs: onnx, folded, eager, bf16 or int8
    precision: str                              # fp32, bf16 or int8
    runtime: OnnxPolicy | OpenVinoPolicy | None  # a numpy runner; None: `policy` runs under torch
    policy: Policy | None                       # the torch policy (None when a runtime holds the weights)
    gate: GateResult | None = None              # the accuracy gate's verdict, for bf16 / int8


def build_backend(policy: Policy, backend: str = "auto", device: str = "cpu", *, name: str = "model",
                  max_batch_size: int = 1, gate_tolerance: float = DEFAULT_TOLERANCE,
                  gate_data: str | None = None) -> Backend:
    """ValueError (one line) for a backend that cannot run here; the policy is not changed. bf16 / int8 compile
    batch 1 and `max_batch_size` for their static shapes (other sizes run on a dynamic batch axis)."""
    if backend not in BACKENDS:
        raise ValueError(f"unknown backend {backend!r}; choose one of {', '.join(BACKENDS)}")
    on_cpu = torch.device(device).type == "cpu"
    if backend in ("onnx", *PRECISIONS) and not on_cpu:
        raise ValueError(f"backend {backend} runs on the CPU only, not on {device}; use folded")
    if backend == "eager":
        return Backend("eager", "fp32", None, policy)
    folded = fold_policy(policy)
    gate = None
    if backend in PRECISIONS:
        lowp, gate = _low_precision(folded, backend, name, (1, max_batch_size), gate_tolerance, gate_data)
        if lowp is not None:
            return Backend(backend, backend, lowp, None, gate)
    if backend == "folded" or not on_cpu:
        return Backend("folded", "fp32", None, folded, gate)
    try:
        return Backend("onnx", "fp32", OnnxPolicy.build(folded), None, gate)
    except OnnxExportError as e:
        if backend == "onnx":
            raise ValueError(f"backend onnx: {e}") from None
        log.warning("model %s: serving the folded torch network (%s)", name, e)
        return Backend("folded", "fp32", None, folded, gate)


def _low_precision(folded: Policy, precision: str, name: str, static_batches: tuple[int, ...], tolerance: float,
                   gate_data: str | None) -> tuple[OpenVinoPolicy | None, GateResult | None]:
    """The OpenVINO policy at `precision` if it passes the gate, else None (one log line), and the verdict."""
    # The observations first: a --gate-data that does not fit is refused before the seconds of compression.
    obs = dataset_observations(folded, gate_data) if gate_data else synthetic_observations(folded)
    try:
        lowp = OpenVinoPolicy.build(folded, precision, static_batches=static_batches)
    except LowPrecisionError as e:
        log.warning("model %s: serving fp32 instead of %s: %s", name, precision, e)
        return None, None

    def fp32(points, agent_pos, noise):
        with torch.inference_mode():
            return folded.predict_action(torch.from_numpy(points), torch.from_numpy(agent_pos),
                                         noise=torch.from_numpy(noise)).numpy()

    gate = check(fp32, lowp.run, folded, obs, tolerance)
    if not gate.passed:
        log.warning("model %s: serving fp32 instead of %s: %s", name, precision, gate.line())
        return None, gate
    log.info("model %s: serving %s: %s", name, precision, gate.line())
    return lowp, gate
