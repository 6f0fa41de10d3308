"""Every inference backend serves the same actions as the eager network; bad choices are refused."""
import numpy as np
import pytest

from flowpolicy.policy.fold import FoldedConv1d
from flowpolicy.server.models import Payload, ServedModel


def _payloads(spec, n):
    rng = np.random.default_rng(0)
    return [Payload(rng.uniform(-1, 1, (spec.n_obs_steps, spec.n_points, 3)).astype(np.float32),
                    rng.uniform(0, 1, (spec.n_obs_steps, spec.state_dim)).astype(np.float32), noise_seed=i)
            for i in range(n)]


def test_backends_agree(tiny_checkpoint):
    eager = ServedModel.load(tiny_checkpoint, name="e", device="cpu", max_batch_size=4, backend="eager")
    folded = ServedModel.load(tiny_checkpoint, name="f", device="cpu", max_batch_size=4, backend="folded")
    onnx = ServedModel.load(tiny_checkpoint, name="o", device="cpu", max_batch_size=4, backend="onnx")
    assert any(isinstance(m, FoldedConv1d) for m in folded.policy.modules())
    assert not any(isinstance(m, FoldedConv1d) for m in eager.policy.modules())
    assert onnx.onnx is not None and onnx.policy is None  # one copy of the weights: the session's
    assert (eager.backend, folded.backend, onnx.backend) == ("eager", "folded", "onnx")
    for n in (1, 3):  # batch sizes other than the export's: the batch axis is dynamic
        payloads = _payloads(eager.spec, n)
        for a, b, c in zip(eager.run_batch(payloads), folded.run_batch(payloads), onnx.run_batch(payloads)):
            assert a.shape == c.shape == (eager.spec.executed_steps, eager.spec.action_dim)
            np.testing.assert_allclose(a, b, atol=1e-5)
            np.testing.assert_allclose(a, c, atol=1e-5)


def test_auto_serves_onnx_on_cpu(tiny_checkpoint):
    model = ServedModel.load(tiny_checkpoint, name="a", device="cpu", max_batch_size=2)  # the default
    assert model.backend == "onnx"


def test_auto_falls_back_to_folded_when_the_export_fails(tiny_checkpoint, monkeypatch, caplog):
    from flowpolicy.policy import onnx_backend

    def broken(policy):
        raise onnx_backend.OnnxExportError("ONNX export failed: simulated")
    monkeypatch.setattr(onnx_backend, "export_onnx", broken)
    model = ServedModel.load(tiny_checkpoint, name="a", device="cpu", max_batch_size=2)
    assert model.backend == "folded" and model.onnx is None
    assert "simulated" in caplog.text
    with pytest.raises(ValueError, match="backend onnx: ONNX export failed: simulated"):
        ServedModel.load(tiny_checkpoint, name="o", device="cpu", max_batch_size=2, backend="onnx")


def test_unknown_backend_is_refused(tiny_checkpoint):
    with pytest.raises(ValueError, match="unknown backend"):
        ServedModel.load(tiny_checkpoint, name="x", device="cpu", max_batch_size=1, backend="tensorrt")
