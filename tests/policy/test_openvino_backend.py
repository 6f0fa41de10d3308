"""The OpenVINO bf16 / int8 backends: close to fp32 at every batch size, refused cleanly where they cannot run."""
import sys

import numpy as np
import pytest
import torch

from flowpolicy.policy.fold import fold_policy
from flowpolicy.policy.openvino_backend import LowPrecisionError, OpenVinoPolicy
from tests.helpers import make_tiny_policy

REAL_OPENVINO = pytest.importorskip("openvino")
pytest.importorskip("nncf")


@pytest.fixture(scope="module")
def folded():
    return fold_policy(make_tiny_policy())


def _inputs(policy, batch, seed=0):
    s = policy.spec
    rng = np.random.default_rng(seed)
    return (rng.uniform(-1, 1, (batch, s.n_obs_steps, s.n_points, 3)).astype(np.float32),
            rng.uniform(0, 1, (batch, s.n_obs_steps, s.state_dim)).astype(np.float32),
            rng.standard_normal((batch, s.horizon, s.action_dim)).astype(np.float32))


@pytest.mark.parametrize("precision", ["bf16", "int8"])
def test_low_precision_actions_stay_close_to_fp32(folded, precision):
    lowp = OpenVinoPolicy.build(folded, precision, threads=1, static_batches=(1, 4))
    assert lowp.precision == precision
    for batch in (1, 3, 4):  # static batch 1 (int8: fp32 activations), the dynamic model, static batch 4
        points, agent_pos, noise = _inputs(folded, batch, seed=batch)
        with torch.inference_mode():
            ref = folded.predict_action(torch.from_numpy(points), torch.from_numpy(agent_pos),
                                        noise=torch.from_numpy(noise)).numpy()
        got = lowp.run(points, agent_pos, noise)
        assert got.shape == ref.shape and got.dtype == np.float32
        diff = np.abs(got - ref).max()
        assert 0 < diff < 0.05  # not exact (it is low precision), but close
        got[:] = 0  # the result is the caller's own array, not the runtime's buffer
        assert np.abs(lowp.run(points, agent_pos, noise) - ref).max() == diff


def test_static_batches_get_their_own_compiled_model(folded):
    lowp = OpenVinoPolicy.build(folded, "int8", threads=1, static_batches=(1, 4))
    assert set(lowp.requests) == {1, 4, None}
    shapes = {b: [tuple(t.get_partial_shape().to_shape()) if t.get_partial_shape().is_static else None
                  for t in r.model_inputs] for b, r in lowp.requests.items()}
    assert shapes[1][0][0] == 1 and shapes[4][0][0] == 4 and shapes[None] == [None, None, None]


def test_unknown_precision_and_missing_runtime_are_one_line(folded, monkeypatch):
    with pytest.raises(ValueError, match="unknown precision 'fp8'"):
        OpenVinoPolicy.build(folded, "fp8")

    monkeypatch.setitem(sys.modules, "openvino", None)  # `import openvino` raises ImportError
    with pytest.raises(LowPrecisionError, match=r"need OpenVINO: pip install 'flowpolicy-serving\[lowp\]'"):
        OpenVinoPolicy.build(folded, "bf16")
    monkeypatch.setitem(sys.modules, "openvino", REAL_OPENVINO)
    monkeypatch.setitem(sys.modules, "nncf", None)
    with pytest.raises(LowPrecisionError, match="the int8 backend needs NNCF"):
        OpenVinoPolicy.build(folded, "int8")


def test_a_compression_failure_is_one_line(folded, monkeypatch):
    import nncf

    def broken(model, **kwargs):
        raise nncf.InternalError("weights of an unexpected layout\n  (internal details)")
    monkeypatch.setattr(nncf, "compress_weights", broken)
    with pytest.raises(LowPrecisionError) as e:
        OpenVinoPolicy.build(folded, "int8")
    assert str(e.value) == "NNCF could not compress the weights: InternalError: weights of an unexpected layout"
