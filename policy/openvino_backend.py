"""Low-precision CPU inference of a (folded) policy in OpenVINO: bf16, and int8 weights.

The same in-memory ONNX graph that the onnx backend runs (onnx_backend.export_onnx) is converted to an
OpenVINO model and compiled for the CPU:

    bf16   weights and activations in bfloat16 (AMX / AVX512-BF16 where the CPU has them, emulated
           otherwise): half the bytes per call of fp32.
    int8   the weights of every matrix multiply compressed to int8 (per output channel, symmetric; NNCF's
           weight compression), decompressed inside the kernel: a quarter of the bytes. Activations stay
           fp32 for batches up to `INT8_F32_MAX_BATCH`, where a call is bound by reading the weights, and
           are bf16 above it, where it is bound by arithmetic (docs/serving.md, "Low precision").

A low-precision policy is not exact: `precision_gate.check` decides whether its actions are close enough
to fp32 to be served. Nothing is written to disk.

    lowp = OpenVinoPolicy.build(fold_policy(policy), "int8", threads=2)
    actions = lowp.run(points, agent_pos, noise)  # (B, To, N, 3), (B, To, Ds), (B, H, Da) float32 numpy
                                                 # -> (B, executed_steps, Da) float32
"""
from __future__ import annotations

import contextlib
import io
import logging
import threading

import numpy as np
import torch

from .onnx_backend import INPUTS, OnnxExportError, export_onnx
from .policy import Policy

PRECISIONS = ("bf16", "int8")
# Measured crossover on a 2-core AMX CPU (docs/serving.md): fp32 activations win below it, bf16 above.
INT8_F32_MAX_BATCH = 8


class LowPrecisionError(RuntimeError):
    """The low-precision backend is not available here or could not be built; str() is one line."""


def _openvino():
    try:
        import openvino as ov
    except ImportError as e:
        raise LowPrecisionError("the bf16 and int8 backends need OpenVINO: pip install 'flowpolicy-serving[lowp]'") from e
    return ov


def _compress_int8(model):
    try:
        import nncf
    except ImportError as e:
        raise LowPrecisionError("the int8 backend needs NNCF: pip install 'flowpolicy-serving[lowp]'") from e
    logging.getLogger("nncf").setLevel(logging.ERROR)  # its per-layer tables are not one log line
    with contextlib.redirect_stdout(io.StringIO()):  # nor is its progress bar, which has no switch
        return nncf.compress_weights(model, mode=nncf.CompressWeightsMode.INT8_SYM)


class OpenVinoPolicy:
    def __init__(self, stages: list[tuple[int, object]], precision: str, executed_steps: int, action_dim: int):
        """stages: (largest batch, compiled model) pairs in increasing order; the last takes any batch."""
        self.stages = [(max_batch, compiled.create_infer_request()) for max_batch, compiled in stages]
        self.precision = precision
        self.executed_steps = executed_steps
        self.action_dim = action_dim
        self._lock = threading.Lock()  # an infer request runs one call at a time

    @classmethod
    def build(cls, policy: Policy, precision: str, threads: int | None = None) -> "OpenVinoPolicy":
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r}; choose one of {', '.join(PRECISIONS)}")
        ov = _openvino()
        if next(policy.parameters()).device.type != "cpu":
            raise LowPrecisionError(f"the {precision} backend runs on the CPU")
        try:
            model = ov.convert_model(io.BytesIO(export_onnx(policy)))
        except OnnxExportError as e:
            raise LowPrecisionError(str(e)) from None
        config = {"INFERENCE_NUM_THREADS": threads or torch.get_num_threads(), "PERFORMANCE_HINT": "LATENCY"}
        core = ov.Core()
        try:
            if precision == "bf16":
                stages = [(0, core.compile_model(model, "CPU", {**config, "INFERENCE_PRECISION_HINT": "bf16"}))]
            else:
                model = _compress_int8(model)
                stages = [(INT8_F32_MAX_BATCH, core.compile_model(model, "CPU", {**config, "INFERENCE_PRECISION_HINT": "f32"})),
                          (0, core.compile_model(model, "CPU", {**config, "INFERENCE_PRECISION_HINT": "bf16"}))]
        except RuntimeError as e:  # OpenVINO's messages span pages; the first line says what failed
            raise LowPrecisionError(f"OpenVINO could not compile the {precision} model: {str(e).splitlines()[0]}") from None
        return cls(stages, precision, policy.spec.executed_steps, policy.spec.action_dim)

    def _request(self, batch: int):
        for max_batch, request in self.stages:
            if batch <= max_batch or max_batch == 0:
                return request
        return self.stages[-1][1]

    def run(self, points: np.ndarray, agent_pos: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """(B, To, N, 3), (B, To, Ds), (B, H, Da) float32 -> (B, executed_steps, Da) float32 (a new array)."""
        request = self._request(points.shape[0])
        with self._lock:
            out = request.infer(dict(zip(INPUTS, (points, agent_pos, noise))), share_inputs=True)
            return np.array(out[0], dtype=np.float32)

    def predict_action(self, points: torch.Tensor, agent_pos: torch.Tensor, *, noise: torch.Tensor) -> torch.Tensor:
        """Policy.predict_action's signature (CPU tensors in and out), for side-by-side use."""
        return torch.from_numpy(self.run(points.numpy(), agent_pos.numpy(), noise.numpy()))
