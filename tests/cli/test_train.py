"""fp-train (flowpolicy.cli.train): the training command with in-training simulator rollouts."""

import json

import pytest
import torch

from flowpolicy.cli import train as fp_train
from flowpolicy.policy import train_cli
from flowpolicy.policy.checkpoint import load_checkpoint
from tests.helpers import make_toy_dataset


def test_the_policy_packages_own_command_knows_no_rollout_flags(tmp_path, capsys):
    """policy/train_cli is fp-train without the simulator: a rollout flag there is a usage error."""
    data = make_toy_dataset(tmp_path / "toy.zarr", episodes=2, length=10, n_points=32)
    with pytest.raises(SystemExit) as e:
        train_cli.main(["--data", str(data), "--out", str(tmp_path / "m.pt"), "--rollout-episodes", "1"])
    assert e.value.code == 2 and "--rollout-episodes" in capsys.readouterr().err
    assert any(a.dest == "rollout_layouts" for a in fp_train.build_parser()._actions)


def test_fp_train_records_rollout_success_and_keeps_it_out_of_the_training_time(tmp_path, monkeypatch):
    data = make_toy_dataset(tmp_path / "toy.zarr", episodes=3, length=20, n_points=32, task="door-open")
    out = tmp_path / "m.pt"
    # A fake clock: every reading advances 1 ms, and a rollout takes 1000 s of it.
    import flowpolicy.sim_worker.train_rollouts as tr
    import flowpolicy.policy.train as train_mod
    clock = {"now": 0.0}

    def perf_counter():
        clock["now"] += 1e-3
        return clock["now"]

    real_hook = tr.rollout_hook

    def slow_hook(*a, **k):
        hook = real_hook(*a, **k)

        def timed(step, policy):
            clock["now"] += 1000.0
            return hook(step, policy)
        return timed

    monkeypatch.setattr(train_mod.time, "perf_counter", perf_counter)
    monkeypatch.setattr(fp_train, "rollout_hook", slow_hook)
    rc = fp_train.main(["--data", str(data), "--out", str(out), "--preset", "tiny", "--steps", "4",
                         "--batch-size", "8", "--eval-every", "2", "--rollout-episodes", "1", "--no-progress"])
    assert rc == 0
    st = torch.load(out.with_name(out.name + ".state"), weights_only=True)
    hist = json.loads(st["history"])
    assert [r["step"] for r in hist] == [2, 4]
    assert all(r["success"] in (0.0, 1.0) for r in hist)          # one real episode each
    assert load_checkpoint(out).provenance["train_seconds"] < 1000


def test_fp_train_refuses_rollouts_of_an_unknown_task_before_training(tmp_path, capsys):
    data = make_toy_dataset(tmp_path / "toy.zarr", episodes=2, length=10, n_points=32, task="no-such-task")
    out = tmp_path / "m.pt"
    with pytest.raises(SystemExit) as e:
        fp_train.main(["--data", str(data), "--out", str(out), "--preset", "tiny", "--steps", "2",
                        "--rollout-episodes", "1", "--no-progress"])
    assert e.value.code != 0
    err = capsys.readouterr().err.strip()
    assert err.startswith("fp-train: ") and "no-such-task" in err and len(err.splitlines()) == 1
    assert not out.exists()
