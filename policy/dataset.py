"""DP3 zarr dataset layout: read (zarr format 2 or 3) and write (format 2 by default, which DP3 reads).

    data/point_cloud (T, N, C) float32   xyz (+ rgb) per frame
    data/state       (T, Ds)   float32   agent_pos
    data/action      (T, Da)   float32   executed action
    data/depth       (T, H, W) float32   optional, metres
    data/img         (T, H, W, 3) uint8  optional
    data/full_state  (T, S)    float32   optional (Metaworld raw 39-D observation)
    meta/episode_ends (E,)     int64     cumulative exclusive episode ends
Root attributes carry the recording metadata (task, camera, crop, point count, seed, versions).
Other groups (fp-serve --record keeps its per-request record under record/) are not read here.

A dataset is one such zarr, or a directory of them (fp-serve --record writes one per episode):
read_dataset concatenates the directory's `*.zarr` in name order, which must share their shapes and
the attributes training uses (task, observation).
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path

import numcodecs
import numpy as np
import zarr

REQUIRED = ("point_cloud", "state", "action")
OPTIONAL = ("depth", "img", "full_state")
CHUNK_FRAMES = 100


class DatasetError(Exception):
    """A dataset that cannot be used; str() is one line naming the path and the problem."""


@dataclass
class ReplayData:
    data: dict[str, np.ndarray]
    episode_ends: np.ndarray
    attrs: dict = field(default_factory=dict)

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def n_frames(self) -> int:
        return int(self.episode_ends[-1]) if len(self.episode_ends) else 0

    def episode_slices(self) -> list[slice]:
        starts = np.concatenate([[0], self.episode_ends[:-1]])
        return [slice(int(s), int(e)) for s, e in zip(starts, self.episode_ends)]

    def content_hash(self) -> str:
        """sha256 over the required arrays and episode ends: identifies the training data in provenance."""
        h = hashlib.sha256()
        for key in REQUIRED:
            h.update(np.ascontiguousarray(self.data[key]).tobytes())
        h.update(self.episode_ends.astype(np.int64).tobytes())
        return h.hexdigest()


class DatasetWriter:
    """Appends whole episodes; each one is on disk (and counted in episode_ends) when add_episode returns."""

    def __init__(self, path: str | os.PathLike, attrs: dict | None = None, zarr_format: int = 2):
        self.path = Path(path)
        self.root = zarr.open_group(str(self.path), mode="w", zarr_format=zarr_format)
        self.root.attrs.update(attrs or {})
        self.data = self.root.require_group("data")
        self.meta = self.root.require_group("meta")
        self.ends: list[int] = []
        # Blosc zstd level 3 with byte shuffle, as DP3 writes; format 3 spells the same codec differently.
        self._compressor = (numcodecs.Blosc(cname="zstd", clevel=3, shuffle=numcodecs.Blosc.SHUFFLE) if zarr_format == 2
                            else zarr.codecs.BloscCodec(cname="zstd", clevel=3, shuffle="shuffle"))
        self._write_ends()

    def _write_ends(self) -> None:
        arr = np.asarray(self.ends, dtype=np.int64)
        self.meta.create_array("episode_ends", shape=arr.shape, dtype="int64", chunks=(max(len(arr), 1),),
                               compressors=self._compressor, overwrite=True)[:] = arr

    def add_episode(self, point_cloud, state, action, depth=None, img=None, full_state=None) -> None:
        arrays = {"point_cloud": point_cloud, "state": state, "action": action,
                  "depth": depth, "img": img, "full_state": full_state}
        arrays = {k: np.asarray(v) for k, v in arrays.items() if v is not None}
        lengths = {k: len(v) for k, v in arrays.items()}
        if len(set(lengths.values())) != 1 or not lengths["action"]:
            raise DatasetError(f"episode arrays must share a non-zero length, got {lengths}")
        start = self.ends[-1] if self.ends else 0
        n = lengths["action"]
        for key, value in arrays.items():
            value = value.astype(np.uint8 if key == "img" else np.float32)
            if key not in self.data:
                self.data.create_array(key, shape=(0, *value.shape[1:]), dtype=value.dtype,
                                       chunks=(CHUNK_FRAMES, *value.shape[1:]), compressors=self._compressor)
            arr = self.data[key]
            if arr.shape[0] != start:
                raise DatasetError(f"{key}: every episode must carry the same arrays")
            arr.resize((start + n, *arr.shape[1:]))
            arr[start : start + n] = value
        self.ends.append(start + n)
        self._write_ends()

    def add_group(self, name: str, arrays: dict[str, np.ndarray]) -> None:
        """Whole arrays under group `name` (not data/), compressed as the episode arrays are."""
        group = self.root.require_group(name)
        for key, value in arrays.items():
            value = np.asarray(value)
            chunks = (max(min(len(value), CHUNK_FRAMES), 1), *value.shape[1:]) if value.ndim else ()
            group.create_array(key, shape=value.shape, dtype=value.dtype, chunks=chunks,
                               compressors=self._compressor, overwrite=True)[...] = value

    def close(self) -> None:
        """Trims arrays to the last finished episode (a partial write of an interrupted one is dropped)."""
        end = self.ends[-1] if self.ends else 0
        for key in list(self.data.array_keys()):
            arr = self.data[key]
            if arr.shape[0] != end:
                arr.resize((end, *arr.shape[1:]))


def is_zarr_group(path: Path) -> bool:
    return (path / ".zgroup").is_file() or (path / "zarr.json").is_file()


def episode_paths(path: str | os.PathLike) -> list[Path]:
    """The zarrs of a directory of datasets in name order (a recording directory: oldest first).
    Names starting with '.' (episodes still being written) are skipped."""
    return sorted(p for p in Path(path).iterdir()
                  if p.name.endswith(".zarr") and not p.name.startswith(".") and p.is_dir())


def read_dataset(path: str | os.PathLike, load_optional: bool = False, *,
                 only_successful: bool = False) -> ReplayData:
    """Loads the arrays into memory and checks the layout; raises DatasetError with one clear line.

    `path`: one zarr, or a directory of them (concatenated in name order). only_successful: keep
    the zarrs whose attrs say success true (what fp-serve --record stores), DatasetError if none."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: no such dataset")
    if path.is_dir() and not is_zarr_group(path):
        parts = episode_paths(path)
        if not parts:
            raise DatasetError(f"{path}: neither a zarr dataset nor a directory of *.zarr datasets")
        if only_successful:
            parts = [p for p in parts if _attrs(p).get("success") is True]
            if not parts:
                raise DatasetError(f"{path}: none of its {len(episode_paths(path))} datasets has attrs success true")
        return concatenate(path, [(p, _read_one(p, load_optional)) for p in parts])
    data = _read_one(path, load_optional)
    if only_successful and data.attrs.get("success") is not True:
        raise DatasetError(f"{path}: its attrs do not say success true (success={data.attrs.get('success')!r})")
    return data


# Attributes training reads from the data: every part of a directory must agree on them.
SHARED_ATTRS = ("task", "observation")
_MISSING = object()


def _attrs(path: Path) -> dict:
    try:
        return dict(zarr.open_group(str(path), mode="r").attrs)
    except Exception as e:  # zarr raises several types for a non-zarr folder
        raise DatasetError(f"{path}: not a zarr dataset ({type(e).__name__})") from None


def concatenate(path: Path, parts: list[tuple[Path, ReplayData]]) -> ReplayData:
    """One ReplayData of several datasets (in order); DatasetError when shapes or SHARED_ATTRS differ.
    attrs: those every part has with the same value."""
    (first_path, first), rest = parts[0], parts[1:]
    for p, d in rest:
        for key, arr in first.data.items():
            if key in d.data and d.data[key].shape[1:] != arr.shape[1:]:
                raise DatasetError(f"{path}: {p.name} has data/{key} frames of shape {d.data[key].shape[1:]}, "
                                   f"{first_path.name} {arr.shape[1:]} (every dataset must share shapes)")
        for key in SHARED_ATTRS:
            a, b = first.attrs.get(key, _MISSING), d.attrs.get(key, _MISSING)
            if a != b:
                show = lambda v: "none" if v is _MISSING else repr(v)  # noqa: E731
                raise DatasetError(f"{path}: {p.name} has attrs {key} {show(b)}, {first_path.name} {show(a)} "
                                   "(every dataset must agree)")
    keys = [k for k in first.data if all(k in d.data for _, d in rest)]
    data = {k: np.concatenate([d.data[k] for _, d in parts]) for k in keys}
    offsets = np.cumsum([0] + [d.n_frames for _, d in parts[:-1]])
    ends = np.concatenate([d.episode_ends + off for (_, d), off in zip(parts, offsets)]).astype(np.int64)
    attrs = {k: v for k, v in first.attrs.items() if all(d.attrs.get(k, _MISSING) == v for _, d in rest)}
    return ReplayData(data=data, episode_ends=ends, attrs=attrs)


def _read_one(path: Path, load_optional: bool) -> ReplayData:
    try:
        root = zarr.open_group(str(path), mode="r")
    except Exception as e:  # zarr raises several types for a non-zarr folder
        raise DatasetError(f"{path}: not a zarr dataset ({type(e).__name__})") from None
    if "data" not in root or "meta" not in root or "episode_ends" not in root["meta"]:
        raise DatasetError(f"{path}: not a DP3 dataset (needs data/ and meta/episode_ends)")
    missing = [k for k in REQUIRED if k not in root["data"]]
    if missing:
        raise DatasetError(f"{path}: missing data/{missing[0]} (needs {', '.join('data/' + k for k in REQUIRED)})")
    ends = np.asarray(root["meta/episode_ends"][:], dtype=np.int64)
    if len(ends) == 0:
        raise DatasetError(f"{path}: dataset holds no episodes")
    if np.any(np.diff(ends) <= 0) or ends[0] <= 0:
        raise DatasetError(f"{path}: meta/episode_ends must be strictly increasing positive ends, got {ends[:5]}...")
    keys = list(REQUIRED) + ([k for k in OPTIONAL if k in root["data"]] if load_optional else [])
    data = {}
    for key in keys:
        arr = root["data"][key]
        if arr.shape[0] < ends[-1]:
            raise DatasetError(f"{path}: data/{key} has {arr.shape[0]} frames, episode_ends needs {ends[-1]}")
        data[key] = np.asarray(arr[: ends[-1]])
    pc = data["point_cloud"]
    if pc.ndim != 3 or pc.shape[2] < 3:
        raise DatasetError(f"{path}: data/point_cloud must be (T, N, 3 or 6), got {pc.shape}")
    for key in ("state", "action"):
        if data[key].ndim != 2:
            raise DatasetError(f"{path}: data/{key} must be (T, D), got {data[key].shape}")
    for key, arr in data.items():
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise DatasetError(f"{path}: data/{key} contains NaN or infinite values")
    return ReplayData(data=data, episode_ends=ends, attrs=dict(root.attrs))
