"""`fp-bench probe` end to end on tiny settings, with the real fp-train and fp-eval: the matrix's dataset ->
train -> validation episodes -> JSON.

The figures are checked against the env's episode flags and the validation layout stream, never asserted.
"""
from __future__ import annotations

import json
from dataclasses import replace

import pytest

from flowpolicy.bench import cli, probe, results_matrix
from flowpolicy.bench.results_report import probe_table
from flowpolicy.bench.results_stages import Run, Settings
from flowpolicy.policy import train_cli
from flowpolicy.sim_worker.observation import ObsConfig
from flowpolicy.sim_worker.seeding import layout_seed
from tests.helpers import make_toy_dataset

TINY = ["--preset", "tiny", "--steps", "4", "--batch-size", "8", "--n-points", "64", "--eval-every", "2",
        "--delta-t", "0.05"]


def _args(root, name="tiny", *extra):
    return ["--task", "door-open", "--name", name, "--episodes", "1", "--val-seeds", "0,1",
            "--data-work", str(root / "matrix"), "--work", str(root / "probes"), "--docs", str(root / "docs"), *extra]


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("probe")
    # stands in for the matrix's collected demos: the door-open pipeline's metadata, random frames
    make_toy_dataset(root / "matrix" / "data" / "door-open.zarr", episodes=3, length=20, n_points=64, task="door-open",
                     observation=ObsConfig.for_task("door-open", n_points=64).to_dict())
    assert cli.main(["probe", *_args(root), "--", *TINY]) == 0
    return root


def test_the_probe_scores_the_validation_layouts(root):
    rec = json.loads((root / "docs" / "door-open__flowpolicy__s0__tiny.json").read_text())
    summary = json.loads((root / "probes" / "tiny" / "door-open" / "flowpolicy-s0.validation.json").read_text())
    eps = summary["episodes"]
    assert [e["layout_seed"] for e in eps] == [layout_seed(0, 0, "validation"), layout_seed(1, 0, "validation")]
    v = rec["validation"]
    assert v["layout_stream"] == "validation" and v["episodes"] == 2
    assert v["successes"] == sum(e["success"] for e in eps)
    assert v["success_per_seed"] == {str(s): float(e["success"]) for s, e in zip((0, 1), eps)}
    assert (rec["steps"], rec["batch_size"], rec["delta_t"], rec["method"]) == (4, 8, 0.05, "flowpolicy")
    assert rec["crop"] == list(ObsConfig.for_task("door-open").crop)     # the dataset's, via the checkpoint
    assert rec["checkpoint"]["argmax_search"] == "fp32"                 # fp32 training's, via the checkpoint
    assert [h["step"] for h in rec["history"]] == [2, 4]
    train = rec["commands"]["train"].split()
    for opt, value in zip(TINY[::2], TINY[1::2]):                 # each option once, with the probe's value
        assert train.count(opt) == 1 and train[train.index(opt) + 1] == value
    assert "--rollout-episodes" not in train
    # the probe command carries every setting, so it repeats this probe whatever the matrix's settings are later
    probe_cmd = rec["commands"]["probe"].split()
    settings = probe_cmd[probe_cmd.index("--") + 1:]
    assert probe_cmd[probe_cmd.index("--data-work") + 1] == str(root / "matrix")     # the same demos
    assert not {"--data", "--out", "--method", "--seed"} & set(settings)     # the probe's own options set those
    later = replace(Settings(**results_matrix.SETTINGS), steps=3000, delta_t=0.5, lr=1e-4)
    ckpt = root / "probes" / "tiny" / "door-open" / "flowpolicy-s0.pt"
    repeated = probe.probe_argvs(Run("door-open", "flowpolicy", 0), later, root / "matrix" / "data" / "door-open.zarr",
                                 ckpt, ckpt.with_suffix(".validation.json"), settings)[0]
    parse = train_cli.build_parser().parse_args
    assert parse(repeated) == parse(train[1:])
    trace = root / "probes" / "tiny" / "door-open" / "flowpolicy-s0.validation.trace.npz"
    assert rec["commands"]["eval"].endswith(f"--layouts validation --trace {trace}") and trace.exists()
    # the grasps of its episodes are summed up (the toy demos hold no simulator state, so they have none)
    assert rec["grasp"]["policy"]["all"]["episodes"] == 2 and "demos" not in rec["grasp"]


def test_a_second_call_reuses_the_probe_and_other_settings_are_refused(root, capsys):
    ckpt = root / "probes" / "tiny" / "door-open" / "flowpolicy-s0.pt"
    before = ckpt.stat().st_mtime_ns
    assert probe.main(_args(root) + ["--", *TINY]) == 0
    assert ckpt.stat().st_mtime_ns == before
    capsys.readouterr()
    assert probe.main(_args(root) + ["--", *TINY[:-1], "0.1"]) == 2      # same name, another delta_t
    err = capsys.readouterr().err.strip()
    assert err.startswith("fp-bench probe: error: ") and "delta_t 0.05 != 0.1" in err and len(err.splitlines()) == 1
    assert "trained with other settings" in err and "choose another --name" in err
    assert probe.main(_args(root) + ["--", *TINY, "--prediction", "sample"]) == 2   # another network output
    assert "prediction velocity != sample" in capsys.readouterr().err
    assert probe.main(_args(root) + ["--", *TINY, "--pair-limit", "segment"]) == 2   # pairs kept in a segment
    assert "pair_limit end != segment" in capsys.readouterr().err
    assert probe.main(_args(root) + ["--", *TINY, "--alpha", "0.01"]) == 2   # another velocity-term weight
    assert "alpha 1e-05 != 0.01" in capsys.readouterr().err
    assert probe.main(_args(root) + ["--", *TINY, "--augment-shift", "0.02"]) == 2   # moved training scenes
    assert "augment_shift 0.0 != 0.02" in capsys.readouterr().err
    assert ckpt.stat().st_mtime_ns == before


def test_action_steps_score_the_same_checkpoint_beside_its_probe(root):
    ckpt = root / "probes" / "tiny" / "door-open" / "flowpolicy-s0.pt"
    before = ckpt.stat().st_mtime_ns
    assert probe.main(_args(root, "tiny", "--action-steps", "1") + ["--", *TINY]) == 0
    assert ckpt.stat().st_mtime_ns == before                        # evaluated again, not trained again
    rec = json.loads((root / "docs" / "door-open__flowpolicy__s0__tiny-act1.json").read_text())
    summary = json.loads((root / "probes" / "tiny" / "door-open" / "flowpolicy-s0.validation-act1.json").read_text())
    assert (rec["name"], rec["action_steps"], summary["policy"]["executed_steps"]) == ("tiny-act1", 1, 1)
    assert rec["validation"]["successes"] == sum(e["success"] for e in summary["episodes"])
    assert rec["commands"]["eval"].endswith("--action-steps 1")
    probe_cmd = rec["commands"]["probe"].split()
    assert (probe_cmd[probe_cmd.index("--name") + 1], probe_cmd[probe_cmd.index("--action-steps") + 1]) == ("tiny", "1")
    row = next(r for r in probe_table([rec]) if "tiny-act1" in r)
    assert "/ 1 of 3 |" in row


def test_override_names_each_option_once_with_the_extra_value():
    base = ["--data", "d", "--steps", "1000", "--no-progress", "--resume"]
    assert probe.override(base, ["--steps", "4000", "--delta-t", "0.1", "--resume", "--lr", "-1"]) == \
        ["--data", "d", "--no-progress", "--steps", "4000", "--delta-t", "0.1", "--resume", "--lr", "-1"]
    assert probe.without(base, probe.OWN) == ["--steps", "1000", "--no-progress", "--resume"]


def test_list_prints_the_recorded_probes(root, capsys):
    assert probe.main(["--list", "--docs", str(root / "docs")]) == 0
    out = capsys.readouterr().out
    # the table plane is cropped; 2 demos (3 toy episodes, one held out), 64 points, the default history of 2,
    # horizon 4, 3 actions executed per call
    assert "| door-open | flowpolicy | tiny | no | 2 / 64 / 2 / 4 / 3 | 0 | 4 | 8 | 0.001 | 0.05 |" in out


def test_a_record_without_its_spec_reads_it_from_its_commands(root):
    rec = json.loads((root / "docs" / "door-open__flowpolicy__s0__tiny.json").read_text())
    assert (rec["n_points"], rec["n_obs_steps"], rec["horizon"], rec["n_action_steps"]) == (64, 2, 4, 4)
    assert rec["demos"] == 2
    old = {k: v for k, v in rec.items() if k not in ("demos", "n_points", "n_obs_steps", "horizon", "n_action_steps")}
    old["commands"] = {**rec["commands"], "collect": "fp-collect --task door-open --episodes 11 --n-points 96",
                       "train": "fp-train --data d.zarr --out p.pt --steps 4 --n-obs-steps 4 --horizon 8 --n-action-steps 3"}
    assert "| no | 10 / 96 / 4 / 8 / 3 | 0 | 4 |" in probe_table([old])[-1]


def test_the_table_names_a_probe_s_non_default_flow_settings(root):
    rec = json.loads((root / "docs" / "door-open__flowpolicy__s0__tiny.json").read_text())
    assert "| 0.05 |" in probe_table([rec])[-1]
    rec = {**rec, "prediction": "sample", "num_segments": 1, "pair_limit": "segment"}
    assert "| 0.05, predicts the sample, 1 segment, pairs within their segment |" in probe_table([rec])[-1]
    assert "| 0.05, 3 segments, pairs within their segment |" in probe_table([{**rec, "num_segments": 3,
                                                                              "prediction": "velocity"}])[-1]
    assert rec["augment_shift"] == 0.0 and ", shift" not in probe_table([rec])[-1]
    assert probe_table([{**rec, "augment_shift": 0.02}])[-1].endswith(" min, shift 2 cm |")
    assert rec["point_pooling"] == "max" and "pooled" not in probe_table([rec])[-1]
    assert probe_table([{**rec, "point_pooling": "max+mean"}])[-1].endswith(" min, max+mean-pooled |")
    assert rec.get("point_encoding", "xyz") == "xyz" and "features" not in probe_table([rec])[-1]
    assert probe_table([{**rec, "point_encoding": "fourier"}])[-1].endswith(" min, fourier features |")
    assert probe_table([{**rec, "point_encoding": "fourier", "fourier_octaves": 4}])[-1].endswith(
        " min, fourier features (4 octaves) |")
    assert "frame" not in probe_table([rec])[-1]
    assert probe_table([{**rec, "point_encoding": "fourier", "point_frame": "hand"}])[-1].endswith(
        " min, fourier features, hand frame |")
    assert rec["compile_search"] is False and "compiled" not in probe_table([rec])[-1]
    assert probe_table([{**rec, "compile_search": True}])[-1].endswith(" min, compiled search |")
    old = {k: v for k, v in rec.items() if k != "compile_search"}       # a record from before the field
    old["commands"] = {**rec["commands"], "train": rec["commands"]["train"] + " --compile-search"}
    assert probe_table([old])[-1].endswith(" min, compiled search |")
    assert "| 0.05, alpha 0.01 |" in probe_table([{**rec, "alpha": 0.01, "prediction": "velocity", "num_segments": 2,
                                                   "pair_limit": "end"}])[-1]


def exit_code(argv: list[str]) -> int:
    try:
        return probe.main(argv)
    except SystemExit as e:                      # argparse's own refusals
        return e.code


@pytest.mark.parametrize("argv, message", [
    (["--task", "door-open"], "--task and --name are required"),
    (["--task", "door-open", "--name", "../x"], "bad probe name"),
    (["--task", "door-open", "--name", "x", "--val-seeds", "a"], "bad seed list"),
    (["--task", "shelf-place", "--name", "x"], "shelf-place is a test task"),
    (["--task", "juggle", "--name", "x"], "unknown task 'juggle'"),
    (["--task", "door-open", "--name", "x", "--method", "dp3"], "invalid choice: 'dp3'"),
    (["--task", "door-open", "--name", "x", "--demos", "0"], "expected a whole number >= 1, got '0'"),
])
def test_bad_arguments_are_one_line(tmp_path, argv, message, capsys):
    assert exit_code(argv + ["--docs", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("fp-bench probe: error: ") and message in err and len(err.splitlines()) == 1


def test_a_corrupt_probe_json_is_one_clear_error(tmp_path, capsys):
    (tmp_path / "door-open__ddim__s0__x.json").write_text('{"name": "x"}')
    assert probe.main(["--list", "--docs", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "door-open__ddim__s0__x.json: not a result record (no " in err and len(err.splitlines()) == 1


def test_the_declared_split_is_disjoint_and_covers_every_group():
    from flowpolicy.bench.results_matrix import DEV_TASKS, RUNS, TEST_TASKS
    from flowpolicy.bench.results_stages import parse_run
    from flowpolicy.sim_worker.tasks import resolve_task

    assert not set(DEV_TASKS) & set(TEST_TASKS) and {parse_run(r).task for r in RUNS} <= set(DEV_TASKS)
    groups = ("easy", "medium", "hard", "very hard")
    assert len(TEST_TASKS) >= 10 and all(list(TEST_TASKS.values()).count(g) >= 2 for g in groups)
    assert set(DEV_TASKS.values()) | set(TEST_TASKS.values()) == set(groups)
    for task in [*DEV_TASKS, *TEST_TASKS]:
        assert resolve_task(task).kind == "metaworld"


def test_a_probe_of_another_point_count_collects_its_own_demos(tmp_path):
    calls = {}

    def collect(argv):
        calls["fp-collect"] = argv
        out = argv[argv.index("--out") + 1]
        make_toy_dataset(out, episodes=3, length=20, n_points=96, task="door-open",
                         observation=ObsConfig.for_task("door-open", n_points=96).to_dict())
        return 0

    def train(argv):
        calls["fp-train"] = argv
        return 3                                   # stop here: what was collected and trained on is the point

    s = Settings(**results_matrix.SETTINGS)
    with pytest.raises(probe.ResultsError, match="fp-train exited with status 3"):
        probe.run_probe(Run("door-open", "flowpolicy", 0), s, "pts96", tmp_path / "matrix", tmp_path / "probes",
                        tmp_path / "docs", ["--n-points", "96"], {"fp-collect": collect, "fp-train": train},
                        log=lambda line: None)
    collected = calls["fp-collect"]
    assert collected[collected.index("--n-points") + 1] == "96"
    data = tmp_path / "matrix" / "data" / "door-open-96pts.zarr"
    assert (data / "data").is_dir() and not (tmp_path / "matrix" / "data" / "door-open.zarr").exists()
    trained = calls["fp-train"]
    assert trained[trained.index("--data") + 1] == str(data) and trained.count("--n-points") == 1


@pytest.mark.parametrize("demos, extra, name", [(20, [], "door-open-20demos.zarr"),
                                                (20, ["--n-points", "96"], "door-open-96pts-20demos.zarr")])
def test_a_probe_of_another_number_of_demos_collects_its_own(tmp_path, demos, extra, name):
    calls = {}

    def collect(argv):
        calls["fp-collect"] = argv
        out = argv[argv.index("--out") + 1]
        n = int(argv[argv.index("--n-points") + 1])
        make_toy_dataset(out, episodes=3, length=20, n_points=n, task="door-open",
                         observation=ObsConfig.for_task("door-open", n_points=n).to_dict())
        return 0

    def train(argv):
        calls["fp-train"] = argv
        return 3

    s = Settings(**results_matrix.SETTINGS)
    with pytest.raises(probe.ResultsError, match="fp-train exited with status 3"):
        probe.run_probe(Run("door-open", "flowpolicy", 0), s, "d20", tmp_path / "matrix", tmp_path / "probes",
                        tmp_path / "docs", extra, {"fp-collect": collect, "fp-train": train},
                        log=lambda line: None, demos=demos)
    collected = calls["fp-collect"]
    assert collected[collected.index("--episodes") + 1] == str(demos + 1)        # the demos and one held out
    assert collected[collected.index("--seed") + 1] == str(s.demo_seed)          # the matrix's layouts first
    trained = calls["fp-train"]
    assert trained[trained.index("--data") + 1] == str(tmp_path / "matrix" / "data" / name)
    assert probe.probe_data("door-open", s, tmp_path / "matrix", [], s.demos)[1].name == "door-open.zarr"
