"""The ONNX Runtime backend: the exported graph equals the torch policy, for both heads and any batch."""
import sys

import pytest
import torch

from flowpolicy.policy.config import make_config
from flowpolicy.policy.fold import fold_policy
from flowpolicy.policy.onnx_backend import OnnxExportError, OnnxPolicy, _example
from flowpolicy.policy.policy import Policy


def _policy(method: str, prediction: str = "velocity", pooling: str = "max", encoding: str = "xyz",
            hand_xyz: tuple = ()) -> Policy:
    torch.manual_seed(0)
    return Policy(make_config("tiny", n_points=64, state_dim=5, action_dim=3, method=method,
                              prediction=prediction, point_pooling=pooling, point_encoding=encoding,
                              hand_xyz=hand_xyz)).eval()


@pytest.mark.parametrize("method, prediction, pooling, encoding, hand_xyz", [
    ("flowpolicy", "velocity", "max", "xyz", ()), ("flowpolicy", "sample", "max", "xyz", ()),
    ("ddim", "velocity", "max", "xyz", ()),
    ("flowpolicy", "velocity", "max+mean", "xyz", ()), ("flowpolicy", "velocity", "max", "fourier", ()),
    ("flowpolicy", "velocity", "max", "fourier", (2, 3, 4))])
def test_onnx_equals_torch(method, prediction, pooling, encoding, hand_xyz):
    policy = fold_policy(_policy(method, prediction, pooling, encoding, hand_xyz))
    onnx = OnnxPolicy.build(policy, threads=1)  # build() itself checks batches 1 and 3
    inputs = _example(policy, 5, seed=7)
    with torch.inference_mode():
        ref = policy.predict_action(inputs[0], inputs[1], noise=inputs[2]).numpy()
    got = onnx.run(*(x.numpy() for x in inputs))
    assert got.shape == (5, policy.spec.executed_steps, 3)
    assert abs(got - ref).max() < 1e-5


def test_a_graph_that_disagrees_is_refused():
    policy = _policy("flowpolicy")
    onnx = OnnxPolicy.build(policy, threads=1)
    with torch.no_grad():
        policy.unet.final_conv[-1].bias.add_(1.0)  # the torch policy changes after the export
    with pytest.raises(OnnxExportError, match="disagrees with the torch policy at batch 1"):
        onnx._check(policy, atol=1e-4)


def test_missing_onnxruntime_is_one_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails as if not installed
    with pytest.raises(OnnxExportError, match="pip install onnxruntime"):
        OnnxPolicy.build(_policy("flowpolicy"))
