import numpy as np
import pytest
import torch
import zarr

from flowpolicy.policy import train as train_module
from flowpolicy.policy import train_cli
from flowpolicy.policy.checkpoint import load_checkpoint
from flowpolicy.policy.config import DEFAULT_PRESET, PRESETS, RECIPES, Recipe, make_config
from flowpolicy.policy.dataset import read_dataset
from flowpolicy.policy.train import TrainConfig, _batch_rows, argmax_search, cosine_with_warmup, train
from tests.helpers import make_toy_dataset

pytestmark = pytest.mark.unit


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return make_toy_dataset(tmp_path_factory.mktemp("data") / "toy.zarr", episodes=4, length=30, n_points=32)


def test_fp_train_end_to_end_writes_a_loadable_checkpoint(toy, tmp_path, capsys):
    out = tmp_path / "m.pt"
    rc = train_cli.main(["--data", str(toy), "--out", str(out), "--preset", "tiny", "--steps", "30",
                         "--batch-size", "16", "--eval-every", "10", "--no-progress", "--n-points", "16"])
    assert rc == 0
    line = capsys.readouterr().out
    assert "steps=30" in line and "held-out action MSE=" in line
    ck = load_checkpoint(out)
    assert ck.task == "toy" and ck.spec.n_points == 16 and ck.raw_state is not None
    assert ck.provenance["steps_done"] == 30 and len(ck.provenance["data_hash"]) == 64
    with torch.inference_mode():
        a = ck.policy.predict_action(torch.randn(1, 2, 16, 3), torch.randn(1, 2, 9))
    assert a.shape == (1, 3, 4) and torch.isfinite(a).all()


def test_fp_train_trains_the_ddim_baseline(toy, tmp_path):
    out = tmp_path / "d.pt"
    assert train_cli.main(["--data", str(toy), "--out", str(out), "--preset", "tiny", "--method", "ddim",
                           "--epochs", "1", "--batch-size", "32", "--no-progress"]) == 0
    assert load_checkpoint(out).method == "ddim"


def test_fp_train_bad_inputs(toy, tmp_path, capsys):
    assert train_cli.main(["--data", str(tmp_path / "x.zarr"), "--out", str(tmp_path / "m.pt")]) == 2
    assert "no such dataset" in capsys.readouterr().err
    assert train_cli.main(["--data", str(toy), "--out", str(tmp_path / "m.pt"), "--n-points", "999"]) == 2
    assert "exceeds" in capsys.readouterr().err
    assert train_cli.main(["--data", str(toy), "--out", str(tmp_path / "m.pt"), "--delta-t", "1.5"]) == 2
    assert "delta_t must be in (0, 1)" in capsys.readouterr().err
    for flag in ("--steps", "--epochs", "--batch-size"):     # 0 is refused, not replaced by the preset's default
        assert train_cli.main(["--data", str(toy), "--out", str(tmp_path / "m.pt"), flag, "0"]) == 2
        assert "must be positive" in capsys.readouterr().err
    assert not (tmp_path / "m.pt").exists()


def test_fp_train_defaults_are_the_presets_recipe(toy, tmp_path):
    # Only the budget is given: batch size, lr, warm-up and delta_t come from the tiny preset's recipe, and the
    # checkpoint records what was used.
    out = tmp_path / "m.pt"
    assert train_cli.main(["--data", str(toy), "--out", str(out), "--preset", "tiny", "--steps", "2",
                           "--no-progress"]) == 0
    ck = load_checkpoint(out)
    recipe = RECIPES["tiny"]
    assert (recipe.batch_size, recipe.lr, recipe.delta_t) == (64, 1e-3, 0.25)
    assert ck.provenance["train"]["batch_size"] == recipe.batch_size and ck.provenance["train"]["lr"] == recipe.lr
    assert ck.provenance["train"]["warmup_steps"] == 2     # the recipe's 200, capped at the budget
    assert ck.config.consistency.delta_t == recipe.delta_t


def test_fp_train_help_prints_every_presets_defaults(capsys):
    with pytest.raises(SystemExit):
        train_cli.main(["--help"])
    out = capsys.readouterr().out
    assert "cpu-small  --steps 2000 --batch-size 64 --lr 0.001 --warmup 200 --delta-t 0.25" in out
    assert "paper      --epochs 3000 --batch-size 128 --lr 0.0001 --warmup 500 --delta-t 0.01" in out


def test_recipes_cover_every_preset_and_validate():
    assert set(RECIPES) == set(PRESETS) and DEFAULT_PRESET in RECIPES
    with pytest.raises(ValueError, match="exactly one of steps and epochs"):
        Recipe(batch_size=8, lr=1e-3, warmup=0, delta_t=0.25, steps=10, epochs=1)
    with pytest.raises(ValueError, match="delta_t"):
        Recipe(batch_size=8, lr=1e-3, warmup=0, delta_t=1.5, steps=10)


def test_fp_train_delta_t_reaches_the_checkpoint(toy, tmp_path):
    out = tmp_path / "m.pt"
    assert train_cli.main(["--data", str(toy), "--out", str(out), "--preset", "tiny", "--steps", "2",
                           "--batch-size", "8", "--delta-t", "0.1", "--no-progress"]) == 0
    assert load_checkpoint(out).config.consistency.delta_t == 0.1


def test_fp_train_flow_options_reach_the_checkpoint(toy, tmp_path, capsys):
    out = tmp_path / "m.pt"
    assert train_cli.main(["--data", str(toy), "--out", str(out), "--preset", "tiny", "--steps", "2",
                           "--batch-size", "8", "--prediction", "sample", "--num-segments", "1",
                           "--pair-limit", "segment", "--alpha", "0.01", "--no-progress"]) == 0
    cc = load_checkpoint(out).config.consistency
    assert (cc.prediction, cc.num_segments, cc.pair_limit, cc.alpha) == ("sample", 1, "segment", 0.01)
    assert train_cli.main(["--data", str(toy), "--out", str(tmp_path / "n.pt"), "--num-segments", "0"]) == 2
    assert "num_segments must be a positive integer" in capsys.readouterr().err
    assert train_cli.main(["--data", str(toy), "--out", str(tmp_path / "a.pt"), "--alpha", "-1"]) == 2
    assert "alpha must be >= 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train_cli.main(["--data", str(toy), "--out", str(out), "--prediction", "noise"])
    assert "invalid choice" in capsys.readouterr().err


def test_fp_train_fourier_octaves_reach_the_checkpoint_and_need_fourier_features(toy, tmp_path, capsys):
    out = tmp_path / "m.pt"
    assert train_cli.main(["--data", str(toy), "--out", str(out), "--preset", "tiny", "--steps", "2",
                           "--batch-size", "8", "--point-encoding", "fourier", "--fourier-octaves", "2",
                           "--no-progress"]) == 0
    ck = load_checkpoint(out)
    assert ck.config.network.fourier_octaves == 2 and ck.policy.encoder.points.mlp[0].in_features == 3 + 6 * 2
    for flags, message in ((["--fourier-octaves", "2"], "--fourier-octaves needs --point-encoding fourier"),
                           (["--point-encoding", "fourier", "--fourier-octaves", "0"],
                            "fourier_octaves must be a positive integer")):
        assert train_cli.main(["--data", str(toy), "--out", str(tmp_path / "n.pt"), "--preset", "tiny",
                               "--steps", "2", *flags]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "n.pt").exists()
    with pytest.raises(SystemExit):
        train_cli.main(["--data", str(toy), "--out", str(out), "--pair-limit", "data"])
    assert "invalid choice" in capsys.readouterr().err


def test_fp_train_history_and_chunk_reach_the_checkpoint(toy, tmp_path, capsys):
    out = tmp_path / "m.pt"
    assert train_cli.main(["--data", str(toy), "--out", str(out), "--preset", "tiny", "--steps", "2",
                           "--batch-size", "8", "--n-obs-steps", "3", "--horizon", "6", "--n-action-steps", "3",
                           "--n-points", "16", "--no-progress"]) == 0
    ck = load_checkpoint(out)
    assert (ck.spec.n_obs_steps, ck.spec.horizon, ck.spec.n_action_steps, ck.spec.executed_steps) == (3, 6, 3, 3)
    with torch.inference_mode():
        a = ck.policy.predict_action(torch.randn(2, 3, 16, 3), torch.randn(2, 3, 9))
    assert a.shape == (2, 3, 4) and torch.isfinite(a).all()
    for flags, message in ((["--horizon", "5"], "horizon 5 must be a multiple of 2"),
                           (["--n-obs-steps", "5"], "n_obs_steps (5) must be <= horizon (4)"),
                           (["--n-action-steps", "0"], "n_action_steps must be a positive integer")):
        assert train_cli.main(["--data", str(toy), "--out", str(tmp_path / "n.pt"), "--preset", "tiny",
                               "--steps", "2", *flags]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "n.pt").exists()


@pytest.mark.parametrize("flag, value, bad, widened", [
    ("--point-pooling", "max+mean", "mean",
     lambda enc: enc.projection[0].in_features == 2 * PRESETS["tiny"].point_dims[-1]),
    ("--point-encoding", "fourier", "sine", lambda enc: enc.mlp[0].in_features == 39)])
def test_fp_train_encoder_choices_reach_the_checkpoint(toy, tmp_path, capsys, flag, value, bad, widened):
    out = tmp_path / "m.pt"
    assert train_cli.main(["--data", str(toy), "--out", str(out), "--preset", "tiny", "--steps", "3",
                           "--batch-size", "8", flag, value, "--no-progress"]) == 0
    ck = load_checkpoint(out)
    assert getattr(ck.config.network, flag[2:].replace("-", "_")) == value
    assert widened(ck.policy.encoder.points)
    with torch.inference_mode():
        a = ck.policy.predict_action(torch.randn(2, 2, 32, 3), torch.randn(2, 2, 9))
    assert a.shape == (2, 3, 4) and torch.isfinite(a).all()
    with pytest.raises(SystemExit):
        train_cli.main(["--data", str(toy), "--out", str(tmp_path / "n.pt"), flag, bad])
    assert "invalid choice" in capsys.readouterr().err


def _weights(path):
    return load_checkpoint(path).policy.state_dict()


@pytest.mark.parametrize("pooling", ["max", "max+mean"])   # max+mean draws points from torch's global generator
def test_training_is_deterministic_and_resume_continues_exactly(toy, tmp_path, pooling):
    data = read_dataset(toy)
    cfg = make_config("tiny", n_points=32, state_dim=9, action_dim=4, point_pooling=pooling)
    full = TrainConfig(steps=12, batch_size=16, warmup_steps=2, ckpt_every=6, eval_every=6)
    a = train(data, cfg, full, tmp_path / "a.pt", task="toy", progress=False)
    b = train(data, cfg, full, tmp_path / "b.pt", task="toy", progress=False)
    wa, wb = _weights(a.path), _weights(b.path)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # A 12-step run killed at step 8 (state saved at step 6), then resumed: the same weights.
    often = TrainConfig(steps=12, batch_size=16, warmup_steps=2, ckpt_every=6, eval_every=1)
    with pytest.raises(_Killed):
        train(data, cfg, often, tmp_path / "c.pt", task="toy", progress=False, on_eval=_kill_at(8))
    c = train(data, cfg, full, tmp_path / "c.pt", task="toy", progress=False, resume=True)
    wc = _weights(c.path)
    assert c.steps == 12
    assert all(torch.allclose(wa[k], wc[k], atol=1e-6) for k in wa)


class _Killed(Exception):
    pass


def _kill_at(step):
    def hook(s, _policy):
        if s == step:
            raise _Killed
    return hook


def test_resume_refuses_a_different_config(toy, tmp_path):
    data = read_dataset(toy)
    tc = TrainConfig(steps=2, batch_size=8, warmup_steps=0, ckpt_every=1, eval_every=1)
    train(data, make_config("tiny", n_points=32, state_dim=9, action_dim=4), tc, tmp_path / "m.pt", task="t", progress=False)
    with pytest.raises(ValueError, match="different config"):
        train(data, make_config("tiny", n_points=32, state_dim=9, action_dim=4, method="ddim"), tc,
              tmp_path / "m.pt", task="t", progress=False, resume=True)


def test_schedule_and_batches():
    assert cosine_with_warmup(0, 10, 100) == 0 and cosine_with_warmup(10, 10, 100) == 1
    assert cosine_with_warmup(100, 10, 100) == pytest.approx(0, abs=1e-12)
    rows = torch.cat([_batch_rows(s, 40, 8, 0) for s in range(5)])
    assert sorted(rows.tolist()) == list(range(40))  # one epoch covers every window once
    assert torch.equal(_batch_rows(7, 40, 8, 0), _batch_rows(7, 40, 8, 0))
    assert not np.array_equal(_batch_rows(5, 40, 8, 0).numpy(), _batch_rows(5, 40, 8, 1).numpy())


def test_fp_train_on_a_directory_of_episodes_and_only_the_successful_ones(tmp_path, capsys):
    rec = tmp_path / "rec"
    rec.mkdir()
    for i, success in enumerate([True, None, False, True]):
        make_toy_dataset(rec / f"ep{i}.zarr", episodes=1, length=12, n_points=16, seed=i, task="door-open",
                         observation={"n_points": 16})
        zarr.open_group(str(rec / f"ep{i}.zarr"), mode="r+").attrs["success"] = success
    out = tmp_path / "all.pt"
    args = ["--out", str(out), "--preset", "tiny", "--steps", "2", "--batch-size", "4", "--no-progress"]
    assert train_cli.main(["--data", str(rec), *args]) == 0
    ck = load_checkpoint(out)
    assert ck.task == "door-open" and ck.obs_meta == {"n_points": 16}
    assert ck.provenance["data_hash"] == read_dataset(rec).content_hash()
    assert train_cli.main(["--data", str(rec), "--only-successful", *args]) == 0
    assert load_checkpoint(out).provenance["data_hash"] == read_dataset(rec, only_successful=True).content_hash()
    assert read_dataset(rec, only_successful=True).n_episodes == 2
    for i in (0, 3):
        zarr.open_group(str(rec / f"ep{i}.zarr"), mode="r+").attrs["success"] = False
    capsys.readouterr()
    assert train_cli.main(["--data", str(rec), "--only-successful", *args]) == 2
    assert "none of its 4 datasets has attrs success true" in capsys.readouterr().err


def test_fast_kernels_train_like_the_reference_ones(toy, tmp_path):
    # The arg-max points' backward, live-tap convolutions and fused AdamW compute the same gradients as the
    # stock path: a few steps from the same seed end at the same weights up to float rounding.
    data = read_dataset(toy)
    cfg = make_config("tiny", n_points=32, state_dim=9, action_dim=4)
    runs = {k: train(data, cfg, TrainConfig(steps=6, batch_size=16, warmup_steps=1, ckpt_every=6, eval_every=6, kernels=k),
                     tmp_path / f"{k}.pt", task="toy", progress=False) for k in ("fast", "reference")}
    fast, ref = _weights(runs["fast"].path), _weights(runs["reference"].path)
    assert all(torch.allclose(fast[k], ref[k], atol=1e-4) for k in ref)
    assert runs["fast"].final_loss == pytest.approx(runs["reference"].final_loss, rel=1e-3)
    assert load_checkpoint(runs["fast"].path).provenance["train"]["kernels"] == "fast"


def test_bf16_training_keeps_fp32_weights_and_learns(toy, tmp_path, capsys):
    out = tmp_path / "b.pt"
    assert train_cli.main(["--data", str(toy), "--out", str(out), "--preset", "tiny", "--steps", "8",
                           "--batch-size", "16", "--no-progress", "--n-points", "16", "--precision", "bf16"]) == 0
    ck = load_checkpoint(out)
    assert ck.provenance["train"]["precision"] == "bf16"
    assert all(v.dtype == torch.float32 for v in ck.policy.state_dict().values() if v.is_floating_point())
    assert "held-out action MSE=" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        train_cli.main(["--data", str(toy), "--out", str(out), "--precision", "fp8"])
    assert "invalid choice" in capsys.readouterr().err
    with pytest.raises(ValueError, match="precision must be one of"):
        TrainConfig(precision="fp16")
    with pytest.raises(ValueError, match="kernels must be"):
        TrainConfig(kernels="turbo")
    with pytest.raises(ValueError, match="compile_search needs kernels 'fast'"):
        TrainConfig(kernels="reference", compile_search=True)


@pytest.mark.parametrize("emulated", [True, False])
def test_bf16_on_a_cpu_without_bf16_units_searches_on_rounded_values_and_says_so(toy, tmp_path, capsys, monkeypatch,
                                                                                 emulated):
    monkeypatch.setattr(train_cli, "bf16_emulated", lambda: emulated)
    monkeypatch.setattr(train_module, "bf16_emulated", lambda: emulated)
    argv = ["--data", str(toy), "--out", str(tmp_path / "w.pt"), "--preset", "tiny", "--steps", "2",
            "--batch-size", "8", "--no-progress", "--n-points", "16", "--device", "cpu"]
    assert train_cli.main(argv + ["--precision", "bf16"]) == 0
    err = capsys.readouterr().err
    assert ("no AVX512-BF16 or AMX-BF16 units" in err) == emulated
    search = load_checkpoint(tmp_path / "w.pt").provenance["argmax_search"]
    assert search == ("bf16-rounded" if emulated else "bf16-kernels")
    assert train_cli.main(argv + ["--out", str(tmp_path / "f.pt")]) == 0       # fp32: nothing to say
    assert "AMX" not in capsys.readouterr().err
    assert load_checkpoint(tmp_path / "f.pt").provenance["argmax_search"] == "fp32"


def test_compile_search_reaches_the_point_encoder_and_the_checkpoint(toy, tmp_path, monkeypatch):
    compiled = []
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: compiled.append(kw) or fn)   # records, runs eagerly
    argv = ["--data", str(toy), "--out", str(tmp_path / "c.pt"), "--preset", "tiny", "--steps", "2",
            "--batch-size", "8", "--no-progress", "--n-points", "16", "--device", "cpu"]
    assert train_cli.main(argv + ["--compile-search"]) == 0
    assert compiled == [{"dynamic": False, "options": {"emulate_precision_casts": True}}]   # once, for the run
    assert load_checkpoint(tmp_path / "c.pt").provenance["train"]["compile_search"] is True
    assert train_cli.main(argv + ["--out", str(tmp_path / "e.pt")]) == 0 and len(compiled) == 1
    assert load_checkpoint(tmp_path / "e.pt").provenance["train"]["compile_search"] is False
    result = train(read_dataset(toy), make_config("tiny", n_points=16, state_dim=9, action_dim=4),
                   TrainConfig(steps=3, batch_size=8, ckpt_every=3, eval_every=3), tmp_path / "t.pt",
                   task="toy", progress=False)
    assert 0 < result.first_step_seconds < result.seconds


def test_each_precision_names_its_arg_max_search(monkeypatch):
    for emulated, on_cpu in ((True, "bf16-rounded"), (False, "bf16-kernels")):
        monkeypatch.setattr(train_module, "bf16_emulated", lambda: emulated)
        assert argmax_search("bf16", "cpu") == on_cpu
        assert argmax_search("bf16", "cuda") == "bf16-kernels"           # a GPU's bf16 is native
        assert (argmax_search("bf16-native", "cpu"), argmax_search("bf16-rounded", "cuda")) == \
            ("bf16-kernels", "bf16-rounded")                              # fp-bench train's fixed candidates
        # fp32, and whole-step autocast, whose search has always run in fp32 inside it
        assert argmax_search("fp32", "cpu") == argmax_search("bf16-autocast", "cpu") == "fp32"


def _with_state_xyz(path, state_xyz):
    zarr.open_group(str(path), mode="r+").attrs["state_xyz"] = state_xyz
    return path


def test_fp_train_augment_shift_trains_on_moved_scenes_and_records_it(tmp_path, capsys):
    toy = _with_state_xyz(make_toy_dataset(tmp_path / "toy.zarr", episodes=3, length=20, n_points=32),
                          [[0, 1, 2], [3, 4, 5], [6, 7, 8]])
    base = ["--data", str(toy), "--preset", "tiny", "--steps", "6", "--batch-size", "8", "--no-progress"]
    assert train_cli.main([*base, "--out", str(tmp_path / "plain.pt")]) == 0
    assert train_cli.main([*base, "--out", str(tmp_path / "shift.pt"), "--augment-shift", "0.02"]) == 0
    plain, shift = load_checkpoint(tmp_path / "plain.pt"), load_checkpoint(tmp_path / "shift.pt")
    assert plain.provenance["train"]["augment_shift"] == 0.0
    assert shift.provenance["train"]["augment_shift"] == 0.02
    assert shift.provenance["train"]["state_xyz"] == [[0, 1, 2], [3, 4, 5], [6, 7, 8]]
    wp, ws = plain.raw_state, shift.raw_state
    assert any(not torch.equal(wp[k], ws[k]) for k in wp)            # the moved scenes changed the updates


def test_fp_train_point_frame_hand_takes_the_first_state_xyz_and_needs_it(toy, tmp_path, capsys):
    with_xyz = _with_state_xyz(make_toy_dataset(tmp_path / "toy.zarr", episodes=3, length=20, n_points=32),
                               [[3, 4, 5], [0, 1, 2]])
    out = tmp_path / "m.pt"
    assert train_cli.main(["--data", str(with_xyz), "--out", str(out), "--preset", "tiny", "--steps", "2",
                           "--batch-size", "8", "--point-frame", "hand", "--no-progress"]) == 0
    assert load_checkpoint(out).config.network.hand_xyz == (3, 4, 5)
    assert train_cli.main(["--data", str(toy), "--out", str(tmp_path / "n.pt"), "--point-frame", "hand"]) == 2
    err = capsys.readouterr().err
    assert "--point-frame hand needs to know which state dims" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "n.pt").exists()


def test_fp_train_augment_shift_bad_inputs(toy, tmp_path, capsys):
    out = tmp_path / "m.pt"
    assert train_cli.main(["--data", str(toy), "--out", str(out), "--augment-shift", "0.02"]) == 2
    err = capsys.readouterr().err
    assert "no state_xyz" in err and "collect the demos again" in err and len(err.strip().splitlines()) == 1
    bad = _with_state_xyz(make_toy_dataset(tmp_path / "bad.zarr", episodes=2, length=10, n_points=16), [[0, 1, 9]])
    assert train_cli.main(["--data", str(bad), "--out", str(out), "--augment-shift", "0.02"]) == 2
    assert "below 9" in capsys.readouterr().err
    assert train_cli.main(["--data", str(toy), "--out", str(out), "--augment-shift", "-0.01"]) == 2
    assert ">= 0 metres" in capsys.readouterr().err
    assert not out.exists()
    with pytest.raises(ValueError, match="needs state_xyz"):
        TrainConfig(augment_shift=0.01)
