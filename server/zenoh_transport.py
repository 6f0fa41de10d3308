"""Zenoh transport of fp-serve: each served model as zenoh queryables over the shared Engine.

    transport = await start(engine, metrics, "tcp/0.0.0.0:7447")   # on the server's event loop
    ...
    await transport.close()

Key expressions and payloads (flowpolicy.v1.zenoh_keys defines them):
    flowpolicy/<model>/act?session=<id>          ActRequest -> ActResponse
    flowpolicy/<model>/act?session=<id>;close    (no payload) frees the session -> ActResponse OK
    flowpolicy/<model>/info                      -> ModelInfo
A request that parses as an ActRequest is always answered with an ActResponse (ok reply) carrying
its status, as on a gRPC stream; bytes that are no ActRequest have no request id to answer and
get `reply_err` with a serialized flowpolicy.v1.Status. The session id plays the gRPC stream's
part: one engine stream (observation history) per id, freed on close, after SESSION_IDLE_S
without requests, or (least recently used first) beyond MAX_SESSIONS.

Threads: zenoh calls `_on_query` on its own threads; it only hands the query to the event loop
(run_coroutine_threadsafe) and returns, so zenoh's pool never waits on inference. The engine is
used on the event loop only. Replies go out from one reply thread: a reply to a congested peer
may block (zenoh's congestion control) and must not stall the event loop that gRPC shares.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import zenoh
from google.protobuf.message import DecodeError

from flowpolicy.server import codec
from flowpolicy.server.codec import DEFAULT_MAX_REQUEST_BYTES, INTERNAL_MESSAGE
from flowpolicy.server.engine import Engine
from flowpolicy.server.errors import InvalidArgument, ServingError, clip
from flowpolicy.server.metrics import ServerMetrics
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1.zenoh_keys import (
    CLOSE_PARAM, SESSION_PARAM, act_key, encoding, info_key, zenoh_config, zenoh_error_line)

log = logging.getLogger(__name__)

TRANSPORT = "zenoh"
SESSION_IDLE_S = 300.0   # a robot that sent nothing for 5 min starts a new history (history_reset)
MAX_SESSIONS = 4096
_SESSION_ID = re.compile(r"^[A-Za-z0-9._-]{1,128}$")
_ENCODINGS = {m: encoding(m) for m in ("ActResponse", "ModelInfo", "Status")}


class ZenohStartError(RuntimeError):
    """The zenoh session cannot open (bad endpoint, port in use); str() is one line."""


async def start(engine: Engine, metrics: ServerMetrics | None, endpoint: str | Sequence[str] | None, *,
                connect: Sequence[str] = (), multicast: bool = False, config_file: str | None = None,
                session_idle_s: float = SESSION_IDLE_S, max_sessions: int = MAX_SESSIONS,
                max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES) -> "ZenohTransport":
    """Open a zenoh session listening on `endpoint` (one or several; None: only `connect`) and
    declare every model's queryables. Call on the event loop that runs `engine`."""
    listen = [endpoint] if isinstance(endpoint, str) else list(endpoint or ())
    try:
        cfg = zenoh_config(listen=listen, connect=connect, multicast=multicast, config_file=config_file)
    except ValueError as e:
        raise ZenohStartError(str(e)) from None
    t = ZenohTransport(engine, metrics, session_idle_s=session_idle_s, max_sessions=max_sessions,
                       max_request_bytes=max_request_bytes)
    await t.open(cfg, " ".join(listen + list(connect)) or "the configured endpoints")
    return t


class _Sessions:
    """session id -> engine stream id, least recently used first."""

    def __init__(self, engine: Engine, metrics: ServerMetrics | None, idle_s: float, max_sessions: int):
        self.engine, self.metrics, self.idle_s, self.max = engine, metrics, idle_s, max_sessions
        self._by_id: OrderedDict[str, tuple[int, float]] = OrderedDict()

    def __len__(self) -> int:
        return len(self._by_id)

    def stream(self, session_id: str, now: float) -> int:
        entry = self._by_id.pop(session_id, None)
        if entry is None:
            while len(self._by_id) >= self.max:
                self._drop(*self._by_id.popitem(last=False))
            entry = (self.engine.open_stream(), now)
            if self.metrics:
                self.metrics.stream_opened(TRANSPORT)
        self._by_id[session_id] = (entry[0], now)
        return entry[0]

    def close(self, session_id: str) -> None:
        entry = self._by_id.pop(session_id, None)
        if entry is not None:
            self._drop(session_id, entry)

    def expire(self, now: float) -> None:
        while self._by_id:
            sid, (stream, last) = next(iter(self._by_id.items()))
            if now - last < self.idle_s:
                break
            del self._by_id[sid]
            self._drop(sid, (stream, last))

    def close_all(self) -> None:
        while self._by_id:
            self._drop(*self._by_id.popitem(last=False))

    def _drop(self, session_id: str, entry: tuple[int, float]) -> None:
        self.engine.close_stream(entry[0])
        if self.metrics:
            self.metrics.stream_closed(TRANSPORT)


class ZenohTransport:
    def __init__(self, engine: Engine, metrics: ServerMetrics | None, *, session_idle_s: float = SESSION_IDLE_S,
                 max_sessions: int = MAX_SESSIONS, max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES):
        self.engine, self.metrics = engine, metrics
        self.max_request_bytes = max_request_bytes
        self.sessions = _Sessions(engine, metrics, session_idle_s, max_sessions)
        # Queries handed to the loop and not yet answered; beyond the limit they are refused at once.
        self.max_pending = 2 * sum(b.max_queue for b in engine.batchers.values()) + 64
        self._pending = 0
        self._count_lock = threading.Lock()
        self._replies = ThreadPoolExecutor(1, thread_name_prefix="zenoh-reply")
        self._queryables: list[zenoh.Queryable] = []
        self._z: zenoh.Session | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._sweeper: asyncio.Task | None = None
        self._closing = False
        if metrics:
            metrics.transport(TRANSPORT)

    async def open(self, cfg: zenoh.Config, where: str) -> None:
        self._loop = asyncio.get_running_loop()
        try:
            self._z = await self._loop.run_in_executor(None, zenoh.open, cfg)
        except zenoh.ZError as e:
            raise ZenohStartError(f"zenoh: cannot listen on {where}: {zenoh_error_line(e)}") from None
        for name in self.engine.models:
            self._queryables.append(self._z.declare_queryable(
                act_key(name), lambda q, m=name: self._on_query(q, m), complete=True))
            spec = dataclasses.replace(self.engine.describe(name), max_request_bytes=self.max_request_bytes)
            info = codec.model_info(spec).SerializeToString()
            self._queryables.append(self._z.declare_queryable(
                info_key(name), lambda q, k=info_key(name), b=info: self._reply_now(q, k, b, "ModelInfo"),
                complete=True))
        self._sweeper = asyncio.create_task(self._sweep())
        log.info("zenoh: serving %s on %s", ", ".join(act_key(n) for n in self.engine.models), where)

    # ---- zenoh threads -------------------------------------------------------------------------
    def _on_query(self, query: zenoh.Query, model: str) -> None:
        received = time.monotonic()
        with self._count_lock:
            refused = self._closing or self._pending >= self.max_pending
            if not refused:
                self._pending += 1
        if refused:
            code, msg = (("UNAVAILABLE", "server is shutting down; reconnect to another replica")
                         if self._closing else ("RESOURCE_EXHAUSTED", "too many zenoh queries waiting"))
            self._count(model, code)
            resp = codec.error_response("", model, code, msg)
            self._reply_now(query, act_key(model), resp.SerializeToString(), "ActResponse")
            return
        work = self._handle(query, model, received)
        try:  # hand over and return: zenoh's thread never waits for the answer
            asyncio.run_coroutine_threadsafe(work, self._loop)
        except RuntimeError:  # the loop is gone: the server is stopping
            work.close()
            self._done()
            query.drop()

    def _reply_now(self, query: zenoh.Query, key: str, data: bytes, message: str, error: bool = False) -> None:
        try:
            if error:
                query.reply_err(data, encoding=_ENCODINGS[message])
            else:
                query.reply(key, data, encoding=_ENCODINGS[message])
        except zenoh.ZError as e:  # the querier went away: nothing to tell it
            log.debug("zenoh reply on %s failed: %s", key, zenoh_error_line(e))
        finally:
            query.drop()  # finalizes the query: the querier stops waiting for more replies

    # ---- event loop ----------------------------------------------------------------------------
    async def _handle(self, query: zenoh.Query, model: str, received: float) -> None:
        key = act_key(model)
        try:
            data, error, message = await self._answer(query, model, received)
        except Exception:
            log.exception("zenoh: query on %s failed", key)
            self._count(model, "INTERNAL")
            resp = codec.error_response("", None, "INTERNAL", INTERNAL_MESSAGE)
            data, error, message = resp.SerializeToString(), False, "ActResponse"
        finally:
            self._done()
        try:
            self._replies.submit(self._reply_now, query, key, data, message, error)
        except RuntimeError:  # close() ran out of time and shut the reply thread down
            self._reply_now(query, key, data, message, error)

    async def _answer(self, query: zenoh.Query, model: str, received: float) -> tuple[bytes, bool, str]:
        """-> (reply bytes, is an error reply, message name); never raises for a request's fault."""
        params = query.parameters
        session_id = params.get(SESSION_PARAM)
        if session_id is not None and params.get(CLOSE_PARAM) is not None:
            self.sessions.close(session_id)
            return pb.ActResponse(status=codec.status("OK"), model=model).SerializeToString(), False, "ActResponse"
        try:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            msg = pb.ActRequest.FromString(payload)
        except DecodeError:
            self._count(model, "INVALID_ARGUMENT")
            status = codec.status("INVALID_ARGUMENT", "payload: expected a serialized flowpolicy.v1.ActRequest")
            return status.SerializeToString(), True, "Status"
        rid = msg.request_id[:128]
        label = model if msg.model in ("", model) else None  # never an arbitrary client string
        try:
            if len(payload) > self.max_request_bytes:
                if self.metrics:
                    self.metrics.request_too_large(TRANSPORT)
                raise InvalidArgument("request", f"at most {self.max_request_bytes} bytes (the server's "
                                      "--max-request-bytes)", f"{len(payload)} bytes")
            if session_id is None or not _SESSION_ID.match(session_id):
                raise InvalidArgument(f"selector parameter {SESSION_PARAM}",
                                      "a session id of 1-128 characters [A-Za-z0-9._-]",
                                      "none" if session_id is None else repr(session_id[:40]))
            if msg.model and msg.model != model and msg.model in self.engine.obs_specs:
                raise InvalidArgument("model", f"{model!r} (the key expression's model) or empty", repr(clip(msg.model)))
            if not msg.model:
                msg.model = model
            inp = codec.decode_act_request(msg, self.engine.obs_specs)  # NOT_FOUND for a model nobody serves
            sid = self.sessions.stream(session_id, received)
            result = await self.engine.submit(sid, inp, received=received)
        except ServingError as e:
            self._count(label, e.code)
            return codec.error_response(rid, model, e.code, e.message).SerializeToString(), False, "ActResponse"
        if self.metrics:
            self.metrics.observe_request(result.model, TRANSPORT, "OK", result.latency_s)
        return codec.ok_response(result).SerializeToString(), False, "ActResponse"

    def _done(self) -> None:
        with self._count_lock:
            self._pending -= 1

    def _count(self, model: str | None, code: str) -> None:
        if self.metrics:
            self.metrics.observe_request(model, TRANSPORT, code, None)

    async def _sweep(self) -> None:
        """Free the histories of sessions that went quiet (zenoh has no stream end to notice)."""
        period = min(30.0, max(0.05, self.sessions.idle_s / 4))
        while True:
            await asyncio.sleep(period)
            self.sessions.expire(time.monotonic())

    # ---- shutdown ------------------------------------------------------------------------------
    @property
    def pending(self) -> int:
        return self._pending

    async def close(self, timeout: float = 5.0) -> None:
        """Stop taking queries (answered UNAVAILABLE), let handed-over ones finish (up to
        `timeout`), then undeclare, send the last replies and close the zenoh session."""
        self._closing = True
        deadline = time.monotonic() + timeout
        while self._pending > 0 and time.monotonic() < deadline:
            await asyncio.sleep(0.005)
        if self._sweeper is not None:
            self._sweeper.cancel()
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(None, self._close_zenoh)
        self.sessions.close_all()

    def _close_zenoh(self) -> None:
        self._replies.shutdown(wait=True)  # the answers already computed still go out
        for q in self._queryables:
            q.undeclare()
        self._queryables.clear()
        if self._z is not None and not self._z.is_closed():
            self._z.close()
