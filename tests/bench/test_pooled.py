"""fp-bench pooled: the object's share of the max-pooled channels and the policy's change without its points,
on a tiny checkpoint (random weights) and a real Metaworld layout."""
from __future__ import annotations

import copy
import json

import numpy as np
import pytest
import torch

from flowpolicy.bench import cli, pooled
from flowpolicy.policy.checkpoint import load_checkpoint
from tests.helpers import make_tiny_policy


def test_without_object_replaces_its_points_by_others():
    pts = np.arange(15, dtype=np.float32).reshape(5, 3)
    near = np.array([False, True, False, True, False])
    out = pooled.without_object(pts, near)
    assert out.shape == pts.shape and not {tuple(p) for p in out} & {tuple(p) for p in pts[near]}
    np.testing.assert_array_equal(out[~near], pts[~near])


def test_a_point_far_out_wins_channels_and_moves_the_action(tiny_checkpoint):
    policy = load_checkpoint(tiny_checkpoint).policy.eval()
    rng = np.random.default_rng(0)
    cloud = rng.uniform(-0.1, 0.1, (64, 3)).astype(np.float32)
    state = np.zeros(9, np.float32)
    cloud[0] = (5.0, -5.0, 5.0)                                       # an outlier: the maximum of many channels
    far = pooled.layout_figures(policy, cloud, state, cloud[0], radius_m=0.01)
    assert far["object_points"] == 1 and far["channels_won"] > 0 and far["action_change"] > 0
    inside = pooled.layout_figures(policy, cloud, state, np.array([9.0, 9, 9], np.float32), radius_m=0.01)
    assert inside == {"object_points": 0, "channels_won": 0.0, "action_change": 0.0, "feature_change": 0.0}


def test_the_encoder_sees_the_normalized_cloud_so_the_units_do_not_matter():
    # The same weights with the point normalizer fitted on the same scenes in centimetres from another origin:
    # every figure the same.
    metres = make_tiny_policy()
    rng = np.random.default_rng(0)
    scenes = torch.from_numpy(rng.uniform(0.2, 0.6, (256, 3)).astype(np.float32))
    metres.point_normalizer.fit(scenes)
    centimetres = copy.deepcopy(metres)
    centimetres.point_normalizer.fit(100 * scenes + 37)
    cloud = rng.uniform(0.2, 0.6, (64, 3)).astype(np.float32)
    state = np.zeros(9, np.float32)
    a = pooled.layout_figures(metres, cloud, state, cloud[0], radius_m=0.05)
    b = pooled.layout_figures(centimetres, 100 * cloud + 37, state, 100 * cloud[0] + 37, radius_m=5.0)
    assert a["object_points"] == b["object_points"] > 0 and a["channels_won"] == b["channels_won"]
    assert a["feature_change"] == pytest.approx(b["feature_change"], abs=1e-4)
    assert a["action_change"] == pytest.approx(b["action_change"], abs=1e-4)


def test_with_mean_pooling_an_object_that_wins_no_channel_still_moves_the_action():
    cloud = np.random.default_rng(0).uniform(-0.1, 0.1, (64, 3)).astype(np.float32)
    cloud[:3] = 0.005 * np.eye(3)                                     # a small object in the middle of the cloud
    for pooling, moves in (("max", False), ("max+mean", True)):
        r = pooled.layout_figures(make_tiny_policy(point_pooling=pooling), cloud, np.zeros(9, np.float32),
                                  np.zeros(3, np.float32), radius_m=0.01)
        assert (r["object_points"], r["channels_won"]) == (3, 0.0)
        assert (r["action_change"] > 0) == moves, pooling


def test_the_cli_reads_layouts_of_a_metaworld_task(tiny_checkpoint, tmp_path, capsys):
    out = tmp_path / "p.json"
    assert cli.main(["pooled", "--ckpt", tiny_checkpoint, "--episodes", "2", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert (r["task"], r["layout_stream"], len(r["layouts"]), r["channels"]) == ("door-open", "validation", 2, 32)
    assert all(0 <= row["channels_won"] <= 1 for row in r["layouts"])
    assert json.loads(capsys.readouterr().out)["median"] == r["median"]


@pytest.mark.parametrize("argv, message", [
    (["--task", "adroit-door"], "pooled reads Metaworld's simulator state"),
    (["--episodes", "0"], "--episodes must be >= 1"),
    (["--seeds", "x"], "bad seed list"),
])
def test_bad_arguments_are_one_line(tiny_checkpoint, argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["pooled", "--ckpt", tiny_checkpoint, *argv])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fp-bench pooled: error: ") and message in err and len(err.splitlines()) == 1
