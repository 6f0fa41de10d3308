"""fp-bench sight: the points of the policy's cloud near a Metaworld task's object and goal, on real layouts."""
from __future__ import annotations

import json

import numpy as np
import pytest

from flowpolicy.bench import cli, sight


def test_near_counts_the_points_inside_the_radius():
    pts = np.array([[0, 0, 0], [0.02, 0, 0], [0, 0.05, 0]], np.float32)
    assert sight.near(pts, np.zeros(3), 0.03) == 2 and sight.near(pts, np.array([9.0, 9, 9]), 0.03) == 0


def test_the_hole_under_the_crop_is_not_seen_and_the_goal_marker_follows_the_goal_after_a_step(tmp_path, capsys):
    out = tmp_path / "sight.json"
    assert cli.main(["sight", "--tasks", "hand-insert,push", "--episodes", "2", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    hand, push = r["tasks"]["hand-insert"], r["tasks"]["push"]
    # hand-insert's goal is a hole 2 cm below the table top, under the crop's floor: no point on any layout
    assert hand["goal_points"] == hand["goal_points_after_step"] == [0, 0] and min(hand["object_points"]) >= 1
    assert max(hand["goal_moves_cm"]) > 1
    # push's goal is a marker on the table: seen once a step has put it there, elsewhere on the frame after reset
    assert min(push["goal_points_after_step"]) >= 1
    assert min(push["marker_off_cm"]) > 1 and all(row["marker_off_cm_after_step"] == 0 for row in push["layouts"])
    assert capsys.readouterr().out.startswith("hand-insert: object moves ")


@pytest.mark.parametrize("argv, message", [
    (["--tasks", "adroit-door"], "sight reads Metaworld's simulator state"),
    (["--tasks", "no-such-task"], "no-such-task"),
    (["--tasks", "push", "--episodes", "0"], "--episodes must be >= 1"),
])
def test_bad_arguments_are_one_line(argv, message, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["sight", *argv])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fp-bench sight: error: ") and message in err and len(err.splitlines()) == 1
