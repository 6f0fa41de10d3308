"""`fp-bench results` end to end on tiny settings: collect -> train -> eval -> JSON -> report -> ship.

One real run (tiny preset, 10 steps, 2 short collected demos, 2 evaluation episodes of 100 steps) feeds the
assertions; success figures are checked against the env's per-episode flags, never asserted as values.
"""
from __future__ import annotations

import contextlib
import io
import json
import os
import re
from pathlib import Path

import pytest

from flowpolicy.bench import results, results_matrix, results_report
from flowpolicy.bench.results_matrix import (ARCHIVES, DECLARED, DELTA_T, Layout, NextMatrix, Run, Settings, parse_run,
                                            train_argv)
from flowpolicy.sim_worker.observation import ObsConfig

TINY = ["--preset", "tiny", "--steps", "10", "--demos", "2", "--episodes", "1", "--eval-seeds", "0,1",
        "--max-steps", "100", "--eval-every", "5", "--threads", "1", "--rollout-episodes", "1"]
RUN = "door-open/flowpolicy/s0"


def _args(root, *extra):
    return ["--work", str(root / "work"), "--docs", str(root / "docs"), "--report", str(root / "RESULTS.md"),
            "--ship", f"{RUN}={root / 'ship' / 'door-open.pt'}", *TINY, *extra]


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory):
    root = tmp_path_factory.mktemp("results")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert results.main(_args(root, "--runs", RUN)) == 0
    (root / "log.txt").write_text(out.getvalue())
    return root


def test_log_says_when_each_run_started_and_how_long_it_took(pipeline):
    log = (pipeline / "log.txt").read_text()
    assert re.search(rf"^== {RUN} \(started \d\d:\d\d UTC\)$", log, re.M)
    took = re.search(rf"^{RUN}: success .* s training, (\d+\.\d) min in all$", log, re.M)
    assert took and float(took.group(1)) > 0


def test_result_json_matches_the_env_episodes(pipeline):
    rec = json.loads((pipeline / "docs" / "door-open__flowpolicy__s0.json").read_text())
    summary = json.loads((pipeline / "work" / "door-open" / "flowpolicy-s0.eval.json").read_text())
    eps = summary["episodes"]
    assert [(e["seed"], e["episode"]) for e in eps] == [(0, 0), (1, 0)]
    for e in eps:                                   # a success flag is backed by a step at which it was seen
        assert e["success"] == (e["first_success_step"] is not None)
        assert 1 <= e["length"] <= 100
    assert rec["successes"] == sum(e["success"] for e in eps)
    assert rec["success_per_seed"] == {str(s): float(e["success"]) for s, e in zip((0, 1), eps)}
    assert rec["success_mean"] == pytest.approx(rec["successes"] / 2)
    assert (rec["task"], rec["method"], rec["preset"], rec["nfe"], rec["steps"], rec["demos"]) == \
        ("door-open", "flowpolicy", "tiny", 1, 10, 2)
    assert rec["train_seconds"] > 0 and rec["inference_ms"]["p50"] > 0
    assert [h["step"] for h in rec["history"]] == [5, 10] and all(h["val_mse"] > 0 for h in rec["history"])
    # one in-training rollout episode per eval point; the protocol figure is the mean of the (at most 5) best
    rates = [h["success"] for h in rec["history"]]
    assert set(rates) <= {0.0, 1.0} and rec["protocol_top5"] == pytest.approx(sum(rates) / len(rates))
    assert "--rollout-episodes 1 --rollout-max-steps 100" in rec["commands"]["train"]
    assert rec["commands"]["train"].endswith(f"--delta-t {DELTA_T:g}") and rec["settings"]["delta_t"] == DELTA_T
    assert rec["commands"]["train"].startswith("fp-train --data ") and "--preset tiny" in rec["commands"]["train"]
    assert rec["crop"] == list(ObsConfig.for_task("door-open").crop)      # the collected dataset's, via the checkpoint


def test_expert_runs_the_same_episodes(pipeline):
    ex = json.loads((pipeline / "docs" / "door-open__expert.json").read_text())
    assert ex["episodes"] == 2 and set(ex["success_per_seed"]) == {"0", "1"}
    for seed in (0, 1):
        s = json.loads((pipeline / "work" / "door-open" / f"expert-seed{seed}.eval.json").read_text())["door-open"]
        policy_eps = json.loads((pipeline / "work" / "door-open" / "flowpolicy-s0.eval.json").read_text())["episodes"]
        assert [e["layout_seed"] for e in s["episodes"]] == [e["layout_seed"] for e in policy_eps if e["seed"] == seed]
        assert ex["success_per_seed"][str(seed)] == float(s["episodes"][0]["success"])


def test_report_lists_rows_pending_runs_and_plot(pipeline):
    text = (pipeline / "RESULTS.md").read_text()
    assert "| door-open | FlowPolicy (one-step) | 0 | 1 |" in text
    assert "| door-open | scripted expert |" in text
    assert f"FlowPolicy's consistency pairs are delta_t {DELTA_T:g} apart in time (the reference's: 0.01)" in text
    assert "cropped to the world-frame box x (-0.6, 0.6), y (0.3, 1), z (0.005, 0.6) m: the table plane (z = 0) dropped" in text
    pending = [r for r in DECLARED if r != parse_run(RUN)]
    for r in pending:
        assert f"`fp-bench results --runs {r.label}`" in text
    assert (pipeline / "results_learning_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "## The paper's protocol figure" in text and "| door-open | " in text.split("protocol figure")[1]


def test_report_summarises_an_archived_matrix_below_the_current_one(pipeline, tmp_path):
    docs = tmp_path / "docs"
    (docs / "lr1e-4").mkdir(parents=True)
    for name in ("door-open__flowpolicy__s0.json", "door-open__expert.json"):
        (docs / "lr1e-4" / name).write_text((pipeline / "docs" / name).read_text())
    assert results.main(["--work", str(tmp_path / "w"), "--docs", str(docs), "--report", str(tmp_path / "R.md"),
                         "--report-only", "--ship", "none"]) == 0
    text = (tmp_path / "R.md").read_text()
    current, archived = text.split("## Earlier matrix: the reference learning rate")
    assert "| door-open | pending | pending |" in current       # the archive is not counted as a current result
    rec = json.loads((pipeline / "docs" / "door-open__flowpolicy__s0.json").read_text())
    pct = f"{100 * rec['success_mean']:.1f}"
    assert f"| door-open | {pct} | pending |" in archived
    # with the same run in the current matrix too, the comparison table shows both and a zero change
    (docs / "door-open__flowpolicy__s0.json").write_text((pipeline / "docs" / "door-open__flowpolicy__s0.json").read_text())
    assert results.main(["--work", str(tmp_path / "w"), "--docs", str(docs), "--report", str(tmp_path / "R.md"),
                         "--report-only", "--ship", "none"]) == 0
    assert f"| door-open | {pct} / {pct} (+0.0) | - |" in (tmp_path / "R.md").read_text()


def test_shipped_checkpoint_is_ema_only_with_provenance(pipeline):
    from flowpolicy.policy.checkpoint import load_checkpoint, read_header
    header, tensors = read_header(pipeline / "ship" / "door-open.pt")
    assert tensors and all(k.startswith("ema/") for k in tensors)
    assert {str(t.dtype) for t in tensors.values() if t.is_floating_point()} == {"torch.float16", "torch.float32"}
    prov = header["provenance"]
    rec = json.loads((pipeline / "docs" / "door-open__flowpolicy__s0.json").read_text())
    assert prov["source_sha256"] == rec["checkpoint"]["sha256"] and prov["run"] == RUN
    assert prov["commands"]["train"] == rec["commands"]["train"]
    assert load_checkpoint(pipeline / "ship" / "door-open.pt").task == "door-open"


def test_rerun_resumes_without_retraining(pipeline):
    ckpt = pipeline / "work" / "door-open" / "flowpolicy-s0.pt"
    ev = pipeline / "work" / "door-open" / "flowpolicy-s0.eval.json"
    before = (ckpt.stat().st_mtime_ns, ev.stat().st_mtime_ns)
    (pipeline / "docs" / "door-open__flowpolicy__s0.json").unlink()     # only the record is missing
    assert results.main(_args(pipeline, "--runs", RUN)) == 0
    assert (ckpt.stat().st_mtime_ns, ev.stat().st_mtime_ns) == before
    assert (pipeline / "docs" / "door-open__flowpolicy__s0.json").exists()


def test_list_shows_status(pipeline, capsys):
    assert results.main(_args(pipeline, "--list")) == 0
    out = capsys.readouterr().out
    assert f"{RUN:36s} done" in out and "door-open/ddim/s0" in out and "pending" in out


def test_checkpoint_from_other_settings_is_refused(pipeline, tmp_path, capsys):
    os.makedirs(tmp_path / "work" / "door-open")
    src = pipeline / "work" / "door-open" / "flowpolicy-s0.pt"
    (tmp_path / "work" / "door-open" / "flowpolicy-s0.pt").write_bytes(src.read_bytes())
    args = _args(tmp_path, "--runs", RUN)
    args[args.index("--steps") + 1] = "11"
    assert results.main(args) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "trained with other settings" in err[0]
    assert results.main(_args(tmp_path, "--runs", RUN, "--lr", "3e-4")) == 1     # same steps, another lr
    assert "lr 0.001" in capsys.readouterr().err
    assert results.main(_args(tmp_path, "--runs", RUN, "--delta-t", "0.1")) == 1  # another consistency gap
    assert f"delta_t {DELTA_T}" in capsys.readouterr().err


def test_only_flowpolicy_trains_with_the_consistency_gap(tmp_path):
    lay = Layout(tmp_path, tmp_path, tmp_path / "R.md")
    fp = train_argv(Run("hammer", "flowpolicy"), Settings(delta_t=0.3), lay)
    assert fp[fp.index("--delta-t") + 1] == "0.3"
    assert "--delta-t" not in train_argv(Run("hammer", "ddim"), Settings(delta_t=0.3), lay)
    with pytest.raises(ValueError, match="delta_t"):
        Settings(delta_t=1.0)


def test_parse_run():
    assert parse_run("hammer/ddim/s2") == Run("hammer", "ddim", 2)
    assert parse_run("hammer/ddim") == Run("hammer", "ddim", 0)
    for bad in ("hammer", "hammer/dp3/s0", "hammer/ddim/sx", "a/b/c/d"):
        with pytest.raises(ValueError):
            parse_run(bad)


def test_report_only_with_no_results(tmp_path):
    assert results.main(["--work", str(tmp_path / "w"), "--docs", str(tmp_path / "d"),
                         "--report", str(tmp_path / "R.md"), "--report-only", "--ship", "none"]) == 0
    text = (tmp_path / "R.md").read_text()
    assert text.count("`fp-bench results --runs ") == len(DECLARED)
    assert "| door-open | pending | pending | pending |" in text


def test_rebuilding_the_report_keeps_its_hand_written_part(tmp_path):
    report = tmp_path / "R.md"
    start, end = results_report.HAND_WRITTEN
    report.write_text(f"# old\n{start}\n## A run outside the matrix\n\n| a | b |\n{end}\nold generated text\n")
    argv = ["--work", str(tmp_path / "w"), "--docs", str(tmp_path / "d"), "--report", str(report), "--report-only",
            "--ship", "none"]
    for _ in range(2):
        assert results.main(argv) == 0
        text = report.read_text()
        assert text.count(start) == 1 and text.count("## A run outside the matrix\n\n| a | b |\n") == 1
        assert "old generated text" not in text and text.index(start) > text.index("## Summary")


def test_shipped_run_also_has_the_per_call_figure(pipeline):
    rec = json.loads((pipeline / "docs" / "door-open__flowpolicy__s0.json").read_text())
    pc = rec["per_call"]
    s = json.loads((pipeline / "work" / "door-open" / "flowpolicy-s0.eval-per-call.json").read_text())
    assert s["history"] == "per-call" and pc["episodes"] == len(s["episodes"]) == 2
    assert pc["successes"] == sum(e["success"] for e in s["episodes"])
    assert "--history per-call" in pc["command"] and pc["ckpt"].endswith("ship/door-open.pt")


def test_run_lock_is_exclusive_and_taken_over_when_stale(tmp_path):
    from flowpolicy.bench.results_stages import RunLock
    ckpt = tmp_path / "flowpolicy-s0.pt"
    a, b = RunLock(ckpt), RunLock(ckpt)
    assert a.acquire() and not b.acquire() and b.busy()
    a.release()
    assert not b.busy() and b.acquire()
    b.release()
    (tmp_path / "flowpolicy-s0.pt.lock").write_text(str(2**22 + 1))     # above Linux's largest pid_max: no such process
    assert a.acquire()
    a.release()
    assert list(tmp_path.iterdir()) == []


def test_archive_comparison_uses_the_training_seeds_both_matrices_ran():
    from flowpolicy.bench.results_report import _versus_lines
    current = {Run("hammer", "flowpolicy", 0): {"success_mean": 0.5}, Run("hammer", "flowpolicy", 1): {"success_mean": 0.9},
               Run("hammer", "ddim", 1): {"success_mean": 0.8}}
    earlier = {Run("hammer", "flowpolicy", 0): {"success_mean": 0.3}, Run("hammer", "ddim", 0): {"success_mean": 0.7}}
    assert _versus_lines(current, earlier, ["hammer"])[-1] == "| hammer | 50.0 / 30.0 (+20.0) | - |"


@pytest.fixture
def next_matrix(monkeypatch):
    """A next matrix declared for the test (the declared one may have none in progress)."""
    nxt = NextMatrix(folder="steps4000", work="runs/results-4000", report="runs/results-4000/RESULTS.md",
                     overrides={"steps": 4000, "eval_every": 500}, title="twice the budget, in progress",
                     about="The declared runs at 4000 steps.")
    for module in (results_matrix, results, results_report):
        monkeypatch.setattr(module, "NEXT", nxt)
    return nxt


def test_report_summarises_the_next_matrix_beside_the_declared_one(pipeline, tmp_path, next_matrix):
    docs = tmp_path / "docs"
    (docs / next_matrix.folder).mkdir(parents=True)
    for name in ("door-open__flowpolicy__s0.json", "door-open__expert.json"):
        (docs / next_matrix.folder / name).write_text((pipeline / "docs" / name).read_text())
    assert results.main(["--work", str(tmp_path / "w"), "--docs", str(docs), "--report", str(tmp_path / "R.md"),
                         "--report-only", "--ship", "none"]) == 0
    current, nxt = (tmp_path / "R.md").read_text().split(f"## Next matrix: {next_matrix.title}")
    assert "| door-open | pending | pending |" in current      # the next matrix is not counted as a current result
    rec = json.loads((pipeline / "docs" / "door-open__flowpolicy__s0.json").read_text())
    assert f"| door-open | {100 * rec['success_mean']:.1f} | pending |" in nxt
    assert f"1 of its {len(DECLARED)} declared runs have finished; `fp-bench results --next` runs the rest" in nxt
    assert f"Its runs trained on:\n\n- {rec['machine']['cpu']} " in nxt and ": 1 run(s), training at " in nxt


def test_next_matrix_report_lists_its_pending_runs_with_next(pipeline, tmp_path, monkeypatch, next_matrix):
    monkeypatch.chdir(tmp_path)                 # NEXT's work folder and report are relative paths
    (tmp_path / "docs" / "results" / next_matrix.folder).mkdir(parents=True)
    name = "door-open__flowpolicy__s0.json"
    (tmp_path / "docs" / "results" / next_matrix.folder / name).write_text((pipeline / "docs" / name).read_text())
    assert results.main(["--next", "--report-only"]) == 0
    text = (tmp_path / next_matrix.report).read_text()
    assert "`fp-bench results --next --runs door-open/ddim/s0`" in text
    assert "`fp-bench results --runs " not in text and "--runs door-open/flowpolicy/s0`" not in text


def test_next_matrix_keeps_its_own_folders_and_settings(capsys, next_matrix):
    s = next_matrix.settings()
    assert s != Settings() and {k for k in s.to_dict() if s.to_dict()[k] != Settings().to_dict()[k]} == set(next_matrix.overrides)
    lay = next_matrix.layout(Layout(Path("runs/results"), Path("docs/results"), Path("docs/RESULTS.md")).docs)
    assert lay.docs == Path("docs/results") / next_matrix.folder and lay.work != Path("runs/results")
    for flag in (["--steps", "3"], ["--work", "w"], ["--rollout-episodes", "0"], ["--ship", "none"]):
        assert results.main(["--next", "--list", *flag]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"drop {flag[0]}" in err[0]


def test_next_without_a_declared_next_matrix_is_one_clear_error(monkeypatch, capsys):
    for module in (results_matrix, results, results_report):
        monkeypatch.setattr(module, "NEXT", None)
    assert results.main(["--next", "--list"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no next matrix is declared" in err[0]


def test_committed_records_were_made_with_the_declared_settings():
    results_dir = Path(__file__).resolve().parents[2] / "docs" / "results"
    recs = [json.loads(p.read_text()) for p in sorted(results_dir.glob("*.json"))]
    assert {(r.task, r.method, r.seed) for r in DECLARED} >= {(x["task"], x["method"], x["train_seed"])
                                                              for x in recs if x["method"] != "expert"}
    for rec in recs:
        if rec["method"] != "expert":
            assert rec["settings"] == Settings().to_dict(), (rec["task"], rec["method"], rec["train_seed"])
            assert f"--steps {Settings().steps} " in rec["commands"]["train"]
    for rec in (json.loads(p.read_text()) for p in sorted((results_dir / "steps1000").glob("*__s*.json"))):
        assert rec["steps"] == 1000 and rec["settings"]["threads"] == 1       # the archived budget


def test_each_archive_is_compared_with_the_matrix_above_it(pipeline, tmp_path):
    first, second = list(ARCHIVES)[:2]
    docs = tmp_path / "docs"
    rec = json.loads((pipeline / "docs" / "door-open__flowpolicy__s0.json").read_text())
    for folder, success in (("", 0.9), (first, 0.6), (second, 0.3)):
        (docs / folder).mkdir(parents=True, exist_ok=True)
        (docs / folder / "door-open__flowpolicy__s0.json").write_text(json.dumps(dict(rec, success_mean=success)))
    assert results.main(["--work", str(tmp_path / "w"), "--docs", str(docs), "--report", str(tmp_path / "R.md"),
                         "--report-only", "--ship", "none"]) == 0
    text = (tmp_path / "R.md").read_text()
    one = text.split(f"## Earlier matrix: {ARCHIVES[first].title}")[1].split("## Earlier matrix")[0]
    two = text.split(f"## Earlier matrix: {ARCHIVES[second].title}")[1].split("## ")[0]
    assert "| door-open | 90.0 / 60.0 (+30.0) | - |" in one          # the declared matrix above the first
    assert "| door-open | 60.0 / 30.0 (+30.0) | - |" in two          # the first archive above the second
    for f in ARCHIVES[first].findings:
        assert f"- {f}" in one


def test_goal_lines_call_equal_success_level_despite_rounding():
    from flowpolicy.bench.results_report import _goal_lines
    # 49/60 both: (0.85 + 0.95 + 0.65) / 3 and (0.8 + 0.85 + 0.8) / 3 differ in the last bits
    res = {Run("assembly", "flowpolicy"): {"success_mean": (0.85 + 0.95 + 0.65) / 3},
           Run("assembly", "ddim"): {"success_mean": (0.8 + 0.85 + 0.8) / 3}}
    assert "assembly: FlowPolicy 81.7% is at least as high as the DDIM baseline's 81.7%" in "\n".join(_goal_lines(res, ["assembly"]))
    res[Run("assembly", "flowpolicy")] = {"success_mean": 0.8}
    assert "assembly: FlowPolicy 80.0% is below the DDIM baseline's 81.7%" in "\n".join(_goal_lines(res, ["assembly"]))


def test_records_name_the_cpu_and_the_report_splits_runs_by_machine(pipeline, tmp_path):
    from flowpolicy.bench.results_stages import SPEED_FLAGS
    rec = json.loads((pipeline / "docs" / "door-open__flowpolicy__s0.json").read_text())
    m = rec["machine"]
    assert set(m["cpu_flags"]) <= set(SPEED_FLAGS)
    if Path("/proc/cpuinfo").exists() and "model\t" in Path("/proc/cpuinfo").read_text():   # x86 Linux
        assert len(m["cpu_id"].split("-")) == 3
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "door-open__flowpolicy__s0.json").write_text(json.dumps(rec))
    other = dict(rec, train_seed=1, machine=dict(m, cpu_id="6-143-8", cpu_flags=["avx2", "amx_bf16"]))
    other["train_seconds"] = 2 * rec["train_seconds"]
    (docs / "door-open__flowpolicy__s1.json").write_text(json.dumps(other))
    argv = ["--work", str(tmp_path / "w"), "--docs", str(docs), "--report", str(tmp_path / "R.md"), "--report-only",
            "--ship", "none"]
    assert results.main(argv) == 0
    text = (tmp_path / "R.md").read_text()
    lines = text.split("## Machine", 1)[1].strip().splitlines()
    assert len(lines) == 2 and "(x86 family-model-stepping 6-143-8; avx2, amx_bf16; no avx512f, " in lines[1]
    assert all(": 1 run(s), training at " in line for line in lines)
    minutes = [float(line.split(" min per run")[0].rsplit("(", 1)[1]) for line in lines]
    assert minutes[1] == pytest.approx(2 * minutes[0], abs=0.1)   # the second machine's run took twice as long
    assert "They trained on more than one machine" in text
    (docs / "door-open__flowpolicy__s1.json").unlink()
    assert results.main(argv) == 0
    assert "more than one machine" not in (tmp_path / "R.md").read_text()
