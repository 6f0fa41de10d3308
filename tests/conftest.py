"""Project-wide fixtures. Headless rendering must be chosen before anything imports mujoco."""
from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402

from tests.helpers import make_tiny_checkpoint  # noqa: E402

# Two cores are shared by the tests and the servers they start: one intra-op thread keeps runs stable.
torch.set_num_threads(1)


def pytest_collection_modifyitems(items):
    """A test module marked `unit` (pytestmark) holds fast in-process tests only; every other test is an
    integration test (real servers, processes, rendering, training). `pytest -m unit` is the quick loop."""
    for item in items:
        if item.get_closest_marker("unit") is None:
            item.add_marker(pytest.mark.integration)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> str:
    """A tiny random-weight FlowPolicy checkpoint: 64 points, state 9, action 4, task door-open."""
    return str(make_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "door-open.pt"))


@pytest.fixture(scope="session")
def tiny_policy(tiny_checkpoint):
    """The tiny checkpoint's torch policy as trained: the in-process reference served actions must equal."""
    from flowpolicy.policy.checkpoint import load_checkpoint
    return load_checkpoint(tiny_checkpoint).policy.eval()
