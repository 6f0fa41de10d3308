"""Python client for fp-serve's zenoh transport: the same session API as PolicyClient (no torch).

    with ZenohPolicyClient("tcp/127.0.0.1:7447") as c:     # or connect("zenoh/tcp/127.0.0.1:7447")
        info = c.model_info()
        s = c.session()
        actions = s.act(points, agent_pos)                 # (executed_steps, Da) float32
        s.reset(); s.close()

Key expressions and payloads: flowpolicy.v1.zenoh_keys. A session id replaces the gRPC stream:
the server keeps one observation history per id and frees it on close, or after a while without
requests. The client waits (within its timeout) for the server's queryables to appear, so it may
start before the server and finds a restarted one by itself. What a session sends, checks and
retries is flowpolicy.client.session's; this module moves its requests as zenoh queries.
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections.abc import Sequence

import zenoh
from google.protobuf.message import DecodeError

from flowpolicy.client.blocking import BlockingSession
from flowpolicy.client.errors import PolicyError, ServerUnavailable, code_name
from flowpolicy.client.messages import model_spec
from flowpolicy.client.session import ANSWER_MARGIN_S, RETRY_CODES, Pause, Retry, Send, Step
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1.spec import ModelSpec
from flowpolicy.v1.zenoh_keys import (
    CLOSE_PARAM, SCHEME, SESSION_PARAM, act_key, encoding, info_key, parse_target, zenoh_config, zenoh_error_line)

log = logging.getLogger(__name__)


class ZenohPolicyClient:
    """One zenoh session (peer mode) connected to `connect` endpoints; thread-safe."""

    def __init__(self, connect: str | Sequence[str], timeout_s: float = 5.0, *, config_file: str | None = None,
                 multicast: bool = False, max_reconnects: int = 5, backoff_base_s: float = 0.1,
                 backoff_max_s: float = 2.0):
        self.endpoints = parse_target(connect) if isinstance(connect, str) else list(connect)
        self.target = SCHEME + ",".join(self.endpoints)
        self.timeout_s = timeout_s
        self.max_reconnects = max_reconnects
        self.backoff = (backoff_base_s, backoff_max_s)
        cfg = zenoh_config(connect=self.endpoints, multicast=multicast, config_file=config_file)
        try:
            self._z = zenoh.open(cfg)
        except zenoh.ZError as e:
            raise ServerUnavailable(f"cannot open a zenoh session to {self.target}: {zenoh_error_line(e)}") from None
        self._queriers: dict[str, zenoh.Querier] = {}
        self._lock = threading.Lock()

    # ---- queries -------------------------------------------------------------------------------
    def _querier(self, key: str) -> zenoh.Querier:
        """A querier per key, kept only to learn when a queryable matches (routes arrive shortly
        after connecting, and again after the server restarts)."""
        with self._lock:
            q = self._queriers.get(key)
            if q is None:
                # Target ALL: "matching" as soon as any queryable intersects key (wildcards included).
                q = self._queriers[key] = self._z.declare_querier(key, target=zenoh.QueryTarget.ALL)
            return q

    def query(self, key: str, *, parameters: str = "", payload: bytes | None = None, message: str = "",
              timeout_s: float, first_only: bool = True) -> list[zenoh.Reply]:
        """Replies to one query: the first one (first_only: the nearest complete queryable answers)
        or all of them; [] when no queryable matched. Zenoh answers a query that ran out of time
        with an error reply ("Timeout")."""
        selector = f"{key}?{parameters}" if parameters else key
        handler = self._z.get(selector, payload=payload, encoding=encoding(message) if message else None,
                              target=zenoh.QueryTarget.BEST_MATCHING if first_only else zenoh.QueryTarget.ALL,
                              consolidation=zenoh.ConsolidationMode.NONE, timeout=max(0.001, timeout_s))
        replies = []
        for reply in handler:
            replies.append(reply)
            if first_only:
                break
        return replies

    def wait_route(self, model: str, key: str, deadline: float) -> None:
        """Return once a queryable serves `key` (of `model`). NOT_FOUND at once when servers answer
        without that model; ServerUnavailable when none appears by `deadline`. Routes arrive
        shortly after connecting, and again after a server restarts."""
        q = self._querier(key)
        if _wait_matching(q, min(0.05, max(0.0, deadline - time.monotonic()))):
            return
        served = self._served_names()
        if served and model not in served:
            raise PolicyError("NOT_FOUND", f"model: no model named {model!r}; served: {', '.join(served)}")
        if not _wait_matching(q, max(0.0, deadline - time.monotonic())):
            raise ServerUnavailable(f"no policy server serves {key} on {self.target}")

    def _served_names(self) -> list[str]:
        replies = self.query(info_key("*"), timeout_s=0.5, first_only=False)
        return sorted({model_spec(_parse(r, pb.ModelInfo)).name for r in replies if r.ok is not None})

    # ---- models --------------------------------------------------------------------------------
    def models(self) -> list[ModelSpec]:
        deadline = time.monotonic() + self.timeout_s
        attempt = 0
        # A wildcard has no matching status: poll while the routes are not there yet.
        while not (replies := self.query(info_key("*"), timeout_s=max(0.05, deadline - time.monotonic()),
                                         first_only=False)):
            pause = min(0.02 * 2 ** attempt, 0.5)
            if time.monotonic() + pause >= deadline:
                raise ServerUnavailable(f"no policy server answers {info_key('*')} on {self.target}")
            time.sleep(pause)
            attempt += 1
        found = {m.name: m for m in (model_spec(_parse(r, pb.ModelInfo)) for r in replies)}
        return [found[n] for n in sorted(found)]

    def list_models(self) -> list[str]:
        return [m.name for m in self.models()]

    def model_info(self, name: str | None = None) -> ModelSpec:
        if not name:
            models = self.models()
            if len(models) != 1:
                raise PolicyError("INVALID_ARGUMENT", "model: expected one of "
                                  f"{', '.join(m.name for m in models)} (several models are served), got empty")
            return models[0]
        deadline = time.monotonic() + self.timeout_s
        self.wait_route(name, info_key(name), deadline)
        replies = self.query(info_key(name), timeout_s=max(0.05, deadline - time.monotonic()))
        if not replies:
            raise ServerUnavailable(f"no policy server answered {info_key(name)} on {self.target}")
        return model_spec(_parse(replies[0], pb.ModelInfo))

    def session(self, model: str | None = None) -> "ZenohPolicySession":
        return ZenohPolicySession(self, model or self.model_info().name)

    def close(self) -> None:
        with self._lock:
            for q in self._queriers.values():
                q.undeclare()
            self._queriers.clear()
        if not self._z.is_closed():
            self._z.close()

    def __enter__(self) -> "ZenohPolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class ZenohPolicySession(BlockingSession):
    """One episode session (its id keys the history on the server). One act() at a time.
    A query has no stream to reopen: a failed request goes again, with backoff, within its timeout."""

    def __init__(self, client: ZenohPolicyClient, model: str):
        super().__init__(client.target, model, client.timeout_s,
                         Retry(client.max_reconnects, *client.backoff, lost_codes=RETRY_CODES, within_timeout=True))
        self.client = client
        self.session_id = uuid.uuid4().hex
        self._key = act_key(model)
        self._params = f"{SESSION_PARAM}={self.session_id}"

    @property
    def reconnects(self) -> int:
        """Times the server started a history this session did not ask for (it expired it, or restarted)."""
        return self.history_restarts

    def _perform(self, step: Step):
        if isinstance(step, Send):
            return self._query(step)
        if isinstance(step, Pause):
            time.sleep(step.seconds)
        return None  # DROP_STREAM: a query has no stream to drop

    def _query(self, step: Send):
        """-> (the ActResponse, or the PolicyError of an error reply or a missing route; sent_at)."""
        sent = time.monotonic()
        deadline = sent + step.time_left_s
        try:
            self.client.wait_route(self.model, self._key, deadline)
            sent = time.monotonic()
            replies = self.client.query(self._key, parameters=self._params, payload=step.request.SerializeToString(),
                                        message="ActRequest", timeout_s=max(0.0, deadline - sent) + ANSWER_MARGIN_S)
            if not replies:  # the server went away between the route check and the query
                raise ServerUnavailable(f"no policy server answered {self._key} on {self.client.target}")
            return _parse(replies[0], pb.ActResponse), sent
        except PolicyError as e:
            return e, sent

    def close(self) -> None:
        """Tell the server to free this session's history (fire and forget). As with a gRPC
        session, a later act() starts over: a new session id and a new history."""
        if not self.history_open:
            return
        self.history_open = False
        try:
            if not self.client._z.is_closed():
                self.client._z.get(f"{self._key}?{self._params};{CLOSE_PARAM}", timeout=1.0)
        except zenoh.ZError as e:  # the server frees idle sessions itself
            log.debug("closing zenoh session %s: %s", self.session_id, zenoh_error_line(e))
        self.session_id = uuid.uuid4().hex
        self._params = f"{SESSION_PARAM}={self.session_id}"
        self.reset()


def _wait_matching(querier: zenoh.Querier, timeout_s: float) -> bool:
    """True once some queryable matches the querier (routes arrive shortly after connecting)."""
    if querier.matching_status.matching:
        return True
    matched = threading.Event()
    listener = querier.declare_matching_listener(lambda status: status.matching and matched.set())
    try:
        return querier.matching_status.matching or matched.wait(timeout_s)
    finally:
        listener.undeclare()


def _parse(reply: zenoh.Reply, message_type):
    """A reply -> message_type; an error reply -> PolicyError with the server's Status."""
    if reply.ok is not None:
        try:
            return message_type.FromString(reply.ok.payload.to_bytes())
        except DecodeError:
            raise PolicyError("INTERNAL", f"the server's reply is no flowpolicy.v1.{message_type.__name__}") from None
    err = reply.err
    data = err.payload.to_bytes()
    if str(err.encoding).startswith(str(zenoh.Encoding.APPLICATION_PROTOBUF)):
        try:
            status = pb.Status.FromString(data)
        except DecodeError:
            status = None
        if status is not None:
            raise PolicyError(code_name(status.code), status.message)
    text = data.decode("utf-8", "replace").strip() or "error reply"
    if text.lower() == "timeout":  # zenoh's own answer when the query ran out of time
        raise PolicyError("DEADLINE_EXCEEDED", "no answer from the server before the query timeout")
    raise PolicyError("UNKNOWN", text.splitlines()[0])

