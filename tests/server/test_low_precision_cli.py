"""fp-serve --backend int8 end to end: the gate's verdict reaches clients in ModelInfo.precision."""
from __future__ import annotations

import numpy as np
import pytest

from flowpolicy.client import PolicyClient
from tests.server.serving_helpers import fp_serve, random_obs, wait_ready_file

pytest.importorskip("openvino")


@pytest.mark.parametrize("tolerance, precision", [("0.05", "int8"), ("1e-9", "fp32")])
def test_served_precision_follows_the_gate(tiny_checkpoint, tmp_path, tolerance, precision):
    ready = tmp_path / "ready.json"
    proc = fp_serve(["--ckpt", tiny_checkpoint, "--port", "0", "--metrics-port", "-1", "--backend", "int8",
                     "--gate-tolerance", tolerance, "--ready-file", str(ready)])
    try:
        port = wait_ready_file(ready, proc)["port"]
        with PolicyClient(f"127.0.0.1:{port}") as c:
            assert c.model_info().precision == precision
            s = c.session()
            actions = s.act(*random_obs(np.random.default_rng(0)))
            assert actions.shape == (c.model_info().executed_steps, 4) and np.isfinite(actions).all()
            s.close()
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=30)
    verdict = "serving int8:" if precision == "int8" else "serving fp32 instead of int8:"
    assert sum(verdict in line for line in err.splitlines()) == 1, err
    assert "Traceback" not in err


def test_gate_tolerance_must_be_positive(tiny_checkpoint):
    proc = fp_serve(["--ckpt", tiny_checkpoint, "--backend", "int8", "--gate-tolerance", "0"])
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 2 and "--gate-tolerance: must be > 0, got 0" in err
