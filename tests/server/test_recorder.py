"""fp-serve --record's episode recorder through its engine-facing API: what is read back is what was sent
and served, bit for bit; the size bound drops the oldest episodes; close() flushes; errors stay inside."""

import logging

import numpy as np
import pytest
import zarr

from flowpolicy.policy.dataset import read_dataset
from flowpolicy.server.recorder import EpisodeRecorder, RecorderError

pytestmark = pytest.mark.unit

N, DS, DA, K = 16, 9, 4, 3
META = {"n_points": N, "camera": "corner"}


def frames(rng, n):
    return [(rng.standard_normal((N, 3)).astype(np.float32), rng.standard_normal(DS).astype(np.float32))
            for _ in range(n)]


def feed(rec, key, obs, acted, chunks, *, model="door-open", version="v1", seeds=None):
    """Send frames; `acted` frame indices are Act requests, served chunks[i] when it is not None."""
    for f, (points, agent_pos) in enumerate(obs):
        a = f in acted
        rec.frame(key, model=model, version=version, obs_meta=META, task="door-open", points=points,
                  agent_pos=agent_pos, acted=a, noise_seed=(seeds or {}).get(f))
        if a and chunks.get(f) is not None:
            rec.actions(key, chunks[f], server_ms=2.5 + f, queue_wait_ms=0.5, compute_ms=1.25, batch_size=f + 1)


def chunk(rng):
    return rng.standard_normal((K, DA)).astype(np.float32)


def episodes(root):
    return sorted(p for p in root.iterdir() if p.name.endswith(".zarr"))


def test_an_episode_reads_back_bit_identical_with_each_frame_labelled_by_the_action_it_executed(tmp_path):
    rng = np.random.default_rng(0)
    obs = frames(rng, 8)
    chunks = {0: chunk(rng), 3: chunk(rng), 6: chunk(rng)}
    rec = EpisodeRecorder(tmp_path / "rec", max_bytes=1 << 30)
    feed(rec, ("s1", "door-open"), obs, {0, 3, 6}, chunks, seeds={0: 7, 6: 2**64 - 5})
    rec.end(("s1", "door-open"), True)
    assert rec.close() and rec.written == 1 and rec.errors == 0
    [path] = episodes(tmp_path / "rec")
    assert path.name.endswith("-000001-door-open.zarr")
    d = read_dataset(path)
    assert np.array_equal(d.data["point_cloud"], np.stack([p for p, _ in obs]))
    assert np.array_equal(d.data["state"], np.stack([s for _, s in obs]))
    expected = np.concatenate([chunks[0], chunks[3], chunks[6][:2]])   # the last chunk ran 2 of its 3 steps
    assert np.array_equal(d.data["action"], expected) and list(d.episode_ends) == [8]
    assert d.attrs["task"] == "door-open" and d.attrs["observation"] == META
    assert (d.attrs["model"], d.attrs["version"], d.attrs["success"], d.attrs["source"]) == \
        ("door-open", "v1", True, "fp-serve --record")
    r = zarr.open_group(str(path), mode="r")["record"]
    assert r["acted"][:].tolist() == [True, False, False, True, False, False, True, False]
    assert r["act_frame"][:].tolist() == [0, 3, 6] and r["frame_row"][:].tolist() == list(range(8))
    assert np.array_equal(r["chunk"][:], np.stack([chunks[0], chunks[3], chunks[6]]))
    assert r["noise_seed"][:].tolist() == [7, -1, -5]                   # -1: none; >= 2**63 as seed - 2**64
    assert r["server_ms"][:].tolist() == [2.5, 5.5, 8.5] and r["batch_size"][:].tolist() == [1, 4, 7]
    assert r["served"][:].all() and r["unlabelled_point_cloud"].shape == (0, N, 3)


def test_frames_without_a_known_action_stay_out_of_the_training_arrays_and_split_the_runs(tmp_path):
    rng = np.random.default_rng(1)
    obs = frames(rng, 8)
    # frame 0: an Act that got no chunk (e.g. its deadline passed); frames 5, 6 lie beyond frame 2's chunk
    chunks = {0: None, 2: chunk(rng), 7: chunk(rng)}
    rec = EpisodeRecorder(tmp_path, max_bytes=1 << 30)
    feed(rec, "k", obs, {0, 2, 7}, chunks)
    rec.end("k", None)
    rec.close()
    [path] = episodes(tmp_path)
    d = read_dataset(path)
    assert list(d.episode_ends) == [3, 4] and d.attrs["success"] is None
    assert np.array_equal(d.data["point_cloud"], np.stack([obs[f][0] for f in (2, 3, 4, 7)]))
    assert np.array_equal(d.data["action"], np.concatenate([chunks[2], chunks[7][:1]]))
    r = zarr.open_group(str(path), mode="r")["record"]
    assert r["frame_row"][:].tolist() == [-1, -1, 0, 1, 2, -1, -1, 3]
    assert np.array_equal(r["unlabelled_state"][:], np.stack([obs[f][1] for f in (0, 1, 5, 6)]))
    assert r["served"][:].tolist() == [False, True, True] and np.isnan(r["chunk"][0]).all()


def test_an_episode_without_a_served_action_is_dropped_and_keys_are_separate_episodes(tmp_path):
    rng = np.random.default_rng(2)
    rec = EpisodeRecorder(tmp_path, max_bytes=1 << 30)
    feed(rec, "observed-only", frames(rng, 3), set(), {})
    feed(rec, "a", frames(rng, 2), {0}, {0: chunk(rng)})
    feed(rec, "b", frames(rng, 4), {0}, {0: chunk(rng)}, model="other")
    rec.end("observed-only", False)
    rec.end("b", False)
    rec.end("a", True)
    rec.close()
    names = [p.name for p in episodes(tmp_path)]
    assert len(names) == 2 and names[0].endswith("-other.zarr") and names[1].endswith("-door-open.zarr")
    assert [read_dataset(tmp_path / n).n_frames for n in names] == [3, 2]


def test_close_writes_the_open_episodes_and_waits_for_the_writer(tmp_path):
    rng = np.random.default_rng(3)
    rec = EpisodeRecorder(tmp_path, max_bytes=1 << 30)
    for i in range(5):
        feed(rec, i, frames(rng, 6), {0, 3}, {0: chunk(rng), 3: chunk(rng)})
        if i < 3:
            rec.end(i, True)
    assert rec.close(timeout=30)
    assert len(episodes(tmp_path)) == 5 and rec.stats()["written"] == 5
    assert [read_dataset(p).attrs["success"] for p in episodes(tmp_path)] == [True] * 3 + [None] * 2
    feed(rec, 9, frames(rng, 2), {0}, {0: chunk(rng)})      # after close: ignored, nothing raised
    rec.end(9, True)
    assert len(episodes(tmp_path)) == 5


def test_the_size_bound_deletes_the_oldest_episodes_first(tmp_path):
    rng = np.random.default_rng(4)
    one = EpisodeRecorder(tmp_path / "one", max_bytes=1 << 30)
    feed(one, 0, frames(rng, 6), {0, 3}, {0: chunk(rng), 3: chunk(rng)})
    one.close()
    size = one.stats()["bytes"]
    root = tmp_path / "bounded"
    rec = EpisodeRecorder(root, max_bytes=int(size * 3.5))
    marks = []
    for i in range(6):
        obs = frames(rng, 6)
        marks.append(obs[0][1])
        feed(rec, i, obs, {0, 3}, {0: chunk(rng), 3: chunk(rng)})
        rec.end(i, None)
    rec.close()
    kept = episodes(root)
    assert len(kept) == 3 and rec.deleted == 3 and rec.stats()["bytes"] <= size * 3.5
    assert [read_dataset(p).data["state"][0].tolist() for p in kept] == [m.tolist() for m in marks[3:]]
    # A new recorder counts the episodes already there: its first one pushes out the oldest.
    again = EpisodeRecorder(root, max_bytes=int(size * 3.5))
    feed(again, 0, frames(rng, 6), {0, 3}, {0: chunk(rng), 3: chunk(rng)})
    again.end(0, None)
    again.close()
    assert [p.name for p in episodes(root)][:2] == [p.name for p in kept[1:]] and len(episodes(root)) == 3


def test_a_bad_root_is_one_clear_error_at_construction(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(RecorderError, match=r"recording directory .*file: exists and is not a directory"):
        EpisodeRecorder(tmp_path / "file", max_bytes=1 << 20)
    with pytest.raises(RecorderError, match=r"recording directory .*file/sub: Not a directory"):
        EpisodeRecorder(tmp_path / "file" / "sub", max_bytes=1 << 20)
    for bad in (0, -1.0, float("nan"), None):
        with pytest.raises(RecorderError, match="positive number of bytes"):
            EpisodeRecorder(tmp_path / "ok", max_bytes=bad)
    half = EpisodeRecorder(tmp_path / "ok", max_bytes=0.5 * 2**30)   # --record-max-gb 0.5
    assert half.max_bytes == 2**29 and half.close()
    assert issubclass(RecorderError, ValueError)   # a user error: fp-serve prints its one line, exit status 2


def test_a_write_error_is_logged_once_counted_and_never_raised(tmp_path, caplog):
    rng = np.random.default_rng(5)
    rec = EpisodeRecorder(tmp_path, max_bytes=1 << 30)
    with caplog.at_level(logging.ERROR, logger="flowpolicy.server.recorder"):
        for i in range(2):   # frames of different point counts cannot be stacked into one episode
            rec.frame(i, model="m", version="v", obs_meta={}, task="t", points=np.zeros((N, 3), np.float32),
                      agent_pos=np.zeros(DS, np.float32), acted=True, noise_seed=None)
            rec.actions(i, chunk(rng), server_ms=1, queue_wait_ms=0, compute_ms=1, batch_size=1)
            rec.frame(i, model="m", version="v", obs_meta={}, task="t", points=np.zeros((N + 1, 3), np.float32),
                      agent_pos=np.zeros(DS, np.float32), acted=False, noise_seed=None)
            rec.end(i, True)
        feed(rec, "good", frames(rng, 3), {0}, {0: chunk(rng)})
        rec.end("good", True)
        rec.close()
    assert rec.errors == 2 and rec.written == 1
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "\n" not in errors[0].getMessage()
    assert [p.name.startswith(".") for p in tmp_path.iterdir()] == [False]   # no half-written episode left


def test_the_recorder_copies_what_it_is_given(tmp_path):
    rec = EpisodeRecorder(tmp_path, max_bytes=1 << 30)
    points, agent_pos, actions = np.ones((N, 3), np.float32), np.ones(DS, np.float32), np.ones((K, DA), np.float32)
    rec.frame("k", model="m", version="v", obs_meta={}, task="t", points=points, agent_pos=agent_pos, acted=True,
              noise_seed=1)
    rec.actions("k", actions, server_ms=1, queue_wait_ms=0, compute_ms=1, batch_size=1)
    points[:] = agent_pos[:] = actions[:] = 5    # the engine reuses its buffers
    rec.end("k", True)
    rec.close()
    d = read_dataset(episodes(tmp_path)[0])
    assert (d.data["point_cloud"] == 1).all() and (d.data["state"] == 1).all() and (d.data["action"] == 1).all()
