"""fp-bench overload on small settings: it runs both phases against one server and writes the
documented JSON fields; no answer is lost, duplicated or misordered."""
import json

from flowpolicy.bench import cli

PHASE_KEYS = ("ok_per_s", "exhausted", "deadline_exceeded", "ok_p50_ms", "ok_p99_ms",
              "deadline_answer_p99_ms_over_budget", "lost", "duplicated", "misordered", "mean_batch",
              "loop_lag_p50_ms", "loop_lag_p99_ms")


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
        assert 0 < r[phase]["loop_lag_p50_ms"] <= r[phase]["loop_lag_p99_ms"]  # the probe ran during the phase
        assert (r[phase]["lost"], r[phase]["duplicated"], r[phase]["misordered"], r[phase]["stream_errors"]) == (0, 0, 0, 0)
    assert r["without_budgets"]["deadline_exceeded"] == 0
    assert r["without_budgets"]["exhausted"] > 0  # the scenario does overload the server
    assert r["short_budget_streams"] == 4
    assert r["health_end"] == "SERVING" and "rss_growth" in r and r["ok_ratio_with_short_budgets"] > 0


def test_bucket_quantile_reads_the_observations_between_two_scrapes():
    from flowpolicy.bench.harness import bucket_quantile
    before = {0.001: 5.0, 0.01: 5.0, 0.1: 5.0, float("inf"): 5.0}
    after = {0.001: 95.0, 0.01: 104.0, 0.1: 105.0, float("inf"): 105.0}   # 90, 9, 1 new observations
    assert bucket_quantile(before, after, 0.5) == 0.001
    assert bucket_quantile(before, after, 0.95) == 0.01
    assert bucket_quantile(before, after, 0.999) == 0.1
    assert bucket_quantile(after, after, 0.5) is None
