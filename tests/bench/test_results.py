"""`fp-bench results` on a tmp matrix: collect -> train -> eval -> JSON -> report tables -> ship.

fp-train is the real one (tiny preset, a few steps, on a toy dataset that stands in for fp-collect's); the
simulator stages are fakes passed in as `commands`, so their figures are known: seed 0's episode succeeds and
seed 1's fails, for the policy and the expert alike.
"""
from __future__ import annotations

import calendar
import contextlib
import io
import itertools
import json
import re
import time
import types
from pathlib import Path

import pytest

from flowpolicy.bench import results, results_matrix, results_report, results_stages
from flowpolicy.bench.results import project_commands, run_lock
from flowpolicy.bench.results_stages import EXPERT, Run, Settings, parse_run, record_settings
from flowpolicy.sim_worker.observation import ObsConfig
from tests.helpers import make_toy_dataset

REPO = Path(__file__).resolve().parents[2]
TINY = ["--preset", "tiny", "--steps", "4", "--batch-size", "8", "--n-points", "64", "--demos", "2", "--episodes", "1",
        "--eval-seeds", "0,1", "--max-steps", "100", "--eval-every", "2", "--threads", "1", "--rollout-episodes", "0"]
RUN = "door-open/flowpolicy/s0"


def _value(argv: list[str], flag: str) -> str:
    return argv[argv.index(flag) + 1]


class Fakes(dict):
    """The stage programs: a toy fp-collect, the real fp-train, fakes of fp-eval and the expert; `calls` logs them."""

    def __init__(self):
        self.calls: list[str] = []
        real = project_commands()
        super().__init__({"fp-collect": self.collect, "fp-train": real["fp-train"], "fp-eval": self.eval,
                          EXPERT: self.expert})
        for prog in list(self):
            self[prog] = self._logged(prog, self[prog])

    def _logged(self, prog, fn):
        def call(argv):
            self.calls.append(prog)
            return fn(argv)
        return call

    @staticmethod
    def collect(argv):
        task = _value(argv, "--task")
        out = make_toy_dataset(_value(argv, "--out"), episodes=int(_value(argv, "--episodes")), length=20, n_points=64,
                               task=task, observation=ObsConfig.for_task(task, n_points=64).to_dict())
        import zarr
        zarr.open_group(str(out), mode="r+").attrs["state_xyz"] = [[0, 1, 2], [3, 4, 5], [6, 7, 8]]   # as fp-collect
        return 0

    @staticmethod
    def eval(argv):
        seeds = [int(s) for s in _value(argv, "--seeds").split(",")]
        eps = [{"seed": s, "episode": 0, "success": s == 0} for s in seeds]
        Path(_value(argv, "--json")).write_text(json.dumps({
            "per_seed_success_rate": {str(s): float(s == 0) for s in seeds}, "episodes": eps,
            "layout_stream": _value(argv, "--layouts") if "--layouts" in argv else "eval",
            "latency_ms": {"p50": 1.5, "p90": 2.0, "p99": 3.0, "mean": 1.6},
            "history": "per-call" if "--history" in argv else "consecutive"}))
        return 0

    @staticmethod
    def expert(argv):
        seed = _value(argv, "--seed")
        summary = {"per_seed_success_rate": {seed: float(seed == "0")}, "n_episodes": int(_value(argv, "--episodes"))}
        Path(_value(argv, "--json")).write_text(json.dumps({_value(argv, "--tasks"): summary}))
        return 0


def _args(root: Path, *extra: str) -> list[str]:
    return ["--work", str(root / "work"), "--docs", str(root / "docs"), "--report", str(root / "RESULTS.md"),
            "--ship", f"{RUN}={root / 'ship' / 'door-open.pt'}", *TINY, *extra]


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    root = tmp_path_factory.mktemp("results")
    (root / "RESULTS.md").write_text("# Results\n\nWritten by people.\n\n<!-- fp-bench results: summary -->\nold\n"
                                     "<!-- end of fp-bench results: summary -->\n\nMore prose.\n")
    fakes, log = Fakes(), io.StringIO()
    with contextlib.redirect_stdout(log):
        assert results.main(_args(root, "--runs", RUN), commands=fakes) == 0
    (root / "calls.json").write_text(json.dumps(fakes.calls))
    (root / "log.txt").write_text(log.getvalue())
    return root


def _record(root: Path) -> dict:
    return json.loads((root / "docs" / "door-open__flowpolicy__s0.json").read_text())


def test_each_stage_runs_once_and_the_log_says_how_long_a_run_took(pipeline):
    assert json.loads((pipeline / "calls.json").read_text()) == \
        ["fp-collect", "fp-train", "fp-eval", EXPERT, EXPERT, "fp-eval"]     # the last: the shipped file, per call
    log = (pipeline / "log.txt").read_text()
    assert re.search(rf"^== {RUN} \(started \d\d:\d\d UTC\)$", log, re.M)
    assert re.search(rf"^{RUN}: success 0.500 \(1/2, 95% CI 0.09-0.91; std over env seeds 0.500\), \d+ s training, "
                     rf"\d+\.\d min in all$", log, re.M)
    assert f"  $ fp-train --data {pipeline}/work/data/door-open.zarr " in log      # each stage's command line


def test_the_record_holds_the_figures_and_the_exact_commands(pipeline):
    rec = _record(pipeline)
    assert (rec["successes"], rec["episodes"], rec["success_mean"], rec["success_std"]) == (1, 2, 0.5, 0.5)
    assert (rec["task"], rec["method"], rec["preset"], rec["nfe"], rec["steps"], rec["demos"]) == \
        ("door-open", "flowpolicy", "tiny", 1, 4, 2)
    assert [h["step"] for h in rec["history"]] == [2, 4] and rec["protocol_top5"] is None
    assert rec["crop"] == list(ObsConfig.for_task("door-open").crop)      # the dataset's, via the checkpoint
    assert rec["checkpoint"]["argmax_search"] == "fp32"                     # fp32 training's, via the checkpoint
    work = pipeline / "work"
    assert rec["commands"] == {
        "collect": f"fp-collect --task door-open --episodes 3 --out {work}/data/door-open.zarr --seed 0 "
                   "--n-points 64 --no-progress --max-steps 100",
        "train": f"fp-train --data {work}/data/door-open.zarr --out {work}/door-open/flowpolicy-s0.pt --preset tiny "
                 "--method flowpolicy --steps 4 --batch-size 8 --seed 0 --n-points 64 --val-episodes 1 --eval-every 2 "
                 "--threads 1 --lr 0.001 --warmup 200 --no-progress --resume --delta-t 0.25",
        "eval": f"fp-eval --ckpt {work}/door-open/flowpolicy-s0.pt --task door-open --episodes 1 --seeds 0,1 "
                f"--json {work}/door-open/flowpolicy-s0.eval.json --no-progress --max-steps 100"}
    assert rec["settings"] == {**results_matrix.SETTINGS, "preset": "tiny", "steps": 4, "batch_size": 8, "n_points": 64,
                               "demos": 2, "episodes": 1, "eval_seeds": [0, 1], "max_steps": 100, "eval_every": 2,
                               "threads": 1, "rollout_episodes": 0}


def test_the_expert_runs_the_same_episodes(pipeline):
    ex = json.loads((pipeline / "docs" / "door-open__expert.json").read_text())
    assert ex["success_per_seed"] == {"0": 1.0, "1": 0.0} and ex["episodes"] == 2 and ex["success_mean"] == 0.5
    assert ex["commands"]["eval"][1] == (f"{EXPERT} --tasks door-open --episodes 1 --seed 1 --json "
                                         f"{pipeline}/work/door-open/expert-seed1.eval.json --max-steps 100")


def test_the_report_fills_its_tables_and_keeps_the_prose(pipeline):
    text = (pipeline / "RESULTS.md").read_text()
    assert text.startswith("# Results\n\nWritten by people.\n\n<!-- fp-bench results: summary -->\n| task |")
    assert "\nold\n" not in text and "-->\n\nMore prose.\n\n## The paper's protocol figure\n\n<!--" in text
    assert text.index("More prose.") < text.index("## Every run\n\n<!-- fp-bench results: runs -->")   # added last
    assert "| door-open | 50.0 | pending | 50.0 |" in text
    assert "| door-open | FlowPolicy (one-step) | 0 | 1 | 50.0 +- 50.0 (1/2) | 100 / 0 | 1.5 |" in text
    for r in results_matrix.RUNS[1:]:
        assert f"- `{parse_run(r).label}`: `fp-bench results --runs {parse_run(r).label}`" in text
    # every table but the test set's (`--test` fills those) and a later recipe's (`--next --recipe` fills those)
    own = [t for t in results_report.TITLES if not t.startswith(("test-", "dev-against"))]
    assert text.count("<!-- fp-bench results: ") == len(own) and "dev-against" not in text


def test_a_rerun_redoes_nothing_that_is_done(pipeline):
    ckpt = pipeline / "work" / "door-open" / "flowpolicy-s0.pt"
    before = ckpt.stat().st_mtime_ns
    (pipeline / "docs" / "door-open__flowpolicy__s0.json").unlink()       # only the record is missing
    fakes = Fakes()
    assert results.main(_args(pipeline, "--runs", RUN), commands=fakes) == 0
    assert fakes.calls == [] and ckpt.stat().st_mtime_ns == before and _record(pipeline)["successes"] == 1


def test_the_shipped_checkpoint_is_ema_only_with_provenance_and_its_served_figure(pipeline):
    from flowpolicy.policy.checkpoint import load_checkpoint, read_header
    header, tensors = read_header(pipeline / "ship" / "door-open.pt")
    assert tensors and all(k.startswith("ema/") for k in tensors)
    assert {str(t.dtype) for t in tensors.values() if t.is_floating_point()} == {"torch.float16", "torch.float32"}
    rec = _record(pipeline)
    assert header["provenance"]["source_sha256"] == rec["checkpoint"]["sha256"] and header["provenance"]["run"] == RUN
    assert load_checkpoint(pipeline / "ship" / "door-open.pt").task == "door-open"
    pc = rec["per_call"]
    assert pc["command"].endswith("--history per-call") and pc["ckpt"].endswith("ship/door-open.pt")
    assert (pc["successes"], pc["episodes"]) == (1, 2)


def test_list_shows_each_run_s_status(pipeline, capsys):
    assert results.main(_args(pipeline, "--list")) == 0
    out = capsys.readouterr().out
    assert f"{RUN:36s} done" in out and re.search(r"^door-open/ddim/s0 +pending$", out, re.M)


def test_a_checkpoint_from_other_settings_is_refused_in_one_line(pipeline, tmp_path, capsys):
    (tmp_path / "work" / "door-open").mkdir(parents=True)
    src = pipeline / "work" / "door-open" / "flowpolicy-s0.pt"
    (tmp_path / "work" / "door-open" / "flowpolicy-s0.pt").write_bytes(src.read_bytes())
    for flags, says in ((["--lr", "3e-4"], "lr 0.001 != 0.0003"), (["--delta-t", "0.1"], "delta_t 0.25 != 0.1"),
                        (["--batch-size", "4"], "batch_size 8 != 4"), (["--precision", "bf16"], "precision fp32 != bf16"),
                        (["--augment-shift", "0.01"], "augment_shift 0.0 != 0.01"),
                        (["--point-encoding", "fourier"], "point_encoding xyz != fourier"),
                        (["--point-encoding", "fourier", "--fourier-octaves", "2"], "fourier_octaves 6 != 2"),
                        (["--compile-search"], "compile_search False != True")):
        assert results.main(_args(tmp_path, "--runs", RUN, *flags), commands=Fakes()) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "trained with other settings" in err[0] and says in err[0]


def test_a_corrupt_checkpoint_is_one_clear_error(tmp_path, capsys):
    (tmp_path / "work" / "door-open").mkdir(parents=True)
    (tmp_path / "work" / "door-open" / "flowpolicy-s0.pt").write_bytes(b"not a checkpoint")
    assert results.main(_args(tmp_path, "--runs", RUN), commands=Fakes()) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "flowpolicy-s0.pt" in err[0] and "move it away" in err[0]


def test_a_second_process_skips_a_run_that_another_is_on(pipeline, tmp_path, capsys):
    with run_lock(tmp_path / "work" / "door-open" / "flowpolicy-s0.pt") as held:
        assert held
        fakes = Fakes()
        assert results.main(_args(tmp_path, "--runs", RUN), commands=fakes) == 0
        assert "another process is working on it" in capsys.readouterr().out and "fp-train" not in fakes.calls
        assert results.main(_args(tmp_path, "--list")) == 0
        assert f"{RUN:36s} pending (a process is on it)" in capsys.readouterr().out
    with run_lock(tmp_path / "work" / "door-open" / "flowpolicy-s0.pt") as held:
        assert held                                     # released when the block ended


def test_parse_run():
    assert parse_run("hammer/ddim/s2") == Run("hammer", "ddim", 2) and parse_run("hammer/ddim") == ("hammer", "ddim", 0)
    for bad, says in (("hammer", "bad run"), ("hammer/ddim/sx", "bad run"), ("a/b/c/d", "bad run"),
                      ("hammer/dp3/s0", "unknown method 'dp3'"), ("juggle/ddim/s0", "unknown task 'juggle'")):
        with pytest.raises(ValueError, match=says):
            parse_run(bad)


def exit_code(main, argv: list[str], **kw) -> int:
    """main's status, whether it returns it or argparse exits with it."""
    try:
        return main(argv, **kw)
    except SystemExit as e:
        return e.code


@pytest.mark.parametrize("argv, says", [
    (["--runs", "juggle/flowpolicy"], "unknown task 'juggle'"),
    (["--runs", "door-open/dp3"], "unknown method 'dp3'"),
    (["--ship", "door-open/flowpolicy/s0"], "bad --ship"),
    (["--no-train-after", "25:00"], "--no-train-after"),
    (["--eval-seeds", "a"], "bad seed list"),
    (["--steps", "many"], "--steps"),
    (["--steps", "0"], "bad settings: steps 0"),
    (["--delta-t", "1.5"], "delta_t"),
])
def test_bad_arguments_are_one_line_and_exit_2(tmp_path, argv, says, capsys):
    assert exit_code(results.main, ["--work", str(tmp_path), "--docs", str(tmp_path), "--list", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fp-bench results: error: ") and says in err[0]


def test_a_cutoff_before_the_time_of_day_is_the_next_day():
    evening = calendar.timegm((2026, 12, 20, 22, 44, 0))
    assert results.deadline((0, 49), evening) == calendar.timegm((2026, 12, 21, 0, 49, 0))
    assert results.deadline((23, 5), evening) == calendar.timegm((2026, 12, 20, 23, 5, 0))
    assert results.deadline((22, 44), evening) == calendar.timegm((2026, 12, 21, 22, 44, 0))


def test_a_cutoff_earlier_today_lets_training_start_and_a_cutoff_passed_mid_run_stops_it(tmp_path, capsys,
                                                                                       monkeypatch):
    a_minute_ago = time.strftime("%H:%M", time.gmtime(time.time() - 60))
    fakes = Fakes()
    assert results.main(_args(tmp_path / "a", "--runs", RUN, "--no-train-after", a_minute_ago), commands=fakes) == 0
    assert "fp-train" in fakes.calls
    clock = itertools.chain([0.0], itertools.repeat(2 * 86400.0))   # the matrix starts, then a day passes
    monkeypatch.setattr(results.time, "time", lambda: next(clock))
    fakes = Fakes()
    assert results.main(_args(tmp_path / "b", "--runs", RUN, "--no-train-after", "00:01"), commands=fakes) == 0
    assert "fp-train" not in fakes.calls
    assert f"{RUN}: not started (past --no-train-after 00:01); pending" in capsys.readouterr().out


def test_a_report_with_a_broken_marker_pair_is_refused_and_left_as_it_is(tmp_path, capsys):
    report = tmp_path / "R.md"
    report.write_text("# Results\n\n<!-- fp-bench results: summary -->\nprose that must not be lost\n")
    assert results.main(["--docs", str(tmp_path / "d"), "--report", str(report), "--report-only"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "markers of table 'summary'" in err[0]
    assert report.read_text().endswith("prose that must not be lost\n")


@pytest.mark.parametrize("content, says", [("{not json", "not valid JSON"), ('{"task": "door-open"}', "no commands")])
def test_a_corrupt_result_json_is_one_clear_error(tmp_path, content, says, capsys):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "door-open__flowpolicy__s0.json").write_text(content)
    assert results.main(["--docs", str(tmp_path / "docs"), "--report", str(tmp_path / "R.md"), "--report-only"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "door-open__flowpolicy__s0.json" in err[0] and says in err[0]
    assert not (tmp_path / "R.md").exists()


def test_the_committed_tables_are_what_the_committed_jsons_give(tmp_path):
    report = tmp_path / "RESULTS.md"
    report.write_text((REPO / "docs" / "RESULTS.md").read_text())
    m = results.matrix(results.build_parser().parse_args([]))
    results_report.build(report, REPO / "docs" / "results", list(m.runs))
    assert report.read_text() == (REPO / "docs" / "RESULTS.md").read_text()


def test_the_committed_test_set_tables_are_what_its_jsons_give(tmp_path):
    report = tmp_path / "RESULTS.md"
    report.write_text((REPO / "docs" / "RESULTS.md").read_text())
    m = results.matrix(results.build_parser().parse_args(["--test"]))
    results_report.build_test(report, REPO / "docs" / "results" / "test", list(m.runs), m.command, results_matrix)
    assert report.read_text() == (REPO / "docs" / "RESULTS.md").read_text()
    for path in (REPO / "docs" / "results" / "test").glob("*__s*.json"):
        rec = json.loads(path.read_text())
        assert record_settings(rec) == m.settings.to_dict() and rec["task"] in results_matrix.TEST_TASKS, path.name


def test_committed_records_were_made_with_the_declared_settings():
    recs = [json.loads(p.read_text()) for p in sorted((REPO / "docs" / "results").glob("*__s*.json"))]
    declared = {parse_run(r) for r in results_matrix.RUNS}
    assert declared == {(x["task"], x["method"], x["train_seed"]) for x in recs}
    for rec in recs:
        # records written before the precision and shift settings existed were trained in fp32, unshifted
        assert record_settings(rec) == Settings(**results_matrix.SETTINGS).to_dict(), \
            (rec["task"], rec["method"])
    assert {parse_run(r) for r in results_matrix.SHIPPED} <= declared and len(declared) == len(results_matrix.RUNS)


def _data(**next_matrix) -> types.SimpleNamespace:
    """The declared matrix's data with a next matrix declared (the module itself has none in progress)."""
    data = {k: getattr(results_matrix, k) for k in dir(results_matrix) if k.isupper()}
    return types.SimpleNamespace(**{**data, "NEXT": next_matrix or None})


def test_the_next_matrix_has_its_own_folders_settings_and_report(pipeline, tmp_path, capsys):
    data = _data(folder="steps4000", work=str(tmp_path / "w4000"), report=str(tmp_path / "R4000.md"),
                 settings={"steps": 4000, "eval_every": 500})
    m = results.matrix(results.build_parser(data).parse_args(["--next"]), data)
    assert (m.settings.steps, m.settings.eval_every, m.work, m.docs) == \
        (4000, 500, tmp_path / "w4000", Path(results.DOCS) / "steps4000")
    assert m.ckpt(Run("hammer", "ddim", 1)) == tmp_path / "w4000" / "hammer" / "ddim-s1.pt" and m.shipped == {}
    for flag in (["--steps", "3"], ["--work", "w"], ["--rollout-episodes", "0"], ["--ship", "none"]):
        assert results.main(["--next", "--list", *flag], data=data) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"drop {flag[0]}" in err[0]
    assert results.main(["--next", "--list"], data=data) == 0
    assert "door-open/ddim/s0" in capsys.readouterr().out


def test_a_next_matrix_may_name_its_own_runs(tmp_path, capsys):
    data = _data(folder="dev", work=str(tmp_path / "w"), settings={"steps": 4000},
                 runs=("hammer/flowpolicy/s0", "hammer/ddim/s0"))
    m = results.matrix(results.build_parser(data).parse_args(["--next"]), data)
    assert m.runs == (Run("hammer", "flowpolicy", 0), Run("hammer", "ddim", 0))
    assert results.main(["--next", "--list"], data=data) == 0
    listed = capsys.readouterr().out
    assert "hammer/ddim/s0" in listed and "door-open" not in listed
    bad = _data(folder="dev", work=str(tmp_path / "w"), settings={}, runs=("hammer/sgd/s0",))
    assert results.main(["--next", "--list"], data=bad) == 2
    assert "sgd" in capsys.readouterr().err


def test_the_declared_next_matrix_runs_development_tasks_at_the_test_recipe():
    nxt = results_matrix.NEXT
    assert nxt["settings"] == results_matrix.TEST["settings"]
    assert {parse_run(r)[0] for r in nxt["runs"]} <= set(results_matrix.DEV_TASKS)


def test_the_next_matrix_at_another_recipe_has_its_own_folders_and_settings(tmp_path, capsys):
    data = _data(folder="dev", work=str(tmp_path / "w"), settings={"steps": 4000}, runs=("hammer/flowpolicy/s0",))
    data.NEXT_MORE_RECIPES = {"shift1cm": {"folder": "dev-shift1cm", "work": str(tmp_path / "w1"),
                                           "report": str(tmp_path / "R1.md"), "tables": "-shift1cm",
                                           "against": str(REPO / "docs" / "results" / "dev-steps4000-bf16"),
                                           "settings": {"steps": 4000, "augment_shift": 0.01},
                                           "runs": ("hammer/flowpolicy/s0", "hammer/ddim/s0")}}
    m = results.matrix(results.build_parser(data).parse_args(["--next", "--recipe", "shift1cm"]), data)
    assert (m.settings.steps, m.settings.augment_shift, m.work, m.docs, m.report) == \
        (4000, 0.01, tmp_path / "w1", Path(results.DOCS) / "dev-shift1cm", tmp_path / "R1.md")
    assert m.runs == (Run("hammer", "flowpolicy", 0), Run("hammer", "ddim", 0))
    assert m.command == "fp-bench results --next --recipe shift1cm"
    assert results.matrix(results.build_parser(data).parse_args(["--next"]), data).settings.augment_shift == 0.0
    assert results.main(["--next", "--recipe", "shift1cm", "--list"], data=data) == 0
    assert "hammer/ddim/s0" in capsys.readouterr().out
    # its report sets each of its tasks against the matrix it was declared beside (NEXT's committed records)
    assert results.main(["--next", "--recipe", "shift1cm", "--report-only"], data=data) == 0
    text = (tmp_path / "R1.md").read_text()
    assert "<!-- fp-bench results: dev-against-shift1cm -->" in text
    assert "| medium | hammer | 83.3 / pending | pending | 86.7 / pending | pending |" in text
    assert "door-open" not in text.split("dev-against-shift1cm -->")[1]       # only the tasks it runs
    _refused_in_one_line(
        data, capsys,
        (["--next", "--recipe", "shift9cm", "--list"], "no next matrix is declared at recipe 'shift9cm' (declared: shift1cm;"),
        (["--next", "--recipe", "shift1cm", "--augment-shift", "0.05", "--list"], "drop --augment-shift"),
        (["--next", "--recipe", "shift1cm", "--runs", "push/flowpolicy/s0", "--list"], "a test task"),
        (["--next", "--train-seed", "1", "--list"], "--train-seed names a test table; give it with --test"))


def test_the_declared_development_shift_recipe_differs_from_next_in_its_shift_alone():
    more, nxt = results_matrix.NEXT_MORE_RECIPES["shift2cm"], results_matrix.NEXT
    assert more["against"] == nxt["folder"]           # its report reads each task against NEXT's records
    assert more["settings"] == {**nxt["settings"], "augment_shift": 0.02}
    assert more["settings"] == results_matrix.TEST_MORE_RECIPES["shift2cm"]["settings"]   # the test table's recipe
    assert sorted(more["runs"]) == sorted(nxt["runs"])
    assert more["folder"] != nxt["folder"] and more["work"] != nxt["work"] and more["report"] != nxt["report"]


def test_the_declared_development_fourier_recipe_differs_from_the_shift_recipe_in_its_encoding_alone():
    more, shift = results_matrix.NEXT_MORE_RECIPES["fourier-shift2cm"], results_matrix.NEXT_MORE_RECIPES["shift2cm"]
    assert more["against"] == shift["folder"] and more["settings"] == {**shift["settings"], "point_encoding": "fourier"}
    assert sorted(more["runs"]) == sorted(shift["runs"]) and more["runs"][:5] == tuple(
        r for r in shift["runs"] if "/flowpolicy/" in r)                   # FlowPolicy first, as the rule reads it
    assert {more["folder"], more["work"], more["report"]}.isdisjoint({shift["folder"], shift["work"], shift["report"]})
    m = results.matrix(results.build_parser().parse_args(["--next", "--recipe", "fourier-shift2cm"]))
    assert (m.settings.point_encoding, m.against_label) == ("fourier", "the shift recipe")
    run, data, ckpt = m.runs[0], m.dataset("assembly"), m.ckpt(m.runs[0])
    argv = results_stages.train_argv(run, m.settings, data, ckpt)
    assert argv[argv.index("--point-encoding") + 1] == "fourier" and "--augment-shift" in argv
    assert "--point-encoding" not in results_stages.train_argv(run, Settings(**results_matrix.SETTINGS), data, ckpt)
    with pytest.raises(ValueError, match="bad settings: point_encoding 'sine'"):
        Settings(**{**results_matrix.SETTINGS, "point_encoding": "sine"})


def test_the_declared_two_octave_recipe_differs_from_the_shift_recipe_in_its_encoding_and_search_alone():
    more, shift = results_matrix.NEXT_MORE_RECIPES["fourier2-shift2cm"], results_matrix.NEXT_MORE_RECIPES["shift2cm"]
    assert more["against"] == shift["folder"] and more["settings"] == {
        **shift["settings"], "point_encoding": "fourier", "fourier_octaves": 2, "compile_search": True}
    assert sorted(more["runs"]) == sorted(shift["runs"]) and more["runs"][:5] == tuple(
        r for r in shift["runs"] if "/flowpolicy/" in r)
    others = [results_matrix.NEXT_MORE_RECIPES[k] for k in ("shift2cm", "fourier-shift2cm")]
    assert all({more["folder"], more["work"], more["report"]}.isdisjoint({o["folder"], o["work"], o["report"]})
               for o in others)
    m = results.matrix(results.build_parser().parse_args(["--next", "--recipe", "fourier2-shift2cm"]))
    run, data, ckpt = m.runs[0], m.dataset("assembly"), m.ckpt(m.runs[0])
    argv = results_stages.train_argv(run, m.settings, data, ckpt)
    assert argv[argv.index("--fourier-octaves") + 1] == "2" and "--compile-search" in argv
    plain = results_stages.train_argv(run, Settings(**results_matrix.SETTINGS), data, ckpt)
    assert "--fourier-octaves" not in plain and "--compile-search" not in plain
    given = results.matrix(results.build_parser().parse_args(["--compile-search", "--point-encoding", "fourier",
                                                               "--fourier-octaves", "3"]))
    assert (given.settings.compile_search, given.settings.fourier_octaves) == (True, 3)
    with pytest.raises(ValueError, match="bad settings: fourier_octaves 2 .*only with point_encoding fourier"):
        Settings(**{**results_matrix.SETTINGS, "fourier_octaves": 2})
    with pytest.raises(ValueError, match="bad settings: fourier_octaves 0"):
        Settings(**{**results_matrix.SETTINGS, "point_encoding": "fourier", "fourier_octaves": 0})


def test_next_without_a_declared_next_matrix_is_one_clear_error(capsys):
    assert results.main(["--next", "--list"], data=_data()) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no next matrix is declared" in err[0]


def test_the_stages_run_the_installed_programs():
    import tomllib
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    for prog, module in results.PROGRAMS.items():
        if prog.startswith("fp-"):
            assert scripts[prog] == f"flowpolicy.{module}:main", prog
    # the matrix's training command, with its in-training rollouts, is one fp-train accepts
    from flowpolicy.cli.train import build_parser
    s = Settings(**results_matrix.SETTINGS)
    assert s.rollout_episodes > 0
    args = build_parser().parse_args(results_stages.train_argv(Run("hammer", "flowpolicy"), s, Path("d.zarr"), Path("c.pt")))
    assert args.rollout_episodes == s.rollout_episodes


def test_the_declared_test_set_spans_every_group_with_both_methods():
    groups = set(results_matrix.TEST_TASKS.values())
    assert groups == set(results_matrix.PAPER_GROUPS) and not set(results_matrix.TEST_TASKS) & set(results_matrix.DEV_TASKS)
    assert all(sum(g == group for g in results_matrix.TEST_TASKS.values()) >= 2 for group in groups)
    runs = [parse_run(r) for r in results_matrix.TEST["runs"]]
    assert sorted(runs) == sorted(Run(t, m, 0) for t in results_matrix.TEST_TASKS for m in results_matrix.METHODS)


def _refused_in_one_line(data, capsys, *cases) -> None:
    """Each (argv, says): `fp-bench results argv` exits 2 with one line of stderr that says `says`."""
    capsys.readouterr()
    for argv, says in cases:
        assert results.main(argv, data=data) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], (argv, err)


def test_the_test_set_runs_in_its_own_folders_and_fills_its_table_by_group(tmp_path, capsys):
    tiny = {"preset": "tiny", "steps": 4, "batch_size": 8, "n_points": 64, "demos": 2, "episodes": 1,
            "eval_seeds": (0, 1), "max_steps": 100, "eval_every": 2, "threads": 1, "rollout_episodes": 0,
            "precision": "bf16"}
    report = tmp_path / "R.md"
    report.write_text("# Results\n\nProse.\n")
    data = _data()
    data.TEST = {"work": str(tmp_path / "w"), "folder": str(tmp_path / "d"), "report": str(report),
                 "settings": tiny, "runs": ("coffee-button/flowpolicy/s0", "push/ddim/s0")}
    fakes = Fakes()
    assert results.main(["--test", "--runs", "coffee-button/flowpolicy/s0"], commands=fakes, data=data) == 0
    rec = json.loads((tmp_path / "d" / "coffee-button__flowpolicy__s0.json").read_text())
    assert rec["settings"]["precision"] == "bf16" and "--precision bf16" in rec["commands"]["train"]
    text = report.read_text()
    assert "Prose." in text and "## The test set" in text
    # seed 0's episode succeeds, seed 1's fails: 1 of 2, with its Wilson interval
    assert "| easy | coffee-button | 50.0 [9, 91] | pending |" in text
    assert "| easy | 1 of 3 / 0 of 3 | 50.0 | pending | 90.2 / 87.3 (21 tasks) |" in text
    assert "| very hard | 0 of 2 / 0 of 2 | pending | pending | 36.6 / 39.4 (5 tasks) |" in text
    assert "`push/ddim/s0`: `fp-bench results --test --runs push/ddim/s0`" in text
    assert not (tmp_path / "d" / "door-open__flowpolicy__s0.json").exists()
    _refused_in_one_line(
        data, capsys, (["--runs", "coffee-button/flowpolicy/s0", "--list"], "a test task: it runs with --test only"),
        (["--test", "--runs", "door-open/flowpolicy/s0", "--list"], "a development task"),
        (["--test", "--steps", "3", "--list"], "drop --steps"), (["--test", "--next", "--list"], "give one"))


def test_the_test_set_with_more_demos_has_its_own_folders_settings_and_tables(tmp_path, capsys):
    tiny = {"preset": "tiny", "steps": 4, "batch_size": 8, "n_points": 64, "episodes": 1, "eval_seeds": (0, 1),
            "max_steps": 100, "eval_every": 2, "threads": 1, "rollout_episodes": 0}
    report = tmp_path / "R.md"
    data = _data()
    data.TEST = {"work": str(tmp_path / "w"), "folder": str(tmp_path / "d"), "report": str(report),
                 "settings": {**tiny, "demos": 2}, "runs": ("coffee-button/flowpolicy/s0",)}
    data.TEST_MORE_DEMOS = {3: {"work": str(tmp_path / "w3"), "folder": str(tmp_path / "d3"), "report": str(report),
                                "tables": "-demos3", "settings": {**tiny, "demos": 3},
                                "runs": ("coffee-button/flowpolicy/s0", "push/ddim/s0")}}
    m = results.matrix(results.build_parser(data).parse_args(["--test", "--demos", "3"]), data)
    assert (m.settings.demos, m.work, m.docs, m.tables) == (3, tmp_path / "w3", tmp_path / "d3", "-demos3")
    assert results.matrix(results.build_parser(data).parse_args(["--test", "--demos", "10"]), data).work == tmp_path / "w"
    fakes = Fakes()
    assert results.main(["--test", "--demos", "3", "--runs", "coffee-button/flowpolicy/s0"], commands=fakes, data=data) == 0
    rec = json.loads((tmp_path / "d3" / "coffee-button__flowpolicy__s0.json").read_text())
    assert rec["settings"]["demos"] == 3 and "--episodes 4" in rec["commands"]["collect"]     # 3 demos + 1 held out
    text = report.read_text()
    assert "<!-- fp-bench results: test-set-demos3 -->" in text and "<!-- fp-bench results: test-set -->" not in text
    assert "`push/ddim/s0`: `fp-bench results --test --demos 3 --runs push/ddim/s0`" in text
    assert not (tmp_path / "d").exists()
    _refused_in_one_line(
        data, capsys, (["--test", "--demos", "7", "--list"], "no test table is declared at 7 demos (declared: 3, 10;"),
        (["--test", "--demos", "3", "--steps", "3", "--list"], "drop --steps"))


def test_the_test_set_at_another_recipe_has_its_own_folders_settings_and_tables(tmp_path, capsys):
    tiny = {"preset": "tiny", "steps": 4, "batch_size": 8, "n_points": 64, "episodes": 1, "eval_seeds": (0, 1),
            "max_steps": 100, "eval_every": 2, "threads": 1, "rollout_episodes": 0, "demos": 2}
    report = tmp_path / "R.md"
    data = _data()
    data.TEST = {"work": str(tmp_path / "w"), "folder": str(tmp_path / "d"), "report": str(report),
                 "settings": tiny, "runs": ("coffee-button/flowpolicy/s0",)}
    data.TEST_MORE_RECIPES = {"shift1cm": {"work": str(tmp_path / "w1"), "folder": str(tmp_path / "d1"),
                                           "report": str(report), "tables": "-shift1cm",
                                           "settings": {**tiny, "augment_shift": 0.01}, "against": str(tmp_path / "d"),
                                           "runs": ("coffee-button/flowpolicy/s0", "push/ddim/s0")}}
    m = results.matrix(results.build_parser(data).parse_args(["--test", "--recipe", "shift1cm"]), data)
    assert (m.settings.augment_shift, m.work, m.docs, m.tables) == (0.01, tmp_path / "w1", tmp_path / "d1", "-shift1cm")
    assert results.matrix(results.build_parser(data).parse_args(["--test"]), data).settings.augment_shift == 0.0
    assert results.main(["--test", "--recipe", "shift1cm", "--runs", "coffee-button/flowpolicy/s0"],
                        commands=Fakes(), data=data) == 0
    rec = json.loads((tmp_path / "d1" / "coffee-button__flowpolicy__s0.json").read_text())
    assert rec["settings"]["augment_shift"] == 0.01 and "--augment-shift 0.01" in rec["commands"]["train"]
    ckpt = tmp_path / "w1" / "coffee-button" / "flowpolicy-s0.pt"
    assert results_stages.read_header(ckpt)["provenance"]["train"]["augment_shift"] == 0.01   # what fp-train did
    text = report.read_text()
    assert "<!-- fp-bench results: test-set-shift1cm -->" in text and "<!-- fp-bench results: test-set -->" not in text
    assert "<!-- fp-bench results: test-against-shift1cm -->" in text
    assert "| easy | coffee-button | pending / 50.0 | pending |" in text       # against the (unrun) declared table
    assert "| group | task | FlowPolicy test set / shift1cm % |" in text
    assert "`push/ddim/s0`: `fp-bench results --test --recipe shift1cm --runs push/ddim/s0`" in text
    assert not (tmp_path / "d").exists()
    _refused_in_one_line(
        data, capsys,
        (["--test", "--recipe", "shift9cm", "--list"], "no test table is declared at recipe 'shift9cm' (declared: shift1cm;"),
        (["--recipe", "shift1cm", "--list"], "--recipe names a test table or a next matrix; give it with --test"),
        (["--test", "--recipe", "shift1cm", "--train-seed", "1", "--list"],
         "no test table is declared at recipe 'shift1cm' and training seed 1 (declared seeds: 0;"),
        (["--test", "--recipe", "shift1cm", "--demos", "3", "--list"], "--recipe and --demos name different"),
        (["--test", "--recipe", "shift1cm", "--augment-shift", "0.05", "--list"], "drop --augment-shift"))


def test_the_declared_shift_recipe_differs_from_the_test_set_in_its_shift_alone():
    more = results_matrix.TEST_MORE_RECIPES["shift2cm"]
    assert more["settings"] == {**results_matrix.TEST["settings"], "augment_shift": 0.02}
    assert sorted(more["runs"]) == sorted(results_matrix.TEST["runs"])
    assert more["folder"] != results_matrix.TEST["folder"] and more["work"] != results_matrix.TEST["work"]
    assert more["against"] == results_matrix.TEST["folder"]         # its report reads each task against TEST's
    with pytest.raises(ValueError, match="augment_shift -0.01"):
        Settings(**{**results_matrix.SETTINGS, "augment_shift": -0.01})


def test_the_declared_two_octave_test_table_differs_from_the_shift_recipe_in_its_encoding_and_search_alone(tmp_path):
    more, shift = results_matrix.TEST_MORE_RECIPES["fourier2-shift2cm"], results_matrix.TEST_MORE_RECIPES["shift2cm"]
    assert more["settings"] == {**shift["settings"], "point_encoding": "fourier", "fourier_octaves": 2,
                                "compile_search": True}
    assert more["settings"] == {**results_matrix.NEXT_MORE_RECIPES["fourier2-shift2cm"]["settings"],
                                **results_matrix.TEST["settings"]}        # the development tasks' recipe
    assert more["runs"] == shift["runs"] and more["against"] == shift["folder"]
    assert {more["folder"], more["work"]}.isdisjoint({shift["folder"], shift["work"]})
    m = results.matrix(results.build_parser().parse_args(["--test", "--recipe", "fourier2-shift2cm"]))
    assert (m.against, m.against_label) == (Path(results.DOCS) / shift["folder"], "the shift recipe")
    plain = results.matrix(results.build_parser().parse_args(["--test", "--recipe", "shift2cm"]))
    assert plain.against_label == "the test set"
    report = tmp_path / "R.md"
    results_report.build_test(report, tmp_path / "none", list(m.runs), m.command, results_matrix, m.tables,
                              against=tmp_path / "none", base=m.against_label)
    assert "| group | task | FlowPolicy shift recipe / fourier2-shift2cm % |" in report.read_text()


def test_the_declared_test_set_with_20_demos_differs_from_the_test_set_in_its_demos_alone():
    more = results_matrix.TEST_MORE_DEMOS[20]
    assert more["settings"] == {**results_matrix.TEST["settings"], "demos": 20}
    assert sorted(more["runs"]) == sorted(results_matrix.TEST["runs"])
    assert more["folder"] != results_matrix.TEST["folder"] and more["work"] != results_matrix.TEST["work"]


@pytest.mark.parametrize("table", [["--demos", "20"], ["--train-seed", "1"], ["--recipe", "shift2cm"],
                                   ["--recipe", "fourier2-shift2cm"],
                                   ["--recipe", "fourier2-shift2cm", "--train-seed", "1"]])
def test_the_committed_tables_of_the_other_test_tables_are_what_their_jsons_give(tmp_path, table):
    report = tmp_path / "RESULTS.md"
    report.write_text((REPO / "docs" / "RESULTS.md").read_text())
    m = results.matrix(results.build_parser().parse_args(["--test", *table]))
    beside, against = (REPO / p if p else None for p in (m.beside, m.against))
    results_report.build_test(report, REPO / m.docs, list(m.runs), m.command, results_matrix, m.tables, beside,
                              against, m.against_label)
    assert report.read_text() == (REPO / "docs" / "RESULTS.md").read_text()
    for path in (REPO / m.docs).glob("*__s*.json"):
        rec = json.loads(path.read_text())
        assert record_settings(rec) == m.settings.to_dict() and rec["task"] in results_matrix.TEST_TASKS, path.name


@pytest.mark.parametrize("second, first", [("test-s1", "test"), ("test-fourier2-shift2cm-s1", "test-fourier2-shift2cm")])
def test_the_committed_second_seed_records_differ_from_the_first_seed_s_in_the_training_seed_alone(second, first):
    second_folder, first_folder = REPO / "docs" / "results" / second, REPO / "docs" / "results" / first
    for path in second_folder.glob("*__s1.json"):
        rec = json.loads(path.read_text())
        rec0 = json.loads((first_folder / path.name.replace("__s1.json", "__s0.json")).read_text())
        assert rec["train_seed"] == 1 and record_settings(rec) == record_settings(rec0), path.name
        assert rec["checkpoint"]["data_hash"] == rec0["checkpoint"]["data_hash"], f"{path.name}: other demos"
        same = ("eval_seeds", "episodes", "layout_stream", "crop", "n_points", "demos")
        assert {k: rec[k] for k in same} == {k: rec0[k] for k in same}, path.name      # the same evaluation
    for path in second_folder.glob("*__expert.json"):     # the same episodes, again
        rec, rec0 = (json.loads(p.read_text()) for p in (path, first_folder / path.name))
        assert rec["success_per_seed"] == rec0["success_per_seed"], path.name


def test_the_test_set_at_another_training_seed_shares_its_demos_and_sets_the_seeds_side_by_side(tmp_path, capsys):
    tiny = {"preset": "tiny", "steps": 4, "batch_size": 8, "n_points": 64, "demos": 2, "episodes": 1,
            "eval_seeds": (0, 1), "max_steps": 100, "eval_every": 2, "threads": 1, "rollout_episodes": 0}
    report = tmp_path / "R.md"
    data = _data()
    data.TEST = {"work": str(tmp_path / "w"), "folder": str(tmp_path / "d"), "report": str(report),
                 "settings": tiny, "runs": ("coffee-button/flowpolicy/s0", "coffee-button/ddim/s0")}
    data.TEST_MORE_SEEDS = {1: {"work": str(tmp_path / "w"), "folder": str(tmp_path / "d1"), "report": str(report),
                                "tables": "-s1", "settings": tiny, "beside": str(tmp_path / "d"),
                                "runs": ("coffee-button/flowpolicy/s1", "coffee-button/ddim/s1", "push/ddim/s1")}}
    fakes = Fakes()
    assert results.main(["--test"], commands=fakes, data=data) == 0
    assert results.main(["--test", "--train-seed", "1", "--runs", "coffee-button/flowpolicy/s1",
                         "--runs", "coffee-button/ddim/s1"], commands=fakes, data=data) == 0
    assert fakes.calls.count("fp-collect") == 1 and fakes.calls.count("fp-train") == 4   # seed 1 reuses the demos
    rec = json.loads((tmp_path / "d1" / "coffee-button__ddim__s1.json").read_text())
    assert rec["train_seed"] == 1 and "--seed 1" in rec["commands"]["train"] and "--data " + str(tmp_path / "w") in \
        rec["commands"]["train"]
    assert not (tmp_path / "d" / "coffee-button__ddim__s1.json").exists()
    text = report.read_text()
    assert "<!-- fp-bench results: test-set-s1 -->" in text and "<!-- fp-bench results: test-seeds-s1 -->" in text
    assert "| easy | coffee-button | 50.0 / 50.0 | 50.0 / 50.0 | 50.0 / 50.0 |" in text
    assert "| hard | push | pending / pending | pending / pending | pending |" in text
    assert "| easy | 1 of 3 | 50.0 | 50.0 | 90.2 / 87.3 |" in text
    assert "`push/ddim/s1`: `fp-bench results --test --train-seed 1 --runs push/ddim/s1`" in text
    _refused_in_one_line(
        data, capsys,
        (["--test", "--train-seed", "2", "--list"], "no test table is declared at training seed 2 (declared: 0, 1;"),
        (["--test", "--train-seed", "1", "--demos", "3", "--list"], "give one"),
        (["--train-seed", "1", "--list"], "give it with --test"),
        (["--test", "--train-seed", "1", "--runs", "push/ddim/s0", "--list"],
         "push/ddim/s0: not a run of this test table (its training seed: s1;"),
        (["--test", "--runs", "push/ddim/s1", "--list"], "its training seed: s0;"))


def test_a_recipe_s_second_training_seed_shares_its_demos_and_sets_its_seeds_side_by_side(tmp_path, capsys):
    tiny = {"preset": "tiny", "steps": 4, "batch_size": 8, "n_points": 64, "demos": 2, "episodes": 1,
            "eval_seeds": (0, 1), "max_steps": 100, "eval_every": 2, "threads": 1, "rollout_episodes": 0,
            "augment_shift": 0.01}
    report = tmp_path / "R.md"
    data = _data()
    data.TEST_MORE_RECIPES = {"shift1cm": {"work": str(tmp_path / "w"), "folder": str(tmp_path / "d"),
                                           "report": str(report), "tables": "-shift1cm", "settings": tiny,
                                           "runs": ("coffee-button/flowpolicy/s0", "coffee-button/ddim/s0")}}
    data.TEST_MORE_RECIPE_SEEDS = {("shift1cm", 1): {
        "work": str(tmp_path / "w"), "folder": str(tmp_path / "d1"), "report": str(report),
        "tables": "-shift1cm-s1", "settings": tiny, "beside": str(tmp_path / "d"),
        "runs": ("coffee-button/flowpolicy/s1", "coffee-button/ddim/s1", "push/ddim/s1")}}
    fakes = Fakes()
    assert results.main(["--test", "--recipe", "shift1cm"], commands=fakes, data=data) == 0
    assert results.main(["--test", "--recipe", "shift1cm", "--train-seed", "1", "--runs", "coffee-button/flowpolicy/s1",
                         "--runs", "coffee-button/ddim/s1"], commands=fakes, data=data) == 0
    assert fakes.calls.count("fp-collect") == 1 and fakes.calls.count("fp-train") == 4   # seed 1 reuses the demos
    rec = json.loads((tmp_path / "d1" / "coffee-button__ddim__s1.json").read_text())
    assert rec["train_seed"] == 1 and rec["settings"]["augment_shift"] == 0.01 and "--seed 1" in rec["commands"]["train"]
    assert not (tmp_path / "d" / "coffee-button__ddim__s1.json").exists()
    text = report.read_text()
    assert "<!-- fp-bench results: test-set-shift1cm-s1 -->" in text
    assert "<!-- fp-bench results: test-seeds-shift1cm-s1 -->" in text
    assert "| easy | coffee-button | 50.0 / 50.0 | 50.0 / 50.0 | 50.0 / 50.0 |" in text
    assert "`push/ddim/s1`: `fp-bench results --test --recipe shift1cm --train-seed 1 --runs push/ddim/s1`" in text
    _refused_in_one_line(
        data, capsys,
        (["--test", "--recipe", "shift1cm", "--train-seed", "2", "--list"],
         "no test table is declared at recipe 'shift1cm' and training seed 2 (declared seeds: 0, 1;"),
        (["--test", "--recipe", "shift1cm", "--train-seed", "1", "--runs", "push/ddim/s0", "--list"],
         "push/ddim/s0: not a run of this test table (its training seed: s1;"))


def test_the_declared_two_octave_second_seed_differs_from_its_first_in_the_training_seed_alone():
    first, more = results_matrix.TEST_MORE_RECIPES["fourier2-shift2cm"], \
        results_matrix.TEST_MORE_RECIPE_SEEDS[("fourier2-shift2cm", 1)]
    assert more["settings"] == first["settings"] and more["work"] == first["work"]
    assert sorted(more["runs"]) == sorted(r.replace("/s0", "/s1") for r in first["runs"])
    assert more["folder"] != first["folder"] and more["beside"] == first["folder"] and "against" not in more
    m = results.matrix(results.build_parser().parse_args(["--test", "--recipe", "fourier2-shift2cm",
                                                          "--train-seed", "1"]))
    assert m.command == "fp-bench results --test --recipe fourier2-shift2cm --train-seed 1"
    assert m.settings.compile_search and m.settings.fourier_octaves == 2 and m.tables == "-fourier2-shift2cm-s1"


def _rec(task: str, method: str, seed: int, rate: float) -> dict:
    return {"task": task, "method": method, "train_seed": seed, "success_mean": rate}


def test_the_seeds_table_averages_the_seeds_and_gives_the_gap_with_its_standard_error():
    groups = {"a": "easy", "b": "easy", "c": "hard"}
    paper = {"easy": (90.2, 87.3, 21), "hard": (37.2, 32.7, 4)}
    first = {(t, m, 0): _rec(t, m, 0, r) for t, m, r in
             (("a", "flowpolicy", 0.5), ("a", "ddim", 0.7), ("b", "flowpolicy", 1.0), ("b", "ddim", 1.0),
              ("c", "flowpolicy", 0.2), ("c", "ddim", 0.4))}
    second = {(t, m, 1): _rec(t, m, 1, r) for t, m, r in
              (("a", "flowpolicy", 0.7), ("a", "ddim", 0.5), ("b", "flowpolicy", 0.9), ("b", "ddim", 1.0),
               ("c", "flowpolicy", 0.3))}
    text = "\n".join(results_report.seeds_table(first, second, (0, 1), groups, paper))
    assert "| FlowPolicy s0 / s1 % | DDIM s0 / s1 % |" in text
    assert "| easy | a | 50.0 / 70.0 | 70.0 / 50.0 | 60.0 / 60.0 |" in text
    assert "| easy | b | 100.0 / 90.0 | 100.0 / 100.0 | 95.0 / 100.0 |" in text
    assert "| hard | c | 20.0 / 30.0 | 40.0 / pending | pending |" in text      # c's DDIM seed 1 is missing
    assert "| easy | 2 of 2 | 77.5 | 80.0 | 90.2 / 87.3 |" in text and "| hard | 0 of 1 | pending | pending |" in text
    # gaps 0.0 and -5.0: mean -2.5, sd 3.54, se 2.5
    assert "Over the 2 of 3 task(s) with both seeds of both methods: FlowPolicy **77.5%**, DDIM **80.0%**; " \
           "FlowPolicy minus DDIM per task, two-seed means: mean -2.5 points, standard error 2.5." in text
    # FlowPolicy moves 20, 10, 10 (c counts: both of its seeds ran); DDIM 20, 0
    assert "FlowPolicy (one-step), seed s0 to s1 on the same task: median move 10.0 points, largest 20.0 (3 task(s))." in text
    assert "DDIM baseline, seed s0 to s1 on the same task: median move 10.0 points, largest 20.0 (2 task(s))." in text


def test_the_recipe_table_gives_each_method_s_change_and_the_gap_at_the_recipe_with_standard_errors():
    groups = {"a": "easy", "b": "easy", "c": "hard"}
    first = {(t, m, 0): _rec(t, m, 0, r) for t, m, r in
             (("a", "flowpolicy", 0.5), ("a", "ddim", 0.7), ("b", "flowpolicy", 1.0), ("b", "ddim", 1.0),
              ("c", "flowpolicy", 0.2), ("c", "ddim", 0.4))}
    second = {(t, m, 0): _rec(t, m, 0, r) for t, m, r in
              (("a", "flowpolicy", 0.8), ("a", "ddim", 0.6), ("b", "flowpolicy", 0.9), ("b", "ddim", 1.0),
               ("c", "flowpolicy", 0.3))}
    text = "\n".join(results_report.recipe_table(first, second, "shift2cm", groups))
    assert "| group | task | FlowPolicy test set / shift2cm % | change | DDIM test set / shift2cm % | change |" in text
    assert "| easy | a | 50.0 / 80.0 | +30.0 | 70.0 / 60.0 | -10.0 |" in text
    assert "| hard | c | 20.0 / 30.0 | +10.0 | 40.0 / pending | pending |" in text    # c's DDIM run is pending
    # FlowPolicy changes +30, -10, +10: mean +10.0, sd 20.0, se 11.5; DDIM -10, 0: mean -5.0, sd 7.07, se 5.0
    assert ("FlowPolicy (one-step), shift2cm minus the test set per task: mean +10.0 points, standard error 11.5 "
            "(3 of 3 task(s)); means over those tasks 56.7% and **66.7%**.") in text
    assert ("DDIM baseline, shift2cm minus the test set per task: mean -5.0 points, standard error 5.0 (2 of 3 "
            "task(s)); means over those tasks 85.0% and **80.0%**.") in text
    # at the recipe, FlowPolicy minus DDIM on a and b: +20, -10: mean +5.0, sd 21.2, se 15.0
    assert "At shift2cm, FlowPolicy minus DDIM per task: mean +5.0 points, standard error 15.0 (2 of 3 task(s))." in text
    assert results_report.recipe_table({}, {}, "shift2cm", groups)[-1] == "| hard | c | pending / pending | pending | pending / pending | pending |"


def test_the_development_recipe_table_sets_each_run_against_the_test_recipe_s(tmp_path):
    against = REPO / "docs" / "results" / "dev-steps4000-bf16"
    docs = tmp_path / "dev-shift"
    docs.mkdir()
    rec = json.loads((against / "hammer__flowpolicy__s0.json").read_text())
    (docs / "hammer__flowpolicy__s0.json").write_text(json.dumps({**rec, "successes": 54, "success_mean": 0.9}))
    declared = [("hammer", "flowpolicy", 0), ("assembly", "flowpolicy", 0)]
    report = results_report.build(tmp_path / "R.md", docs, declared, "fp-bench results --next --recipe shift2cm",
                                  "-shift2cm", against, results_matrix.DEV_TASKS)
    text = report.read_text()
    assert "## The development tasks with and without the scene shift" in text
    assert ("| group | task | FlowPolicy test recipe / shift2cm % | change | DDIM test recipe / shift2cm % | "
            "change |") in text
    assert "| medium | hammer | 83.3 / 90.0 | +6.7 | 86.7 / pending | pending |" in text
    assert "| hard | assembly | 88.3 / pending | pending | 80.0 / pending | pending |" in text
    assert text.index("| medium | hammer") < text.index("| hard | assembly")    # by group, as the split has them
    assert ("FlowPolicy (one-step), shift2cm minus the test recipe per task: mean +6.7 points (1 of 2 task(s)); "
            "means over those tasks 83.3% and **90.0%**.") in text                # no standard error of one task
    assert "`assembly/flowpolicy/s0`: `fp-bench results --next --recipe shift2cm --runs assembly/flowpolicy/s0`" in text


@pytest.mark.unit
def test_the_test_table_names_the_machines_that_trained_its_runs():
    amd = {"cpu_id": "26-2-1", "cpu_flags": ["avx2", "avx512_vnni", "avx512_bf16"]}
    old = {"cpu_id": "6-106-6", "cpu_flags": ["avx2", "avx512_vnni"]}
    recs = [{"train_seconds": s, "machine": m} for s, m in ((600, amd), (492, amd), (1272, old), (1476, old), (60, {}))]
    assert results_report.trained_on(recs) == (
        "Trained on (cpu id, its bf16 units): 26-2-1 (avx512_bf16) 2 run(s), 8.2 to 10.0 min; "
        "6-106-6 (no bf16 units) 2 run(s), 21.2 to 24.6 min; unknown (no bf16 units) 1 run(s), 1.0 to 1.0 min.")


def test_the_committed_shift_records_differ_from_the_first_seed_s_in_the_shift_alone():
    for path in (REPO / "docs" / "results" / "test-shift2cm").glob("*__s0.json"):
        rec = json.loads(path.read_text())
        first = json.loads((REPO / "docs" / "results" / "test" / path.name).read_text())
        assert record_settings(rec) == {**record_settings(first), "augment_shift": 0.02}, path.name
        assert rec["checkpoint"]["data_hash"] == first["checkpoint"]["data_hash"], f"{path.name}: other demos"
        same = ("eval_seeds", "episodes", "layout_stream", "crop", "n_points", "demos", "train_seed")
        assert {k: rec[k] for k in same} == {k: first[k] for k in same}, path.name      # the same evaluation


def test_the_declared_second_seed_differs_from_the_test_set_in_its_training_seed_alone():
    more = results_matrix.TEST_MORE_SEEDS[1]
    assert more["settings"] == results_matrix.TEST["settings"] and more["work"] == results_matrix.TEST["work"]
    assert sorted(more["runs"]) == sorted(r.replace("/s0", "/s1") for r in results_matrix.TEST["runs"])
    assert more["folder"] != results_matrix.TEST["folder"] and more["beside"] == results_matrix.TEST["folder"]


def _eval_summary(task: str, backend: str, successes: list[bool], precision: str | None = None) -> dict:
    """An fp-eval --backend summary with the keys the low-precision table reads."""
    return {"task": task, "episodes": [{"seed": i // 20, "episode": i % 20, "success": ok} for i, ok in enumerate(successes)],
            "latency_ms": {"p50": {"eager": 9.0, "bf16": 5.0, "int8": 4.0}[backend]},
            "policy": {"ckpt": f"runs/{task}.pt", "backend": backend, "precision": precision or (backend if backend != "eager" else "fp32")}}


@pytest.mark.unit
def test_wilson_interval():
    lo, hi = results_report.wilson(59, 60)
    assert (round(lo, 3), round(hi, 3)) == (0.911, 0.997)
    assert results_report.wilson(0, 60)[0] == 0.0 and results_report.wilson(60, 60)[1] == pytest.approx(1.0)


@pytest.mark.unit
def test_the_low_precision_table_compares_each_precision_with_fp32s_interval(tmp_path):
    folder = tmp_path / "precision"
    folder.mkdir()
    fp32 = [True] * 50 + [False] * 10
    records = {"eager": fp32, "bf16": [True] * 49 + [False] * 11,            # one more failure: within
               "int8": [True] * 30 + [False] * 30}                           # far below: outside
    for backend, outcomes in records.items():
        (folder / f"hammer__{backend}.json").write_text(json.dumps(_eval_summary("hammer", backend, outcomes)))
    (folder / "door-open__eager.json").write_text(json.dumps(_eval_summary("door-open", "eager", [True] * 60)))
    (folder / "door-open__int8.json").write_text(json.dumps(_eval_summary("door-open", "int8", [True] * 60, "fp32")))
    lines = results_report.precision_table(results_report.load_precision(folder))
    door, hammer = lines[2], lines[3]
    assert "50/60 = 83.3% (95% CI 72.0-90.7)" in hammer
    assert "49/60 = 81.7%, within; 1 episodes changed" in hammer and "30/60 = 50.0%, OUTSIDE; 20 episodes changed" in hammer
    assert hammer.endswith("| 9.00 / 5.00 / 4.00 |")
    assert "60/60 = 100.0%, within; 0 episodes changed; served fp32 (gate)" in door and "| - |" in door


@pytest.mark.unit
def test_a_low_precision_run_on_other_episodes_is_refused(tmp_path):
    folder = tmp_path / "precision"
    folder.mkdir()
    (folder / "hammer__eager.json").write_text(json.dumps(_eval_summary("hammer", "eager", [True] * 60)))
    (folder / "hammer__int8.json").write_text(json.dumps(_eval_summary("hammer", "int8", [True] * 40)))
    with pytest.raises(results_stages.ResultsError, match="hammer: the int8 evaluation ran other episodes than fp32's"):
        results_report.precision_table(results_report.load_precision(folder))


def test_an_interrupted_collection_never_passes_for_a_dataset(tmp_path):
    data = tmp_path / "data" / "door-open.zarr"
    argv = ["--task", "door-open", "--episodes", "3", "--out", str(results_stages.partial_path(data))]

    def dies_half_way(argv):                     # zarr's metadata is on disk, the arrays are not
        out = Path(_value(argv, "--out"))
        (out / "meta").mkdir(parents=True)
        return 1

    with pytest.raises(results_stages.ResultsError, match="fp-collect exited with status 1"):
        results_stages.collect_into(data, argv, {"fp-collect": dies_half_way}, lambda line: None)
    assert not data.exists()
    results_stages.collect_into(data, argv, {"fp-collect": Fakes.collect}, lambda line: None)
    assert (data / "data").is_dir() and not results_stages.partial_path(data).exists()  # the leftover was replaced


def test_the_one_step_cost_table_quotes_its_jsons():
    """docs/RESULTS.md's `fp-eval --flow-steps` table: each cell's episodes and the policy's evaluations
    are those of the committed JSON it names."""
    text = (REPO / "docs" / "RESULTS.md").read_text()
    section = text.split("### What sampling in one step costs", 1)[1].split("\n### ", 1)[0]
    rows = re.findall(r"^\| (pick-place-wall|hammer) \| (.+?) \| (.+?) \| (.+?) \|", section, re.M)
    assert [r[0] for r in rows] == ["pick-place-wall", "hammer"]
    for task, *cells in rows:
        for n, cell in zip((1, 2, 4), cells):
            rec = json.loads((REPO / "docs" / "results" / "diagnostics" / f"{task}__flow-steps{n}.json").read_text())
            wins = sum(e["success"] for e in rec["episodes"])
            assert f"({wins}/{rec['n_episodes']};" in cell, (task, n, cell)
            assert rec["policy"]["network_evaluations"] == n and rec["layout_stream"] == "validation"
