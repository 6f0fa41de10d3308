"""fp-bench overload on small settings: it runs both phases against one server and writes the
documented JSON fields; no answer is lost, duplicated or misordered."""
import json

from flowpolicy.bench import cli

PHASE_KEYS = ("ok_per_s", "exhausted", "deadline_exceeded", "ok_p50_ms", "ok_p99_ms",
              "deadline_answer_p99_ms_over_budget", "lost", "duplicated", "misordered", "mean_batch")


def test_overload_writes_both_phases(tmp_path):
    out = tmp_path / "overload.json"
    # 8 streams x 8 in flight = 64 requests against a queue of 16: the queue overflows.
    assert cli.main(["--threads", "1", "overload", "--streams", "8", "--channels", "2", "--in-flight", "8",
                     "--duration", "2", "--rounds", "1", "--short-fraction", "0.5", "--budget-ms", "5",
                     "--max-queue", "16", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    for phase in ("without_budgets", "with_short_budgets"):
        assert all(k in r[phase] for k in PHASE_KEYS), r[phase]
        assert r[phase]["ok"] > 0
        assert (r[phase]["lost"], r[phase]["duplicated"], r[phase]["misordered"], r[phase]["stream_errors"]) == (0, 0, 0, 0)
    assert r["without_budgets"]["deadline_exceeded"] == 0
    assert r["without_budgets"]["exhausted"] > 0  # the scenario does overload the server
    assert r["short_budget_streams"] == 4
    assert r["health_end"] == "SERVING" and "rss_growth" in r and r["ok_ratio_with_short_budgets"] > 0
