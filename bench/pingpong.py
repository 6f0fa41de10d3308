"""A bare gRPC bidi ping-pong server and clients: the transport floor under Act.

The server answers every message on a stream with a fixed reply of `--reply-bytes`; the
clients send messages of the size of a serialized ActRequest. Comparing this with Act over the
same loopback isolates what the policy server adds (codec, history, batcher, thread hops).

    python -m flowpolicy.bench.pingpong --reply-bytes 200 --ready-file /tmp/pp.json
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import queue
import signal
import time

import grpc

METHOD = "/flowpolicy.bench.PingPong/Exchange"


def _identity(b: bytes) -> bytes:
    return b


async def serve(host: str, port: int, reply_bytes: int, ready_file: str | None) -> None:
    reply = b"\x01" * reply_bytes

    async def exchange(request_iterator, context):
        async for _ in request_iterator:
            yield reply

    server = grpc.aio.server(options=[("grpc.so_reuseport", 0)])
    handler = grpc.method_handlers_generic_handler("flowpolicy.bench.PingPong", {
        "Exchange": grpc.stream_stream_rpc_method_handler(exchange, _identity, _identity)})
    server.add_generic_rpc_handlers((handler,))
    bound = server.add_insecure_port(f"{host}:{port}")
    await server.start()
    if ready_file:
        tmp = ready_file + ".tmp"
        with open(tmp, "w") as f:
            json.dump({"port": bound}, f)
        os.replace(tmp, ready_file)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    await server.stop(0.5)


def sync_round_trips(target: str, payload: bytes, n: int) -> list[float]:
    """n closed-loop round trips on one stream with the blocking API; seconds each."""
    with grpc.insecure_channel(target) as ch:
        call_fn = ch.stream_stream(METHOD, request_serializer=_identity, response_deserializer=_identity)
        q: queue.SimpleQueue = queue.SimpleQueue()
        call = call_fn(iter(q.get, None))
        out = []
        for _ in range(n):
            t0 = time.perf_counter()
            q.put(payload)
            next(call)
            out.append(time.perf_counter() - t0)
        q.put(None)
        call.cancel()
    return out


async def aio_round_trips(target: str, payload: bytes, n: int) -> list[float]:
    """n closed-loop round trips on one stream with grpc.aio; seconds each."""
    async with grpc.aio.insecure_channel(target) as ch:
        call = ch.stream_stream(METHOD, request_serializer=_identity, response_deserializer=_identity)()
        out = []
        for _ in range(n):
            t0 = time.perf_counter()
            await call.write(payload)
            await call.read()
            out.append(time.perf_counter() - t0)
        await call.done_writing()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flowpolicy.bench.pingpong", description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=0)
    p.add_argument("--reply-bytes", type=int, required=True)
    p.add_argument("--ready-file")
    args = p.parse_args(argv)
    asyncio.run(serve(args.host, args.port, args.reply_bytes, args.ready_file))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
