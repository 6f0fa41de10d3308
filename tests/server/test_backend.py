"""The folded inference backend serves the same actions as the eager network."""
import numpy as np
import pytest

from flowpolicy.policy.fold import FoldedConv1d
from flowpolicy.server.models import Payload, ServedModel


def test_folded_and_eager_backends_agree(tiny_checkpoint):
    eager = ServedModel.load(tiny_checkpoint, name="e", device="cpu", max_batch_size=4, backend="eager")
    folded = ServedModel.load(tiny_checkpoint, name="f", device="cpu", max_batch_size=4)  # the default
    assert any(isinstance(m, FoldedConv1d) for m in folded.policy.modules())
    assert not any(isinstance(m, FoldedConv1d) for m in eager.policy.modules())
    rng = np.random.default_rng(0)
    s = eager.spec
    payloads = [Payload(rng.uniform(-1, 1, (s.n_obs_steps, s.n_points, 3)).astype(np.float32),
                        rng.uniform(0, 1, (s.n_obs_steps, s.state_dim)).astype(np.float32), noise_seed=i)
                for i in range(3)]
    for a, b in zip(eager.run_batch(payloads), folded.run_batch(payloads)):
        assert a.shape == (s.executed_steps, s.action_dim)
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_unknown_backend_is_refused(tiny_checkpoint):
    with pytest.raises(ValueError, match="unknown backend"):
        ServedModel.load(tiny_checkpoint, name="x", device="cpu", max_batch_size=1, backend="onnx")
