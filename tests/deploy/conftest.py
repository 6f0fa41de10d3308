"""Fixtures of the deploy tests: the promtool/prometheus binaries, and a real fp-serve with traffic.

`served_with_traffic` starts `python -m flowpolicy.server.cli` on a tiny checkpoint (ports 0, ready
file), opens Act sessions through flowpolicy.client and sends a known number of good and bad
requests, so /metrics holds every series the dashboard and the rules read.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from tests.deploy.fp_serve_support import Served, send_traffic, start_fp_serve, stop


def _binary(name: str) -> str:
    path = shutil.which(name) or (f"/usr/bin/{name}" if os.access(f"/usr/bin/{name}", os.X_OK) else None)
    if path is None:
        pytest.skip(f"`{name}` not installed (Debian package `prometheus`: apt-get install -y prometheus)")
    return path


@pytest.fixture(scope="session")
def promtool() -> str:
    return _binary("promtool")


@pytest.fixture(scope="session")
def prometheus_bin() -> str:
    return _binary("prometheus")


@pytest.fixture(scope="session")
def fp_serve(tiny_checkpoint, tmp_path_factory):
    """A real fp-serve on a tiny checkpoint: (process, ready-file dict)."""
    proc, ready = start_fp_serve(Path(tiny_checkpoint), tmp_path_factory.mktemp("fp-serve"))
    yield proc, ready
    stop(proc)


@pytest.fixture(scope="session")
def served_with_traffic(fp_serve) -> Served:
    """fp-serve after 40 good and 3 bad Act requests."""
    from flowpolicy.client import PolicyClient

    _, ready = fp_serve
    client = PolicyClient(f"127.0.0.1:{ready['port']}", timeout_s=10.0)
    try:
        (model,) = client.list_models()
    finally:
        client.close()
    served = Served(port=ready["port"], metrics_port=ready["metrics_port"], model=model)
    send_traffic(served, n_ok=40, n_bad=3)
    return served
