"""--max-connection-age-s: the server ends client connections after a while (GOAWAY) so that clients
re-resolve and reach new replicas, without cutting a stream that is still running."""

from __future__ import annotations

import threading
import time

import grpc
import numpy as np

from flowpolicy.client import PolicyClient
from flowpolicy.server.cli import build_parser
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1 import policy_pb2_grpc as pb_grpc
from tests.server.serving_helpers import random_obs, start_server


def test_flag_default_and_off():
    assert build_parser().parse_args(["--ckpt", "x.pt"]).max_connection_age_s == 300.0
    assert build_parser().parse_args(["--ckpt", "x.pt", "--max-connection-age-s", "0"]).max_connection_age_s == 0.0


def test_old_connections_are_replaced_and_running_streams_are_not_cut(tiny_model):
    server = start_server([tiny_model], max_connection_age_s=0.3)
    try:
        # An idle-between-calls channel: each GOAWAY sends it back through IDLE/CONNECTING to READY.
        states: list[grpc.ChannelConnectivity] = []
        lock = threading.Lock()
        with grpc.insecure_channel(server.address) as ch:
            ch.subscribe(lambda s: lock.acquire() and (states.append(s), lock.release()), try_to_connect=True)
            stub = pb_grpc.PolicyServiceStub(ch)
            with PolicyClient(server.address) as c:
                s = c.session()
                obs = random_obs(np.random.default_rng(0))
                t_end = time.monotonic() + 1.2  # four connection ages
                while time.monotonic() < t_end:
                    stub.ListModels(pb.ListModelsRequest(), timeout=5)
                    s.act(*obs)  # one stream, opened before the first GOAWAY
                    time.sleep(0.02)
                assert s.reconnects == 0 and not s.history_restarted
                s.close()
        with lock:
            ready = [i for i, st in enumerate(states) if st == grpc.ChannelConnectivity.READY]
        assert len(ready) >= 2, f"the connection was never replaced: {states}"
    finally:
        server.stop(grace=1.0)
