import numpy as np
import pytest
import zarr

from flowpolicy.policy.config import PolicySpec
from flowpolicy.policy.dataset import DatasetError, DatasetWriter, read_dataset
from flowpolicy.policy.windows import window_indices

pytestmark = pytest.mark.unit


def _episode(rng, length, n=16):
    return rng.random((length, n, 6)).astype(np.float32), rng.random((length, 9)), rng.random((length, 4))


@pytest.mark.parametrize("fmt", [2, 3])
def test_round_trip_in_both_zarr_formats(tmp_path, fmt):
    rng = np.random.default_rng(0)
    eps = [_episode(rng, n) for n in (5, 130, 7)]  # 130 > one 100-frame chunk
    w = DatasetWriter(tmp_path / "d.zarr", {"task": "door-open", "observation": {"n_points": 16}}, zarr_format=fmt)
    for pc, st, ac in eps:
        w.add_episode(pc, st, ac, depth=np.zeros((len(ac), 8, 8)))
    w.close()
    assert zarr.open_group(str(tmp_path / "d.zarr"), mode="r").metadata.zarr_format == fmt
    r = read_dataset(tmp_path / "d.zarr", load_optional=True)
    assert list(r.episode_ends) == [5, 135, 142]
    assert r.attrs["task"] == "door-open" and r.attrs["observation"] == {"n_points": 16}
    assert np.allclose(r.data["point_cloud"], np.concatenate([e[0] for e in eps]))
    assert np.allclose(r.data["action"], np.concatenate([e[2] for e in eps]))
    assert r.data["depth"].shape == (142, 8, 8)
    assert r.data["state"].dtype == np.float32


def test_interrupted_writer_keeps_finished_episodes(tmp_path):
    rng = np.random.default_rng(1)
    w = DatasetWriter(tmp_path / "d.zarr", {})
    w.add_episode(*_episode(rng, 10))
    w.add_episode(*_episode(rng, 12))
    # An interruption mid-episode: the data arrays grew, episode_ends did not.
    w.data["action"].resize((30, 4))
    w.close()
    r = read_dataset(tmp_path / "d.zarr")
    assert list(r.episode_ends) == [10, 22] and r.data["action"].shape == (22, 4)
    # An unclosed writer is readable too (episode_ends is authoritative).
    w2 = DatasetWriter(tmp_path / "e.zarr", {})
    w2.add_episode(*_episode(rng, 4))
    assert read_dataset(tmp_path / "e.zarr").n_frames == 4


def test_bad_datasets_give_one_clear_line(tmp_path):
    with pytest.raises(DatasetError, match="no such dataset"):
        read_dataset(tmp_path / "none.zarr")
    (tmp_path / "plain").mkdir()
    with pytest.raises(DatasetError):
        read_dataset(tmp_path / "plain")
    g = zarr.open_group(str(tmp_path / "partial.zarr"), mode="w", zarr_format=2)
    g.create_array("meta/episode_ends", shape=(1,), dtype="int64")[:] = [3]
    g.create_array("data/state", shape=(3, 9), dtype="float32")
    with pytest.raises(DatasetError, match="missing data/point_cloud"):
        read_dataset(tmp_path / "partial.zarr")
    rng = np.random.default_rng(2)
    w = DatasetWriter(tmp_path / "nan.zarr", {})
    pc, st, ac = _episode(rng, 5)
    ac[2, 1] = np.nan
    w.add_episode(pc, st, ac)
    with pytest.raises(DatasetError, match="NaN"):
        read_dataset(tmp_path / "nan.zarr")
    with pytest.raises(DatasetError, match="share a non-zero length"):
        w.add_episode(pc, st[:3], ac)


def test_windows_and_edge_padding():
    spec = PolicySpec(n_points=4, state_dim=2, action_dim=2)  # horizon 4, pad_before 1, pad_after 3
    idx = window_indices(np.array([5, 12]), spec)
    assert len(idx) == (5 + 1) + (7 + 1)  # L + 1 windows per episode
    assert idx[0].tolist() == [0, 0, 1, 2]  # first frame repeated before the start
    assert idx[5].tolist() == [4, 4, 4, 4]  # last frame repeated after the end
    assert idx[6].tolist() == [5, 5, 6, 7]  # never crosses into the previous episode
    assert idx.max() == 11 and idx[6:].min() == 5
    assert window_indices(np.array([5, 12]), spec, episodes=[1]).tolist() == idx[6:].tolist()


def _write(path, rng, lengths, attrs, n=16):
    w = DatasetWriter(path, attrs)
    eps = [_episode(rng, length, n) for length in lengths]
    for pc, st, ac in eps:
        w.add_episode(pc, st, ac)
    w.close()
    return eps


def test_a_directory_of_datasets_is_concatenated_in_name_order(tmp_path):
    rng = np.random.default_rng(3)
    meta = {"task": "door-open", "observation": {"n_points": 16}, "source": "fp-serve --record"}
    b = _write(tmp_path / "b.zarr", rng, [4], {**meta, "success": False, "version": "v2"})
    a = _write(tmp_path / "a.zarr", rng, [3, 5], {**meta, "success": True, "version": "v1"})
    (tmp_path / ".c.zarr.tmp").mkdir()          # an episode still being written
    (tmp_path / "notes.txt").write_text("not a dataset")
    r = read_dataset(tmp_path)
    assert list(r.episode_ends) == [3, 8, 12]
    assert np.array_equal(r.data["action"], np.concatenate([e[2] for e in a + b]).astype(np.float32))
    assert r.attrs == meta                       # what every part agrees on: success and version differ
    ok = read_dataset(tmp_path, only_successful=True)
    assert list(ok.episode_ends) == [3, 8] and ok.attrs["success"] is True


def test_a_directory_whose_datasets_disagree_is_one_clear_line(tmp_path):
    rng = np.random.default_rng(4)
    _write(tmp_path / "shapes" / "a.zarr", rng, [3], {"task": "t"})
    _write(tmp_path / "shapes" / "b.zarr", rng, [3], {"task": "t"}, n=8)
    with pytest.raises(DatasetError, match=r"b.zarr has data/point_cloud frames of shape \(8, 6\), a.zarr \(16, 6\)"):
        read_dataset(tmp_path / "shapes")
    _write(tmp_path / "tasks" / "a.zarr", rng, [3], {"task": "door-open", "observation": {"n_points": 16}})
    _write(tmp_path / "tasks" / "b.zarr", rng, [3], {"task": "drawer-open", "observation": {"n_points": 16}})
    with pytest.raises(DatasetError, match="b.zarr has attrs task 'drawer-open', a.zarr 'door-open'"):
        read_dataset(tmp_path / "tasks")
    _write(tmp_path / "obs" / "a.zarr", rng, [3], {"task": "t", "observation": {"n_points": 16}})
    _write(tmp_path / "obs" / "b.zarr", rng, [3], {"task": "t"})
    with pytest.raises(DatasetError, match="b.zarr has attrs observation none"):
        read_dataset(tmp_path / "obs")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="neither a zarr dataset nor a directory of"):
        read_dataset(tmp_path / "empty")
    with pytest.raises(DatasetError, match="none of its 2 datasets has attrs success true"):
        read_dataset(tmp_path / "tasks", only_successful=True)
    with pytest.raises(DatasetError, match="do not say success true"):
        read_dataset(tmp_path / "tasks" / "a.zarr", only_successful=True)
