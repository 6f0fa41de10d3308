"""Low-precision CPU inference of a (folded) policy in OpenVINO: bf16, and int8 weights.

The same in-memory ONNX graph that the onnx backend runs (onnx_backend.export_onnx) is converted to an
OpenVINO model and compiled for the CPU:

    bf16   weights and activations in bfloat16 (AMX / AVX512-BF16 where the CPU has them, emulated
           otherwise): half the bytes per call of fp32.
    int8   the weights of every matrix multiply compressed to int8 (per output channel, with a zero point;
           NNCF's weight compression) and decompressed inside the kernel: a quarter of the bytes.
           Activations are fp32 at batch 1, where a call is bound by reading the weights, and bf16 at
           larger batches, where it is bound by arithmetic.

OpenVINO's CPU kernels are much faster on static shapes than on a dynamic batch axis (docs/serving.md,
"Low precision"), so each policy holds one compiled model per static batch size it is asked for
(`static_batches`, e.g. 1 and the server's largest batch) and a dynamic one for every other size.
A low-precision policy is not exact: precision_gate.check decides whether it is served. Nothing is
written to disk.

    lowp = OpenVinoPolicy.build(fold_policy(policy), "int8", threads=2, static_batches=(1, 32))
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
    try:
        with contextlib.redirect_stdout(io.StringIO()):  # nor is its progress bar, which has no switch
            return nncf.compress_weights(model, mode=nncf.CompressWeightsMode.INT8_ASYM)
    except Exception as e:  # any failure means: serve fp32 instead, said in one line
        raise LowPrecisionError(f"NNCF could not compress the weights: {type(e).__name__}: {_first_line(e)}") from None


def _first_line(e: Exception) -> str:
    """OpenVINO's and NNCF's messages span pages; the first line says what failed."""
    return (str(e).strip().splitlines() or [""])[0]


def _activations(precision: str, batch: int | None) -> str:
    """int8 keeps fp32 activations at batch 1 (weight-bound), bf16 elsewhere (arithmetic-bound)."""
    return "f32" if precision == "int8" and batch == 1 else "bf16"


class OpenVinoPolicy:
    def __init__(self, requests: dict[int | None, object], precision: str, executed_steps: int, action_dim: int):
        """requests: batch size -> infer request of the model compiled for it; None -> the dynamic one."""
        self.requests = requests
        self.precision = precision
        self.executed_steps = executed_steps
        self.action_dim = action_dim
        self._lock = threading.Lock()  # an infer request runs one call at a time

    @classmethod
    def build(cls, policy: Policy, precision: str, threads: int | None = None,
              static_batches: tuple[int, ...] = (1,)) -> "OpenVinoPolicy":
        if precision not in PRECISIONS:
            raise ValueError(f"unknown precision {precision!r}; choose one of {', '.join(PRECISIONS)}")
        ov = _openvino()
        if next(policy.parameters()).device.type != "cpu":
            raise LowPrecisionError(f"the {precision} backend runs on the CPU")
        try:
            dynamic = ov.convert_model(io.BytesIO(export_onnx(policy)))
        except OnnxExportError as e:
            raise LowPrecisionError(str(e)) from None
        except Exception as e:  # an operator OpenVINO cannot convert
            raise LowPrecisionError(f"OpenVINO could not read the exported model: {_first_line(e)}") from None
        config = {"INFERENCE_NUM_THREADS": threads or torch.get_num_threads(), "PERFORMANCE_HINT": "LATENCY"}
        core = ov.Core()
        requests = {}
        for batch in (*sorted(set(static_batches)), None):
            model = dynamic if batch is None else _with_batch(ov, dynamic.clone(), batch)
            if precision == "int8":  # after the reshape: compressing first and reshaping after loses it
                model = _compress_int8(model)
            try:
                compiled = core.compile_model(model, "CPU", {**config, "INFERENCE_PRECISION_HINT": _activations(precision, batch)})
            except RuntimeError as e:
                raise LowPrecisionError(f"OpenVINO could not compile the {precision} model: {_first_line(e)}") from None
            requests[batch] = compiled.create_infer_request()
        return cls(requests, precision, policy.spec.executed_steps, policy.spec.action_dim)

    def run(self, points: np.ndarray, agent_pos: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """(B, To, N, 3), (B, To, Ds), (B, H, Da) float32 -> (B, executed_steps, Da) float32 (a new array)."""
        request = self.requests.get(points.shape[0], self.requests[None])
        with self._lock:
            out = request.infer(dict(zip(INPUTS, (points, agent_pos, noise))), share_inputs=True)
            return np.array(out[0], dtype=np.float32)

    def predict_action(self, points: torch.Tensor, agent_pos: torch.Tensor, *, noise: torch.Tensor) -> torch.Tensor:
        """Policy.predict_action's signature (CPU tensors in and out), for side-by-side use."""
        return torch.from_numpy(self.run(points.numpy(), agent_pos.numpy(), noise.numpy()))


def _with_batch(ov, model, batch: int):
    """The model with its batch axis fixed to `batch` (every input's first dimension)."""
    model.reshape({inp.get_any_name(): ov.PartialShape([batch, *inp.get_partial_shape()[1:]]) for inp in model.inputs})
    return model
