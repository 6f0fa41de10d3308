"""fp-eval --trace: every executed step's simulator state and action, laid out like a dataset's arrays."""

import numpy as np
import pytest

from flowpolicy.sim_worker.baselines import ExpertPolicy, RandomPolicy
from flowpolicy.sim_worker.envs import make_env
from flowpolicy.sim_worker.runner import run_episodes
from flowpolicy.sim_worker.seeding import layout_seed
from flowpolicy.sim_worker.trace import load_trace


def test_the_trace_holds_each_executed_step(tmp_path):
    path = tmp_path / "new" / "t.npz"                                  # its folder is made
    s = run_episodes("button-press-wall", RandomPolicy(4, seed=1), seeds=[0], episodes=2, max_steps=9, trace=str(path))
    t = load_trace(path)
    lengths = [e["length"] for e in s["episodes"]]
    assert t["episode_ends"].tolist() == np.cumsum(lengths).tolist() and s["trace"] == str(path)
    assert t["full_state"].shape == (sum(lengths), 39) and t["action"].shape == (sum(lengths), 4)
    assert np.abs(t["action"]).max() <= 1.0                      # what was executed, clipped to the box
    assert t["layout_seed"].tolist() == [layout_seed(0, i, "eval") for i in range(2)]
    env = make_env("button-press-wall")                         # the first state is the layout's, before any step
    env.reset(layout_seed(0, 1, "eval"))
    np.testing.assert_allclose(t["full_state"][lengths[0]], env.full_state(), atol=1e-6)
    env.close()


def test_the_trace_marks_which_episodes_succeeded(tmp_path):
    from flowpolicy.sim_worker.runner import EpisodeRunner
    from flowpolicy.sim_worker.trace import Trace
    runner, trace = EpisodeRunner("button-press-wall", max_steps=120), Trace()
    try:
        good = runner.run_episode(ExpertPolicy(runner.env), 0, 0, trace=trace)   # the expert reads the runner's env
        bad = runner.run_episode(RandomPolicy(4, seed=0), 0, 1, trace=trace)
    finally:
        runner.close()
    trace.save(tmp_path / "t.npz")
    t = load_trace(tmp_path / "t.npz")
    assert (good.success, bad.success) == (True, False) and t["success"].tolist() == [True, False]
    assert t["episode_ends"].tolist() == [good.length, good.length + bad.length]


def test_bad_trace_paths_and_files_are_one_clear_error(tmp_path):
    with pytest.raises(ValueError, match="expected a .npz path"):
        run_episodes("button-press-wall", RandomPolicy(4), seeds=[0], episodes=1, max_steps=3, trace=str(tmp_path / "t.txt"))
    (tmp_path / "bad.npz").write_text("not a zip")
    with pytest.raises(ValueError, match="not a readable .npz"):
        load_trace(tmp_path / "bad.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a trace \\(no action, episode_ends, full_state\\)"):
        load_trace(tmp_path / "other.npz")
