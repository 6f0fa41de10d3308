import numpy as np
import pytest
import torch

from flowpolicy.policy.ema import EMA, ema_decay
from flowpolicy.policy.history import ObservationHistory
from flowpolicy.policy.normalizer import RangeNormalizer

pytestmark = pytest.mark.unit


def test_normalizer_maps_to_unit_range_and_back():
    data = torch.stack([torch.linspace(-3, 5, 100), torch.linspace(0, 0.1, 100), torch.full((100,), 7.0)], dim=1)
    n = RangeNormalizer(3).fit(data)
    x = n.normalize(data)
    assert torch.allclose(x[:, :2].amin(0), torch.tensor([-1.0, -1.0])) and torch.allclose(x[:, :2].amax(0), torch.ones(2))
    assert torch.all(x[:, 2] == 0)  # constant channel -> 0, no division by zero
    assert torch.allclose(n.unnormalize(x), data, atol=1e-5)


def test_ema_decay_schedule():
    assert ema_decay(0) == 0.0 and ema_decay(1) == 0.0
    assert ema_decay(2) == pytest.approx(1 - 2 ** -0.75)
    assert ema_decay(10**9) == 0.9999


def test_ema_tracks_the_weights():
    model = torch.nn.Linear(2, 2)
    ema = EMA(model)
    with torch.no_grad():
        model.weight.fill_(1.0)
    ema.update(model)  # decay 0: copy
    assert torch.all(ema.model.weight == 1.0)
    with torch.no_grad():
        model.weight.fill_(3.0)
    ema.update(model)  # decay 0 again (second update)
    ema.update(model)
    assert torch.all(ema.model.weight == 3.0)


def test_history_pads_with_first_frame_then_slides():
    h = ObservationHistory(2)
    with pytest.raises(RuntimeError):
        h.stacked()
    p = [np.full((4, 3), i, np.float32) for i in range(3)]
    s = [np.full(2, i, np.float32) for i in range(3)]
    h.push(p[0], s[0])
    pts, st = h.stacked()
    assert pts.shape == (2, 4, 3) and np.all(pts[:, 0, 0] == [0, 0]) and np.all(st[:, 0] == [0, 0])
    h.push(p[1], s[1]); h.push(p[2], s[2])
    assert np.all(h.stacked()[0][:, 0, 0] == [1, 2])
    h.reset(); h.push(p[2], s[2])
    assert np.all(h.stacked()[1][:, 0] == [2, 2])
