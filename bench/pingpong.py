"""Bare ping-pong servers and clients over gRPC and zenoh: the transport floor under Act.

A server answers every message with a fixed reply of `--reply-bytes`; the clients send messages of
the size of a serialized ActRequest (`floor_messages`). Comparing this with Act over the same
loopback isolates what the policy server adds (codec, history, batcher, thread hops).

    python -m flowpolicy.bench.pingpong --reply-bytes 200 --ready-file /tmp/pp.json
    python -m flowpolicy.bench.pingpong --reply-bytes 200 --ready-file /tmp/zpp.json --zenoh-listen tcp/127.0.0.1:7448
    python -m flowpolicy.bench.pingpong --reply-bytes 200 --ready-file /tmp/tpp.json --think-ms 4

With `--think-ms`, each message is handed to a worker thread that computes for that long (with the
GIL released, as torch's kernels do) and hands the reply back to the event loop with
`call_soon_threadsafe`: the floor of any server that computes on a thread of its own, i.e. the
transport plus the thread and process wake-ups around a pass of that length, without fp-serve's code.
With `--think-inline` as well, the pass runs on the event loop itself (no thread hand-off). With
`--sync-server`, the server is gRPC's blocking one (a thread of its pool per stream) and the pass runs on
the stream's own thread: the floor of a sync-server design with a thread per stream.
"""

from __future__ import annotations

import argparse
import asyncio
import hashlib
import json
import os
import queue
import signal
import threading
import time
from concurrent import futures

import grpc

from flowpolicy.client.messages import build_request
from flowpolicy.v1 import policy_pb2 as pb

METHOD = "/flowpolicy.bench.PingPong/Exchange"
ZENOH_KEY = "flowpolicy-bench/pingpong"


def floor_messages(obs) -> tuple[pb.ActRequest, pb.ActResponse]:
    """A real Act request for `obs` and a response of the served size: the bare ping-pong servers echo
    payloads of exactly these sizes, so the transport floor is measured on the same bytes."""
    req = build_request("0123456789ab-1", "bench", *obs, reset=False, timeout_s=30, noise_seed=None)
    resp = pb.ActResponse(request_id="0123456789ab-1", status=pb.Status(code=0), model="bench",
                          model_version="0123456789ab", actions=pb.Tensor(shape=[3, 4], dtype=1, data=b"\0" * 48),
                          timings=pb.Timings(queue_wait_ms=0.1, compute_ms=1.0, server_ms=1.2, batch_size=1))
    return req, resp


def _identity(b: bytes) -> bytes:
    return b


def _ready(ready_file: str | None, info: dict) -> None:
    """The ready file appears whole (written aside, then renamed): the parent polls for it."""
    if ready_file:
        with open(ready_file + ".tmp", "w") as f:
            json.dump(info, f)
        os.replace(ready_file + ".tmp", ready_file)


# ---- gRPC ------------------------------------------------------------------------------------------
def _exchange_handler(exchange):
    """METHOD served by `exchange` (a stream-stream handler, sync or async), bytes in and out."""
    return grpc.method_handlers_generic_handler("flowpolicy.bench.PingPong", {
        "Exchange": grpc.stream_stream_rpc_method_handler(exchange, _identity, _identity)})


_WORK = b"\x00" * 65536  # hashlib releases the GIL while it hashes buffers of this size


def compute_for(seconds: float) -> None:
    """Keep this thread's core busy for `seconds`, mostly without the GIL (like a forward pass)."""
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        hashlib.sha256(_WORK)


def _thinker(loop: asyncio.AbstractEventLoop, think_s: float) -> queue.SimpleQueue:
    """A worker thread: each future put on the returned queue is resolved, on `loop`, after
    compute_for(think_s)."""
    work: queue.SimpleQueue = queue.SimpleQueue()

    def run() -> None:
        while True:
            fut = work.get()
            compute_for(think_s)
            loop.call_soon_threadsafe(fut.set_result, None)
    threading.Thread(target=run, name="think", daemon=True).start()
    return work


async def serve(host: str, port: int, reply_bytes: int, ready_file: str | None, think_ms: float = 0.0,
                think_inline: bool = False) -> None:
    reply = b"\x01" * reply_bytes
    loop = asyncio.get_running_loop()
    work = _thinker(loop, think_ms / 1000) if think_ms > 0 and not think_inline else None

    async def exchange(request_iterator, context):
        async for _ in request_iterator:
            if think_inline:
                compute_for(think_ms / 1000)
            elif work is not None:
                fut = loop.create_future()
                work.put(fut)
                await fut
            yield reply

    server = grpc.aio.server(options=[("grpc.so_reuseport", 0)])
    server.add_generic_rpc_handlers((_exchange_handler(exchange),))
    bound = server.add_insecure_port(f"{host}:{port}")
    await server.start()
    _ready(ready_file, {"port": bound})
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    await stop.wait()
    await server.stop(0.5)


def serve_sync(host: str, port: int, reply_bytes: int, ready_file: str | None, think_ms: float = 0.0) -> None:
    """gRPC's blocking server: each stream's messages are answered on the pool thread that serves the
    stream, after compute_for(think_ms) on that same thread."""
    reply = b"\x01" * reply_bytes

    def exchange(request_iterator, context):
        for _ in request_iterator:
            if think_ms > 0:
                compute_for(think_ms / 1000)
            yield reply

    server = grpc.server(futures.ThreadPoolExecutor(max_workers=16), options=[("grpc.so_reuseport", 0)])
    server.add_generic_rpc_handlers((_exchange_handler(exchange),))
    bound = server.add_insecure_port(f"{host}:{port}")
    server.start()
    _ready(ready_file, {"port": bound})
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    stop.wait()
    server.stop(0.5).wait()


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


async def aio_round_trips(target: str, payload: bytes, n: int, method: str = METHOD) -> list[float]:
    """n closed-loop round trips on one stream of `method` with grpc.aio, bytes in and out; seconds each."""
    async with grpc.aio.insecure_channel(target) as ch:
        call = ch.stream_stream(method, request_serializer=_identity, response_deserializer=_identity)()
        out = []
        for _ in range(n):
            t0 = time.perf_counter()
            await call.write(payload)
            await call.read()
            out.append(time.perf_counter() - t0)
        await call.done_writing()
    return out


# ---- zenoh -----------------------------------------------------------------------------------------
def serve_zenoh(endpoint: str, reply_bytes: int, ready_file: str | None) -> None:
    """A queryable answering every query at once, from zenoh's own thread, with reply_bytes bytes."""
    import zenoh

    from flowpolicy.v1.zenoh_keys import zenoh_config
    reply = b"\x01" * reply_bytes
    z = zenoh.open(zenoh_config(listen=[endpoint]))

    def on_query(q):
        with q:
            q.reply(ZENOH_KEY, reply)

    qa = z.declare_queryable(ZENOH_KEY, on_query, complete=True)
    _ready(ready_file, {"endpoint": endpoint})
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    stop.wait()
    qa.undeclare()
    z.close()


def zenoh_round_trips(client, payload: bytes, n: int) -> list[float]:
    """n closed-loop query/reply round trips to the zenoh ping-pong queryable through `client` (a
    ZenohPolicyClient connected to it); seconds each."""
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        (reply,) = client.query(ZENOH_KEY, payload=payload, timeout_s=10.0)
        reply.ok.payload.to_bytes()  # what a real client does with the answer
        out.append(time.perf_counter() - t0)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flowpolicy.bench.pingpong", description=__doc__.split("\n\n")[0])
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=0)
    p.add_argument("--reply-bytes", type=int, required=True)
    p.add_argument("--ready-file")
    p.add_argument("--zenoh-listen", metavar="ENDPOINT", help="serve a zenoh queryable here instead of gRPC")
    p.add_argument("--think-ms", type=float, default=0.0,
                   help="gRPC: compute this long on a worker thread before each reply (default 0: answer at once)")
    p.add_argument("--think-inline", action="store_true", help="compute --think-ms on the event loop, not a thread")
    p.add_argument("--sync-server", action="store_true",
                   help="gRPC's blocking server instead of grpc.aio; --think-ms runs on the stream's own thread")
    args = p.parse_args(argv)
    if args.think_ms < 0:
        p.error(f"--think-ms must be >= 0, got {args.think_ms}")
    if args.sync_server and (args.zenoh_listen or args.think_inline):
        p.error("--sync-server is a gRPC server whose passes run on the stream's thread: "
                "drop --zenoh-listen and --think-inline")
    if args.zenoh_listen:
        serve_zenoh(args.zenoh_listen, args.reply_bytes, args.ready_file)
    elif args.sync_server:
        serve_sync(args.host, args.port, args.reply_bytes, args.ready_file, args.think_ms)
    else:
        asyncio.run(serve(args.host, args.port, args.reply_bytes, args.ready_file, args.think_ms, args.think_inline))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
