"""fp-bench grasp: the first close of the gripper, the hand's distance to the object there, and the lift, read
from a trace and from a dataset laid out alike."""
from __future__ import annotations

import json

import numpy as np
import pytest
import zarr

from flowpolicy.bench import cli, grasp
from flowpolicy.sim_worker.trace import Trace


def _episode(close_at: int, offset_xy: tuple[float, float], lift: float, steps: int = 6, obj_xy=(0.1, 0.6)):
    """A 39-D state stream: the object at `obj_xy`, 2 cm up, the hand `offset_xy` from it and 5 cm above; the
    gripper closes from step `close_at` on, and the object then rises by `lift` m."""
    state, action = np.zeros((steps, 39), np.float32), np.zeros((steps, 4), np.float32)
    state[:, 4:7] = (*obj_xy, 0.02)
    state[:, 0:3] = (obj_xy[0] + offset_xy[0], obj_xy[1] + offset_xy[1], 0.07)
    action[:, 3] = -1.0
    action[close_at:, 3] = 1.0
    state[close_at + 1:, 6] += lift
    return state, action


def test_the_first_close_and_the_lift_are_read_per_episode():
    row = grasp.grasp_of(*_episode(2, (0.03, 0.04), 0.05), lift_m=0.02)
    assert row == {"close_step": 2, "xy_cm": 5.0, "above_cm": 5.0, "lifted": True, "hand_xy_cm": [13.0, 64.0],
                   "object_start_xy_cm": [10.0, 60.0]}
    assert grasp.grasp_of(*_episode(2, (0.0, 0.01), 0.01), lift_m=0.02)["lifted"] is False
    state, action = _episode(2, (0, 0), 0)
    action[:, 3] = -1
    assert grasp.grasp_of(state, action, 0.02) == {"close_step": None, "xy_cm": None, "above_cm": None, "lifted": False,
                                                   "hand_xy_cm": None, "object_start_xy_cm": [10.0, 60.0]}


def test_the_slope_says_whether_the_close_point_follows_the_object():
    layouts = [(0.0, 0.6), (0.1, 0.65), (-0.1, 0.7), (0.05, 0.55)]
    following = [grasp.grasp_of(*_episode(2, (0.01, 0.0), 0.05, obj_xy=xy), 0.02) for xy in layouts]
    f = grasp.follows(following)
    assert f["slope_xy"] == [1.0, 1.0] and f["hand_std_xy_cm"] == f["object_std_xy_cm"]
    fixed = []
    for xy in layouts:                      # the hand closes at (0, 0.6) wherever the object is
        state, action = _episode(2, (0.0, 0.0), 0.0, obj_xy=xy)
        state[:, 0:2] = (0.0, 0.6)
        fixed.append(grasp.grasp_of(state, action, 0.02))
    f = grasp.follows(fixed)
    assert f["slope_xy"] == [0.0, 0.0] and f["hand_std_xy_cm"] == [0.0, 0.0] and f["hand_mean_xy_cm"] == [0.0, 60.0]
    assert grasp.follows(fixed[:2]) is None


def test_the_cli_sets_a_trace_beside_the_demos(tmp_path, capsys):
    trace = Trace()
    for i, (off, lift, ok) in enumerate([((0.01, 0), 0.05, True), ((0.03, 0), 0.0, False), ((0.05, 0), 0.0, False)]):
        for s, a in zip(*_episode(1, off, lift)):
            trace.step(s, a)
        trace.end_episode(0, i, 100 + i, ok)
    trace.save(tmp_path / "t.npz")
    demos = zarr.open_group(str(tmp_path / "d.zarr"), mode="w")
    (s1, a1), (s2, a2) = _episode(3, (0.004, 0.003), 0.05), _episode(2, (0.0, 0.01), 0.05)
    demos.create_array("data/full_state", data=np.concatenate([s1, s2]))
    demos.create_array("data/action", data=np.concatenate([a1, a2]))
    demos.create_array("meta/episode_ends", data=np.array([6, 12], np.int64))
    out = tmp_path / "g.json"
    assert cli.main(["grasp", "--trace", str(tmp_path / "t.npz"), "--demos", str(tmp_path / "d.zarr"),
                     "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["summary"]["successes"] == {"episodes": 1, "closed": 1, "lifted": 1, "xy_cm_median": 1.0,
                                         "xy_cm_range": [1.0, 1.0]}
    assert r["summary"]["failures"]["xy_cm_median"] == 4.0 and r["summary"]["failures"]["lifted"] == 0
    assert [e["close_step"] for e in r["demo_episodes"]] == [3, 2]
    assert r["demo_summary"]["all"] == {"episodes": 2, "closed": 2, "lifted": 2, "xy_cm_median": 0.75, "xy_cm_range": [0.5, 1.0]}
    assert r["demo_summary"]["follows"] is None and r["summary"]["follows"]["slope_xy"] == [None, None]
    assert json.loads(capsys.readouterr().out)["summary"] == r["summary"]       # the printed summary is the file's


@pytest.mark.parametrize("make, message", [
    (lambda p: p.write_text("no zip"), "not a readable .npz"),
    (lambda p: np.savez(p, full_state=np.zeros((3, 24)), action=np.zeros((3, 4)), episode_ends=np.array([3])),
     "full_state of shape (3, 24), expected (T, 39)"),
])
def test_bad_traces_are_one_line(tmp_path, make, message, capsys):
    make(tmp_path / "t.npz")
    assert cli.main(["grasp", "--trace", str(tmp_path / "t.npz")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fp-bench grasp: error: ") and message in err and len(err.splitlines()) == 1


def test_demos_without_simulator_state_are_one_line(tmp_path, capsys):
    trace = Trace()
    for s, a in zip(*_episode(1, (0, 0), 0)):
        trace.step(s, a)
    trace.end_episode(0, 0, 0, False)
    trace.save(tmp_path / "t.npz")
    zarr.open_group(str(tmp_path / "d.zarr"), mode="w").create_array("data/action", data=np.zeros((3, 4)))
    assert cli.main(["grasp", "--trace", str(tmp_path / "t.npz"), "--demos", str(tmp_path / "d.zarr")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fp-bench grasp: error: demos ") and "not a collected dataset with full_state" in err
    assert len(err.splitlines()) == 1
