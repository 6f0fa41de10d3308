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
What a session sends, checks and retries is flowpolicy.client.session's; this module moves its
requests over one blocking Act stream at a time.
"""

from __future__ import annotations

import queue
import threading
import time

import grpc

from flowpolicy.client.blocking import BlockingSession
from flowpolicy.client.channels import GrpcClientBase, StreamSlot
from flowpolicy.client.errors import from_rpc_error
from flowpolicy.client.messages import model_spec
from flowpolicy.client.session import DROP_STREAM, NoAnswer, Retry, Send, Step, UnaryRetry
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1 import policy_pb2_grpc as pb_grpc
from flowpolicy.v1.spec import ModelSpec

_CLOSE = None


class PolicyClient(GrpcClientBase):
    channels = grpc

    # ---- unary calls (retried with backoff while the server is unreachable) -------------------
    def _unary(self, method, request):
        retry = UnaryRetry(self.timeout_s, self.backoff)
        while True:
            try:
                return method(request, timeout=retry.time_left_s(), metadata=self.metadata)
            except grpc.RpcError as e:
                time.sleep(retry.pause_s(from_rpc_error(e, self.target)))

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

    def exchange(self, req: pb.ActRequest, timeout: float, target: str):
        """-> the ActResponse, or what ended the stream: the RpcError as PolicyError, NoAnswer.CLOSED
        (the server ended it), NoAnswer.TIMED_OUT (the watchdog cancelled it)."""
        deadline = time.monotonic() + timeout
        self._deadline = deadline
        if deadline < self._wake_at:  # only a shorter deadline than the watchdog expects needs a wake-up
            with self._cv:
                self._cv.notify()
        self._requests.put(req)
        try:
            return next(self._call)
        except StopIteration:
            return NoAnswer.CLOSED
        except grpc.RpcError as e:
            return NoAnswer.TIMED_OUT if self.timed_out else from_rpc_error(e, target)
        finally:
            self._deadline = None

    def cancel(self) -> None:
        self._requests.put(_CLOSE)
        self._call.cancel()
        with self._cv:
            self._closed = True
            self._cv.notify()


class PolicySession(BlockingSession):
    """One episode stream. Not thread-safe: one act() at a time (one robot, one stream)."""

    def __init__(self, client: PolicyClient, model: str | None = None):
        super().__init__(client.target, model, client.timeout_s, Retry(client.max_reconnects, *client.backoff))
        self.client = client
        self._streams = StreamSlot(lambda: _Stream(client._stub, client.metadata))

    def _perform(self, step: Step):
        if isinstance(step, Send):
            stream = self._streams.get()
            sent = time.monotonic()
            return stream.exchange(step.request, step.wait_s, self.client.target), sent
        if step is DROP_STREAM:
            self._streams.drop()
        else:
            time.sleep(step.seconds)
        return None

    @property
    def reconnects(self) -> int:
        """Streams this session had to reopen (each one started a new history on the server)."""
        return self._streams.reconnects

    def close(self) -> None:
        self._streams.drop()
