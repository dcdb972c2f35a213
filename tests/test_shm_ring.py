"""Shared-memory rings and command queue, exercised across real processes."""
import multiprocessing as mp
import time

import numpy as np
import pytest

from diffusion_policy.common.shm_ring import (FieldSpec, QueueFull, RingOverrun, SharedCommandQueue,
                                              SharedRing, make_specs)

pytestmark = pytest.mark.realtime  # wall-clock deadlines: `make test` runs these alone (pytest.ini)

SPECS = make_specs({"index": np.int64(0), "block": np.zeros((64, 64), np.float32),
                    "timestamp": 0.0})
CTX = mp.get_context("spawn")


def _writer(handle, n, period_s, started):
    ring = SharedRing.attach(handle)
    started.set()
    for i in range(n):
        ring.put({"index": i, "block": np.full((64, 64), i, np.float32), "timestamp": time.time()})
        if period_s:
            time.sleep(period_s)
    ring.close()


def _producer(handle, n):
    q = SharedCommandQueue.attach(handle)
    sent = 0
    while sent < n:
        try:
            q.put({"index": sent, "block": np.full((64, 64), sent, np.float32), "timestamp": 0.0})
            sent += 1
        except QueueFull:
            time.sleep(0.0005)
    q.close()


def test_reader_never_sees_a_torn_record_while_another_process_writes():
    ring = SharedRing.create(SPECS, capacity=32)
    started = CTX.Event()
    p = CTX.Process(target=_writer, args=(ring.handle, 3000, 0.0, started))
    p.start()
    assert started.wait(30)
    seen, overruns = 0, 0
    while p.is_alive() or seen < 1:
        try:
            d = ring.get_last_k(8)
        except (LookupError, RingOverrun):
            overruns += 1
            continue
        # each record is internally consistent and the indices are consecutive
        assert np.all(d["block"] == d["index"][:, None, None])
        assert np.all(np.diff(d["index"]) == 1)
        seen += 1
    p.join(10)
    assert p.exitcode == 0
    last = ring.get_last()
    assert int(last["index"]) == 2999 and ring.count == 3000
    assert seen > 10
    ring.close()


def test_get_all_since_streams_everything_in_order_and_detects_overrun():
    ring = SharedRing.create(SPECS, capacity=64)
    started = CTX.Event()
    p = CTX.Process(target=_writer, args=(ring.handle, 400, 0.0005, started))
    p.start()
    assert started.wait(30)
    got, count = [], 0
    while p.is_alive() or count < ring.count:
        d, count = ring.get_all_since(count)
        got.extend(d["index"].tolist())
        time.sleep(0.002)
    p.join(10)
    assert got == list(range(400))

    # a reader that falls more than a ring behind is told how much it lost
    with pytest.raises(RingOverrun) as e:
        ring.get_all_since(400 - 64 - 10)
    assert e.value.n_lost == 11
    d, end = ring.get_all_since(400 - 64 - 10, strict=False)
    assert end == 400 and d["index"][0] == 400 - 63 and d["index"][-1] == 399
    ring.close()


def test_empty_ring_and_bad_arguments_fail_clearly():
    ring = SharedRing.create(SPECS, capacity=8)
    with pytest.raises(LookupError, match="empty"):
        ring.get_last_k(1)
    with pytest.raises(ValueError, match="capacity"):
        ring.get_last_k(8)
    with pytest.raises(KeyError, match="missing fields"):
        ring.put({"index": 1})
    ring.put({"index": 3, "block": np.ones((64, 64), np.float32), "timestamp": 1.0})
    only = ring.get_last_k(1, fields=("index",))
    assert list(only) == ["index"] and only["index"].tolist() == [3]
    with pytest.raises(KeyError, match="no field"):
        ring.get_last_k(1, fields=("nope",))
    with pytest.raises(ValueError, match="ahead of the writer"):
        ring.get_all_since(5)
    ring.close()
    with pytest.raises(ValueError, match="unique"):
        SharedRing.create((FieldSpec("a", (), "<f8"), FieldSpec("a", (), "<f8")), 4)


def test_command_queue_delivers_every_command_in_order_from_another_process():
    q = SharedCommandQueue.create(SPECS, capacity=16)
    p = CTX.Process(target=_producer, args=(q.handle, 500))
    p.start()
    got = []
    deadline = time.monotonic() + 60
    while len(got) < 500 and time.monotonic() < deadline:
        d = q.get_all()
        assert np.all(d["block"] == d["index"][:, None, None])
        got.extend(d["index"].tolist())
        time.sleep(0.001)
    p.join(10)
    assert got == list(range(500)) and p.exitcode == 0
    assert len(q) == 0
    q.close()


def test_command_queue_refuses_instead_of_blocking_when_full():
    q = SharedCommandQueue.create(make_specs({"x": 0.0}), capacity=4)
    for i in range(4):
        q.put({"x": float(i)})
    with pytest.raises(QueueFull):
        q.put({"x": 9.0})
    assert q.get_all()["x"].tolist() == [0.0, 1.0, 2.0, 3.0]
    assert q.get_all()["x"].shape == (0,)
    q.put({"x": 5.0})
    assert len(q) == 1
    q.close()
