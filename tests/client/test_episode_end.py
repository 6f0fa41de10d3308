"""end_episode in the sans-IO session core, with hand-built responses: what it sends, that the next
request starts a new history, and that a server which does not know episode ends fails nothing."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from flowpolicy.client.chunks import ActionChunkQueue
from flowpolicy.client.errors import PolicyError
from flowpolicy.client.session import DROP_STREAM, NoAnswer, Send, run_steps
from flowpolicy.v1 import policy_pb2 as pb
from tests.client.test_session_core import ACTIONS, CODES, answer, core, drive, scripted, sends

pytestmark = pytest.mark.unit


def taken_ok(req: pb.ActRequest) -> pb.ActResponse:
    """A server that knows episode ends: OK, no actions."""
    return pb.ActResponse(request_id=req.request_id, model="door-open")


def refused(req: pb.ActRequest) -> pb.ActResponse:
    """A server that predates episode ends: the request has no observation."""
    resp = pb.ActResponse(request_id=req.request_id)
    resp.status.code, resp.status.message = CODES["INVALID_ARGUMENT"], "observation: required"
    return resp


def end(c, *replies, success=None, **kw):
    """Run one end_episode, answering its Sends in order -> (what it returned, the steps it took)."""
    taken: list = []
    return run_steps(c.episode_end(success, **kw), scripted(replies, taken)), taken


@pytest.mark.parametrize("success", [True, False, None])
def test_the_end_goes_once_with_its_outcome_and_no_observation_and_the_next_act_starts_over(success):
    c = core()
    drive(c, answer)
    ok, taken = end(c, taken_ok, success=success, timeout_s=0.25)
    assert ok and [type(s) for s in taken] == [Send]
    (req,) = sends(taken)
    assert req.HasField("episode_end") and not req.HasField("observation") and req.model == "door-open"
    assert req.episode_end.HasField("success") == (success is not None)
    assert success is None or req.episode_end.success is success
    assert req.timeout_ms == 250 and req.request_id
    got, taken = drive(c, answer)
    np.testing.assert_array_equal(got, ACTIONS)
    assert sends(taken)[0].reset   # a new episode, a new history


def test_nothing_is_sent_when_no_episode_is_open():
    c = core()
    assert end(c) == (True, [])
    drive(c, answer)
    end(c, taken_ok)
    assert end(c, success=True) == (True, [])       # that episode already ended


def test_a_server_that_refuses_the_end_fails_nothing_and_warns_once(caplog):
    c = core()
    with caplog.at_level(logging.WARNING, logger="flowpolicy.client.session"):
        for _ in range(3):
            drive(c, answer)
            ok, taken = end(c, refused, success=True)
            assert not ok and len(taken) == 1       # never retried
    assert c.episode_ends_refused == 3
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "INVALID_ARGUMENT" in warnings[0] and "observation: required" in warnings[0]
    _, taken = drive(c, answer)
    assert sends(taken)[0].reset


@pytest.mark.parametrize("reply", [NoAnswer.TIMED_OUT, NoAnswer.CLOSED, PolicyError("UNAVAILABLE", "down")])
def test_no_answer_to_the_end_drops_the_stream_and_is_no_failure(reply):
    c = core()
    drive(c, answer)
    ok, taken = end(c, reply)
    assert not ok and [type(s) for s in taken] == [Send, type(DROP_STREAM)]
    assert c.episode_ends_refused == 1


def test_an_answer_for_another_request_is_not_taken_as_the_end():
    c = core()
    drive(c, answer)
    ok, _ = end(c, lambda req: pb.ActResponse(request_id="someone-else-1"))
    assert not ok


class FakeSession:
    def __init__(self):
        self.calls = []

    def act(self, points, agent_pos):
        self.calls.append("act")
        return ACTIONS

    def end_episode(self, success=None):
        self.calls.append(("end", success))
        return True

    def reset(self):
        self.calls.append("reset")


def test_the_chunk_queue_drops_the_rest_of_its_chunk_at_the_end():
    s = FakeSession()
    q = ActionChunkQueue(s)
    q.next(None, None)
    assert not q.needs_observation()
    assert q.end_episode(True) and q.needs_observation()
    assert s.calls == ["act", ("end", True)]
