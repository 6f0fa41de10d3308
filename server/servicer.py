"""The gRPC PolicyService: a thin layer between flowpolicy.v1 messages and the Engine.

Act streams are pipelined: a reader task decodes and queues each request as it arrives (so a
client may have several requests in flight on one stream, up to PIPELINE_DEPTH), with no task
of its own per request, and the handler answers them strictly in request order. Every request gets a response carrying its
request id and a status; a failed request never ends the stream. Unexpected exceptions are
logged here with their traceback and reach the client as INTERNAL with one short line.

Message size: the transport accepts messages up to `transport_limit(max_request_bytes)`, above the
served limit, so that a request over `max_request_bytes` still arrives as a message and is answered
INVALID_ARGUMENT on its stream (which goes on serving) instead of gRPC ending the whole stream. The
Act deserializer sees the wire size and hands the reader an `Oversized` in place of the request.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import time

import grpc
from google.protobuf.message import DecodeError

from flowpolicy.server.tickets import Ticket
from flowpolicy.server import codec
from flowpolicy.server.codec import DEFAULT_MAX_REQUEST_BYTES, INTERNAL_MESSAGE
from flowpolicy.server.engine import Engine
from flowpolicy.server.errors import ServingError
from flowpolicy.server.metrics import ServerMetrics
from flowpolicy.server.requests import ActResult, model_label
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1 import policy_pb2_grpc as pb_grpc

log = logging.getLogger(__name__)

TRANSPORT = "grpc"
GRPC_MAX_MESSAGE = 2**31 - 1                   # gRPC's message lengths are int32
PIPELINE_DEPTH = 64  # requests one stream may have in flight before the server stops reading it
_END = object()      # the client half-closed (or the read failed)
_DRAIN = object()    # the server is shutting down


class _Abort:
    """End the stream with this status once the requests before it are answered."""

    def __init__(self, code: grpc.StatusCode, details: str):
        self.code, self.details = code, details


class Oversized:
    """An Act message over the served size limit: its request id (to answer it) and its size."""

    __slots__ = ("request_id", "nbytes")

    def __init__(self, request_id: str, nbytes: int):
        self.request_id, self.nbytes = request_id, nbytes


def transport_limit(max_request_bytes: int) -> int:
    """gRPC's receive limit for a served limit: twice it, at least 16 MiB more (so a request well over
    the limit is still answered in its stream), within gRPC's int32 maximum."""
    return min(GRPC_MAX_MESSAGE, max(2 * max_request_bytes, max_request_bytes + 16 * 1024 * 1024))


def act_request_deserializer(max_request_bytes: int):
    """bytes -> ActRequest, or Oversized when the bytes exceed `max_request_bytes`."""
    parse = pb.ActRequest.FromString

    def deserialize(data: bytes):
        msg = parse(data)
        if len(data) > max_request_bytes:
            return Oversized(msg.request_id[:128], len(data))
        return msg
    return deserialize


def add_to_server(servicer: "PolicyServicer", server, max_request_bytes: int) -> None:
    """pb_grpc.add_PolicyServiceServicer_to_server with the size-checking Act deserializer."""
    handlers = {
        "Act": grpc.stream_stream_rpc_method_handler(
            servicer.Act, request_deserializer=act_request_deserializer(max_request_bytes),
            response_serializer=pb.ActResponse.SerializeToString),
        "ListModels": grpc.unary_unary_rpc_method_handler(
            servicer.ListModels, request_deserializer=pb.ListModelsRequest.FromString,
            response_serializer=pb.ListModelsResponse.SerializeToString),
        "GetModelInfo": grpc.unary_unary_rpc_method_handler(
            servicer.GetModelInfo, request_deserializer=pb.GetModelInfoRequest.FromString,
            response_serializer=pb.ModelInfo.SerializeToString),
    }
    name = pb.DESCRIPTOR.services_by_name["PolicyService"].full_name
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(name, handlers),))
    server.add_registered_method_handlers(name, handlers)


class PolicyServicer(pb_grpc.PolicyServiceServicer):
    def __init__(self, engine: Engine, metrics: ServerMetrics | None = None,
                 max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES):
        self.engine = engine
        self.metrics = metrics
        self.max_request_bytes = max_request_bytes
        self._streams: set[asyncio.Queue] = set()
        if metrics:
            metrics.transport(TRANSPORT)

    # ---- unary -------------------------------------------------------------------------------
    async def ListModels(self, request: pb.ListModelsRequest, context) -> pb.ListModelsResponse:
        return pb.ListModelsResponse(models=[self._model_info(d) for d in self.engine.descriptions()])

    async def GetModelInfo(self, request: pb.GetModelInfoRequest, context) -> pb.ModelInfo:
        try:
            return self._model_info(self.engine.describe(request.model))
        except ServingError as e:
            await context.abort(grpc.StatusCode[e.code], e.message)

    def _model_info(self, spec) -> pb.ModelInfo:
        return codec.model_info(dataclasses.replace(spec, max_request_bytes=self.max_request_bytes))

    # ---- Act ---------------------------------------------------------------------------------
    def begin_drain(self) -> None:
        """Wake every stream: answer what is in flight, then end it with UNAVAILABLE."""
        for q in self._streams:
            q.put_nowait(_DRAIN)

    async def Act(self, request_iterator, context):
        sid = self.engine.open_stream()
        if self.metrics:
            self.metrics.stream_opened(TRANSPORT)
        queue: asyncio.Queue = asyncio.Queue()  # ActResponse (ready) | Ticket (queued) | sentinels
        slots = asyncio.Semaphore(PIPELINE_DEPTH)
        self._streams.add(queue)
        reader = asyncio.create_task(self._read(sid, request_iterator, context, queue, slots))
        current: Ticket | None = None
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
                        item = queue.get_nowait()
                        if isinstance(item, (Ticket, pb.ActResponse)):
                            current = item if isinstance(item, Ticket) else None
                            yield await self._response(item)
                    current = None
                    context.set_code(grpc.StatusCode.UNAVAILABLE)
                    context.set_details("server is shutting down; reconnect to another replica")
                    break
                current = item if isinstance(item, Ticket) else None
                response = await self._response(item)
                current = None
                slots.release()
                yield response
        finally:
            self._streams.discard(queue)
            reader.cancel()
            if current is not None:
                self.engine.abandon(current)
            while not queue.empty():  # the stream is gone: its queued work leaves the queues, not computed
                item = queue.get_nowait()
                if isinstance(item, Ticket):
                    self.engine.abandon(item)
            self.engine.close_stream(sid)
            if self.metrics:
                self.metrics.stream_closed(TRANSPORT)

    async def _read(self, sid: int, request_iterator, context, queue: asyncio.Queue, slots) -> None:
        try:
            async for msg in request_iterator:
                received = time.monotonic()  # the request's budget counts from here
                remaining = context.time_remaining()
                deadline = received + remaining if remaining is not None else None
                await slots.acquire()
                queue.put_nowait(self._start(sid, msg, received, deadline))
        except asyncio.CancelledError:
            raise
        except DecodeError:  # bytes that are no ActRequest: there is no request id to answer
            queue.put_nowait(_Abort(grpc.StatusCode.INVALID_ARGUMENT,
                                    "a message on this stream is not a valid flowpolicy.v1.ActRequest"))
        except Exception as e:  # the client went away mid-read; the handler ends the stream
            log.debug("stream %d: read ended: %s", sid, e)
        finally:
            queue.put_nowait(_END)

    def _start(self, sid: int, msg, received: float, deadline: float | None) -> pb.ActResponse | Ticket:
        """Decode and queue one request (synchronously, no task per request) -> its answer if it is
        already decided (refused, observe-only), else its ticket. Never raises for a request's fault."""
        if type(msg) is Oversized:
            if self.metrics:
                self.metrics.request_too_large(TRANSPORT)
            return self._error(msg.request_id, None, "INVALID_ARGUMENT",
                               f"request: expected at most {self.max_request_bytes} bytes (the server's "
                               f"--max-request-bytes), got {msg.nbytes} bytes")
        try:
            inp = codec.decode_act_request(msg, self.engine.obs_specs)
            r = self.engine.enqueue(sid, inp, received=received, deadline=deadline)
        except ServingError as e:
            return self._error(msg.request_id[:128], self._model_label(msg.model), e.code, e.message)
        except Exception:
            log.exception("stream %d: request %r failed", sid, msg.request_id[:128])
            return self._error(msg.request_id[:128], self._model_label(msg.model), "INTERNAL", INTERNAL_MESSAGE)
        if isinstance(r, ActResult):  # observe-only or computed inline: answered at once
            if self.metrics:
                self.metrics.observe_request(r.model, TRANSPORT, "OK", r.latency_s)
            return codec.ok_response(r)
        return r

    async def _response(self, item: pb.ActResponse | Ticket) -> pb.ActResponse:
        """A queued request's answer, once its ticket's future is decided; never raises for its fault."""
        if not isinstance(item, Ticket):
            return item
        c = item.context
        try:
            result = await item.future
        except ServingError as e:
            return self._error(c.request_id, c.model, e.code, e.message, c.received)
        except asyncio.CancelledError:
            raise
        except Exception:
            log.exception("request %r failed", c.request_id)
            return self._error(c.request_id, c.model, "INTERNAL", INTERNAL_MESSAGE)
        if self.metrics:
            self.metrics.observe_request(result.model, TRANSPORT, "OK", result.latency_s)
        return codec.ok_response(result)

    def _error(self, rid: str, label: str | None, code: str, message: str,
               received: float | None = None) -> pb.ActResponse:
        if self.metrics:
            self.metrics.observe_request(label, TRANSPORT, code, None)
        return codec.error_response(rid, label, code, message, received)

    def _model_label(self, name: str) -> str | None:
        return model_label(name, self.engine.obs_specs)
