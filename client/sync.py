"""Blocking Python client for PolicyService (no torch).

    with PolicyClient("127.0.0.1:50051") as c:
        info = c.model_info()                    # the only model, or c.model_info("door-open")
        s = c.session()                          # one Act stream = one episode session
        actions = s.act(points, agent_pos)       # (executed_steps, Da) float32
        s.reset()                                # the next act() starts a new history

Every call has a deadline (timeout_s). A stream lost to UNAVAILABLE (server restarted, draining,
unreachable) is reopened with exponential backoff; a new stream means a new observation history
on the server, and the session says so (`history_restarted`, `reconnects`, a log warning).
Failures raise PolicyError(code, message); ServerUnavailable when the server stays unreachable.
"""

from __future__ import annotations

import logging
import queue
import threading
import time

import grpc
import numpy as np

from flowpolicy.client.errors import PolicyError, ServerUnavailable, from_rpc_error
from flowpolicy.v1.spec import ModelSpec
from flowpolicy.client.protocol import (
    model_spec,
    CHANNEL_OPTIONS, RETRY_CODES, BlockingSessionCalls, Credentials, RequestIds, Timings, backoff_s, build_request,
    parse_response, read_pem)
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1 import policy_pb2_grpc as pb_grpc

log = logging.getLogger(__name__)
_CLOSE = None


class PolicyClient:
    def __init__(self, target: str, token: str | None = None, root_certificates: bytes | str | None = None,
                 timeout_s: float = 5.0, *, tls: bool | None = None, client_cert: bytes | str | None = None,
                 client_key: bytes | str | None = None, max_reconnects: int = 5, backoff_base_s: float = 0.1,
                 backoff_max_s: float = 2.0):
        self.target = target
        self.timeout_s = timeout_s
        self.max_reconnects = max_reconnects
        self.backoff = (backoff_base_s, backoff_max_s)
        self.creds = Credentials(token, read_pem(root_certificates), read_pem(client_cert), read_pem(client_key), tls)
        self.metadata = self.creds.metadata()
        self._channel = (grpc.secure_channel(target, self.creds.channel_credentials(), CHANNEL_OPTIONS)
                         if self.creds.secure else grpc.insecure_channel(target, CHANNEL_OPTIONS))
        self._stub = pb_grpc.PolicyServiceStub(self._channel)

    # ---- unary calls (retried with backoff while the server is unreachable) -------------------
    def _unary(self, method, request):
        deadline = time.monotonic() + self.timeout_s
        attempt = 0
        while True:
            try:
                return method(request, timeout=max(0.01, deadline - time.monotonic()), metadata=self.metadata)
            except grpc.RpcError as e:
                err = from_rpc_error(e, self.target)
                pause = backoff_s(attempt, *self.backoff)
                if not isinstance(err, ServerUnavailable) or time.monotonic() + pause >= deadline:
                    raise err from None
                time.sleep(pause)
                attempt += 1

    def models(self) -> list[ModelSpec]:
        return [model_spec(m) for m in self._unary(self._stub.ListModels, pb.ListModelsRequest()).models]

    def list_models(self) -> list[str]:
        return [m.name for m in self.models()]

    def model_info(self, name: str | None = None) -> ModelSpec:
        return model_spec(self._unary(self._stub.GetModelInfo, pb.GetModelInfoRequest(model=name or "")))

    def session(self, model: str | None = None) -> "PolicySession":
        return PolicySession(self, model)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "PolicyClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Stream:
    """One Act call. Requests go through a queue the gRPC thread drains; the caller reads the
    response itself (no extra thread hop), and a watchdog thread cancels the call if no
    response came by the deadline. The watchdog sleeps until the armed deadline, so with a
    steady timeout it wakes about once per timeout period, off the critical path."""

    def __init__(self, stub: pb_grpc.PolicyServiceStub, metadata):
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._call = stub.Act(iter(self._requests.get, _CLOSE), metadata=metadata)
        self._cv = threading.Condition()
        self._deadline: float | None = None   # armed while a response is awaited
        self._wake_at = float("inf")          # when the watchdog will next look
        self._closed = False
        self.timed_out = False
        threading.Thread(target=self._watch, name="policy-stream-watchdog", daemon=True).start()

    def _watch(self) -> None:
        with self._cv:
            while not self._closed:
                now = time.monotonic()
                d = self._deadline
                if d is not None and now >= d:
                    self.timed_out = True
                    self._call.cancel()
                    return
                self._wake_at = d if d is not None else now + 3600.0
                self._cv.wait(self._wake_at - now)

    def exchange(self, req: pb.ActRequest, timeout: float):
        """-> ActResponse, or the RpcError / StatusCode.OK that ended the stream; TimeoutError."""
        deadline = time.monotonic() + timeout
        self._deadline = deadline
        if deadline < self._wake_at:  # only a shorter deadline than the watchdog expects needs a wake-up
            with self._cv:
                self._cv.notify()
        self._requests.put(req)
        try:
            return next(self._call)
        except StopIteration:
            return grpc.StatusCode.OK  # the server ended the stream
        except grpc.RpcError as e:
            if self.timed_out:
                raise TimeoutError from None
            return e
        finally:
            self._deadline = None

    def close(self) -> None:
        self._requests.put(_CLOSE)
        self._call.cancel()
        with self._cv:
            self._closed = True
            self._cv.notify()


class PolicySession(BlockingSessionCalls):
    """One episode stream. Not thread-safe: one act() at a time (one robot, one stream)."""

    def __init__(self, client: PolicyClient, model: str | None = None):
        self.client = client
        self.model = model
        self.history_restarted = False  # the last act() started a new history it did not ask for
        self.last_timings: Timings | None = None
        self.last_model_version: str | None = None
        self._ids = RequestIds()
        self._stream: _Stream | None = None
        self._reset = True
        self._streams_opened = 0

    def reset(self) -> None:
        self._reset = True

    def _send(self, points: np.ndarray, agent_pos: np.ndarray, noise_seed: int | None, timeout_s: float | None,
              observe_only: bool) -> np.ndarray:
        timeout = self.client.timeout_s if timeout_s is None else timeout_s
        rid = self._ids.next()
        req = build_request(rid, self.model, points, agent_pos, reset=self._reset, timeout_s=timeout,
                            noise_seed=noise_seed, observe_only=observe_only)
        attempt = 0
        while True:
            if self._stream is None:
                self._stream = _Stream(self.client._stub, self.client.metadata)
                self._streams_opened += 1
            sent = time.monotonic()
            try:
                # The server answers DEADLINE_EXCEEDED itself; the margin lets that answer arrive.
                resp = self._stream.exchange(req, timeout + 1.0)
            except TimeoutError:
                self._drop()
                raise PolicyError("DEADLINE_EXCEEDED", f"no answer from {self.client.target} within {timeout:.1f}s") from None
            if isinstance(resp, pb.ActResponse):
                try:
                    actions, self.last_timings = parse_response(resp, rid, sent)
                except PolicyError as e:
                    if e.code not in RETRY_CODES or attempt >= self.client.max_reconnects:
                        raise
                    if e.code == "UNAVAILABLE":  # that server is draining: it will end this stream
                        self._drop()
                else:
                    return self._accept(resp, req, actions)
            else:
                self._drop()
                err = (ServerUnavailable(f"policy server {self.client.target} closed the stream")
                       if resp is grpc.StatusCode.OK else from_rpc_error(resp, self.client.target))
                if not isinstance(err, ServerUnavailable) or attempt >= self.client.max_reconnects:
                    raise err
            time.sleep(backoff_s(attempt, *self.client.backoff))
            attempt += 1

    def _accept(self, resp: pb.ActResponse, req: pb.ActRequest, actions: np.ndarray) -> np.ndarray:
        self.last_model_version = resp.model_version
        # The server started a history this session did not ask for: the stream was reopened.
        self.history_restarted = resp.history_reset and not req.reset
        if self.history_restarted:
            log.warning("session to %s: stream reconnected; the server started a new observation history",
                        self.client.target)
        self._reset = False
        return actions

    @property
    def reconnects(self) -> int:
        """Streams this session had to reopen (each one started a new history on the server)."""
        return max(0, self._streams_opened - 1)

    def _drop(self) -> None:
        if self._stream is not None:
            self._stream.close()
            self._stream = None

    def close(self) -> None:
        self._drop()

    def __enter__(self) -> "PolicySession":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
