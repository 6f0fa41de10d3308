"""Smoke runs of fp-bench subcommands on tiny settings: they run and write the documented JSON keys."""
import json

import pytest
import torch

from flowpolicy.bench import cli
from flowpolicy.policy.config import NetworkConfig


def test_nfe_writes_its_figures(tmp_path):
    out = tmp_path / "nfe.json"
    assert cli.main(["nfe", "--preset", "tiny", "--points", "32", "--runs", "3", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    for key in ("flowpolicy_ms", "ddim10_ms", "speedup", "preset", "device", "plain_ms", "optimized_ms",
                "speedup_vs_plain_b1", "max_abs_diff"):
        assert key in r
    assert r["preset"] == "tiny" and r["device"] == "cpu"
    assert r["ddim10_ms"] > r["flowpolicy_ms"] > 0  # ten network evaluations cost more than one
    assert r["max_abs_diff"] < 1e-5 and r["folded_max_abs_diff"] < 1e-5
    assert r["optimized_backend"] == "onnx" and r["folded_ms"] > 0  # optimized = the served default on the CPU


def test_backends_compares_every_cpu_backend(tmp_path):
    out = tmp_path / "be.json"
    assert cli.main(["backends", "--preset", "tiny", "--points", "32", "--batches", "1,4", "--runs", "3",
                     "--no-compile", "--no-low-precision", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert set(r["batches"]) == {"1", "4"}
    for row in r["batches"].values():
        assert set(row) == {"eager", "folded", "onnx"}
        assert row["eager"]["speedup_vs_eager"] == 1.0 and row["eager"]["max_abs_diff"] == 0.0
        assert row["onnx"]["speedup_vs_onnx"] == 1.0
        assert all(v["ms"] > 0 and v["max_abs_diff"] < 1e-5 for v in row.values())
    assert r["startup_s"]["onnx"] >= r["startup_s"]["folded"] > 0
    assert r["fastest_b1"] in {"eager", "folded", "onnx"} and r["rss_growth_mb"]["onnx"] > 0


def test_backends_low_precision_rows_and_readme_table(tmp_path):
    pytest.importorskip("openvino")
    out, readme = tmp_path / "be.json", tmp_path / "README.md"
    readme.write_text("# x\n<!-- fp-bench-backends:start -->\nSTALE-TABLE\n<!-- fp-bench-backends:end -->\ntail\n")
    assert cli.main(["backends", "--preset", "tiny", "--points", "32", "--batches", "1,32", "--runs", "3",
                     "--no-compile", "--json", str(out), "--readme", str(readme)]) == 0
    r = json.loads(out.read_text())
    for row in r["batches"].values():
        assert set(row) == {"eager", "folded", "onnx", "bf16", "int8"}
        assert all(0 < row[name]["max_abs_diff"] < 0.1 for name in ("bf16", "int8"))  # close, not exact
    assert all(r["startup_s"][k] > r["startup_s"]["folded"] for k in ("bf16", "int8"))
    assert {"onnx", "bf16", "int8"} <= set(r["rss_growth_mb"]) and isinstance(r["machine"]["cpu_units"], list)
    text = readme.read_text()
    assert "STALE-TABLE" not in text and text.endswith("<!-- fp-bench-backends:end -->\ntail\n")
    assert "| int8 | int8 weights |" in text and "Measured by `fp-bench backends --preset tiny" in text


@pytest.mark.slow
def test_backends_candidates_are_the_designs_not_kept(tmp_path):
    pytest.importorskip("openvino")
    out = tmp_path / "be.json"
    assert cli.main(["backends", "--preset", "tiny", "--points", "32", "--batches", "1,4", "--runs", "3",
                     "--no-compile", "--candidates", "--json", str(out)]) == 0
    rejected = {"ort-int8-dynamic", "torch-bf16-autocast", "openvino-fp32", "openvino-int4"}
    for row in json.loads(out.read_text())["batches"].values():
        assert set(row) == {"eager", "folded", "onnx", "bf16", "int8"} | rejected
        assert all(0 < row[name]["max_abs_diff"] < 0.1 for name in ("ort-int8-dynamic", "torch-bf16-autocast"))
        assert row["openvino-fp32"]["max_abs_diff"] < 1e-4


def test_train_speed_compares_the_candidates_side_by_side(tmp_path, capsys):
    out = tmp_path / "train.json"
    assert cli.main(["train", "--presets", "tiny", "--points", "32", "--batch-size", "8", "--steps", "4",
                     "--eval-every", "2", "--methods", "flowpolicy,ddim", "--candidates", "reference,fast,fast-bf16",
                     "--rounds", "2", "--round-steps", "2",
                     "--json", str(out)]) == 0
    runs = json.loads(out.read_text())["runs"]
    assert [(r["method"], r["candidate"]) for r in runs] == [
        (m, c) for m in ("flowpolicy", "ddim") for c in ("reference", "fast", "fast-bf16")]
    assert all(r["steps_per_s"] > 0 and [p["step"] for p in r["val_mse"]] == [2, 4] for r in runs)
    assert all(r["val_mse"][-1]["val_mse"] > 0 and len(r["val_mse_ratio_vs_first"]) == 2 for r in runs)
    assert runs[0]["speedup_vs_first"] == 1.0 and all(len(r["ms_per_step_rounds"]) == 2 for r in runs)
    assert cli.main(["train", "--presets", "tiny", "--candidates", "fast,turbo"]) == 2
    assert "unknown training candidate(s) turbo" in capsys.readouterr().err
    assert cli.main(["train", "--presets", "tiny", "--data", str(tmp_path / "missing.zarr")]) == 2
    assert cli.main(["train", "--presets", "tiny", "--round-steps", "1"]) == 2
    assert "round_steps must be at least 2" in capsys.readouterr().err


def test_train_speed_trains_each_fourier_candidate_with_its_octaves(tmp_path, monkeypatch):
    from flowpolicy.bench import train_speed
    seen = []
    real_train = train_speed.train

    def recording_train(replay, cfg, tc, out, **kw):
        seen.append((cfg.network.point_encoding, cfg.network.fourier_octaves))
        return real_train(replay, cfg, tc, out, **kw)

    monkeypatch.setattr(train_speed, "train", recording_train)
    train_speed.run(("tiny",), n_points=32, batch_size=8, steps=2, candidates=("fast-bf16", "fast-bf16-fourier2",
                    "fast-bf16-fourier"), rounds=1, round_steps=2)
    assert set(seen) == {("xyz", NetworkConfig.fourier_octaves), ("fourier", 2),
                         ("fourier", NetworkConfig.fourier_octaves)}


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on machines without a GPU")
@pytest.mark.parametrize("argv", [["nfe", "--device", "cuda"], ["gpu"]])
def test_cuda_request_without_a_gpu_is_one_clear_error(capsys, argv):
    assert cli.main(argv) == 2
    assert "no CUDA device" in capsys.readouterr().err


def test_all_quick_writes_every_figure(tmp_path):
    out, plot = tmp_path / "all.json", tmp_path / "tp.png"
    threads = torch.get_num_threads()
    assert cli.main(["all", "--quick", "--preset", "tiny", "--plot", str(plot), "--json", str(out)]) == 0
    assert torch.get_num_threads() == threads  # benchmarks restore the calling process's thread count
    r = json.loads(out.read_text())
    assert {"flowpolicy_ms", "ddim10_ms", "speedup", "plain_ms", "optimized_ms"} <= set(r["nfe"])
    serve = r["serve"]
    for key in ("inproc_p50_ms", "grpc_p50_ms", "grpc_p99_ms", "floor_p50_ms", "overhead_ratio"):
        assert serve[key] == serve[key] and serve[key] is not None  # present and not NaN
    assert serve["grpc_p50_ms"] > serve["floor_p50_ms"] > 0  # a real call costs more than the bare transport
    assert serve["floor_think_p50_ms"] > serve["think_ms"] > 0  # the think floor includes its pass
    assert min(serve["floor_think_inline_p50_ms"], serve["floor_think_sync_server_p50_ms"]) > serve["think_ms"]
    assert serve["grpc_raw_client_p50_ms"] > serve["floor_p50_ms"]  # raw Act bytes still run the model
    assert serve["backend"] == "auto" and serve["breakdown_p50_ms"]["compute"] > 0
    assert set(serve["breakdown_p50_ms"]) == {"queue_wait", "compute", "server_other", "outside_server"}
    assert {"eager", "folded", "onnx"} <= set(r["backends"]["batches"]["32"])  # all runs without torch.compile
    assert "compiled" not in r["backends"]["batches"]["32"]
    tp = r["throughput"]
    assert [p["streams"] for p in tp["points"]] == [1, 8, 32]
    assert tp["points"][-1]["mean_batch_size"] > 1  # 32 streams really get batched
    for key in ("efficiency", "batching_gain", "plain_b32_ms", "optimized_b32_ms", "speedup_vs_plain_b32"):
        assert tp[key] > 0
    assert plot.stat().st_size > 10_000
    for size in ("84", "128"):
        stages = r["pipeline"][size]
        assert {"step_ms", "render_ms", "cloud_ms", "crop_ms", "fps_ms", "total_ms"} <= set(stages)
        assert stages["total_ms"] >= stages["render_ms"] > 0
    assert r["train"]["runs"][0]["steps_per_s"] > 0


def test_serve_passes_its_serve_flags_to_every_fp_serve(tmp_path, capsys):
    out = tmp_path / "serve.json"
    assert cli.main(["serve", "--preset", "tiny", "--points", "32", "--requests", "6",
                     "--serve-flags", "--gil-switch-ms 5", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["server_args"] == ["--gil-switch-ms", "5"] and r["grpc_p50_ms"] > r["floor_p50_ms"] > 0
    capsys.readouterr()
    assert cli.main(["serve", "--preset", "tiny", "--points", "32", "--requests", "6",
                     "--serve-flags=--no-such-flag"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unrecognized arguments: --no-such-flag" in err[0]


def test_a_reader_that_goes_away_ends_the_command_without_a_traceback():
    """`fp-bench probe --list | head`: the write into a closed pipe raises BrokenPipeError."""
    import subprocess
    import sys
    code = ("import sys; from flowpolicy.bench import cli, probe\n"
            "def listing(argv):\n"
            "    raise BrokenPipeError(32, 'Broken pipe')\n"
            "probe.main = listing\n"
            "sys.exit(cli.main(['probe', '--list']))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
