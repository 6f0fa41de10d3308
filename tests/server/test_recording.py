"""fp-serve --record on a real server: what a client sent and was served comes back from the recording
bit for bit, a sim_worker episode is recorded with its outcome, and fp-train trains on the directory."""

from __future__ import annotations

import numpy as np

from flowpolicy.client import PolicyClient
from flowpolicy.cli.train import main as train_main
from flowpolicy.policy.dataset import read_dataset
from flowpolicy.sim_worker.cli import main as sim_worker_main
from tests.server.serving_helpers import start_server, wait_until


def recorded(root):
    return sorted(p for p in root.iterdir() if p.name.endswith(".zarr") and not p.name.startswith("."))


def test_an_episode_comes_back_bit_identical_and_the_next_one_starts_fresh(tiny_model, tmp_path):
    rec = tmp_path / "rec"
    rng = np.random.default_rng(0)
    frames = [(rng.uniform(-1, 1, (64, 3)).astype(np.float32), rng.uniform(0, 1, 9).astype(np.float32))
              for _ in range(7)]
    srv = start_server([tiny_model], record_dir=str(rec))
    try:
        with PolicyClient(srv.address) as c:
            assert c.model_info().recording
            s = c.session()
            served = []
            for i, (points, agent_pos) in enumerate(frames):   # act, observe, observe, act, ... (k = 3)
                if i % 3 == 0:
                    served.append(s.act(points, agent_pos, noise_seed=i))
                else:
                    s.observe(points, agent_pos)
            assert s.end_episode(success=True)
            s.act(*frames[0])                                  # a second, unfinished episode
            s.close()
        wait_until(lambda: len(recorded(rec)) == 2, 20, "two recorded episodes")
    finally:
        srv.stop(grace=1.0)
    first = read_dataset(recorded(rec)[0])
    assert np.array_equal(first.data["point_cloud"], np.stack([p for p, _ in frames]))
    assert np.array_equal(first.data["state"], np.stack([a for _, a in frames]))
    labels = np.concatenate(served)[: len(frames)]           # frame i executed served[i // 3][i % 3]
    assert np.array_equal(first.data["action"], labels)
    assert first.attrs["success"] is True and first.attrs["version"] == tiny_model.description.version
    assert read_dataset(recorded(rec)[1]).attrs["success"] is None


def test_sim_worker_episodes_are_recorded_and_train_the_next_policy(tiny_model, tmp_path):
    rec = tmp_path / "rec"
    srv = start_server([tiny_model], record_dir=str(rec))
    try:
        assert sim_worker_main(["--task", "door-open", "--server", srv.address, "--episodes", "2",
                                "--max-steps", "12"]) == 0
        wait_until(lambda: len(recorded(rec)) == 2, 20, "two recorded episodes")
    finally:
        srv.stop(grace=1.0)
    data = read_dataset(rec)
    assert data.n_episodes == 2 and data.n_frames == 24          # every step's frame, labelled
    assert all(read_dataset(p).attrs["success"] is False for p in recorded(rec))
    out = tmp_path / "next.pt"
    assert train_main(["--data", str(rec), "--out", str(out), "--preset", "tiny", "--steps", "3",
                       "--batch-size", "4", "--val-episodes", "0", "--no-progress"]) == 0
    assert out.exists()
