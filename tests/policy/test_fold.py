import pytest
import torch
from torch import nn

from flowpolicy.policy.config import make_config
from flowpolicy.policy.fold import FoldedConv1d, FoldedConvTranspose1d, count_weights, fold_policy
from flowpolicy.policy.policy import Policy


@pytest.mark.parametrize("length", [1, 2, 3, 4, 7])
@pytest.mark.parametrize("kernel, stride, padding", [(5, 1, 2), (3, 2, 1), (1, 1, 0), (3, 1, 1)])
def test_folded_conv_equals_conv(length, kernel, stride, padding):
    torch.manual_seed(0)
    conv = nn.Conv1d(6, 5, kernel, stride, padding)
    x = torch.randn(3, 6, length)
    assert torch.allclose(FoldedConv1d(conv, length)(x), conv(x), atol=1e-6)


@pytest.mark.parametrize("length", [1, 2, 3])
def test_folded_transposed_conv_equals_conv(length):
    torch.manual_seed(0)
    conv = nn.ConvTranspose1d(6, 5, 4, 2, 1)
    x = torch.randn(3, 6, length)
    assert torch.allclose(FoldedConvTranspose1d(conv, length)(x), conv(x), atol=1e-6)


@pytest.mark.parametrize("horizon, n_action", [(4, 4), (8, 4), (16, 8)])
@pytest.mark.parametrize("method", ["flowpolicy", "ddim"])
def test_folded_policy_equals_plain_policy(horizon, n_action, method):
    torch.manual_seed(0)
    cfg = make_config("cpu-small", n_points=32, state_dim=9, action_dim=4, method=method,
                      horizon=horizon, n_action_steps=n_action)
    plain = Policy(cfg).eval()
    folded = fold_policy(plain)
    obs = torch.randn(5, 2, 32, 3), torch.randn(5, 2, 9)
    noise = torch.randn(5, horizon, 4)
    with torch.inference_mode():
        diff = (plain.predict_action(*obs, noise=noise) - folded.predict_action(*obs, noise=noise)).abs().max()
    assert diff < 1e-5
    assert plain.unet.down_modules[0][0].blocks[0][0].weight.requires_grad is True  # the original is untouched


def test_paper_network_keeps_only_live_weights():
    plain = Policy(make_config("paper", n_points=16, state_dim=9, action_dim=4)).eval()
    folded = fold_policy(plain)
    assert count_weights(plain.unet) == pytest.approx(243.8e6, rel=1e-3)
    assert count_weights(folded.unet) < 0.32 * count_weights(plain.unet)
    with pytest.raises(RuntimeError, match="built for length"):
        folded.unet(torch.zeros(1, 8, 4), torch.zeros(1), torch.zeros(1, 256))
