"""The tiny preset learns a conditional, bimodal action distribution with one-step sampling.

Consistency flow matching anchors to the data only where r reaches the boundary (t > 0.99), so it needs
more steps than plain regression; 2000 tiny-preset steps take ~40 s on one core.
"""
import numpy as np
import torch

from flowpolicy.policy.config import make_config
from flowpolicy.policy.dataset import DatasetWriter, read_dataset
from flowpolicy.policy.train import TrainConfig, train

CONDITIONS = np.array([[-0.8, 0.5], [0.6, -0.4]], dtype=np.float32)
OFFSET = np.array([0.6, 0.0], dtype=np.float32)  # the two modes are centre +- OFFSET


def _modes(c):
    centre = 0.5 * c
    return centre + OFFSET, centre - OFFSET


def _bimodal_dataset(path, rng):
    w = DatasetWriter(path, {"task": "bimodal"})
    for c in CONDITIONS:
        for sign in (1, -1) * 6:
            length = 8
            mode = _modes(c)[0 if sign > 0 else 1]
            action = np.repeat(mode[None], length, 0) + rng.normal(0, 0.02, (length, 2))
            state = np.repeat(c[None], length, 0)
            points = rng.uniform(-1, 1, (length, 16, 3))
            w.add_episode(points, state, action)
    w.close()
    return path


def test_one_step_samples_land_on_both_modes_not_their_mean(tmp_path):
    torch.manual_seed(0)
    data = read_dataset(_bimodal_dataset(tmp_path / "bimodal.zarr", np.random.default_rng(0)))
    cfg = make_config("tiny", n_points=16, state_dim=2, action_dim=2)
    tc = TrainConfig(steps=2000, batch_size=64, lr=2e-3, warmup_steps=50, val_episodes=0, ckpt_every=2000, eval_every=2000)
    policy = _load(train(data, cfg, tc, tmp_path / "m.pt", task="bimodal", progress=False).path)
    for c in CONDITIONS:
        n = 256
        points = torch.rand(n, 2, 16, 3) * 2 - 1
        state = torch.from_numpy(np.repeat(c[None, None], n, 0).repeat(2, 1))
        with torch.inference_mode():
            actions = policy.predict_action(points, state, generator=torch.Generator().manual_seed(1))[:, 0].numpy()
        plus, minus = _modes(c)
        d_plus = np.linalg.norm(actions - plus, axis=1)
        d_minus = np.linalg.norm(actions - minus, axis=1)
        d_mean = np.linalg.norm(actions - 0.5 * c, axis=1)
        near_plus, near_minus = (d_plus < 0.25).mean(), (d_minus < 0.25).mean()
        assert near_plus > 0.3 and near_minus > 0.3, (c, near_plus, near_minus)
        assert near_plus + near_minus > 0.75, (c, near_plus, near_minus)
        assert (d_mean < 0.2).mean() < 0.1


def _load(path):
    from flowpolicy.policy.checkpoint import load_checkpoint
    return load_checkpoint(path).policy
