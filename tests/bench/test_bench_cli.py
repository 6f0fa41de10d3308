"""Smoke runs of fp-bench subcommands on tiny settings: they run and write the documented JSON keys."""
import json

import pytest
import torch

from flowpolicy.bench import cli


def test_nfe_writes_its_figures(tmp_path):
    out = tmp_path / "nfe.json"
    assert cli.main(["nfe", "--preset", "tiny", "--points", "32", "--runs", "3", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    for key in ("flowpolicy_ms", "ddim10_ms", "speedup", "preset", "device", "plain_ms", "optimized_ms",
                "speedup_vs_plain_b1", "max_abs_diff"):
        assert key in r
    assert r["preset"] == "tiny" and r["device"] == "cpu"
    assert r["ddim10_ms"] > r["flowpolicy_ms"] > 0  # ten network evaluations cost more than one
    assert r["max_abs_diff"] < 1e-5


def test_train_speed_runs_the_training_loop(tmp_path):
    out = tmp_path / "train.json"
    assert cli.main(["train", "--presets", "tiny", "--points", "32", "--batch-size", "8", "--steps", "3",
                     "--methods", "flowpolicy,ddim", "--json", str(out)]) == 0
    runs = json.loads(out.read_text())["runs"]
    assert [(r["preset"], r["method"]) for r in runs] == [("tiny", "flowpolicy"), ("tiny", "ddim")]
    assert all(r["steps_per_s"] > 0 for r in runs)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error on machines without a GPU")
@pytest.mark.parametrize("argv", [["nfe", "--device", "cuda"], ["gpu"]])
def test_cuda_request_without_a_gpu_is_one_clear_error(capsys, argv):
    assert cli.main(argv) == 2
    assert "no CUDA device" in capsys.readouterr().err
