"""Episode store for demonstrations: ``data/<key>`` (time on axis 0) + ``meta/episode_ends``.

In memory (numpy, for training) or on disk (zarr 3 directory store, for recording). Appending is
crash-safe: an episode's arrays are written first and its end is published last, so a writer
killed at any moment leaves every earlier episode intact; anything past the last published end is
ignored on open and overwritten by the next append. Reads the zarr-v2 stores that
real-stanford/diffusion_policy writes (directory or ``.zarr.zip``), read-only.
This module never decides what keys mean; it only stores arrays of equal length per episode.
"""
from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np
import zarr
from zarr.codecs import BloscCodec

EPISODE_ENDS = "episode_ends"
META_ATTR = "episode_meta"  # list of per-episode JSON dicts, in attributes of the meta group
_UNPUBLISHED = -1  # fill value of episode_ends: a slot whose end was never written
_LOWDIM_CHUNK_STEPS = 4096


class ReplayBufferError(ValueError):
    """A store that cannot be read or written as asked; the message names path, key and fix."""


def default_chunks(key: str, shape: tuple[int, ...]) -> tuple[int, ...]:
    """Images (ndim >= 3 per step) one frame per chunk; low-dim data in large chunks."""
    if len(shape) >= 3:
        return (1,) + tuple(shape)
    return (_LOWDIM_CHUNK_STEPS,) + tuple(shape)


def default_compressor(key: str, shape: tuple[int, ...]) -> BloscCodec:
    """A fast codec: lz4 (images, byte shuffle) or zstd (low-dim, bit shuffle)."""
    if len(shape) >= 3:
        return BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")
    return BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")


class _GrowableArray:
    """numpy array with amortized O(1) append along axis 0 (capacity doubling)."""

    def __init__(self, buf: np.ndarray, n: int | None = None):
        self._buf = buf
        self.n = len(buf) if n is None else n

    def view(self) -> np.ndarray:
        return self._buf[: self.n]

    def append(self, x: np.ndarray) -> None:
        need = self.n + len(x)
        if need > len(self._buf):
            cap = max(need, 2 * len(self._buf), 16)
            new = np.empty((cap,) + self._buf.shape[1:], dtype=self._buf.dtype)
            new[: self.n] = self._buf[: self.n]
            self._buf = new
        self._buf[self.n:need] = x
        self.n = need

    def truncate(self, n: int) -> None:
        self.n = n


def _describe(path) -> str:
    return str(path) if path is not None else "<in-memory buffer>"


class ReplayBuffer:
    """Episodes of equal-length arrays keyed by name.

    Construct with one of the class methods: :meth:`create_empty_numpy`,
    :meth:`create_empty_zarr` (new on-disk store), :meth:`create_from_path` (open on disk, ``mode``
    ``"a"`` to append or ``"r"``), :meth:`copy_from_path` (load chosen keys into memory).
    """

    def __init__(self, *, backend: str, path: Path | None, data: dict, ends: Any,
                 meta: list[dict], n_episodes: int, read_only: bool, root=None,
                 chunks: Mapping | None = None, compressors: Mapping | None = None):
        self._backend = backend  # "numpy" | "zarr"
        self.path = path
        self._data = data  # key -> _GrowableArray (numpy) | zarr.Array
        self._ends = ends  # _GrowableArray (numpy) | zarr.Array
        self._meta = meta
        self._n_episodes = n_episodes
        self.read_only = read_only
        self._root = root
        self._chunks = dict(chunks or {})
        self._compressors = dict(compressors or {})

    # ------------------------------------------------------------------ construction
    @classmethod
    def create_empty_numpy(cls) -> "ReplayBuffer":
        return cls(backend="numpy", path=None, data={},
                   ends=_GrowableArray(np.zeros(0, dtype=np.int64)), meta=[], n_episodes=0,
                   read_only=False)

    @classmethod
    def create_empty_zarr(cls, path, chunks: Mapping | None = None,
                          compressors: Mapping | None = None, overwrite: bool = False
                          ) -> "ReplayBuffer":
        """New zarr-3 directory store at ``path``. ``chunks``/``compressors``: per-key overrides
        (chunk shape including the time axis; a ``zarr.codecs`` codec or None for raw)."""
        path = Path(path)
        if path.exists():
            if not overwrite:
                raise ReplayBufferError(f"{path}: already exists; open it with "
                                        "ReplayBuffer.create_from_path(path, mode='a') to append, "
                                        "or pass overwrite=True")
            shutil.rmtree(path)
        root = zarr.open_group(str(path), mode="w", zarr_format=3)
        root.create_group("data")
        meta = root.create_group("meta")
        ends = meta.create_array(EPISODE_ENDS, shape=(0,), chunks=(65536,), dtype="int64",
                                 fill_value=_UNPUBLISHED, compressors=None)
        meta.attrs[META_ATTR] = []
        return cls(backend="zarr", path=path, data={}, ends=ends, meta=[], n_episodes=0,
                   read_only=False, root=root, chunks=chunks, compressors=compressors)

    @classmethod
    def create_from_path(cls, path, mode: str = "a", chunks: Mapping | None = None,
                         compressors: Mapping | None = None) -> "ReplayBuffer":
        """Open an existing store on disk. ``mode="a"`` appends (zarr-3 stores only; a new path
        is created), ``"r"`` reads (also diffusion_policy's zarr-v2 directory or .zarr.zip)."""
        if mode not in ("a", "r"):
            raise ReplayBufferError(f"{path}: mode must be 'a' or 'r', got {mode!r}")
        path = Path(path)
        if not path.exists():
            if mode == "a":
                return cls.create_empty_zarr(path, chunks=chunks, compressors=compressors)
            raise ReplayBufferError(f"{path}: no such store; check the path (generate demos with "
                                    "python -m diffusion_policy.scripts.generate_sim_demos)")
        root = _open_root(path, mode)
        fmt = root.metadata.zarr_format
        if mode == "a" and (fmt != 3 or path.suffix == ".zip"):
            raise ReplayBufferError(f"{path}: zarr v{fmt}{' zip' if path.suffix == '.zip' else ''}"
                                    " stores are read-only here; open with mode='r', or copy with "
                                    "ReplayBuffer.copy_from_path(path).save_to_path(new_path)")
        data_group, meta_group = _require_groups(root, path)
        ends_arr = meta_group[EPISODE_ENDS]
        ends = np.asarray(ends_arr[:])
        n_published = _validate_ends(ends, path)
        data = {k: data_group[k] for k in sorted(data_group.array_keys())}
        end = int(ends[n_published - 1]) if n_published else 0
        _validate_data(data, end, path)
        meta = list(meta_group.attrs.get(META_ATTR, []))[:n_published]
        meta += [{}] * (n_published - len(meta))
        rb = cls(backend="zarr", path=path, data=data, ends=ends_arr, meta=meta,
                 n_episodes=n_published, read_only=(mode == "r"), root=root,
                 chunks=chunks, compressors=compressors)
        if mode == "a" and n_published < len(ends):
            ends_arr.resize((n_published,))  # drop a slot whose end was never published
        return rb

    @classmethod
    def copy_from_path(cls, path, keys: Iterable[str] | None = None) -> "ReplayBuffer":
        """Load the published episodes of a disk store into memory (only ``keys`` if given)."""
        src = cls.create_from_path(path, mode="r")
        wanted = list(src.keys()) if keys is None else list(keys)
        missing = [k for k in wanted if k not in src._data]
        if missing:
            raise ReplayBufferError(f"{path}: no key(s) {missing} under data/ (has "
                                    f"{sorted(src._data)}); fix the key names in shape_meta")
        n = src.n_steps
        data = {k: _GrowableArray(np.asarray(src._data[k][:n])) for k in wanted}
        ends = _GrowableArray(np.asarray(src.episode_ends, dtype=np.int64).copy())
        return cls(backend="numpy", path=None, data=data, ends=ends, meta=list(src._meta),
                   n_episodes=src.n_episodes, read_only=False)

    def save_to_path(self, path, chunks: Mapping | None = None,
                     compressors: Mapping | None = None, overwrite: bool = False) -> "ReplayBuffer":
        """Write all episodes to a new zarr-3 store; built under a temp name, then renamed."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise ReplayBufferError(f"{path}: already exists; pass overwrite=True or pick a new path")
        tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.partial")
        out = ReplayBuffer.create_empty_zarr(tmp, chunks=chunks or self._chunks,
                                             compressors=compressors or self._compressors)
        root = out._root
        n = self.n_steps
        for k in self.keys():
            arr = np.asarray(self._data_view(k)[:n])
            out._create_array(k, arr.shape[1:], arr.dtype, len(arr))
            root["data"][k][:] = arr
        root["meta"].attrs[META_ATTR] = self._meta
        out._ends.resize((self.n_episodes,))
        out._ends[:] = self.episode_ends
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
        return ReplayBuffer.create_from_path(path, mode="a")

    # ------------------------------------------------------------------ properties
    @property
    def backend(self) -> str:
        return self._backend

    @property
    def n_episodes(self) -> int:
        return self._n_episodes

    @property
    def episode_ends(self) -> np.ndarray:
        if self._backend == "numpy":
            return self._ends.view()
        return np.asarray(self._ends[: self._n_episodes], dtype=np.int64)

    @property
    def n_steps(self) -> int:
        ends = self.episode_ends
        return int(ends[-1]) if len(ends) else 0

    @property
    def episode_lengths(self) -> np.ndarray:
        return np.diff(self.episode_ends, prepend=0)

    def keys(self) -> list[str]:
        return list(self._data.keys())

    def __contains__(self, key: str) -> bool:
        return key in self._data

    def __len__(self) -> int:
        return self.n_steps

    def _data_view(self, key: str):
        a = self._data[key]
        return a.view() if isinstance(a, _GrowableArray) else a

    def __getitem__(self, key: str):
        """The array of ``key`` (numpy view in memory, zarr array on disk), time on axis 0.
        On disk it may be longer than :attr:`n_steps` after a crash; index within n_steps."""
        if key not in self._data:
            raise KeyError(f"{_describe(self.path)}: no key {key!r} under data/ "
                           f"(has {self.keys()})")
        return self._data_view(key)

    @property
    def data(self) -> dict:
        return {k: self._data_view(k) for k in self._data}

    # ------------------------------------------------------------------ episodes
    def get_episode_slice(self, i: int) -> slice:
        i = self._check_index(i)
        ends = self.episode_ends
        start = int(ends[i - 1]) if i > 0 else 0
        return slice(start, int(ends[i]))

    def get_episode(self, i: int, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        sl = self.get_episode_slice(i)
        keys = self.keys() if keys is None else keys
        return {k: np.asarray(self[k][sl]) for k in keys}

    def episode_meta(self, i: int) -> dict:
        return dict(self._meta[self._check_index(i)])

    @property
    def episodes_meta(self) -> list[dict]:
        return [dict(m) for m in self._meta]

    def _check_index(self, i: int) -> int:
        n = self.n_episodes
        if not -n <= i < n:
            raise IndexError(f"{_describe(self.path)}: episode {i} out of range ({n} episodes)")
        return i % n

    def add_episode(self, data: Mapping[str, np.ndarray], meta: Mapping | None = None) -> int:
        """Append one episode; returns its index. Visible only once every array is written."""
        if self.read_only:
            raise ReplayBufferError(f"{_describe(self.path)}: opened read-only; open with "
                                    "mode='a' to append")
        data = {k: np.asarray(v) for k, v in data.items()}
        if not data:
            raise ReplayBufferError(f"{_describe(self.path)}: add_episode got no arrays")
        lengths = {k: len(v) if v.ndim else -1 for k, v in data.items()}
        n = next(iter(lengths.values()))
        if n <= 0 or any(L != n for L in lengths.values()):
            raise ReplayBufferError(f"{_describe(self.path)}: episode arrays must share a positive "
                                    f"length on axis 0, got {lengths}; fix the recorder")
        meta = dict(meta or {})
        meta.setdefault("added_at", time.time())
        try:
            json.dumps(meta)
        except TypeError as e:
            raise ReplayBufferError(f"{_describe(self.path)}: episode meta is not JSON ({e}); "
                                    "use plain str/int/float/bool/list/dict values") from None
        if self.n_episodes == 0 and self._data and self._backend == "zarr":
            # arrays left by a first append that never published bind nothing: keep those this
            # episode can extend, recreate the rest (a kill may land between two array creations)
            self._drop_unpublished_arrays({
                k for k, v in data.items() if k in self._data
                and self._data_view(k).shape[1:] == v.shape[1:]
                and np.dtype(self._data_view(k).dtype) == v.dtype})
        elif self.n_episodes > 0 or self._data:
            expected = set(self._data)
            if set(data) != expected:
                raise ReplayBufferError(
                    f"{_describe(self.path)}: episode keys {sorted(data)} differ from the store's "
                    f"{sorted(expected)}; record the same keys for every episode")
        for k, v in data.items():
            if k in self._data:
                have = self._data_view(k)
                if have.shape[1:] != v.shape[1:] or np.dtype(have.dtype) != v.dtype:
                    raise ReplayBufferError(
                        f"{_describe(self.path)}: key {k!r} has per-step shape {v.shape[1:]} "
                        f"{v.dtype}, the store has {have.shape[1:]} {have.dtype}; convert before "
                        "add_episode")
        start = self.n_steps
        end = start + n
        if self._backend == "numpy":
            for k, v in data.items():
                if k not in self._data:
                    self._data[k] = _GrowableArray(np.empty((0,) + v.shape[1:], v.dtype))
                self._data[k].append(v)
            self._meta.append(meta)
            self._ends.append(np.array([end], dtype=np.int64))
        else:
            # 1) data arrays (may extend past the published end; ignored until published)
            for k, v in data.items():
                if k not in self._data:
                    self._create_array(k, v.shape[1:], v.dtype, 0)
                arr = self._data[k]
                arr.resize((end,) + v.shape[1:])
                arr[start:end] = v
            # 2) metadata for the episode-to-be, 3) publish its end (last write)
            self._meta.append(meta)
            self._root["meta"].attrs[META_ATTR] = self._meta
            self._ends.resize((self.n_episodes + 1,))
            self._ends[self.n_episodes] = end
        self._n_episodes += 1
        return self._n_episodes - 1

    def _create_array(self, key, step_shape, dtype, length):
        step_shape = tuple(step_shape)
        chunks = tuple(self._chunks.get(key) or default_chunks(key, step_shape))
        if len(chunks) != len(step_shape) + 1:
            raise ReplayBufferError(f"{_describe(self.path)}: chunks for {key!r} must have "
                                    f"{len(step_shape) + 1} dims (time first), got {chunks}")
        comp = self._compressors.get(key, default_compressor(key, step_shape))
        arr = self._root["data"].create_array(
            key, shape=(length,) + step_shape, chunks=chunks, dtype=dtype,
            compressors=comp, fill_value=0, overwrite=True)
        self._data[key] = arr
        return arr

    def _drop_unpublished_arrays(self, keep: set[str]):
        for k in list(self._data):
            if k not in keep:
                del self._root["data"][k]
                del self._data[k]

    def pop_episode(self) -> dict[str, np.ndarray]:
        """Remove and return the last episode (its data steps are freed)."""
        if self.n_episodes == 0:
            raise IndexError(f"{_describe(self.path)}: pop_episode on an empty buffer")
        ep = self.get_episode(-1)
        self._truncate_episodes(self.n_episodes - 1)
        return ep

    def drop_episode(self, i: int) -> None:
        """Remove episode ``i``; later episodes shift down (rewrites their data)."""
        i = self._check_index(i)
        if i == self.n_episodes - 1:
            self._truncate_episodes(i)
            return
        later = [(self.get_episode(j), self._meta[j]) for j in range(i + 1, self.n_episodes)]
        self._truncate_episodes(i)
        for ep, m in later:
            self.add_episode(ep, m)

    def _truncate_episodes(self, n_keep: int) -> None:
        if self.read_only:
            raise ReplayBufferError(f"{_describe(self.path)}: opened read-only; open with "
                                    "mode='a' to drop episodes")
        ends = self.episode_ends
        n_steps = int(ends[n_keep - 1]) if n_keep else 0
        if self._backend == "numpy":
            self._ends.truncate(n_keep)
            for a in self._data.values():
                a.truncate(n_steps)
            del self._meta[n_keep:]
        else:
            # Unpublish first (slots beyond the shape hold the fill value), then free data.
            self._ends[n_keep:self.n_episodes] = _UNPUBLISHED
            self._ends.resize((n_keep,))
            del self._meta[n_keep:]
            self._root["meta"].attrs[META_ATTR] = self._meta
            for a in self._data.values():
                a.resize((n_steps,) + a.shape[1:])
        self._n_episodes = n_keep

    def __repr__(self) -> str:
        return (f"ReplayBuffer({self._backend}, {_describe(self.path)}, episodes={self.n_episodes}, "
                f"steps={self.n_steps}, keys={self.keys()})")


# ---------------------------------------------------------------------- validation helpers
def register_image_codecs() -> None:
    """Make diffusion_policy's image codecs (``imagecodecs_jpeg2k`` etc.) known to numcodecs, so
    its real-robot stores read. Idempotent."""
    global _CODECS_REGISTERED
    if _CODECS_REGISTERED:
        return
    try:
        from imagecodecs.numcodecs import register_codecs
    except ImportError:  # optional: only stores that use those codecs need it
        return
    register_codecs(verbose=False)
    _CODECS_REGISTERED = True


_CODECS_REGISTERED = False


def _open_root(path: Path, mode: str):
    register_image_codecs()
    try:
        if path.suffix == ".zip":
            store = zarr.storage.ZipStore(str(path), mode="r")
            return zarr.open_group(store, mode="r")
        if mode == "a":
            return zarr.open_group(str(path), mode="r+")
        return zarr.open_group(str(path), mode="r")
    except Exception as e:  # zarr raises several types for "not a store"
        raise ReplayBufferError(f"{path}: not a zarr store ({type(e).__name__}); expected a "
                                "directory or .zarr.zip with data/ and meta/episode_ends") from None


def _require_groups(root, path: Path):
    try:
        data_group = root["data"]
    except KeyError:
        raise ReplayBufferError(f"{path}: no 'data' group; a replay buffer stores arrays under "
                                "data/<key> and meta/episode_ends") from None
    try:
        meta_group = root["meta"]
        meta_group[EPISODE_ENDS]
    except KeyError:
        raise ReplayBufferError(f"{path}: no 'meta/episode_ends'; a replay buffer needs the "
                                "cumulative episode ends (int64) in meta/episode_ends") from None
    return data_group, meta_group


def _validate_ends(ends: np.ndarray, path: Path) -> int:
    """Number of published episodes; raises on corrupt ends."""
    if not np.issubdtype(ends.dtype, np.integer):
        raise ReplayBufferError(f"{path}: meta/episode_ends has dtype {ends.dtype}, expected "
                                "int64 cumulative step counts; rewrite it as integers")
    n = len(ends)
    if n and ends[-1] == _UNPUBLISHED:
        n -= 1  # a crash between reserving the slot and writing the end
    body = ends[:n]
    if n and (body[0] <= 0 or np.any(np.diff(body) <= 0)):
        bad = int(np.argmax(np.diff(np.concatenate([[0], body])) <= 0))
        raise ReplayBufferError(f"{path}: meta/episode_ends must be strictly increasing and "
                                f"positive; entry {bad} is {int(body[bad])} after "
                                f"{int(body[bad - 1]) if bad else 0}; repair or drop that episode")
    return n


def _validate_data(data: Mapping, end: int, path: Path) -> None:
    for k, a in data.items():
        if a.shape[0] < end:
            raise ReplayBufferError(f"{path}: data/{k} has {a.shape[0]} steps but "
                                    f"meta/episode_ends says {end}; arrays must all cover "
                                    "every published episode (re-record or drop the last episode)")
