"""The sans-IO session core driven by hand-built flowpolicy.v1 responses: no server, no transport."""

from __future__ import annotations

import numpy as np
import pytest

from flowpolicy.client.errors import PolicyError, ServerUnavailable
from flowpolicy.client.messages import build_request, decode, encode
from flowpolicy.client.session import (
    DROP_STREAM, RETRY_CODES, NoAnswer, Pause, Retry, Send, SessionCore, UnaryRetry, backoff_s, run_steps)
from flowpolicy.v1 import policy_pb2 as pb

pytestmark = pytest.mark.unit

POINTS = np.zeros((8, 3), np.float32)
AGENT_POS = np.zeros(5, np.float32)
ACTIONS = np.arange(6, dtype=np.float32).reshape(3, 2)
CODES = {"OK": 0, "DEADLINE_EXCEEDED": 4, "NOT_FOUND": 5, "INVALID_ARGUMENT": 3, "RESOURCE_EXHAUSTED": 8,
         "INTERNAL": 13, "UNAVAILABLE": 14}


class Clock:
    def __init__(self, t: float = 100.0):
        self.t = t

    def __call__(self) -> float:
        return self.t


def answer(req: pb.ActRequest, code: str = "OK", *, actions: pb.Tensor | None = None, history_reset: bool = False,
           request_id: str | None = None) -> pb.ActResponse:
    """The server's answer to `req`: ACTIONS and fixed timings, or an error status."""
    resp = pb.ActResponse(request_id=req.request_id if request_id is None else request_id,
                          model_version="v7", history_reset=history_reset,
                          timings=pb.Timings(queue_wait_ms=1.5, compute_ms=2.0, server_ms=4.0, batch_size=3))
    if code != "OK":
        resp.status.code, resp.status.message = CODES[code], f"{code.lower()} from the server"
    else:
        resp.actions.CopyFrom(encode(ACTIONS, "actions", 2) if actions is None else actions)
    return resp


def core(retry: Retry = Retry(backoff_base_s=0.01, backoff_max_s=0.01), timeout_s: float = 2.0, clock=None):
    return SessionCore("fake:1", "door-open", timeout_s, retry, clock=clock or Clock())


def scripted(replies, taken: list):
    """A perform(step) that records each step in `taken` and answers Sends with `replies` in order (a
    reply is a function of the request, or as is), sent at t = 100."""
    pending = list(replies)

    def perform(step):
        taken.append(step)
        if not isinstance(step, Send):
            return None
        reply = pending.pop(0)
        return (reply(step.request) if callable(reply) else reply), 100.0
    return perform


def drive(c: SessionCore, *replies, **call_kw):
    """Run one call, answering its Sends in order -> (actions or the raised PolicyError, the steps it took)."""
    taken: list = []
    try:
        return run_steps(c.call(POINTS, AGENT_POS, **call_kw), scripted(replies, taken)), taken
    except PolicyError as e:
        return e, taken


def sends_of(taken) -> list[Send]:
    return [s for s in taken if isinstance(s, Send)]


def sends(taken) -> list[pb.ActRequest]:
    return [s.request for s in sends_of(taken)]


def test_an_answer_gives_the_actions_timings_and_version_and_the_next_request_continues_the_history():
    clock = Clock()
    c = core(clock=clock)

    def later(req):
        clock.t = 100.25  # the answer comes 250 ms after the send
        return answer(req)

    got, taken = drive(c, later, noise_seed=7, timeout_s=0.5)
    np.testing.assert_array_equal(got, ACTIONS)
    assert got.dtype == np.float32 and got.flags.writeable
    (req,) = sends(taken)
    assert req.reset and req.model == "door-open" and req.noise_seed == 7 and req.timeout_ms == 500
    assert not req.observe_only and taken[0].wait_s == pytest.approx(1.5)  # the server's deadline plus a margin
    assert c.last_timings.batch_size == 3 and c.last_timings.server_ms == 4.0
    assert c.last_timings.round_trip_ms == pytest.approx(250.0)
    assert c.last_model_version == "v7" and not c.history_restarted and c.history_open

    _, taken = drive(c, answer)
    (nxt,) = sends(taken)
    assert not nxt.reset and not nxt.HasField("noise_seed") and nxt.timeout_ms == 2000
    assert nxt.request_id != req.request_id and nxt.request_id.split("-")[0] == req.request_id.split("-")[0]
    c.reset()
    _, taken = drive(c, answer, observe_only=True)
    assert sends(taken)[0].reset and sends(taken)[0].observe_only


def test_a_response_for_another_request_is_refused_and_not_retried():
    c = core()
    err, taken = drive(c, lambda req: answer(req, request_id="someone-else-1"))
    assert isinstance(err, PolicyError) and err.code == "INTERNAL" and "someone-else-1" in err.message
    assert len(taken) == 1 and c.last_timings is None


@pytest.mark.parametrize("code", ["INVALID_ARGUMENT", "NOT_FOUND", "DEADLINE_EXCEEDED", "INTERNAL"])
def test_an_error_status_raises_its_code_once_and_the_episode_still_starts_fresh(code):
    c = core()
    err, taken = drive(c, lambda req: answer(req, code))
    assert type(err) is PolicyError and err.code == code and err.message == f"{code.lower()} from the server"
    assert len(taken) == 1 and not c.history_open
    _, taken = drive(c, answer)
    assert sends(taken)[0].reset  # nothing was accepted: the next request still starts the history


def test_a_full_queue_is_retried_on_the_same_stream_with_the_same_request():
    c = core()
    got, taken = drive(c, lambda req: answer(req, "RESOURCE_EXHAUSTED"), answer)
    np.testing.assert_array_equal(got, ACTIONS)
    assert [type(s) for s in taken] == [Send, Pause, Send]
    first, again = sends(taken)
    assert again is first and 0.005 <= taken[1].seconds <= 0.01


def test_a_draining_server_is_left_and_the_request_goes_on_a_new_stream():
    c = core()
    got, taken = drive(c, lambda req: answer(req, "UNAVAILABLE"), answer)
    np.testing.assert_array_equal(got, ACTIONS)
    assert [type(s) for s in taken] == [Send, type(DROP_STREAM), Pause, Send]


def test_retries_end_after_max_reconnects():
    c = core(Retry(max_reconnects=2, backoff_base_s=0.0))
    err, taken = drive(c, *[lambda req: answer(req, "RESOURCE_EXHAUSTED")] * 3)
    assert err.code == "RESOURCE_EXHAUSTED" and len(sends(taken)) == 3


def test_after_a_reconnect_the_session_says_the_server_started_a_history_it_did_not_ask_for():
    c = core()
    drive(c, answer)
    got, taken = drive(c, NoAnswer.CLOSED, lambda req: answer(req, history_reset=True))
    np.testing.assert_array_equal(got, ACTIONS)
    assert [type(s) for s in taken] == [Send, type(DROP_STREAM), Pause, Send]
    assert not sends(taken)[1].reset  # the same mid-episode request, now on a new stream
    assert c.history_restarted and c.history_restarts == 1
    drive(c, answer)
    assert not c.history_restarted and c.history_restarts == 1


def test_a_history_the_request_asked_for_is_no_restart():
    c = core()
    drive(c, NoAnswer.CLOSED, lambda req: answer(req, history_reset=True))
    assert not c.history_restarted and c.history_restarts == 0


def test_a_stream_that_stays_closed_is_server_unavailable():
    c = core(Retry(max_reconnects=1, backoff_base_s=0.0))
    err, taken = drive(c, NoAnswer.CLOSED, NoAnswer.CLOSED)
    assert isinstance(err, ServerUnavailable) and "fake:1 closed the stream" in err.message
    assert [type(s) for s in taken] == [Send, type(DROP_STREAM), Pause, Send, type(DROP_STREAM)]


def test_a_lost_transport_is_retried_only_for_its_lost_codes():
    exhausted = PolicyError("RESOURCE_EXHAUSTED", "message larger than max")
    err, taken = drive(core(), exhausted)
    assert err is exhausted and [type(s) for s in taken] == [Send, type(DROP_STREAM)]
    got, _ = drive(core(Retry(lost_codes=RETRY_CODES, backoff_base_s=0.0)), exhausted, answer)
    np.testing.assert_array_equal(got, ACTIONS)


def test_no_answer_in_time_drops_the_stream_and_is_deadline_exceeded():
    err, taken = drive(core(), NoAnswer.TIMED_OUT, timeout_s=0.3)
    assert err.code == "DEADLINE_EXCEEDED" and err.message == "no answer from fake:1 within 0.3s"
    assert [type(s) for s in taken] == [Send, type(DROP_STREAM)]


def test_within_timeout_the_tries_share_one_deadline():
    clock = Clock()
    c = core(Retry(backoff_base_s=0.2, backoff_max_s=0.2, lost_codes=RETRY_CODES, within_timeout=True),
             timeout_s=1.0, clock=clock)

    def unavailable_later(req):
        clock.t += 0.45
        return ServerUnavailable("no route")

    err, taken = drive(c, unavailable_later, unavailable_later)
    # Sends at t=0 and t=0.45; after the reply at t=0.9 a pause of 0.1 to 0.2 s would end past t=1.
    assert isinstance(err, ServerUnavailable) and [type(s) for s in taken] == [Send, type(DROP_STREAM), Pause,
                                                                               Send, type(DROP_STREAM)]
    assert [s.time_left_s for s in sends_of(taken)] == pytest.approx([1.0, 0.55])


@pytest.mark.parametrize("tensor", [
    pb.Tensor(shape=[3, 2], dtype=pb.DTYPE_FLOAT32, data=b"\0" * 20),       # 5 floats for 6
    pb.Tensor(shape=[3, 2], dtype=pb.DTYPE_UNSPECIFIED, data=b"\0" * 24),   # no dtype
    pb.Tensor(shape=[], dtype=pb.DTYPE_FLOAT32, data=b""),                  # a scalar without its bytes
    pb.Tensor(shape=[-2, -2], dtype=pb.DTYPE_FLOAT32, data=b"\0" * 16),     # negative sizes whose product fits
])
def test_a_malformed_actions_tensor_is_internal_and_not_retried(tensor):
    c = core()
    err, taken = drive(c, lambda req: answer(req, actions=tensor))
    assert err.code == "INTERNAL" and "malformed actions tensor" in err.message and len(taken) == 1
    with pytest.raises(PolicyError, match="malformed"):
        decode(tensor)


def test_observations_of_the_wrong_rank_are_refused_before_anything_is_sent():
    c = core()
    with pytest.raises(PolicyError, match="points: expected a 2-D array"):
        next(c.call(np.zeros(24, np.float32), AGENT_POS))
    with pytest.raises(PolicyError, match="agent_pos: expected a 1-D array"):
        build_request("x-1", None, POINTS, AGENT_POS[None], reset=True, timeout_s=None, noise_seed=None)


def test_unary_retry_waits_out_unavailable_until_its_deadline_and_raises_anything_else():
    clock = Clock()
    retry = UnaryRetry(1.0, (0.2, 0.2), clock=clock)
    assert retry.time_left_s() == pytest.approx(1.0)
    assert 0.1 <= retry.pause_s(ServerUnavailable("down")) <= 0.2
    with pytest.raises(PolicyError, match="NOT_FOUND"):
        retry.pause_s(PolicyError("NOT_FOUND", "no model"))
    clock.t += 0.9
    with pytest.raises(ServerUnavailable):  # the pause would end past the deadline
        retry.pause_s(ServerUnavailable("down"))
    clock.t += 5
    assert retry.time_left_s() == 0.01


def test_backoff_doubles_with_jitter_up_to_its_cap():
    for attempt, hi in [(0, 0.1), (1, 0.2), (2, 0.4), (5, 1.0)]:
        assert hi / 2 <= backoff_s(attempt, 0.1, 1.0) <= hi
