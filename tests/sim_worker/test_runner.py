"""Episode runner: the success flag is real, layouts follow the seeds, histories are consecutive
frames, bad policy output is refused, summaries have the documented keys, videos are written."""

import numpy as np
import pytest

from flowpolicy.sim_worker.baselines import ExpertPolicy, RandomPolicy
from flowpolicy.sim_worker.runner import EpisodeRunner, PolicyOutputError, run_episodes
from flowpolicy.sim_worker.seeding import layout_seed

SUMMARY_KEYS = {"success_rate", "episodes", "latency_ms", "task", "seeds"}


@pytest.fixture(scope="module")
def runner():
    r = EpisodeRunner("button-press-wall", max_steps=120)
    yield r
    r.close()


def test_expert_reaches_success_random_does_not(runner):
    good = runner.run_episode(ExpertPolicy(runner.env), 0, 0)
    assert good.success and good.first_success_step == good.length < 120
    bad = runner.run_episode(RandomPolicy(4, seed=0), 0, 0)
    assert not bad.success and bad.length == 120 and bad.first_success_step is None
    assert bad.policy_calls == 40                      # chunks of 3 actions
    assert good.layout_seed == bad.layout_seed == layout_seed(0, 0, "eval")


class Recording:
    """A test policy that records what the runner feeds it: n_obs_steps 2, chunks of 3."""

    n_obs_steps = 2

    def __init__(self, env):
        self.env, self.log = env, []

    def reset(self):
        self.log.append(("reset", None))

    def observe(self, points, agent_pos):
        self.log.append(("observe", self.env.env.curr_path_length))

    def act(self, points, agent_pos):
        assert points.shape == (512, 3) and agent_pos.shape == (9,)
        self.log.append(("act", self.env.env.curr_path_length))
        return np.zeros((3, 4), np.float32)


def test_history_gets_the_frames_just_before_each_call(runner):
    p = Recording(runner.env)
    r = runner.run_episode(p, 0, 1)
    assert r.length == 120 and r.policy_calls == 40
    log = p.log[1:]
    assert log[0] == ("act", 0)
    # after that, per chunk: the frame after step 2 is pushed, the frame after step 3 is acted on
    assert log[1:5] == [("observe", 2), ("act", 3), ("observe", 5), ("act", 6)]


class EveryFrame(Recording):
    """A served policy's interface: every frame between calls, and the outcome at the end."""

    observe_every_frame = True

    def end_episode(self, success):
        self.log.append(("end", success))


class OutcomeExpert(ExpertPolicy):
    def end_episode(self, success):
        self.outcome = success


def test_a_policy_that_asks_gets_every_frame_and_hears_each_outcome(runner):
    p = EveryFrame(runner.env)
    r = runner.run_episode(p, 0, 1)
    assert r.length == 120 and r.policy_calls == 40
    log = p.log[1:]
    assert log[:7] == [("act", 0), ("observe", 1), ("observe", 2), ("act", 3), ("observe", 4), ("observe", 5),
                       ("act", 6)]
    assert sorted(t for kind, t in log if kind in ("act", "observe")) == list(range(120))   # each frame once
    assert log[-1] == ("end", False)
    expert = OutcomeExpert(runner.env)
    assert runner.run_episode(expert, 0, 0).success and expert.outcome is True


class Broken:
    def __init__(self, out):
        self.out = out

    def reset(self):
        pass

    def act(self, points, agent_pos):
        return self.out


@pytest.mark.parametrize("out, match", [(np.zeros((3, 5)), r"shape \(3, 5\)"), (np.full((2, 4), np.nan), "non-finite")])
def test_bad_policy_output_is_refused(runner, out, match):
    with pytest.raises(PolicyOutputError, match=match):
        runner.run_episode(Broken(out), 0, 0)


def test_summary_keys_seeds_and_video(tmp_path):
    video = tmp_path / "ep.gif"
    s = run_episodes("reach", RandomPolicy(4, chunk=4), seeds=[3, 4], episodes=1, max_steps=12, record=str(video))
    assert SUMMARY_KEYS <= set(s)
    assert s["seeds"] == [3, 4] and s["task"] == "reach" and s["n_episodes"] == 2
    assert [e["layout_seed"] for e in s["episodes"]] == [layout_seed(3, 0), layout_seed(4, 0)]
    assert all({"success", "length"} <= set(e) for e in s["episodes"])
    assert set(s["latency_ms"]) >= {"p50", "p90", "p99"} and s["latency_ms"]["n"] == 6
    assert 0.0 <= s["success_rate"] <= 1.0 and s["history"] == "per-call"
    import imageio.v2 as imageio

    frames = imageio.mimread(video)
    assert len(frames) == 13 and frames[0].shape[:2] == (256, 256)   # the reset frame + 12 steps


@pytest.mark.slow
def test_expert_succeeds_on_the_five_reference_tasks():
    """The scripted expert, through the full runner, on fresh evaluation layouts (about a minute)."""
    from flowpolicy.sim_worker.expert_check import DEFAULT_TASKS, check

    for task in DEFAULT_TASKS.split(","):
        s = check(task, episodes=5, seed=0)
        assert s["success_rate"] >= 0.6, (task, s["success_rate"])


def test_record_failures_keeps_only_failed_episodes(tmp_path, monkeypatch):
    """Episode 0 counts as a success (its outcome is overridden), episodes 1 and 2 fail: with
    record_failures and record_episodes 1 the video holds episode 1 alone."""
    import dataclasses

    real = EpisodeRunner.run_episode

    def outcome_by_episode(self, policy, seed, episode, **kw):
        return dataclasses.replace(real(self, policy, seed, episode, **kw), success=episode == 0)

    monkeypatch.setattr(EpisodeRunner, "run_episode", outcome_by_episode)
    video = tmp_path / "failures.gif"
    s = run_episodes("reach", RandomPolicy(4, chunk=4), seeds=[3], episodes=3, max_steps=12, record=str(video),
                     record_episodes=1, record_failures=True)
    assert [e["success"] for e in s["episodes"]] == [True, False, False]
    assert s["recorded_episodes"] == [{"seed": 3, "episode": 1}] and s["record"] == str(video)
    import imageio.v2 as imageio

    assert len(imageio.mimread(video)) == 13                      # one episode: its reset frame + 12 steps

    none = tmp_path / "none.gif"
    monkeypatch.setattr(EpisodeRunner, "run_episode", lambda self, *a, **kw: dataclasses.replace(
        real(self, *a, **kw), success=True))
    s = run_episodes("reach", RandomPolicy(4, chunk=4), seeds=[3], episodes=2, max_steps=12, record=str(none),
                     record_failures=True)
    assert s["recorded_episodes"] == [] and s["record"] is None and not none.exists()


def test_a_png_record_is_a_contact_sheet_with_a_row_per_episode(tmp_path):
    import imageio.v2 as imageio

    from flowpolicy.sim_worker.video import SHEET_COLUMNS

    sheet = tmp_path / "sheet.png"
    s = run_episodes("reach", RandomPolicy(4, chunk=4), seeds=[3], episodes=3, max_steps=8, record=str(sheet),
                     record_episodes=2)
    assert s["recorded_episodes"] == [{"seed": 3, "episode": 0}, {"seed": 3, "episode": 1}]
    assert imageio.imread(sheet).shape == (2 * 128, SHEET_COLUMNS * 128, 3)   # half-size frames of 256


def test_a_record_path_of_another_kind_is_refused(tmp_path):
    with pytest.raises(ValueError, match="needs a .mp4, .gif or .png path"):
        run_episodes("reach", RandomPolicy(4), seeds=[0], episodes=1, max_steps=2, record=str(tmp_path / "x.avi"))
