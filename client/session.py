"""The client session core, without I/O: what one episode session sends, how it checks what comes
back, and when it sends a request again. The gRPC (blocking and asyncio) and zenoh sessions are
shells around it that perform its steps and nothing else.

    core = SessionCore("127.0.0.1:50051", "door-open", timeout_s=5.0)
    steps = core.call(points, agent_pos)        # a generator of steps
    step = next(steps)                          # Send(request, time_left_s): send it, wait step.wait_s
    step = steps.send((reply, sent_at))         # reply: ActResponse | PolicyError | NoAnswer
    ...                                         # DROP_STREAM: give the stream up; Pause(seconds): sleep;
                                                # both are answered with None
    # StopIteration.value: actions (executed_steps, Da) float32; a failure raises PolicyError
    steps = core.episode_end(success=True)      # the same steps; the value: whether the server took it
"""

from __future__ import annotations

import enum
import logging
import random
import time
import uuid
from collections.abc import Callable, Generator
from dataclasses import dataclass

import numpy as np

from flowpolicy.client.errors import PolicyError, ServerUnavailable, code_name
from flowpolicy.client.messages import build_request, decode
from flowpolicy.v1 import policy_pb2 as pb

log = logging.getLogger(__name__)

# Answers with these codes were refused before the server touched the stream's history, so the
# request may go again (UNAVAILABLE: that server is draining, a new stream finds another one;
# RESOURCE_EXHAUSTED: its queue was full).
RETRY_CODES = frozenset({"UNAVAILABLE", "RESOURCE_EXHAUSTED"})
# The server answers DEADLINE_EXCEEDED itself at the request's deadline; the margin lets that answer arrive.
ANSWER_MARGIN_S = 1.0


@dataclass(frozen=True)
class Timings:
    """Server-side timings of the last act() plus the client-measured round trip, in ms."""

    queue_wait_ms: float
    compute_ms: float
    server_ms: float
    batch_size: int
    round_trip_ms: float


@dataclass(frozen=True)
class Send:
    """Send `request` (on the open stream, or a new one) and hand back (reply, sent_at): the
    ActResponse, a PolicyError for a lost transport, or a NoAnswer. Wait at most `wait_s`."""

    request: pb.ActRequest
    time_left_s: float  # until the server's own deadline for this request

    @property
    def wait_s(self) -> float:
        return self.time_left_s + ANSWER_MARGIN_S


@dataclass(frozen=True)
class Pause:
    """Sleep `seconds` before the next Send."""

    seconds: float


class DropStream(enum.Enum):
    """Give up the stream (cancel it): the next Send opens a new one. Nothing to do without streams."""

    DROP_STREAM = "drop the stream"


DROP_STREAM = DropStream.DROP_STREAM


class NoAnswer(enum.Enum):
    """What a Send got instead of a response."""

    CLOSED = "the server ended the stream"
    TIMED_OUT = "nothing came within wait_s"


Step = Send | Pause | DropStream


def backoff_s(attempt: int, base: float, cap: float) -> float:
    """Exponential backoff with jitter: attempt 0 -> ~base, doubling up to cap."""
    return min(cap, base * (2 ** attempt)) * random.uniform(0.5, 1.0)


@dataclass(frozen=True)
class Retry:
    """When a failed request goes again, at most max_reconnects times. An answer is retried for
    RETRY_CODES; a lost transport (stream ended, no route, the transport's own error reply) for
    `lost_codes`. `within_timeout`: the tries share the call's timeout, and none starts after it."""

    max_reconnects: int = 5
    backoff_base_s: float = 0.1
    backoff_max_s: float = 2.0
    lost_codes: frozenset[str] = frozenset({"UNAVAILABLE"})
    within_timeout: bool = False


class RequestIds:
    """Unique request ids: '<session prefix>-<counter>'."""

    def __init__(self):
        self.prefix = uuid.uuid4().hex[:12]
        self.n = 0

    def next(self) -> str:
        self.n += 1
        return f"{self.prefix}-{self.n}"


def build_episode_end(rid: str, model: str | None, success: bool | None, timeout_s: float | None) -> pb.ActRequest:
    """-> the ActRequest that ends the stream's episode (no observation); success None: not known."""
    end = pb.EpisodeEnd() if success is None else pb.EpisodeEnd(success=bool(success))
    return pb.ActRequest(request_id=rid, model=model or "", episode_end=end,
                         timeout_ms=max(1, int(timeout_s * 1000)) if timeout_s else 0)


def check_response(resp: pb.ActResponse, rid: str, sent_at: float, now: float) -> tuple[np.ndarray, Timings]:
    """-> (actions (executed_steps, Da), timings); PolicyError for an error status, a stray id or a
    malformed actions tensor."""
    if resp.request_id != rid:
        raise PolicyError("INTERNAL", f"response for request {resp.request_id!r} while waiting for {rid!r}")
    if resp.status.code != 0:
        raise PolicyError(code_name(resp.status.code), resp.status.message)
    t = resp.timings
    return decode(resp.actions), Timings(t.queue_wait_ms, t.compute_ms, t.server_ms, t.batch_size,
                                         (now - sent_at) * 1e3)


class SessionCore:
    """One episode session's state and the steps of its act() and observe() calls. One call at a time.

    history_restarted: the last call's answer started a history this session did not ask for (its
    stream was reopened, or the server restarted or expired it); history_restarts counts those.
    history_open: some answer was accepted since the session began or was last closed."""

    def __init__(self, target: str, model: str | None, timeout_s: float, retry: Retry = Retry(), *,
                 clock: Callable[[], float] = time.monotonic):
        self.target = target
        self.model = model
        self.timeout_s = timeout_s
        self.retry = retry
        self.history_restarted = False
        self.history_restarts = 0
        self.history_open = False
        self.last_timings: Timings | None = None
        self.last_model_version: str | None = None
        self.episode_ends_refused = 0   # episode_end answers that were not OK (a server that predates it)
        self._in_episode = False        # an answer was accepted since the last episode_end
        self._ids = RequestIds()
        self._reset = True
        self._clock = clock

    def reset(self) -> None:
        """The next request starts a new history on the server (a new episode)."""
        self._reset = True

    def call(self, points: np.ndarray, agent_pos: np.ndarray, *, noise_seed: int | None = None,
             timeout_s: float | None = None, observe_only: bool = False) -> Generator[Step, object, np.ndarray]:
        """points (N, 3), agent_pos (Ds,) -> the steps of one request; returns actions (executed_steps, Da)."""
        timeout = self.timeout_s if timeout_s is None else timeout_s
        req = build_request(self._ids.next(), self.model, points, agent_pos, reset=self._reset, timeout_s=timeout,
                            noise_seed=noise_seed, observe_only=observe_only)
        deadline = self._clock() + timeout
        attempt = 0
        while True:
            time_left = max(0.0, deadline - self._clock()) if self.retry.within_timeout else timeout
            reply, sent_at = yield Send(req, time_left)
            answered = isinstance(reply, pb.ActResponse)
            if not answered:  # a stream that ended or timed out carries nothing more
                yield DROP_STREAM
            try:
                actions = self._check(reply, req.request_id, sent_at, timeout)
            except PolicyError as e:
                pause = backoff_s(attempt, self.retry.backoff_base_s, self.retry.backoff_max_s)
                if not self._retries(e, answered, attempt, self._clock() + pause, deadline):
                    raise
                if answered and e.code == "UNAVAILABLE":  # that server is draining: it will end this stream
                    yield DROP_STREAM
                yield Pause(pause)
                attempt += 1
                continue
            return self._accept(reply, req, actions)

    def episode_end(self, success: bool | None = None, *,
                    timeout_s: float | None = None) -> Generator[Step, object, bool]:
        """The steps of telling the server the episode is over, with its outcome -> whether the server
        took it. Sent once, never retried, and never raises for the answer: a server that does not know
        episode_end refuses it (or does not answer), which is one warning per session. Nothing is sent
        when no request was answered since the last episode end. The next request starts a new history."""
        self._reset = True
        if not self._in_episode:
            return True
        self._in_episode = False
        timeout = self.timeout_s if timeout_s is None else timeout_s
        req = build_episode_end(self._ids.next(), self.model, success, timeout)
        reply, _ = yield Send(req, timeout)
        if not isinstance(reply, pb.ActResponse):
            yield DROP_STREAM
        try:
            self._check_episode_end(reply, req.request_id, timeout)
        except PolicyError as e:
            self.episode_ends_refused += 1
            if self.episode_ends_refused == 1:
                log.warning("session to %s: the episode's end was not taken (%s: %s); its outcome is not "
                            "recorded (further ones are not reported)", self.target, e.code, e.message)
            return False
        return True

    def _check_episode_end(self, reply, rid: str, timeout: float) -> None:
        if isinstance(reply, pb.ActResponse):
            if reply.request_id != rid:
                raise PolicyError("INTERNAL", f"response for request {reply.request_id!r} while waiting for {rid!r}")
            if reply.status.code != 0:
                raise PolicyError(code_name(reply.status.code), reply.status.message)
            return
        self._check(reply, rid, 0.0, timeout)   # raises what the missing answer means

    def _check(self, reply, rid: str, sent_at: float, timeout: float) -> np.ndarray:
        if reply is NoAnswer.TIMED_OUT:
            raise PolicyError("DEADLINE_EXCEEDED", f"no answer from {self.target} within {timeout:.1f}s")
        if reply is NoAnswer.CLOSED:
            raise ServerUnavailable(f"policy server {self.target} closed the stream")
        if isinstance(reply, PolicyError):
            raise reply
        actions, self.last_timings = check_response(reply, rid, sent_at, self._clock())
        return actions

    def _retries(self, err: PolicyError, answered: bool, attempt: int, resume_at: float, deadline: float) -> bool:
        codes = RETRY_CODES if answered else self.retry.lost_codes
        if err.code not in codes or attempt >= self.retry.max_reconnects:
            return False
        return not (self.retry.within_timeout and resume_at >= deadline)

    def _accept(self, resp: pb.ActResponse, req: pb.ActRequest, actions: np.ndarray) -> np.ndarray:
        self.last_model_version = resp.model_version
        self.history_restarted = resp.history_reset and not req.reset
        if self.history_restarted:
            self.history_restarts += 1
            log.warning("session to %s: the server started a new observation history (reconnected)", self.target)
        self._reset = False
        self.history_open = True
        self._in_episode = True
        return actions


def run_steps(steps: Generator[Step, object, np.ndarray], perform: Callable[[Step], object]) -> np.ndarray:
    """Drive a call's steps with a blocking perform(step) -> what to send back; -> the call's result."""
    try:
        step = next(steps)
        while True:
            step = steps.send(perform(step))
    except StopIteration as done:
        return done.value


class UnaryRetry:
    """Retry decisions of one unary call (ListModels, GetModelInfo): ServerUnavailable goes again
    with backoff until the call's timeout; any other error is raised."""

    def __init__(self, timeout_s: float, backoff: tuple[float, float], *, clock: Callable[[], float] = time.monotonic):
        self.deadline = clock() + timeout_s
        self.backoff = backoff
        self.attempt = 0
        self._clock = clock

    def time_left_s(self) -> float:
        return max(0.01, self.deadline - self._clock())

    def pause_s(self, err: PolicyError) -> float:
        """-> seconds to sleep before the next attempt; raises err when there is none."""
        pause = backoff_s(self.attempt, *self.backoff)
        if not isinstance(err, ServerUnavailable) or self._clock() + pause >= self.deadline:
            raise err from None
        self.attempt += 1
        return pause
