"""Fixtures of the serving tests: one tiny model and one shared server per module."""

from __future__ import annotations

import pytest

from tests.server.serving_helpers import load_model, start_server


@pytest.fixture(scope="module")
def tiny_model(tiny_checkpoint):
    return load_model(tiny_checkpoint)


@pytest.fixture(scope="module")
def server(tiny_model):
    s = start_server([tiny_model])
    yield s
    s.stop(grace=1.0)
