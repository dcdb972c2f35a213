"""ReplayBuffer: layout, episodes, metadata, crash-safe append, diffusion_policy v2 stores, errors."""
import os
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest
import zarr
from numcodecs import Blosc

from diffusion_policy.common.replay_buffer import ReplayBuffer, ReplayBufferError


def make_episode(i: int, length: int | None = None, hw: int = 8) -> dict:
    """Deterministic episode i: content derived from i so a reader can check it bit-exact."""
    rng = np.random.default_rng(i)
    n = length or int(rng.integers(3, 12))
    return {
        "action": rng.normal(size=(n, 5)).astype(np.float32),
        "robot_joint_pos": rng.normal(size=(n, 6)).astype(np.float32),
        "eye_in_hand_rgb": rng.integers(0, 255, size=(n, hw, hw, 3), dtype=np.uint8),
        "timestamp": np.arange(n, dtype=np.float64) * 0.1 + i,
    }


def assert_episodes(rb: ReplayBuffer, start: int = 0):
    for i in range(start, rb.n_episodes):
        want = make_episode(i)
        got = rb.get_episode(i)
        assert set(got) == set(want)
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=f"episode {i} key {k}")


@pytest.mark.parametrize("backend", ["numpy", "zarr"])
def test_add_get_pop_drop(tmp_path, backend):
    rb = (ReplayBuffer.create_empty_numpy() if backend == "numpy"
          else ReplayBuffer.create_empty_zarr(tmp_path / "d.zarr"))
    for i in range(5):
        assert rb.add_episode(make_episode(i), meta={"exemplar": f"chi_{i % 3 + 1}",
                                                     "success": True}) == i
    lengths = [len(make_episode(i)["action"]) for i in range(5)]
    assert rb.n_episodes == 5 and rb.n_steps == sum(lengths)
    np.testing.assert_array_equal(rb.episode_lengths, lengths)
    np.testing.assert_array_equal(rb.episode_ends, np.cumsum(lengths))
    assert rb.episode_ends.dtype == np.int64
    assert sorted(rb.keys()) == sorted(make_episode(0))
    assert_episodes(rb)
    assert rb.get_episode_slice(1) == slice(lengths[0], lengths[0] + lengths[1])
    assert rb.episode_meta(2)["exemplar"] == "chi_3"
    last = rb.pop_episode()
    np.testing.assert_array_equal(last["action"], make_episode(4)["action"])
    assert rb.n_episodes == 4
    rb.drop_episode(1)
    assert rb.n_episodes == 3
    for j, i in enumerate([0, 2, 3]):
        np.testing.assert_array_equal(rb.get_episode(j)["action"], make_episode(i)["action"])
        assert rb.episode_meta(j)["exemplar"] == f"chi_{i % 3 + 1}"


def test_disk_roundtrip_copy_save_and_chunks(tmp_path):
    path = tmp_path / "demos.zarr"
    rb = ReplayBuffer.create_empty_zarr(path)
    for i in range(4):
        rb.add_episode(make_episode(i), meta={"operator": "op", "seed": i})
    root = zarr.open_group(str(path), mode="r")
    assert root["data/eye_in_hand_rgb"].chunks == (1, 8, 8, 3)  # one frame per chunk
    assert root["data/action"].chunks[0] >= 1000  # low-dim in large chunks
    assert root["meta/episode_ends"].dtype == np.int64
    again = ReplayBuffer.create_from_path(path, mode="r")
    assert again.n_episodes == 4 and again.episode_meta(3)["seed"] == 3
    assert_episodes(again)
    mem = ReplayBuffer.copy_from_path(path, keys=["action", "timestamp"])
    assert mem.backend == "numpy" and sorted(mem.keys()) == ["action", "timestamp"]
    np.testing.assert_array_equal(mem["action"], np.concatenate(
        [make_episode(i)["action"] for i in range(4)]))
    saved = ReplayBuffer.copy_from_path(path).save_to_path(
        tmp_path / "copy.zarr", chunks={"action": (7, 5)})
    assert zarr.open_group(str(tmp_path / "copy.zarr"), mode="r")["data/action"].chunks == (7, 5)
    assert_episodes(saved)
    # append mode continues the store
    rb2 = ReplayBuffer.create_from_path(path, mode="a")
    rb2.add_episode(make_episode(4))
    assert_episodes(ReplayBuffer.create_from_path(path, mode="r"))


WRITER = r"""
import sys
sys.path.insert(0, {tests!r})
from test_replay_buffer import make_episode
from diffusion_policy.common.replay_buffer import ReplayBuffer
rb = ReplayBuffer.create_from_path({path!r}, mode="a")
print("ready", rb.n_episodes, flush=True)
i = rb.n_episodes
while True:
    rb.add_episode(make_episode(i), meta={{"i": i}})
    i += 1
"""


def test_sigkill_during_append_never_loses_published_episodes(tmp_path):
    """A writer killed with SIGKILL at random moments, many times: every published episode reads
    back bit-exact, and the next writer continues from the last published one."""
    path = str(tmp_path / "crash.zarr")
    code = WRITER.format(tests=os.path.dirname(__file__), path=path)
    rng = np.random.default_rng(0)
    n_seen, kills = 0, 15
    for _ in range(kills):
        proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
        line = proc.stdout.readline()
        assert line.startswith("ready"), line
        assert int(line.split()[1]) >= n_seen
        time.sleep(float(rng.uniform(0.0, 0.25)))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        rb = ReplayBuffer.create_from_path(path, mode="r")
        assert rb.n_episodes >= n_seen
        assert_episodes(rb)
        assert [m["i"] for m in rb.episodes_meta] == list(range(rb.n_episodes))
        n_seen = rb.n_episodes
    assert n_seen > 5, n_seen  # the writers did make progress between kills (26 here in 15)


def test_unpublished_tail_is_ignored_and_overwritten(tmp_path):
    path = tmp_path / "tail.zarr"
    rb = ReplayBuffer.create_empty_zarr(path)
    rb.add_episode(make_episode(0))
    # simulate a crash after data was written but before the end was published
    root = zarr.open_group(str(path), mode="r+")
    for k, ep in make_episode(99, length=7).items():
        arr = root["data"][k]
        n = arr.shape[0]
        arr.resize((n + 7,) + arr.shape[1:])
        arr[n:] = ep
    root["meta/episode_ends"].resize((2,))  # slot reserved, end never written (-1)
    rb = ReplayBuffer.create_from_path(path, mode="a")
    assert rb.n_episodes == 1
    rb.add_episode(make_episode(1))
    rb = ReplayBuffer.create_from_path(path, mode="r")
    assert rb.n_episodes == 2
    assert_episodes(rb)


@pytest.mark.parametrize("leftover", ["subset", "superset", "other_shape"])
def test_first_append_killed_between_array_creations_does_not_block_the_store(tmp_path, leftover):
    """A kill during the very first append can leave some arrays and no episode: the next
    writer must still append (the SIGKILL test hit this under load)."""
    path = tmp_path / "first.zarr"
    ReplayBuffer.create_empty_zarr(path)
    root = zarr.open_group(str(path), mode="r+")
    ep = make_episode(0)
    if leftover == "subset":
        keys = ["action", "robot_joint_pos"]
    elif leftover == "superset":
        keys = list(ep) + ["extra"]
        ep_extra = {**ep, "extra": np.zeros((len(ep["action"]), 2), np.float32)}
    else:
        keys = ["action"]
    for k in keys:
        v = ep_extra[k] if leftover == "superset" else ep[k]
        shape = (3, 7) if leftover == "other_shape" else (1,) + v.shape[1:]
        root["data"].create_array(k, shape=shape, dtype=v.dtype)
    rb = ReplayBuffer.create_from_path(path, mode="a")
    assert rb.n_episodes == 0
    rb.add_episode(make_episode(0))
    rb.add_episode(make_episode(1))
    rb = ReplayBuffer.create_from_path(path, mode="r")
    assert rb.n_episodes == 2 and sorted(rb.keys()) == sorted(make_episode(0))
    assert_episodes(rb)


def _write_dp_v2_store(root_or_store, n_eps=3):
    """A store laid out as real-stanford/diffusion_policy writes it (zarr v2 format)."""
    root = zarr.open_group(root_or_store, mode="w", zarr_format=2)
    data = root.create_group("data")
    meta = root.create_group("meta")
    eps = [make_episode(i) for i in range(n_eps)]
    for k in eps[0]:
        arr = np.concatenate([e[k] for e in eps])
        chunks = (1,) + arr.shape[1:] if arr.ndim >= 3 else arr.shape
        data.create_array(k, shape=arr.shape, chunks=chunks, dtype=arr.dtype,
                          compressor=Blosc(cname="lz4", clevel=5))[:] = arr
    ends = np.cumsum([len(e["action"]) for e in eps]).astype(np.int64)
    meta.create_array("episode_ends", shape=ends.shape, dtype=np.int64, chunks=ends.shape,
                      compressor=None)[:] = ends
    return eps


def test_reads_diffusion_policy_v2_directory_and_zip(tmp_path):
    d = tmp_path / "dp.zarr"
    _write_dp_v2_store(str(d))
    assert (d / ".zgroup").exists() and (d / "data" / "action" / ".zarray").exists()
    rb = ReplayBuffer.create_from_path(d, mode="r")
    assert rb.n_episodes == 3
    assert_episodes(rb)
    mem = ReplayBuffer.copy_from_path(d)
    assert_episodes(mem)
    with pytest.raises(ReplayBufferError, match="read-only"):
        ReplayBuffer.create_from_path(d, mode="a")
    # the same store zipped, as diffusion_policy's .zarr.zip datasets
    z = tmp_path / "dp.zarr.zip"
    with zipfile.ZipFile(z, "w", compression=zipfile.ZIP_STORED) as zf:
        for p in d.rglob("*"):
            if p.is_file():
                zf.write(p, p.relative_to(d).as_posix())
    rbz = ReplayBuffer.create_from_path(z, mode="r")
    assert rbz.n_episodes == 3
    assert_episodes(rbz)


def test_reads_diffusion_policy_jpeg2k_images(tmp_path):
    """diffusion_policy's real-robot stores compress camera frames with imagecodecs' JPEG 2000."""
    from imagecodecs.numcodecs import Jpeg2k

    d = tmp_path / "real_dp.zarr"
    root = zarr.open_group(str(d), mode="w", zarr_format=2)
    frames = np.random.default_rng(0).integers(0, 255, size=(6, 24, 24, 3), dtype=np.uint8)
    root.create_group("data").create_array(
        "camera_0", shape=frames.shape, chunks=(1, 24, 24, 3), dtype="u1",
        compressor=Jpeg2k(level=50))[:] = frames
    root.create_group("meta").create_array("episode_ends", shape=(2,), dtype="i8",
                                           compressor=None)[:] = [2, 6]
    codec = Jpeg2k(level=50)  # lossy: expect exactly what the codec round trip gives
    expected = np.stack([np.asarray(codec.decode(codec.encode(f))).reshape(f.shape)
                         for f in frames])
    assert np.abs(expected.astype(int) - frames).max() <= 8
    rb = ReplayBuffer.copy_from_path(d)
    np.testing.assert_array_equal(rb.get_episode(1)["camera_0"], expected[2:])


def test_bad_input_errors_name_path_key_and_fix(tmp_path):
    with pytest.raises(ReplayBufferError, match=r"missing\.zarr: no such store"):
        ReplayBuffer.create_from_path(tmp_path / "missing.zarr", mode="r")
    notzarr = tmp_path / "plain_dir"
    notzarr.mkdir()
    (notzarr / "file.txt").write_text("hello")
    with pytest.raises(ReplayBufferError, match="plain_dir: not a zarr store"):
        ReplayBuffer.create_from_path(notzarr, mode="r")
    noends = tmp_path / "noends.zarr"
    g = zarr.open_group(str(noends), mode="w")
    g.create_group("data")
    g.create_group("meta")
    with pytest.raises(ReplayBufferError, match="no 'meta/episode_ends'"):
        ReplayBuffer.create_from_path(noends, mode="r")
    # non-increasing ends
    bad = tmp_path / "bad_ends.zarr"
    rb = ReplayBuffer.create_empty_zarr(bad)
    rb.add_episode(make_episode(0))
    rb.add_episode(make_episode(1))
    zarr.open_group(str(bad), mode="r+")["meta/episode_ends"][1] = 2
    with pytest.raises(ReplayBufferError, match="strictly increasing.*entry 1"):
        ReplayBuffer.create_from_path(bad, mode="r")
    # wrong dtype of ends
    fl = tmp_path / "float_ends.zarr"
    g = zarr.open_group(str(fl), mode="w")
    g.create_group("data").create_array("action", shape=(4, 5), dtype="f4")
    g.create_group("meta").create_array("episode_ends", shape=(1,), dtype="f8")[:] = 4.0
    with pytest.raises(ReplayBufferError, match="episode_ends has dtype float64"):
        ReplayBuffer.create_from_path(fl, mode="r")
    # data shorter than the published ends
    short = tmp_path / "short.zarr"
    g = zarr.open_group(str(short), mode="w")
    g.create_group("data").create_array("action", shape=(3, 5), dtype="f4")
    g.create_group("meta").create_array("episode_ends", shape=(1,), dtype="i8")[:] = 4
    with pytest.raises(ReplayBufferError, match="data/action has 3 steps"):
        ReplayBuffer.create_from_path(short, mode="r")
    # unequal lengths / wrong dtype / wrong keys on add
    rb = ReplayBuffer.create_empty_numpy()
    with pytest.raises(ReplayBufferError, match="share a positive length"):
        rb.add_episode({"action": np.zeros((4, 5), np.float32), "timestamp": np.zeros(3)})
    rb.add_episode({"action": np.zeros((4, 5), np.float32)})
    with pytest.raises(ReplayBufferError, match="'action' has per-step shape"):
        rb.add_episode({"action": np.zeros((4, 5), np.float64)})
    with pytest.raises(ReplayBufferError, match="differ from the store's"):
        rb.add_episode({"action": np.zeros((4, 5), np.float32), "x": np.zeros(4)})
    with pytest.raises(KeyError, match="no key 'nope'"):
        rb["nope"]
    good = tmp_path / "good.zarr"
    ReplayBuffer.create_empty_zarr(good).add_episode(make_episode(0))
    with pytest.raises(ReplayBufferError, match=r"good\.zarr: no key\(s\) \['nope'\]"):
        ReplayBuffer.copy_from_path(good, keys=["action", "nope"])
    with pytest.raises(ReplayBufferError, match="already exists"):
        ReplayBuffer.create_empty_zarr(bad)
