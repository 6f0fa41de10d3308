"""Analytic checks of the flow sampler and the consistency flow matching loss."""
import dataclasses

import pytest
import torch

from flowpolicy.policy.config import ConsistencyConfig, make_config
from flowpolicy.policy.flow import consistency_fm_loss, euler_sample
from flowpolicy.policy.policy import Policy

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("steps", [1, 2, 7])
def test_constant_velocity_field_is_integrated_exactly(steps):
    v = torch.tensor([0.5, -2.0, 1.0])
    x_0 = torch.randn(5, 4, 3)
    calls = []

    def field(x, t):
        calls.append(t)
        return v.expand_as(x)

    x_1 = euler_sample(field, x_0, steps, eps=1e-2)
    assert torch.allclose(x_1, x_0 + v, atol=1e-6)
    assert len(calls) == steps  # NFE = steps
    assert torch.allclose(calls[0], torch.full((5,), 1e-2))


def test_one_step_policy_makes_exactly_one_network_evaluation():
    policy = Policy(make_config("tiny", n_points=16, state_dim=9, action_dim=4)).eval()
    calls = []
    policy.unet.register_forward_hook(lambda *_: calls.append(1))
    policy.predict_action(torch.randn(2, 2, 16, 3), torch.randn(2, 2, 9))
    assert len(calls) == 1
    ddim = Policy(make_config("tiny", n_points=16, state_dim=9, action_dim=4, method="ddim")).eval()
    calls.clear()
    ddim.unet.register_forward_hook(lambda *_: calls.append(1))
    ddim.predict_action(torch.randn(2, 2, 16, 3), torch.randn(2, 2, 9))
    assert len(calls) == 10


def _straight_line_field(x_1):
    """The exact velocity of the straight path from the x_0 that produced x_t: x_1 - x_0."""
    def field(x_t, t):
        t3 = t.view(-1, 1, 1)
        x_0 = (x_t - t3 * x_1) / (1 - t3).clamp_min(1e-12)
        return x_1 - x_0
    return field


@pytest.mark.parametrize("pair_limit", ["end", "segment"])
@pytest.mark.parametrize("segments", [1, 2, 4])
def test_true_velocity_gives_zero_consistency_loss(segments, pair_limit):
    torch.manual_seed(0)
    x_1 = torch.randn(64, 4, 3)
    cfg = ConsistencyConfig(num_segments=segments, pair_limit=pair_limit, delta_t=0.25)
    field = _straight_line_field(x_1)
    terms = consistency_fm_loss(field, field, x_1, cfg, torch.Generator().manual_seed(1))
    assert terms.loss.item() < 1e-9
    wrong = lambda x, t: field(x, t) + 0.1 * torch.randn_like(x)  # noqa: E731
    assert consistency_fm_loss(wrong, wrong, x_1, cfg, torch.Generator().manual_seed(1)).loss.item() > 1e-5


def test_paired_live_branch_equals_two_separate_calls():
    torch.manual_seed(0)
    policy = Policy(make_config("tiny", n_points=16, state_dim=9, action_dim=4))
    obs = (torch.randn(6, 4, 16, 3), torch.randn(6, 4, 9), torch.randn(6, 4, 4))
    paired = policy.compute_loss(*obs, generator=torch.Generator().manual_seed(3)).loss
    cond = policy.encode(obs[0][:, :2], obs[1][:, :2])
    field = lambda x, t: policy.velocity(x, t, cond)  # noqa: E731
    x_1 = policy.action_normalizer.normalize(obs[2])
    separate = consistency_fm_loss(field, field, x_1, policy.config.consistency, torch.Generator().manual_seed(3)).loss
    assert torch.allclose(paired, separate, rtol=1e-4, atol=1e-9)


@pytest.mark.parametrize("target", ["stopgrad", "ema"])
def test_other_targets_train(target):
    cfg = make_config("tiny", n_points=16, state_dim=9, action_dim=4, target=target)
    policy = Policy(cfg)
    ema = Policy(cfg)
    terms = policy.compute_loss(torch.randn(4, 4, 16, 3), torch.randn(4, 4, 9), torch.randn(4, 4, 4), ema_policy=ema)
    terms.loss.backward()
    assert all(p.grad is not None for p in policy.unet.parameters())
    assert all(p.grad is None for p in ema.parameters())


def _pair_times(cfg, n=512):
    """-> (t, r) (n,) of one loss evaluation, as the two branches were called."""
    times = []
    field = lambda x, t: (times.append(t), torch.zeros_like(x))[1]  # noqa: E731
    consistency_fm_loss(field, field, torch.randn(n, 4, 2), cfg, torch.Generator().manual_seed(0))
    return times


@pytest.mark.parametrize("pair_limit", ["end", "segment"])
def test_pair_limit_keeps_pairs_inside_their_segment_or_the_flow(pair_limit):
    t, r = _pair_times(ConsistencyConfig(delta_t=0.25, pair_limit=pair_limit))
    s = torch.where(t <= 0.5, 0.5, 1.0)
    assert torch.all(r <= 1) and torch.allclose(r[t > 0.75], torch.ones(()))
    crossing = (t > 0.25) & (t <= 0.5)  # first-segment pairs that t + delta_t carries past its end
    assert crossing.sum() > 50
    if pair_limit == "segment":   # there f_r = x_r + (s - r) v_r is the segment's end point x_s itself
        assert torch.all(r <= s) and torch.allclose(r[crossing], torch.full((), 0.5))
    else:
        assert torch.allclose(r, (t + 0.25).clamp(max=1)) and torch.all(r[crossing] > 0.5)


def test_boundary_uses_segment_end_as_target():
    # With r clamped to 1 (t close to 1) and boundary 1, f_r = x_s = x_1: the loss pulls f_t onto the data.
    x_1 = torch.randn(8, 4, 2)
    cfg = dataclasses.replace(ConsistencyConfig(), eps=0.999, delta_t=0.5)  # t in [0.999, 1), r = 1
    zero = lambda x, t: torch.zeros_like(x)  # noqa: E731
    terms = consistency_fm_loss(zero, zero, x_1, cfg, torch.Generator().manual_seed(0))
    assert terms.loss.item() > 0  # f_t = x_t != x_1 although both velocities agree


def test_sample_prediction_derives_the_straight_path_velocity_from_the_predicted_chunk():
    policy = Policy(make_config("tiny", n_points=16, state_dim=9, action_dim=4, prediction="sample")).eval()
    x = torch.randn(3, 4, 4)
    cond = policy.encode(torch.randn(3, 2, 16, 3), torch.randn(3, 2, 9)).detach()
    t = torch.tensor([0.01, 0.5, 0.9])
    x_1_hat = policy.unet(x, t * 99.0, cond)
    v = policy.velocity(x, t, cond)
    assert torch.allclose(v, (x_1_hat - x) / (1 - t).view(-1, 1, 1), atol=1e-5)
    # Where the loss anchors to the data (s = 1), the segment end point is the predicted chunk itself.
    assert torch.allclose(x + (1 - t).view(-1, 1, 1) * v, x_1_hat, atol=1e-5)
    # r = 1 (its velocity is never used by the loss) stays finite.
    assert torch.isfinite(policy.velocity(x, torch.ones(3), cond)).all()
