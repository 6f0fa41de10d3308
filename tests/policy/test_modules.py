import pytest
import torch

from flowpolicy.policy.config import PRESETS, make_config
from flowpolicy.policy.encoder import ObsEncoder, PointEncoder
from flowpolicy.policy.policy import Policy
from flowpolicy.policy.unet import ConditionalUnet1D

pytestmark = pytest.mark.unit


def test_shapes_through_every_module():
    net = PRESETS["tiny"]
    enc = ObsEncoder(net, state_dim=9)
    cond = enc(torch.randn(3, 2, 50, 3), torch.randn(3, 2, 9))
    assert cond.shape == (3, 2 * net.obs_feature_dim)
    unet = ConditionalUnet1D(4, cond.shape[1], net)
    assert unet(torch.randn(3, 4, 4), torch.rand(3) * 99, cond).shape == (3, 4, 4)
    policy = Policy(make_config("tiny", n_points=50, state_dim=9, action_dim=4))
    assert policy.predict_action(torch.randn(3, 2, 50, 3), torch.randn(3, 2, 9)).shape == (3, 3, 4)
    assert policy.predict_action(torch.randn(1, 2, 50, 3), torch.randn(1, 2, 9), num_steps=5).shape == (1, 3, 4)


def test_paper_unet_level_lengths_at_horizon_4():
    with torch.device("meta"):  # shapes only: no 1 GB of weights to initialise or run
        unet = ConditionalUnet1D(4, 256, PRESETS["paper"])
    lengths = []
    hooks = [m.register_forward_hook(lambda _m, _i, out: lengths.append(out.shape[-1]))
             for m in [*[d[1] for d in unet.down_modules], unet.mid_modules[1], *[u[2] for u in unet.up_modules]]]
    with torch.inference_mode():
        unet(*(torch.empty(shape, device="meta") for shape in ((1, 4, 4), (1,), (1, 256))))
    for h in hooks:
        h.remove()
    assert lengths == [4, 2, 1, 1, 2, 4]


def test_point_encoder_is_invariant_to_point_order():
    torch.manual_seed(0)
    enc = PointEncoder((16, 32), 8)
    pts = torch.randn(2, 100, 3)
    perm = torch.randperm(100)
    assert torch.allclose(enc(pts), enc(pts[:, perm]), atol=1e-6)


def test_gradients_reach_every_parameter():
    policy = Policy(make_config("tiny", n_points=32, state_dim=9, action_dim=4))
    terms = policy.compute_loss(torch.randn(4, 4, 32, 3), torch.randn(4, 4, 9), torch.randn(4, 4, 4))
    terms.loss.backward()
    missing = [n for n, p in policy.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert missing == []


@pytest.mark.parametrize("clouds", [3, PointEncoder.ARGMAX_CHUNK + 5])
def test_point_encoder_training_pooling_matches_amax_in_value_and_gradient(clouds):
    # Training runs autograd through the arg-max points only, and evaluation max-with-indices: faster
    # backwards, not a different model. Both give the output and parameter gradients of pooling the whole
    # cloud with amax (random inputs have no ties of positive activations), over more clouds than one
    # arg-max chunk too.
    torch.manual_seed(0)
    enc = PointEncoder((16, 32), 8)
    pts = torch.randn(clouds, 200, 3)
    ref = enc.projection(enc.mlp(pts).amax(dim=-2))
    ref_grads = torch.autograd.grad(ref.square().sum(), list(enc.parameters()))
    for training in (True, False):
        enc.train(training)
        out = enc(pts)
        grads = torch.autograd.grad(out.square().sum(), list(enc.parameters()))
        assert torch.allclose(out, ref, rtol=1e-5, atol=1e-6)
        for g, r in zip(grads, ref_grads):
            assert torch.allclose(g, r, rtol=1e-4, atol=1e-6)


def test_point_encoder_training_path_is_only_taken_with_autograd():
    torch.manual_seed(0)
    enc = PointEncoder((16, 32), 8).train()
    pts = torch.randn(2, 50, 3)
    with torch.no_grad():
        assert torch.equal(enc(pts), enc.projection(enc.mlp(pts).max(dim=-2).values))
    enc.argmax_backward = False                 # the reference path fp-bench train compares with
    out = enc(pts)
    assert torch.equal(out, enc.projection(enc.mlp(pts).max(dim=-2).values))


def test_the_rounded_bf16_search_finds_the_points_that_bf16_kernels_find():
    """fp32 arithmetic on bf16-rounded values gives bf16 kernels' activations up to the order of summation, so
    both searches take the same arg-max points; the fp32 search takes other points for some channels."""
    torch.manual_seed(0)
    enc = PointEncoder((64, 128, 256), 64)
    for m in enc.mlp:
        if isinstance(m, torch.nn.LayerNorm):   # away from the initial affine (1, 0), as a trained one is
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    pts = torch.rand(8, 512, 3) * 0.5
    with torch.no_grad():
        found = {}
        for search in ("fp32", "bf16-kernels", "bf16-rounded"):
            enc.argmax_search = search
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=search == "bf16-kernels"):
                found[search] = enc._arg_max_points(pts)                        # (8, 256)
    same = (found["bf16-rounded"] == found["bf16-kernels"]).float().mean().item()
    assert same >= 0.995
    assert (found["fp32"] == found["bf16-kernels"]).float().mean().item() < same - 0.05
    enc.argmax_search = "bf16-rounded"                # and the training path takes its values from those points
    out = enc.train()(pts)
    assert torch.allclose(out, enc.projection(enc.mlp(pts).max(dim=-2).values), atol=0.05)


def test_a_bf16_network_runs_in_bf16_end_to_end():
    """The time embedding follows a floating input's dtype (a bf16 copy of the network, as on a GPU), and stays
    float32 for DDIM's integer timesteps."""
    from flowpolicy.policy.fold import fold_policy
    from flowpolicy.policy.unet import SinusoidalPosEmb
    from tests.helpers import make_tiny_policy

    emb = SinusoidalPosEmb(16)
    assert emb(torch.tensor([3, 7])).dtype == torch.float32
    assert emb(torch.tensor([0.5], dtype=torch.bfloat16)).dtype == torch.bfloat16
    policy = make_tiny_policy()
    folded, low = fold_policy(policy), fold_policy(policy).to(torch.bfloat16)
    g = torch.Generator().manual_seed(0)
    pts, pos, noise = torch.rand(2, 2, 64, 3, generator=g), torch.rand(2, 2, 9, generator=g), torch.randn(2, 4, 4, generator=g)
    with torch.inference_mode():
        ref = folded.predict_action(pts, pos, noise=noise)
        out = low.predict_action(pts.bfloat16(), pos.bfloat16(), noise=noise.bfloat16())
    assert out.dtype == torch.bfloat16 and 0 < (out.float() - ref).abs().max() < 0.1
