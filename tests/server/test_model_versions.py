"""Model lifecycle in a running server: a models directory followed while serving, versions that never
mix inside an episode, pins, refused files, and the guarded AdminService. Real servers on 127.0.0.1:0."""

from __future__ import annotations

import contextlib
import functools
import os
import shutil

import grpc
import numpy as np
import pytest

from flowpolicy.client import PolicyClient
from flowpolicy.server.cli import load_one
from flowpolicy.server.codec import encode_tensor
from flowpolicy.server.models import file_version
from flowpolicy.server.models_dir import signature
from flowpolicy.v1 import policy_pb2 as pb
from flowpolicy.v1 import policy_pb2_grpc as pb_grpc
from tests.helpers import make_tiny_checkpoint
from tests.server.serving_helpers import metric_value, random_obs, scrape, start_server, wait_until

LOADER = functools.partial(load_one, device="cpu", max_batch_size=8, backend="folded")


def drop_in(src, models_dir, name="door-open"):
    """The documented way to publish a checkpoint: write beside, then rename into place."""
    tmp = models_dir / f".{name}.pt.tmp"
    shutil.copyfile(src, tmp)
    os.replace(tmp, models_dir / f"{name}.pt")


@pytest.fixture
def versions(tmp_path):
    """Two different checkpoints of the same shapes, and a models directory serving the first."""
    a = make_tiny_checkpoint(tmp_path / "a.pt", seed=0)
    b = make_tiny_checkpoint(tmp_path / "b.pt", seed=1)
    d = tmp_path / "models"
    d.mkdir()
    drop_in(a, d)
    return d, file_version(a), file_version(b), a, b


@contextlib.contextmanager
def serving(models, **opts):
    srv = start_server(models, loader=LOADER, **opts)
    try:
        yield srv
    finally:
        srv.stop(grace=1.0)


def serve_dir(models_dir, **opts):
    model = LOADER(models_dir / "door-open.pt", "door-open")
    return serving({"door-open": model}, models_dir=str(models_dir), models_poll_s=0.05,
                   loaded_from_dir={"door-open": signature(models_dir / "door-open.pt")}, **opts)


def test_a_new_file_serves_new_episodes_while_running_ones_keep_their_version(versions):
    d, va, vb, _, b = versions
    obs = random_obs(np.random.default_rng(0))
    with serve_dir(d) as srv, PolicyClient(srv.address) as c:
        old = c.session()
        old.act(*obs)
        assert old.last_model_version == va
        drop_in(b, d)
        wait_until(lambda: c.model_info().version == vb, 20, "the new version to serve new episodes")
        for _ in range(3):  # the running episode stays on its version
            old.act(*obs)
            assert old.last_model_version == va
        new = c.session()
        new.act(*obs)
        assert new.last_model_version == vb
        listed = {(m.version, m.current) for m in c.models()}
        assert listed == {(va, False), (vb, True)}
        old.reset()          # a new episode on the old stream gets the new version
        old.act(*obs)
        assert old.last_model_version == vb
        wait_until(lambda: [m.version for m in c.models()] == [vb], 10, "the old version to be unloaded")
        text = scrape(srv.metrics_port)
        assert metric_value(text, "flowpolicy_model_loads_total", model="door-open", result="loaded") == 1
        assert metric_value(text, "flowpolicy_episodes_total", model="door-open", version=vb) == 2


def test_a_corrupt_or_lying_file_is_refused_and_the_old_version_keeps_serving(versions, tmp_path):
    d, va, _, a, _ = versions
    obs = random_obs(np.random.default_rng(1))
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(a.read_bytes()[: a.stat().st_size // 2])
    other_shape = make_tiny_checkpoint(tmp_path / "wide.pt", seed=2, n_points=32)
    with serve_dir(d) as srv, PolicyClient(srv.address) as c:
        s = c.session()
        for bad, n in ((corrupt, 1), (other_shape, 2)):
            drop_in(bad, d)
            wait_until(lambda: metric_value(scrape(srv.metrics_port), "flowpolicy_model_loads_total",
                                            model="door-open", result="refused") == n, 20, "the refusal")
            s.act(*obs)
            assert s.last_model_version == va and c.model_info().version == va


def test_a_removed_file_drains_then_new_episodes_get_not_found(versions):
    d, va, *_ = versions
    obs = random_obs(np.random.default_rng(2))
    with serve_dir(d) as srv, PolicyClient(srv.address) as c:
        s = c.session()
        s.act(*obs)
        (d / "door-open.pt").unlink()
        wait_until(lambda: not any(m.current for m in c.models()), 20, "the model to be withdrawn")
        s.act(*obs)                                   # the running episode finishes on it
        assert s.last_model_version == va
        fresh = pb_grpc.PolicyServiceStub(grpc.insecure_channel(srv.address))
        observation = pb.Observation(points=encode_tensor(obs[0]), agent_pos=encode_tensor(obs[1]))
        out = list(fresh.Act(iter([pb.ActRequest(request_id="r", model="door-open", observation=observation)]),
                             timeout=10))
        assert out[0].status.code == grpc.StatusCode.NOT_FOUND.value[0]


def test_name_at_version_pins_an_episode_to_a_loaded_version(versions):
    d, va, vb, _, b = versions
    obs = random_obs(np.random.default_rng(3))
    with serve_dir(d) as srv, PolicyClient(srv.address) as c:
        keep = c.session()
        keep.act(*obs)                                # holds va, so it stays loaded
        drop_in(b, d)
        wait_until(lambda: c.model_info().version == vb, 20, "the new version")
        pinned = c.session(f"door-open@{va}")
        pinned.act(*obs)
        assert pinned.last_model_version == va
        with pytest.raises(Exception, match="no loaded version"):
            c.session("door-open@000000000000").act(*obs)


def test_admin_service_loads_pins_and_unloads_only_with_its_own_token(versions):
    d, va, vb, _, b = versions
    obs = random_obs(np.random.default_rng(4))
    model = LOADER(d / "door-open.pt", "door-open")
    with serving({"door-open": model}, auth_tokens=("robot",), admin_tokens=("admin",)) as srv:
        ch = grpc.insecure_channel(srv.address)
        admin = pb_grpc.AdminServiceStub(ch)
        chunks = lambda: iter([pb.LoadModelChunk(name="door-open"), pb.LoadModelChunk(data=b.read_bytes())])
        with pytest.raises(grpc.RpcError) as e:
            admin.LoadModel(chunks(), metadata=[("authorization", "Bearer robot")], timeout=30)
        assert e.value.code() == grpc.StatusCode.UNAUTHENTICATED
        auth = [("authorization", "Bearer admin")]
        with PolicyClient(srv.address, token="robot") as c:
            held = c.session()
            held.act(*obs)                             # holds va while vb arrives
            info = admin.LoadModel(chunks(), metadata=auth, timeout=60)
            assert info.version == vb and info.current
            bad = iter([pb.LoadModelChunk(name="door-open", data=b"not a checkpoint")])
            with pytest.raises(grpc.RpcError) as e:
                admin.LoadModel(bad, metadata=auth, timeout=30)
            assert e.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "\n" not in e.value.details()
            assert "/tmp" not in e.value.details()
            s = c.session()
            s.act(*obs)
            assert s.last_model_version == vb
            assert admin.PinModel(pb.PinModelRequest(name="door-open", version=va), metadata=auth).pinned
            s.reset()
            s.act(*obs)
            assert s.last_model_version == va          # rollback by pin
            admin.PinModel(pb.PinModelRequest(name="door-open"), metadata=auth)
            s.reset()
            s.act(*obs)
            assert s.last_model_version == vb
            gone = admin.UnloadModel(pb.UnloadModelRequest(name="door-open", version=vb), metadata=auth)
            assert list(gone.versions) == [vb]
            with pytest.raises(grpc.RpcError) as e:
                admin.UnloadModel(pb.UnloadModelRequest(name="nope"), metadata=auth)
            assert e.value.code() == grpc.StatusCode.NOT_FOUND
