"""Lock-free shared-memory rings that connect the real stack's processes (robot, cameras, recorder).

``SharedRing``: one writer process appends fixed-spec numpy records; any number of readers copy
the newest ``k`` records or everything since a count, and learn when they were overrun.
``SharedCommandQueue``: one producer, one consumer, bounded, never blocks either side.
Neither ever takes a lock or blocks: a writer must be able to run a 500 Hz loop whatever readers do.

Publication order is the whole protocol: a writer stores the record's data, then the 64-bit
counter (an aligned 8-byte store is atomic; x86-64, the platform the real stack targets, keeps
stores in program order). A reader loads the counter, copies, reloads the counter and discards
any slot the writer may have reused meanwhile.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from multiprocessing import shared_memory
from typing import Mapping, Sequence

import numpy as np

_HEADER_WORDS = 8  # int64 words: [write_count, read_count, capacity, n_fields, ...reserved]
_W_WRITE, _W_READ, _W_CAP = 0, 1, 2
_ALIGN = 64


class RingOverrun(RuntimeError):
    """The writer overwrote records a reader asked for (the reader fell more than a ring behind)."""

    def __init__(self, msg: str, n_lost: int):
        super().__init__(msg)
        self.n_lost = n_lost


class QueueFull(RuntimeError):
    """The consumer has not drained the command queue; the command was not enqueued."""


@dataclass(frozen=True)
class FieldSpec:
    """One field of a record: ``name``, per-record ``shape`` and numpy ``dtype`` (a string)."""

    name: str
    shape: tuple[int, ...]
    dtype: str

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * np.dtype(self.dtype).itemsize


def make_specs(example: Mapping[str, np.ndarray | float | int]) -> tuple[FieldSpec, ...]:
    """Specs from one example record, e.g. ``{"timestamp": 0.0, "rgb": np.zeros((96,96,3), u8)}``."""
    specs = []
    for name, value in example.items():
        arr = np.asarray(value)
        specs.append(FieldSpec(name, tuple(int(s) for s in arr.shape), arr.dtype.str))
    return tuple(specs)


@dataclass(frozen=True)
class RingHandle:
    """Everything a process needs to attach to a ring or queue (picklable, tiny)."""

    shm_name: str
    specs: tuple[FieldSpec, ...]
    capacity: int


def _layout(specs: Sequence[FieldSpec], capacity: int) -> tuple[dict[str, int], int]:
    offsets, off = {}, _HEADER_WORDS * 8
    for s in specs:
        off = (off + _ALIGN - 1) // _ALIGN * _ALIGN
        offsets[s.name] = off
        off += s.nbytes * capacity
    return offsets, off


class _SharedBlock:
    """A header of int64 counters plus one ``(capacity, *shape)`` array per field."""

    def __init__(self, shm: shared_memory.SharedMemory, specs: Sequence[FieldSpec], capacity: int,
                 owner: bool):
        self._shm = shm
        self.specs = tuple(specs)
        self.capacity = int(capacity)
        self.owner = owner
        self._header = np.ndarray((_HEADER_WORDS,), dtype=np.int64, buffer=shm.buf, offset=0)
        offsets, _ = _layout(self.specs, self.capacity)
        self._arrays = {
            s.name: np.ndarray((self.capacity, *s.shape), dtype=np.dtype(s.dtype), buffer=shm.buf,
                               offset=offsets[s.name])
            for s in self.specs}

    @classmethod
    def _create(cls, specs, capacity: int):
        specs = tuple(specs)
        if capacity < 2:
            raise ValueError(f"shared ring capacity must be >= 2, got {capacity}")
        names = [s.name for s in specs]
        if len(set(names)) != len(names) or not names:
            raise ValueError(f"shared ring field names must be unique and non-empty, got {names}")
        _, size = _layout(specs, capacity)
        shm = shared_memory.SharedMemory(create=True, size=size)
        obj = cls(shm, specs, capacity, owner=True)
        obj._header[:] = 0
        obj._header[_W_CAP] = capacity
        return obj

    @classmethod
    def attach(cls, handle: RingHandle):
        shm = shared_memory.SharedMemory(name=handle.shm_name, create=False)
        obj = cls(shm, handle.specs, handle.capacity, owner=False)
        if int(obj._header[_W_CAP]) != handle.capacity:
            raise ValueError(f"shared memory {handle.shm_name} has capacity "
                             f"{int(obj._header[_W_CAP])}, handle says {handle.capacity}")
        return obj

    @property
    def handle(self) -> RingHandle:
        return RingHandle(self._shm.name, self.specs, self.capacity)

    @property
    def field_names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.specs)

    def _store(self, slot: int, record: Mapping[str, np.ndarray]) -> None:
        missing = [n for n in self._arrays if n not in record]
        if missing:
            raise KeyError(f"record is missing fields {missing}; ring fields are "
                           f"{list(self._arrays)}")
        for name, arr in self._arrays.items():
            arr[slot] = record[name]

    def _copy(self, indices: np.ndarray, fields=None) -> dict[str, np.ndarray]:
        slots = indices % self.capacity
        names = self._arrays if fields is None else fields
        return {name: self._arrays[name][slots] for name in names}  # fancy index = copy

    def close(self) -> None:
        """Drop this process's mapping; the owner also frees the segment."""
        self._header = None
        self._arrays = {}
        try:
            self._shm.close()
        except BufferError:  # a view is still alive somewhere in this process
            pass
        if self.owner:
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class SharedRing(_SharedBlock):
    """Single-writer ring of fixed-spec records in shared memory.

    >>> ring = SharedRing.create(make_specs({"t": 0.0, "q": np.zeros(6)}), capacity=256)
    >>> ring.put({"t": 1.0, "q": np.ones(6)}); ring.get_last_k(1)["q"].shape
    (1, 6)
    """

    @classmethod
    def create(cls, specs: Sequence[FieldSpec], capacity: int) -> "SharedRing":
        return cls._create(specs, capacity)

    @property
    def count(self) -> int:
        """Records ever written (the index the next record will get)."""
        return int(self._header[_W_WRITE])

    def put(self, record: Mapping[str, np.ndarray]) -> int:
        """Append one record (writer process only); returns its index. Data first, count last."""
        c = int(self._header[_W_WRITE])
        self._store(c % self.capacity, record)
        self._header[_W_WRITE] = c + 1
        return c

    def _read(self, start: int, end: int, fields=None) -> dict[str, np.ndarray]:
        idx = np.arange(start, end, dtype=np.int64)
        data = self._copy(idx, fields)
        after = int(self._header[_W_WRITE])
        # slot of index i is reused by index i + capacity; the writer may be storing index `after`
        oldest_valid = after - self.capacity + 1
        if start < oldest_valid:
            raise RingOverrun(f"ring overrun: asked from record {start}, oldest intact is "
                              f"{oldest_valid}", n_lost=oldest_valid - start)
        return data

    def get_last_k(self, k: int, retries: int = 3, fields=None) -> dict[str, np.ndarray]:
        """Copies of the newest ``min(k, count)`` records, oldest first (only ``fields`` when
        given: e.g. timestamps without the images). Raises when empty."""
        if fields is not None:
            unknown = [f for f in fields if f not in self._arrays]
            if unknown:
                raise KeyError(f"ring has no field(s) {unknown}; fields are {list(self._arrays)}")
        if not 1 <= k < self.capacity:
            raise ValueError(f"get_last_k needs 1 <= k < capacity ({self.capacity}), got {k}")
        for attempt in range(retries + 1):
            end = int(self._header[_W_WRITE])
            if end == 0:
                raise LookupError("shared ring is empty: its writer has not produced a record yet")
            try:
                return self._read(max(0, end - k), end, fields)
            except RingOverrun:
                if attempt == retries:
                    raise
        raise AssertionError("unreachable")

    def get_last(self) -> dict[str, np.ndarray]:
        """The newest record, each field without the leading record axis."""
        return {k: v[0] for k, v in self.get_last_k(1).items()}

    def get_all_since(self, count: int, strict: bool = True) -> tuple[dict[str, np.ndarray], int]:
        """Records with index ``>= count`` and the count to pass next time.

        ``strict``: raise :class:`RingOverrun` when some of them were already overwritten;
        otherwise return the intact ones (the caller learns the loss from the returned indices:
        ``new_count - len(records)`` > ``count``).
        """
        end = int(self._header[_W_WRITE])
        if count > end:
            raise ValueError(f"get_all_since({count}) is ahead of the writer ({end} records)")
        start = count
        oldest = max(0, end - self.capacity + 1)
        if start < oldest:
            if strict:
                raise RingOverrun(f"ring overrun: {oldest - start} records since {count} were "
                                  "overwritten before they were read", n_lost=oldest - start)
            start = oldest
        try:
            return self._read(start, end), end
        except RingOverrun as e:
            if strict:
                raise
            start += e.n_lost
            return self._read(min(start, end), end), end

    def wait_for_count(self, count: int, timeout_s: float, poll_s: float = 0.001) -> bool:
        """Sleep-poll until at least ``count`` records exist; False on timeout."""
        deadline = time.monotonic() + timeout_s
        while int(self._header[_W_WRITE]) < count:
            if time.monotonic() > deadline:
                return False
            time.sleep(poll_s)
        return True


class SharedCommandQueue(_SharedBlock):
    """Bounded single-producer single-consumer queue of fixed-spec records in shared memory.

    The producer publishes its write count after the data; the consumer publishes its read count
    after copying. ``put`` raises :class:`QueueFull` instead of blocking.
    """

    @classmethod
    def create(cls, specs: Sequence[FieldSpec], capacity: int) -> "SharedCommandQueue":
        return cls._create(specs, capacity)

    def __len__(self) -> int:
        return int(self._header[_W_WRITE]) - int(self._header[_W_READ])

    def put(self, record: Mapping[str, np.ndarray]) -> None:
        w = int(self._header[_W_WRITE])
        if w - int(self._header[_W_READ]) >= self.capacity:
            raise QueueFull(f"command queue full ({self.capacity} pending): its consumer process "
                            "is not draining it (stopped or stalled)")
        self._store(w % self.capacity, record)
        self._header[_W_WRITE] = w + 1

    def get_all(self) -> dict[str, np.ndarray]:
        """Every pending record, oldest first (each field ``(n, *shape)``; ``n`` may be 0)."""
        r = int(self._header[_W_READ])
        w = int(self._header[_W_WRITE])
        data = self._copy(np.arange(r, w, dtype=np.int64))
        self._header[_W_READ] = w
        return data
