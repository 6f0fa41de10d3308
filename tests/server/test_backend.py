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
    assert onnx.runtime is not None and onnx.policy is None  # one copy of the weights: the session's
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
    caplog.set_level("WARNING", logger="flowpolicy.policy.backends")  # the handler's level too, whatever set it
    model = ServedModel.load(tiny_checkpoint, name="a", device="cpu", max_batch_size=2)
    assert model.backend == "folded" and model.runtime is None
    assert "simulated" in caplog.text
    with pytest.raises(ValueError, match="backend onnx: ONNX export failed: simulated"):
        ServedModel.load(tiny_checkpoint, name="o", device="cpu", max_batch_size=2, backend="onnx")


def test_unknown_backend_is_refused(tiny_checkpoint):
    with pytest.raises(ValueError, match="unknown backend"):
        ServedModel.load(tiny_checkpoint, name="x", device="cpu", max_batch_size=1, backend="tensorrt")


@pytest.mark.parametrize("precision", ["bf16", "int8"])
def test_low_precision_is_served_once_it_passes_the_gate(tiny_checkpoint, precision, caplog):
    pytest.importorskip("openvino")
    caplog.set_level("INFO", logger="flowpolicy.policy.backends")
    onnx = ServedModel.load(tiny_checkpoint, name="o", device="cpu", max_batch_size=4, backend="onnx")
    lowp = ServedModel.load(tiny_checkpoint, name="l", device="cpu", max_batch_size=4, backend=precision)
    assert (lowp.backend, lowp.precision, lowp.description.precision) == (precision, precision, precision)
    assert onnx.description.precision == "fp32" and lowp.policy is None  # the runtime holds the only weights
    assert lowp.gate.passed and 0 < lowp.gate.max_diff <= lowp.gate.tolerance
    assert f"model l: serving {precision}: max action difference from fp32" in caplog.text
    payloads = _payloads(onnx.spec, 3)
    for a, b in zip(onnx.run_batch(payloads), lowp.run_batch(payloads)):
        assert np.abs(a - b).max() < 0.05


def test_low_precision_that_fails_the_gate_falls_back_to_fp32(tiny_checkpoint, caplog):
    pytest.importorskip("openvino")
    caplog.set_level("WARNING", logger="flowpolicy.policy.backends")
    model = ServedModel.load(tiny_checkpoint, name="m", device="cpu", max_batch_size=2, backend="int8",
                             gate_tolerance=1e-9)
    assert (model.backend, model.precision, model.description.precision) == ("onnx", "fp32", "fp32")
    assert not model.gate.passed
    lines = [r.getMessage() for r in caplog.records if "instead of int8" in r.getMessage()]
    assert len(lines) == 1 and "over tolerance 1e-09 on 32 synthetic observations" in lines[0]


def test_low_precision_that_cannot_be_built_falls_back_to_fp32(tiny_checkpoint, monkeypatch, caplog):
    from flowpolicy.policy import backends
    from flowpolicy.policy.openvino_backend import LowPrecisionError

    def unavailable(policy, precision, **options):
        raise LowPrecisionError("OpenVINO could not compile the bf16 model: simulated")
    monkeypatch.setattr(backends.OpenVinoPolicy, "build", unavailable)
    caplog.set_level("WARNING", logger="flowpolicy.policy.backends")
    model = ServedModel.load(tiny_checkpoint, name="m", device="cpu", max_batch_size=2, backend="bf16")
    assert (model.backend, model.precision, model.gate) == ("onnx", "fp32", None)
    assert "model m: serving fp32 instead of bf16: OpenVINO could not compile the bf16 model: simulated" in caplog.text


def test_low_precision_refuses_a_gpu_and_bad_gate_data(tiny_checkpoint, tiny_policy, tmp_path):
    from flowpolicy.policy.backends import build_backend
    with pytest.raises(ValueError, match="backend int8 runs on the CPU only, not on cuda"):
        build_backend(tiny_policy, "int8", "cuda")  # refused before anything is moved to the device
    pytest.importorskip("openvino")
    with pytest.raises(ValueError, match="gate data: .*no such dataset"):
        ServedModel.load(tiny_checkpoint, name="m", device="cpu", max_batch_size=2, backend="int8",
                         gate_data=str(tmp_path / "none.zarr"))
