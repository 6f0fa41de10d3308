"""AdminService: load, unload and pin model versions of a running server by RPC.

For deployments without a shared models volume. Served only with `fp-serve --admin-token-file`, and
its calls need one of those tokens (server/auth.py): a robot's token cannot change models. An uploaded
checkpoint is written to a private temporary file and goes through the same loader as `--ckpt` and
`--models-dir` (header bounds, weights, warm-up, the ONNX form checked against torch); it is kept in
memory only, not written into any models directory.
"""

from __future__ import annotations

import asyncio
import logging
import tempfile
from pathlib import Path

import grpc

from flowpolicy.policy.checkpoint import CheckpointError
from flowpolicy.server import codec
from flowpolicy.server.engine import Engine
from flowpolicy.server.errors import ServingError
from flowpolicy.server.metrics import ServerMetrics
from flowpolicy.server.registry import MODEL_NAME, SpecChanged
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1 import policy_pb2_grpc as pb_grpc

log = logging.getLogger(__name__)

MAX_UPLOAD_BYTES = 8 * 2**30  # a paper-size checkpoint is about 1 GB


class AdminServicer(pb_grpc.AdminServiceServicer):
    def __init__(self, engine: Engine, loader, metrics: ServerMetrics | None = None):
        self.engine, self.loader, self.metrics = engine, loader, metrics
        self._lock = asyncio.Lock()  # one load at a time: each takes a CPU core for seconds

    async def LoadModel(self, request_iterator, context) -> pb.ModelInfo:
        name, size = "", 0
        with tempfile.TemporaryDirectory(prefix="fp-serve-upload-") as tmp:
            path = Path(tmp) / "upload.pt"
            with open(path, "wb") as f:
                async for chunk in request_iterator:
                    name = name or chunk.name
                    size += len(chunk.data)
                    if size > MAX_UPLOAD_BYTES:
                        await context.abort(grpc.StatusCode.INVALID_ARGUMENT,
                                            f"checkpoint: expected at most {MAX_UPLOAD_BYTES} bytes")
                    f.write(chunk.data)
            if not MODEL_NAME.match(name):
                await context.abort(grpc.StatusCode.INVALID_ARGUMENT,
                                    f"name: expected a model name matching {MODEL_NAME.pattern}, got {name[:64]!r}")
            async with self._lock:
                loop = asyncio.get_running_loop()
                try:
                    model = await loop.run_in_executor(None, self.loader, path, name)
                    spec = self.engine.add_model(model)
                except (CheckpointError, SpecChanged, ValueError, RuntimeError) as e:
                    if self.metrics:
                        self.metrics.model_load(name, loaded=False)
                    line = (str(e).splitlines()[0] if str(e) else type(e).__name__).replace(str(path), "upload")
                    log.error("AdminService: refused %s: %s", name, line)
                    await context.abort(grpc.StatusCode.INVALID_ARGUMENT, f"checkpoint: {line}")
        if self.metrics:
            self.metrics.model_load(name, loaded=True)
        log.info("AdminService: %s version %s now serves new episodes", name, spec.version)
        return codec.model_info(spec)

    async def UnloadModel(self, request: pb.UnloadModelRequest, context) -> pb.UnloadModelResponse:
        try:
            versions = self.engine.registry.withdraw(request.name, request.version or None)
        except ServingError as e:
            await context.abort(grpc.StatusCode[e.code], e.message)
        log.info("AdminService: %s version(s) %s drain and unload", request.name, ", ".join(versions))
        return pb.UnloadModelResponse(versions=versions)

    async def PinModel(self, request: pb.PinModelRequest, context) -> pb.ModelInfo:
        try:
            spec = self.engine.registry.pin(request.name, request.version or None)
        except ServingError as e:
            await context.abort(grpc.StatusCode[e.code], e.message)
        log.info("AdminService: %s %s", request.name,
                 f"pinned to version {spec.version}" if request.version else "unpinned")
        return codec.model_info(spec)


def add_admin_to_server(servicer: AdminServicer, server) -> None:
    pb_grpc.add_AdminServiceServicer_to_server(servicer, server)
