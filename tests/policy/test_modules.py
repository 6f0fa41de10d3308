import shutil

import pytest
import torch

from flowpolicy.policy.config import PRESETS, make_config
from flowpolicy.policy.encoder import FourierFeatures, ObsEncoder, PointEncoder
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


@pytest.mark.parametrize("encoding", ["xyz", "fourier"])
def test_point_encoder_is_invariant_to_point_order(encoding):
    torch.manual_seed(0)
    enc = PointEncoder((16, 32), 8, encoding=encoding)
    pts = torch.randn(2, 100, 3)
    perm = torch.randperm(100)
    assert torch.allclose(enc(pts), enc(pts[:, perm]), atol=1e-6)


def test_gradients_reach_every_parameter():
    policy = Policy(make_config("tiny", n_points=32, state_dim=9, action_dim=4))
    terms = policy.compute_loss(torch.randn(4, 4, 32, 3), torch.randn(4, 4, 9), torch.randn(4, 4, 4))
    terms.loss.backward()
    missing = [n for n, p in policy.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert missing == []


def test_fourier_features_are_the_coordinates_then_sines_then_cosines_of_pi_2k_times_each():
    xyz = torch.tensor([[0.25, -0.5, 0.125]])
    f = FourierFeatures(octaves=2)(xyz)                                       # (1, 3 + 12)
    angles = torch.pi * torch.tensor([0.25, 0.5, -0.5, -1.0, 0.125, 0.25])   # x at 2^0, 2^1, then y, then z
    assert f.shape == (1, FourierFeatures(octaves=2).out_dim) == (1, 15)
    assert torch.allclose(f, torch.cat([xyz[0], angles.sin(), angles.cos()])[None], atol=1e-6)
    enc = PointEncoder((16, 32), 8, encoding="fourier")
    assert enc.mlp[0].in_features == 3 + 6 * 6 and PointEncoder((16, 32), 8).mlp[0].in_features == 3
    assert PointEncoder((16, 32), 8, encoding="fourier", fourier_octaves=2).mlp[0].in_features == 15


def test_fourier_features_of_a_bf16_network_are_computed_in_fp32():
    xyz = torch.rand(64, 3) * 0.5 + torch.tensor([-0.2, 0.6, 0.0])   # a Metaworld scene's range, metres
    ref = FourierFeatures(6)(xyz)
    low = FourierFeatures(6).to(torch.bfloat16)(xyz)                      # an fp32 cloud into a bf16 network
    assert low.dtype == torch.float32 and torch.equal(low, ref)
    got = FourierFeatures(6)(xyz.bfloat16())                              # a bf16 cloud: only its rounding left
    assert got.dtype == torch.bfloat16
    assert (got.float() - FourierFeatures(6)(xyz.bfloat16().float())).abs().max() <= 2 ** -8


def test_fourier_features_add_no_weights_so_xyz_checkpoints_keep_their_keys():
    keys = set(PointEncoder((16, 32), 8).state_dict())
    assert set(PointEncoder((16, 32), 8, encoding="fourier").state_dict()) == keys
    assert not any(k.startswith("embed") for k in keys)


@pytest.mark.parametrize("encoding", ["xyz", "fourier"])
@pytest.mark.parametrize("clouds", [3, PointEncoder.ARGMAX_CHUNK + 5])
def test_point_encoder_training_pooling_matches_amax_in_value_and_gradient(clouds, encoding):
    # Training runs autograd through the arg-max points only, and evaluation max-with-indices: faster
    # backwards, not a different model. Both give the output and parameter gradients of pooling the whole
    # cloud with amax (random inputs have no ties of positive activations), over more clouds than one
    # arg-max chunk too.
    torch.manual_seed(0)
    enc = PointEncoder((16, 32), 8, encoding=encoding)
    pts = torch.randn(clouds, 200, 3)
    ref = enc.projection(enc.mlp(enc.embed(pts)).amax(dim=-2))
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


def _trained_like_encoder() -> PointEncoder:
    torch.manual_seed(0)
    enc = PointEncoder((64, 128, 256), 64)
    for m in enc.mlp:
        if isinstance(m, torch.nn.LayerNorm):   # away from the initial affine (1, 0), as a trained one is
            m.weight.data.uniform_(0.5, 1.5)
            m.bias.data.uniform_(-0.2, 0.2)
    return enc


def test_the_rounded_bf16_search_finds_the_points_that_bf16_kernels_find():
    """fp32 arithmetic on bf16-rounded values gives bf16 kernels' activations up to the order of summation, so
    both searches take the same arg-max points; the fp32 search takes other points for some channels."""
    enc = _trained_like_encoder()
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


@pytest.mark.skipif(shutil.which("g++") is None and shutil.which("c++") is None,
                    reason="torch.compile on the CPU needs a C++ compiler")
def test_the_compiled_search_finds_the_points_the_eager_search_finds(recwarn):
    """Compiled, the rounded bf16 search keeps its casts: it takes the eager rounded search's points up to the
    order of summation, not those the fp32 search takes."""
    enc = _trained_like_encoder()
    pts = torch.rand(32, 512, 3) * 0.5
    with torch.no_grad():
        enc.argmax_search = "fp32"
        fp32 = torch.cat([a for a, _ in enc._search_chunks(pts, False)])
        enc.argmax_search = "bf16-rounded"
        eager = torch.cat([a for a, _ in enc._search_chunks(pts, False)])            # (32, 256)
        enc.compile_search = True
        compiled = torch.cat([a for a, _ in enc._search_chunks(pts, False)])
    assert enc.compile_search and not [w for w in recwarn if "could not be compiled" in str(w.message)]
    same = (compiled == eager).float().mean().item()
    assert same >= 0.995
    assert (fp32 == eager).float().mean().item() < same - 0.05


def test_a_search_that_cannot_compile_runs_eagerly_with_a_warning(monkeypatch):
    def no_compiler(fn, **kw):
        def fails(*a, **k):
            raise RuntimeError("InvalidCxxCompiler: no working C++ compiler found\n(traceback lines)")
        return fails

    monkeypatch.setattr(torch, "compile", no_compiler)
    enc = _trained_like_encoder().train()
    pts = torch.rand(4, 64, 3)
    expected = enc(pts)
    enc.compile_search = True
    with pytest.warns(RuntimeWarning, match=r"could not be compiled, so it runs eagerly \(RuntimeError: "
                                            r"InvalidCxxCompiler: no working C\+\+ compiler found\)$"):
        out = enc(pts)
    assert torch.equal(out, expected) and not enc.compile_search       # and it does not try again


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


def _mean_encoder(m: int) -> PointEncoder:
    torch.manual_seed(0)
    enc = PointEncoder((16, 32), 8, pooling="max+mean").train()
    enc.MEAN_GRAD_POINTS = m
    return enc


def _reference_max_mean(enc: PointEncoder, pts: torch.Tensor) -> torch.Tensor:
    h = enc.mlp(pts)
    return enc.projection(torch.cat([h.amax(dim=-2), h.mean(dim=-2)], dim=-1))


@pytest.mark.parametrize("clouds", [3, PointEncoder.ARGMAX_CHUNK + 5])
def test_max_mean_training_pooling_has_the_whole_clouds_value_and_with_every_point_drawn_its_gradient(clouds):
    # A loss linear in the output: a sum of squares after the projection's LayerNorm cancels to near nothing,
    # so float noise in the summation order of the mean (one pass against chunks of clouds) would dominate.
    enc = _mean_encoder(m=200)
    pts = torch.randn(clouds, 200, 3)
    probe = torch.randn(clouds, 8)
    ref = _reference_max_mean(enc, pts)
    ref_grads = torch.autograd.grad((ref * probe).sum(), list(enc.parameters()))
    out = enc(pts)
    grads = torch.autograd.grad((out * probe).sum(), list(enc.parameters()))
    assert enc.projection[0].in_features == 2 * 32
    assert torch.allclose(out, ref, rtol=1e-5, atol=1e-6)
    for g, r in zip(grads, ref_grads):
        assert torch.allclose(g, r, rtol=1e-4, atol=1e-5)
    with torch.no_grad():                                   # evaluation pools the whole cloud both ways
        assert torch.allclose(enc.eval()(pts), ref, atol=1e-6)


def test_max_mean_training_gradient_drawn_from_a_few_points_is_the_whole_means_in_expectation():
    enc = _mean_encoder(m=16)
    pts = torch.randn(2, 128, 3)
    probe = torch.randn(2, 8)
    ref = torch.autograd.grad((_reference_max_mean(enc, pts) * probe).sum(), enc.mlp[0].weight)[0]
    draws = []
    for seed in range(300):
        torch.manual_seed(seed)
        out = enc(pts)
        assert torch.allclose(out, _reference_max_mean(enc, pts), rtol=1e-5, atol=1e-6)   # value: never drawn
        draws.append(torch.autograd.grad((out * probe).sum(), enc.mlp[0].weight)[0])
    draws = torch.stack(draws)
    one_off = (draws[0] - ref).norm() / ref.norm()
    mean_off = (draws.mean(0) - ref).norm() / ref.norm()
    assert one_off > 0.01                                   # a single draw is not the whole gradient ...
    assert mean_off < one_off / 4                           # ... their average converges to it


def test_mean_pooling_lets_a_point_that_wins_no_channel_move_the_features():
    torch.manual_seed(0)
    pts = torch.randn(1, 300, 3)
    for pooling, moves in (("max", False), ("max+mean", True)):
        torch.manual_seed(1)
        enc = PointEncoder((16, 32), 8, pooling=pooling).eval()
        with torch.no_grad():
            winners = set(enc._arg_max_points(pts)[0].tolist())
            quiet = next(i for i in range(300) if i not in winners)
            moved = pts.clone()
            moved[0, quiet] *= 0.9                          # stays inside the cloud: wins no channel after either
            assert quiet not in set(enc._arg_max_points(moved)[0].tolist())
            change = (enc(pts) - enc(moved)).abs().max().item()
        assert (change > 1e-6) == moves, (pooling, change)


def _hand_policy(hand_xyz: tuple) -> Policy:
    torch.manual_seed(0)
    policy = Policy(make_config("tiny", n_points=32, state_dim=9, action_dim=4, point_encoding="fourier",
                                hand_xyz=hand_xyz))
    g = torch.Generator().manual_seed(0)
    clouds, state = torch.rand(50, 32, 3, generator=g), torch.rand(50, 9, generator=g)
    policy.fit_normalizers(clouds, state, torch.rand(50, 4, generator=g))
    return policy.eval()


def test_in_the_hand_frame_the_point_features_move_with_the_hand_not_with_the_scene():
    g = torch.Generator().manual_seed(1)
    points, state = torch.rand(3, 2, 32, 3, generator=g), torch.rand(3, 2, 9, generator=g)
    moved_points, moved_state = points + torch.tensor([0.05, -0.03, 0.0]), state.clone()
    moved_state[..., 3:6] += torch.tensor([0.05, -0.03, 0.0])       # the scene and the hand (dims 3-5) move as one
    hand, world = _hand_policy((3, 4, 5)), _hand_policy(())
    with torch.inference_mode():
        for policy, same in ((hand, True), (world, False)):
            a, b = (policy.encoder.points(policy.encoder_points(p, s).flatten(0, 1))
                    for p, s in ((points, state), (moved_points, moved_state)))
            assert torch.allclose(a, b, atol=1e-5) == same
    seen = hand.encoder_points(points, state)
    assert torch.allclose(hand.point_normalizer.unnormalize(seen), points - state[..., None, 3:6], atol=1e-5)


def test_a_hand_frame_fits_its_point_normalizer_on_hand_relative_points_of_each_frame():
    policy = _hand_policy((3, 4, 5))
    g = torch.Generator().manual_seed(0)
    clouds, state = torch.rand(50, 32, 3, generator=g), torch.rand(50, 9, generator=g)
    relative = clouds - state[:, None, 3:6]
    assert torch.allclose(policy.point_normalizer.data_min, relative.flatten(0, 1).amin(0))
    assert torch.allclose(policy.point_normalizer.data_max, relative.flatten(0, 1).amax(0))
    with pytest.raises(ValueError, match=r"each frame's cloud \(T, N, 3\) beside its state"):
        policy.fit_normalizers(clouds.flatten(0, 1), torch.rand(1600, 9), torch.rand(1600, 4))
