import math

import pytest
import torch

from flowpolicy.policy.config import DDIMConfig
from flowpolicy.policy.ddim import DDIM, cosine_alphas_cumprod

pytestmark = pytest.mark.unit


def test_cosine_schedule_is_decreasing_and_in_range():
    ac = cosine_alphas_cumprod(100)
    assert ac.shape == (100,)
    assert torch.all(ac[1:] < ac[:-1])
    assert 0.99 < ac[0] < 1.0 and 0 < ac[-1] < 1e-3


def test_timesteps_are_the_ten_ddim_steps():
    assert DDIM(DDIMConfig()).timesteps == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]


def test_perfect_sample_predictor_recovers_the_data():
    # A denoiser that always predicts the clean sample x_1 must end exactly on x_1 (alpha_prev = 1 at the end).
    x_1 = torch.rand(3, 4, 2) * 1.8 - 0.9
    ddim = DDIM(DDIMConfig())
    out = ddim.sample(lambda x, t: x_1.clone(), torch.randn(3, 4, 2))
    assert torch.allclose(out, x_1, atol=1e-6)


def test_add_noise_matches_the_forward_process():
    ddim = DDIM(DDIMConfig())
    x_1, noise = torch.randn(2, 4, 3), torch.randn(2, 4, 3)
    t = torch.tensor([0, 99])
    ac = ddim.alphas_cumprod
    expected = torch.stack([math.sqrt(ac[i]) * x_1[j] + math.sqrt(1 - ac[i]) * noise[j] for j, i in enumerate(t)])
    assert torch.allclose(ddim.add_noise(x_1, noise, t), expected.float(), atol=1e-6)
