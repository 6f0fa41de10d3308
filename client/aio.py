"""asyncio Python client for PolicyService: the same API as flowpolicy.client.sync, awaited.

    async with AsyncPolicyClient("127.0.0.1:50051") as c:
        s = c.session()
        actions = await s.act(points, agent_pos)

What a session sends, checks and retries is flowpolicy.client.session's; this module awaits its steps.
"""

from __future__ import annotations

import asyncio
import time

import grpc
import numpy as np

from flowpolicy.client.channels import GrpcClientBase, StreamSlot
from flowpolicy.client.errors import from_rpc_error
from flowpolicy.client.messages import model_spec
from flowpolicy.client.session import DROP_STREAM, NoAnswer, Pause, Retry, SessionCore, Step, UnaryRetry
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1.spec import ModelSpec


class AsyncPolicyClient(GrpcClientBase):
    channels = grpc.aio

    async def _unary(self, method, request):
        retry = UnaryRetry(self.timeout_s, self.backoff)
        while True:
            try:
                return await method(request, timeout=retry.time_left_s(), metadata=self.metadata)
            except grpc.RpcError as e:
                await asyncio.sleep(retry.pause_s(from_rpc_error(e, self.target)))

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


class AsyncPolicySession(SessionCore):
    """One episode stream; one act() at a time."""

    def __init__(self, client: AsyncPolicyClient, model: str | None = None):
        super().__init__(client.target, model, client.timeout_s, Retry(client.max_reconnects, *client.backoff))
        self.client = client
        self._streams = StreamSlot(lambda: client._stub.Act(metadata=client.metadata))

    async def act(self, points: np.ndarray, agent_pos: np.ndarray, *, noise_seed: int | None = None,
                  timeout_s: float | None = None) -> np.ndarray:
        """points (N, 3), agent_pos (Ds,) -> actions (executed_steps, Da) float32."""
        return await self._run(self.call(points, agent_pos, noise_seed=noise_seed, timeout_s=timeout_s))

    async def observe(self, points: np.ndarray, agent_pos: np.ndarray, *, timeout_s: float | None = None) -> None:
        """Push a frame into this session's history on the server without inference (see PolicySession)."""
        await self._run(self.call(points, agent_pos, timeout_s=timeout_s, observe_only=True))

    async def end_episode(self, success: bool | None = None, *, timeout_s: float | None = None) -> bool:
        """Tell the server this episode is over, with its outcome (see PolicySession.end_episode)."""
        return await self._run(self.episode_end(success, timeout_s=timeout_s))

    async def _run(self, steps) -> np.ndarray:
        """Drive a call's steps (see flowpolicy.client.session), awaiting each one."""
        try:
            step = next(steps)
            while True:
                step = steps.send(await self._perform(step))
        except StopIteration as done:
            return done.value

    async def _perform(self, step: Step):
        if step is DROP_STREAM:
            self._streams.drop()
        elif isinstance(step, Pause):
            await asyncio.sleep(step.seconds)
        else:
            return await self._exchange(step.request, step.wait_s)
        return None

    async def _exchange(self, request: pb.ActRequest, wait_s: float):
        """-> (the ActResponse, or what ended the stream: a PolicyError, NoAnswer.CLOSED or TIMED_OUT; sent_at)."""
        call = self._streams.get()
        sent = time.monotonic()
        try:
            await call.write(request)
            reply = await asyncio.wait_for(call.read(), wait_s)
        except asyncio.TimeoutError:
            return NoAnswer.TIMED_OUT, sent
        except grpc.RpcError as e:
            return from_rpc_error(e, self.client.target), sent
        return (NoAnswer.CLOSED if reply is grpc.aio.EOF else reply), sent

    @property
    def reconnects(self) -> int:
        return self._streams.reconnects

    async def close(self) -> None:
        if self._streams.stream is not None:
            try:
                await self._streams.stream.done_writing()
            except grpc.RpcError:
                pass
            self._streams.drop()

    async def __aenter__(self) -> "AsyncPolicySession":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()
