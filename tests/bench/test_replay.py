"""fp-bench replay: a recording of a model's own served chunks replays against that model at ~0 and
against another one clearly above; a candidate that cannot take the recording is one line, exit 2."""

import json

import numpy as np
import pytest
import torch

from flowpolicy.bench import cli
from flowpolicy.bench.replay import replay
from flowpolicy.policy.checkpoint import load_checkpoint
from flowpolicy.policy.history import ObservationHistory
from flowpolicy.server.models import Payload, ServedModel
from flowpolicy.server.recorder import EpisodeRecorder
from tests.helpers import make_tiny_checkpoint

pytestmark = pytest.mark.unit


def record(root, ckpt_path, *, episodes=2, frames=11, seeded=True, noise_seed=0):
    """Episodes served by the checkpoint as fp-serve serves it (ServedModel.run_batch on the history the
    engine keeps), fed through the recorder: acted every 3rd frame, observe-only frames between.
    seeded=False: the requests carry no seed and the served x_0 comes from Generator(noise_seed) drawn in
    order, which is what replay draws for them."""
    model = ServedModel(load_checkpoint(ckpt_path), version="v1", device="cpu", max_batch_size=1, backend="folded")
    s = model.spec
    rec = EpisodeRecorder(root, max_bytes=1 << 30)
    rng = np.random.default_rng(0)
    for e in range(episodes):
        hist = ObservationHistory(s.n_obs_steps)
        unseeded = torch.Generator().manual_seed(noise_seed)
        for f in range(frames):
            points = rng.uniform(-1, 1, (s.n_points, 3)).astype(np.float32)
            agent_pos = rng.uniform(0, 1, s.state_dim).astype(np.float32)
            acted = f % 3 == 0
            seed = 1000 * e + f if seeded else None
            hist.push(points, agent_pos)
            rec.frame(e, model="door-open", version="v1", obs_meta={}, task="door-open", points=points,
                      agent_pos=agent_pos, acted=acted, noise_seed=seed if acted else None)
            if acted:
                pts, pos = hist.frames()
                if seeded:
                    [chunk] = model.run_batch([Payload(pts, pos, seed)])
                else:
                    x_0 = torch.randn((s.horizon, s.action_dim), generator=unseeded)
                    with torch.inference_mode():
                        chunk = model.policy.predict_action(torch.from_numpy(np.stack(pts))[None],
                                                            torch.from_numpy(np.stack(pos))[None],
                                                            noise=x_0[None])[0].numpy()
                rec.actions(e, chunk, server_ms=1.0, queue_wait_ms=0.1, compute_ms=0.8, batch_size=1)
        rec.end(e, e == 0)
    assert rec.close() and rec.written == episodes
    return root


@pytest.fixture(scope="module")
def recording(tiny_checkpoint, tmp_path_factory):
    return record(tmp_path_factory.mktemp("rec") / "rec", tiny_checkpoint)


def test_the_served_model_replays_at_zero_and_another_one_does_not(recording, tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "replay.json"
    assert cli.main(["replay", "--data", str(recording), "--ckpt", tiny_checkpoint, "--json", str(out)]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r == json.loads(out.read_text())
    o = r["overall"]
    assert o["episodes"] == 2 and o["compared"] == 8 and o["seeded"] == 8
    assert o["max_abs"] < 1e-5 and o["mean_abs"] <= o["rms"] <= o["max_abs"]
    e0, e1 = r["episodes"]
    assert (e0["frames"], e0["acted"], e0["compared"], e0["steps"]) == (11, 4, 4, 3)
    assert (e0["success"], e1["success"], e0["model"], e0["version"]) == (True, False, "door-open", "v1")
    assert r["candidate"]["n_points"] == 64 and r["candidate"]["executed_steps"] == 3

    other = make_tiny_checkpoint(tmp_path / "other.pt", seed=1)
    far = replay(recording, str(other))["overall"]
    assert far["mean_abs"] > 1e-2 and far["max_abs"] > 1000 * o["max_abs"]


def test_requests_without_a_seed_replay_from_the_noise_seed_drawn_in_order(tiny_checkpoint, tmp_path):
    rec = record(tmp_path / "rec", tiny_checkpoint, episodes=1, seeded=False, noise_seed=5)
    same = replay(rec, tiny_checkpoint, noise_seed=5)["overall"]
    assert same["seeded"] == 0 and same["compared"] == 4 and same["max_abs"] < 1e-5
    assert replay(rec, tiny_checkpoint, noise_seed=6)["overall"]["max_abs"] > 1e-3


def test_a_candidate_that_does_not_fit_the_recording_is_one_line_and_exit_2(recording, tmp_path, capsys):
    wide = make_tiny_checkpoint(tmp_path / "wide.pt", n_points=32)
    with pytest.raises(SystemExit) as e:
        cli.main(["replay", "--data", str(recording), "--ckpt", str(wide)])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and "\n" not in err
    assert err.startswith("fp-bench replay: error: candidate ") and "n_points: recording 64, candidate 32" in err
    with pytest.raises(SystemExit) as e:
        cli.main(["replay", "--data", str(tmp_path / "none"), "--ckpt", str(wide)])
    assert e.value.code == 2 and "no such recording" in capsys.readouterr().err
