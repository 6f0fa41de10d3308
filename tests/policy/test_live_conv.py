import pytest
import torch
from torch import nn

from flowpolicy.policy.live_conv import LiveTapConv1d, live_taps

pytestmark = pytest.mark.unit


def test_live_taps():
    assert live_taps(1, 5, 1, 2) == (2, 2, 1)  # only the centre tap at length 1
    assert live_taps(2, 5, 1, 2) == (1, 3, 2)
    assert live_taps(4, 5, 1, 2) == (0, 4, 4)
    assert live_taps(2, 3, 2, 1) == (1, 2, 1)  # the downsampling conv from length 2


@pytest.mark.parametrize("length", [1, 2, 4, 7])
@pytest.mark.parametrize("kernel,stride,padding,bias", [(5, 1, 2, True), (3, 2, 1, True), (1, 1, 0, True), (5, 1, 2, False)])
def test_training_forward_and_backward_equal_the_stock_convolution(length, kernel, stride, padding, bias):
    torch.manual_seed(0)
    live = LiveTapConv1d(6, 10, kernel, stride, padding, bias=bias).train()
    stock = nn.Conv1d(6, 10, kernel, stride, padding, bias=bias)
    stock.load_state_dict(live.state_dict())
    x = torch.randn(3, 6, length, requires_grad=True)
    out, ref = live(x), stock(x)
    assert out.shape == ref.shape and torch.allclose(out, ref, atol=1e-5)
    g = torch.randn_like(ref)
    grads = torch.autograd.grad(out, [x, *live.parameters()], g)
    ref_grads = torch.autograd.grad(ref, [x, *stock.parameters()], g)
    for a, b in zip(grads, ref_grads):
        assert torch.allclose(a, b, atol=1e-5)


def test_outside_training_it_is_the_stock_convolution():
    torch.manual_seed(0)
    conv = LiveTapConv1d(4, 4, 5, padding=2).eval()
    x = torch.randn(2, 4, 3)
    assert torch.equal(conv(x), nn.functional.conv1d(x, conv.weight, conv.bias, padding=2))
    conv.train()
    conv.live = False
    assert torch.equal(conv(x), nn.functional.conv1d(x, conv.weight, conv.bias, padding=2))
    assert set(conv.state_dict()) == {"weight", "bias"}   # checkpoints are those of nn.Conv1d
