import asyncio
import time

import pytest

from flowpolicy.bench import pingpong
from flowpolicy.bench.harness import pingpong_server


def test_compute_for_keeps_the_thread_busy_that_long():
    t0 = time.perf_counter()
    pingpong.compute_for(0.02)
    assert time.perf_counter() - t0 >= 0.02


def test_think_server_answers_after_its_pass(tmp_path):
    with pingpong_server(tmp_path / "tpp.json", 64, "--think-ms", "20") as info:
        times = asyncio.run(pingpong.aio_round_trips(f"127.0.0.1:{info['port']}", b"x" * 100, 3))
    assert len(times) == 3 and min(times) >= 0.02


@pytest.mark.parametrize("flags", [(), ("--think-ms", "20")])
def test_sync_server_answers_every_message_in_order_after_its_pass(tmp_path, flags):
    with pingpong_server(tmp_path / "sps.json", 64, "--sync-server", *flags) as info:
        times = asyncio.run(pingpong.aio_round_trips(f"127.0.0.1:{info['port']}", b"x" * 100, 3))
        sync = pingpong.sync_round_trips(f"127.0.0.1:{info['port']}", b"x" * 100, 2)
    assert len(times) == 3 and len(sync) == 2
    if flags:
        assert min(times + sync) >= 0.02


def test_sync_server_refuses_flags_of_the_other_servers(capsys):
    for flags in (["--think-inline"], ["--zenoh-listen", "tcp/127.0.0.1:0"]):
        with pytest.raises(SystemExit) as e:
            pingpong.main(["--reply-bytes", "1", "--sync-server", *flags])
        assert e.value.code == 2 and "drop --zenoh-listen and --think-inline" in capsys.readouterr().err


def test_negative_think_time_is_refused(capsys):
    with pytest.raises(SystemExit) as e:
        pingpong.main(["--reply-bytes", "1", "--think-ms", "-1"])
    assert e.value.code == 2 and "--think-ms must be >= 0" in capsys.readouterr().err
