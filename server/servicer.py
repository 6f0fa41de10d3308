"""The gRPC PolicyService: a thin layer between flowpolicy.v1 messages and the Engine.

Act streams are pipelined: a reader task decodes and submits each request as it arrives (so a
client may have several requests in flight on one stream, up to PIPELINE_DEPTH), and the
handler answers them strictly in request order. Every request gets a response carrying its
request id and a status; a failed request never ends the stream. Unexpected exceptions are
logged here with their traceback and reach the client as INTERNAL with one short line.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time

import grpc
from google.protobuf.message import DecodeError

from flowpolicy.server.codec import decode_act_request, encode_tensor
from flowpolicy.server.engine import ActResult, Engine
from flowpolicy.server.errors import ServingError
from flowpolicy.server.metrics import ServerMetrics
from flowpolicy.server.models import ModelDescription
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1 import policy_pb2_grpc as pb_grpc

log = logging.getLogger(__name__)

TRANSPORT = "grpc"
PIPELINE_DEPTH = 64  # requests one stream may have in flight before the server stops reading it
_END = object()      # the client half-closed (or the read failed)
_DRAIN = object()    # the server is shutting down


class _Abort:
    """End the stream with this status once the requests before it are answered."""

    def __init__(self, code: grpc.StatusCode, details: str):
        self.code, self.details = code, details


def model_info_pb(d: ModelDescription) -> pb.ModelInfo:
    return pb.ModelInfo(
        name=d.name, n_points=d.n_points, state_dim=d.state_dim, action_dim=d.action_dim,
        n_obs_steps=d.n_obs_steps, n_action_steps=d.n_action_steps, executed_steps=d.executed_steps,
        horizon=d.horizon, method=d.method, version=d.version, device=d.device, task=d.task,
        obs_meta_json=json.dumps(d.obs_meta, sort_keys=True), max_batch_size=d.max_batch_size)


class PolicyServicer(pb_grpc.PolicyServiceServicer):
    def __init__(self, engine: Engine, metrics: ServerMetrics | None = None):
        self.engine = engine
        self.metrics = metrics
        self._streams: set[asyncio.Queue] = set()
        if metrics:
            metrics.transport(TRANSPORT)

    # ---- unary -------------------------------------------------------------------------------
    async def ListModels(self, request: pb.ListModelsRequest, context) -> pb.ListModelsResponse:
        return pb.ListModelsResponse(models=[model_info_pb(d) for d in self.engine.descriptions()])

    async def GetModelInfo(self, request: pb.GetModelInfoRequest, context) -> pb.ModelInfo:
        try:
            return model_info_pb(self.engine.describe(request.model))
        except ServingError as e:
            await context.abort(e.code, e.message)

    # ---- Act ---------------------------------------------------------------------------------
    def begin_drain(self) -> None:
        """Wake every stream: answer what is in flight, then end it with UNAVAILABLE."""
        for q in self._streams:
            q.put_nowait(_DRAIN)

    async def Act(self, request_iterator, context):
        sid = self.engine.open_stream()
        if self.metrics:
            self.metrics.stream_opened(TRANSPORT)
        queue: asyncio.Queue = asyncio.Queue()
        slots = asyncio.Semaphore(PIPELINE_DEPTH)
        self._streams.add(queue)
        reader = asyncio.create_task(self._read(sid, request_iterator, context, queue, slots))
        current: asyncio.Task | None = None
        try:
            if self.engine.draining:
                queue.put_nowait(_DRAIN)
            while True:
                item = await queue.get()
                if item is _END:
                    break
                if isinstance(item, _Abort):
                    context.set_code(item.code)
                    context.set_details(item.details)
                    break
                if item is _DRAIN:
                    # Answer what was already submitted, then tell the client to go elsewhere.
                    while not queue.empty():
                        current = queue.get_nowait()
                        if isinstance(current, asyncio.Task):
                            yield await current
                    context.set_code(grpc.StatusCode.UNAVAILABLE)
                    context.set_details("server is shutting down; reconnect to another replica")
                    break
                current = item
                response = await current
                slots.release()
                yield response
        finally:
            self._streams.discard(queue)
            reader.cancel()
            if isinstance(current, asyncio.Task):
                current.cancel()
            while not queue.empty():  # the stream is gone: drop its queued work (not computed)
                task = queue.get_nowait()
                if isinstance(task, asyncio.Task):
                    task.cancel()
            self.engine.close_stream(sid)
            if self.metrics:
                self.metrics.stream_closed(TRANSPORT)

    async def _read(self, sid: int, request_iterator, context, queue: asyncio.Queue, slots) -> None:
        try:
            async for msg in request_iterator:
                received = time.monotonic()
                remaining = context.time_remaining()
                deadline = received + remaining if remaining is not None else None
                await slots.acquire()
                queue.put_nowait(asyncio.create_task(self._answer(sid, msg, received, deadline)))
        except asyncio.CancelledError:
            raise
        except DecodeError:  # bytes that are no ActRequest: there is no request id to answer
            queue.put_nowait(_Abort(grpc.StatusCode.INVALID_ARGUMENT,
                                    "a message on this stream is not a valid flowpolicy.v1.ActRequest"))
        except Exception as e:  # the client went away mid-read; the handler ends the stream
            log.debug("stream %d: read ended: %s", sid, e)
        finally:
            queue.put_nowait(_END)

    async def _answer(self, sid: int, msg: pb.ActRequest, received: float, deadline: float | None) -> pb.ActResponse:
        """One request -> its response; never raises for a request's fault."""
        rid = msg.request_id[:128]
        label = self._model_label(msg.model)
        try:
            inp = decode_act_request(msg, self.engine.obs_specs)
            result = await self.engine.submit(sid, inp, received=received, deadline=deadline)
        except ServingError as e:
            return self._error(rid, label, e.code, e.message)
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("stream %d: request %r failed", sid, rid)
            return self._error(rid, label, grpc.StatusCode.INTERNAL, "internal server error (logged on the server)")
        if self.metrics:
            self.metrics.observe_request(result.model, TRANSPORT, "OK", result.latency_s)
        return ok_response(result)

    def _error(self, rid: str, label: str | None, code: grpc.StatusCode, message: str) -> pb.ActResponse:
        if self.metrics:
            self.metrics.observe_request(label, TRANSPORT, code.name, None)
        return pb.ActResponse(request_id=rid, status=pb.Status(code=code.value[0], message=message),
                              model=label or "")

    def _model_label(self, name: str) -> str | None:
        """The served model a request addresses, if any (never an arbitrary client string)."""
        specs = self.engine.obs_specs
        if name in specs:
            return name
        if not name and len(specs) == 1:
            return next(iter(specs))
        return None


def ok_response(r: ActResult) -> pb.ActResponse:
    return pb.ActResponse(
        request_id=r.request_id, status=pb.Status(code=0), actions=encode_tensor(r.actions),
        model=r.model, model_version=r.version, history_reset=r.history_reset,
        timings=pb.Timings(queue_wait_ms=r.queue_wait_s * 1e3, compute_ms=r.compute_s * 1e3,
                           server_ms=r.server_s * 1e3, batch_size=r.batch_size))
