"""asyncio Python client for PolicyService: the same API as flowpolicy.client.sync, awaited.

    async with AsyncPolicyClient("127.0.0.1:50051") as c:
        s = c.session()
        actions = await s.act(points, agent_pos)
"""

from __future__ import annotations

import asyncio
import logging
import time

import grpc
import numpy as np

from flowpolicy.client.errors import PolicyError, ServerUnavailable, from_rpc_error
from flowpolicy.v1.spec import ModelSpec
from flowpolicy.client.protocol import (
    model_spec,
    CHANNEL_OPTIONS, RETRY_CODES, Credentials, RequestIds, Timings, backoff_s, build_request,
    parse_response, read_pem)
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1 import policy_pb2_grpc as pb_grpc

log = logging.getLogger(__name__)


class AsyncPolicyClient:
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
        self._channel = (grpc.aio.secure_channel(target, self.creds.channel_credentials(), CHANNEL_OPTIONS)
                         if self.creds.secure else grpc.aio.insecure_channel(target, CHANNEL_OPTIONS))
        self._stub = pb_grpc.PolicyServiceStub(self._channel)

    async def _unary(self, method, request):
        deadline = time.monotonic() + self.timeout_s
        attempt = 0
        while True:
            try:
                return await method(request, timeout=max(0.01, deadline - time.monotonic()), metadata=self.metadata)
            except grpc.RpcError as e:
                err = from_rpc_error(e, self.target)
                pause = backoff_s(attempt, *self.backoff)
                if not isinstance(err, ServerUnavailable) or time.monotonic() + pause >= deadline:
                    raise err from None
                await asyncio.sleep(pause)
                attempt += 1

    async def models(self) -> list[ModelSpec]:
        resp = await self._unary(self._stub.ListModels, pb.ListModelsRequest())
        return [model_spec(m) for m in resp.models]

    async def list_models(self) -> list[str]:
        return [m.name for m in await self.models()]

    async def model_info(self, name: str | None = None) -> ModelSpec:
        return model_spec(await self._unary(self._stub.GetModelInfo, pb.GetModelInfoRequest(model=name or "")))

    def session(self, model: str | None = None) -> "AsyncPolicySession":
        return AsyncPolicySession(self, model)

    async def close(self) -> None:
        await self._channel.close()

    async def __aenter__(self) -> "AsyncPolicyClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()


class AsyncPolicySession:
    """One episode stream; one act() at a time."""

    def __init__(self, client: AsyncPolicyClient, model: str | None = None):
        self.client = client
        self.model = model
        self.history_restarted = False
        self.last_timings: Timings | None = None
        self.last_model_version: str | None = None
        self._ids = RequestIds()
        self._call = None
        self._reset = True
        self._streams_opened = 0

    def reset(self) -> None:
        self._reset = True

    async def act(self, points: np.ndarray, agent_pos: np.ndarray, *, noise_seed: int | None = None,
                  timeout_s: float | None = None) -> np.ndarray:
        """points (N, 3), agent_pos (Ds,) -> actions (executed_steps, Da) float32."""
        return await self._send(points, agent_pos, noise_seed, timeout_s, observe_only=False)

    async def observe(self, points: np.ndarray, agent_pos: np.ndarray, *, timeout_s: float | None = None) -> None:
        """Push a frame into this session's history on the server without inference: the frames of the
        steps between two act() calls, so that the policy sees consecutive frames as in training."""
        await self._send(points, agent_pos, None, timeout_s, observe_only=True)

    async def _send(self, points: np.ndarray, agent_pos: np.ndarray, noise_seed: int | None,
                    timeout_s: float | None, observe_only: bool) -> np.ndarray:
        timeout = self.client.timeout_s if timeout_s is None else timeout_s
        rid = self._ids.next()
        req = build_request(rid, self.model, points, agent_pos, reset=self._reset, timeout_s=timeout,
                            noise_seed=noise_seed, observe_only=observe_only)
        attempt = 0
        while True:
            if self._call is None:
                self._call = self.client._stub.Act(metadata=self.client.metadata)
                self._streams_opened += 1
            sent = time.monotonic()
            try:
                await self._call.write(req)
                resp = await asyncio.wait_for(self._call.read(), timeout + 1.0)
            except asyncio.TimeoutError:
                self._drop()
                raise PolicyError("DEADLINE_EXCEEDED", f"no answer from {self.client.target} within {timeout:.1f}s") from None
            except grpc.RpcError as e:
                resp = e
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
                       if resp is grpc.aio.EOF else from_rpc_error(resp, self.client.target))
                if not isinstance(err, ServerUnavailable) or attempt >= self.client.max_reconnects:
                    raise err
            await asyncio.sleep(backoff_s(attempt, *self.client.backoff))
            attempt += 1

    def _accept(self, resp: pb.ActResponse, req: pb.ActRequest, actions: np.ndarray) -> np.ndarray:
        self.last_model_version = resp.model_version
        self.history_restarted = resp.history_reset and not req.reset
        if self.history_restarted:
            log.warning("session to %s: stream reconnected; the server started a new observation history",
                        self.client.target)
        self._reset = False
        return actions

    @property
    def reconnects(self) -> int:
        return max(0, self._streams_opened - 1)

    def _drop(self) -> None:
        if self._call is not None:
            self._call.cancel()
            self._call = None

    async def close(self) -> None:
        if self._call is not None:
            try:
                await self._call.done_writing()
            except grpc.RpcError:
                pass
            self._drop()

    async def __aenter__(self) -> "AsyncPolicySession":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()
