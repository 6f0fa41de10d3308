"""ONNX Runtime inference of a (folded) policy: the fastest CPU backend measured for the served network.

`OnnxPolicy.build(policy)` exports the whole inference path, normalization, encoder, the one-step (or
DDIM) sampler and the executed slice, to an in-memory ONNX graph with a dynamic batch axis, opens an
ONNX Runtime session on it and checks it against the torch policy on random batches of 1 and 3.
Nothing is written to disk, so there is no cache to keep valid: the export takes a few seconds for the
paper-size net (less than the checkpoint load) and runs once at start-up.

    onnx = OnnxPolicy.build(fold_policy(policy), threads=1)
    actions = onnx.run(points, agent_pos, noise)   # (B, To, N, 3), (B, To, Ds), (B, H, Da) float32 numpy
                                                  # -> (B, executed_steps, Da) float32
"""
from __future__ import annotations

import io
import warnings

import numpy as np
import torch
from torch import nn

from .policy import Policy

INPUTS = ("points", "agent_pos", "noise")
OPSET = 17


class OnnxExportError(RuntimeError):
    """The policy could not be exported or its ONNX graph disagrees with the torch policy."""


class _PredictAction(nn.Module):
    """predict_action with the noise passed in: a pure function of its three inputs, as ONNX needs."""

    def __init__(self, policy: Policy):
        super().__init__()
        self.policy = policy

    def forward(self, points: torch.Tensor, agent_pos: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        return self.policy.predict_action(points, agent_pos, noise=noise)


def _example(policy: Policy, batch: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    s = policy.spec
    g = torch.Generator().manual_seed(seed)
    p = next(policy.parameters())
    return (torch.rand(batch, s.n_obs_steps, s.n_points, 3, generator=g).to(p.device) * 2 - 1,
            torch.rand(batch, s.n_obs_steps, s.state_dim, generator=g).to(p.device),
            torch.randn(batch, s.horizon, s.action_dim, generator=g).to(p.device))


def export_onnx(policy: Policy) -> bytes:
    """The policy's inference path as a serialized ONNX model (batch axis dynamic)."""
    module = _PredictAction(policy.eval()).eval()
    buf = io.BytesIO()
    try:
        with warnings.catch_warnings(), torch.inference_mode():
            # The tracer warns about shape checks it records as constants: they are, at a fixed horizon.
            warnings.simplefilter("ignore")
            torch.onnx.export(module, _example(policy, 2), buf, dynamo=False, opset_version=OPSET,
                              input_names=list(INPUTS), output_names=["actions"],
                              dynamic_axes={name: {0: "batch"} for name in (*INPUTS, "actions")})
    except Exception as e:  # exporter errors are long and internal; one line for the log / CLI
        raise OnnxExportError(f"ONNX export failed: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}") from e
    return buf.getvalue()


def open_session(model: bytes, threads: int | None = None):
    """An ONNX Runtime CPU session on a serialized model, with `threads` intra-op threads (default: torch's)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads or torch.get_num_threads()
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Idle pool threads would spin waiting for work; on a shared host that steals the cores other
    # processes (and the batcher's own thread) need, the way spinning OpenMP threads do.
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    opts.log_severity_level = 3
    return ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])


class OnnxPolicy:
    def __init__(self, session, executed_steps: int, action_dim: int):
        self.session = session
        self.executed_steps = executed_steps
        self.action_dim = action_dim

    @classmethod
    def build(cls, policy: Policy, threads: int | None = None, check: bool = True, atol: float = 1e-4) -> "OnnxPolicy":
        """Export `policy` (CPU) and open a session with `threads` intra-op threads (default: torch's)."""
        try:
            import onnxruntime  # noqa: F401 (open_session's; checked here for one clear line)
        except ImportError as e:
            raise OnnxExportError("the onnx backend needs the onnxruntime package (pip install onnxruntime)") from e
        if next(policy.parameters()).device.type != "cpu":
            raise OnnxExportError("the onnx backend runs on the CPU; use the folded backend on a GPU")
        out = cls(open_session(export_onnx(policy), threads), policy.spec.executed_steps, policy.spec.action_dim)
        if check:
            out._check(policy, atol)
        return out

    def run(self, points: np.ndarray, agent_pos: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """(B, To, N, 3), (B, To, Ds), (B, H, Da) float32 -> (B, executed_steps, Da) float32."""
        return self.session.run(None, {"points": points, "agent_pos": agent_pos, "noise": noise})[0]

    def predict_action(self, points: torch.Tensor, agent_pos: torch.Tensor, *, noise: torch.Tensor) -> torch.Tensor:
        """Policy.predict_action's signature over the session (CPU tensors in and out), for side-by-side use."""
        return torch.from_numpy(self.run(points.numpy(), agent_pos.numpy(), noise.numpy()))

    def _check(self, policy: Policy, atol: float) -> None:
        for batch in (1, 3):  # two sizes: the batch axis must really be dynamic
            inputs = _example(policy, batch, seed=batch)
            with torch.inference_mode():
                ref = policy.predict_action(inputs[0], inputs[1], noise=inputs[2]).numpy()
            got = self.run(*(x.numpy() for x in inputs))
            diff = float(np.abs(got - ref).max()) if got.shape == ref.shape else float("inf")
            if not diff <= atol:
                raise OnnxExportError(f"ONNX graph disagrees with the torch policy at batch {batch} "
                                      f"(max difference {diff:.2e} > {atol:.0e})")
