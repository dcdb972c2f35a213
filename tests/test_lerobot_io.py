"""LeRobot v3.0 export/import of replay-buffer stores (diffusion_policy/dataset/lerobot_io.py).

A small store (4 episodes of different lengths, two 48x48 cameras, every low-dim key the sim
demo generator records) is exported once and imported back; the tests check the round trip, the
folder layout, atomicity and the errors. Where lerobot-dataset is installed, its own
``LeRobotDataset`` reads the exported folder and writes a generic dataset that we import.

Codec tolerance (AV1 by libsvtav1, yuv420p, crf 30, LeRobot's defaults), measured on these frames:
per-frame mean abs error 2.6 grey levels on average, at most 4.4; per-frame PSNR at least 32 dB
(37.8 dB on average). The asserts allow per-frame MAE <= 6, overall MAE <= 4, PSNR >= 28 dB.
On the 64x64 sim demos (sharper colour edges) the same settings give MAE 4.6-5.1 and PSNR >= 23.7.
"""
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

import av  # noqa: E402 - the 'lerobot' extra, installed by make install: missing is a failure
import pyarrow as pa  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402

from diffusion_policy.common.replay_buffer import ReplayBuffer  # noqa: E402
from diffusion_policy.dataset import lerobot_io as L  # noqa: E402
from diffusion_policy.dataset.lerobot_io import (  # noqa: E402
    LeRobotIOError,
    export_lerobot,
    import_lerobot,
)

LENGTHS = [23, 37, 16, 29]
SIZE = 48
FPS = 10
MAX_FRAME_MAE = 6.0
MAX_MAE = 4.0
MIN_PSNR_DB = 28.0


def _frames(T: int, phase: float) -> np.ndarray:
    """Smooth moving content: drifting sinusoids plus a Gaussian blob on a diagonal ramp."""
    t = np.arange(T, dtype=np.float64)[:, None, None]
    yy, xx = np.mgrid[0:SIZE, 0:SIZE].astype(np.float64)
    cx = SIZE / 2 + SIZE / 4 * np.sin(0.2 * t + phase)
    cy = SIZE / 2 + SIZE / 4 * np.cos(0.15 * t + phase)
    blob = np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * (SIZE / 8) ** 2))
    r = 128 + 54 * np.sin(2 * np.pi * xx / SIZE + 0.3 * t + phase) + 60 * blob
    g = 128 + 48 * np.cos(2 * np.pi * yy / SIZE - 0.2 * t) - 50 * blob
    b = np.broadcast_to(40 + 170 * (xx + yy) / (2 * SIZE), r.shape) + 30 * blob
    return np.clip(np.stack([r, g, b], -1), 0, 255).round().astype(np.uint8)


def _episode(e: int, T: int, rng) -> dict:
    f32 = np.float32
    return {
        "action": rng.normal(size=(T, 5)).astype(f32),
        "left_rgb": _frames(T, e),
        "eye_in_hand_rgb": _frames(T, e + 2.0),
        "jaw_state": rng.random((T, 2)).astype(f32),
        "robot_joint_pos": rng.normal(size=(T, 6)).astype(f32),
        "robot_eef_pos": rng.normal(size=(T, 3)).astype(f32),
        "oracle_carcass_pos": rng.normal(size=(T, 3)).astype(f32),
        "oracle_carcass_quat": rng.normal(size=(T, 4)).astype(f32),
        "oracle_left_leg_pos": rng.normal(size=(T, 3)).astype(f32),
        "oracle_right_leg_from_tcp": rng.normal(size=(T, 3)).astype(f32),
        # real clocks jitter; the export must keep these bits, not frame_index / fps
        "timestamp": 1.7e9 + np.arange(T) / FPS + rng.normal(scale=2e-3, size=T),
    }


def _meta(e: int) -> dict:
    return {"exemplar": f"chi_{e % 3 + 1}", "operator": ["ana", "ben"][e % 2],
            "success": e != 2, "seed": 100 + e, "source": "test", "cell_version": 2,
            "randomization": {"carcass_mass": [1.5, 2.1], "lighting": "default"},
            "cameras": ["eye_in_hand_rgb", "left_rgb"], "image_size": SIZE,
            "added_at": 1797566444.4921427 + e}


def _tree_hash(path: Path) -> dict:
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


@pytest.fixture(autouse=True)
def _scheduling_restored():
    """LeRobot's own writer (the library tests) opens SVT-AV1 encoders, which switch the calling
    thread to SCHED_FIFO where they may: no later test may inherit that."""
    if not hasattr(os, "sched_getscheduler"):
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    yield
    os.sched_setscheduler(0, policy, param)


def test_export_leaves_the_callers_scheduling_policy_alone(tmp_path):
    """Where SVT-AV1 may raise the encoding thread to SCHED_FIFO (as root), the export puts the
    caller's policy back: a dataset export must not leave a process running real-time."""
    if not hasattr(os, "sched_getscheduler"):
        pytest.skip("no Linux scheduler")
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    rb = ReplayBuffer.create_empty_zarr(tmp_path / "s.zarr")
    rb.add_episode(_episode(0, 6, np.random.default_rng(0)), _meta(0))
    export_lerobot(tmp_path / "s.zarr", tmp_path / "out", progress=False)
    assert (os.sched_getscheduler(0), os.sched_getparam(0)) == before


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(store path, exported folder, imported store, hash of the source before export)."""
    root = tmp_path_factory.mktemp("lerobot_io")
    store = root / "demos.zarr"
    rb = ReplayBuffer.create_empty_zarr(store)
    rng = np.random.default_rng(7)
    for e, T in enumerate(LENGTHS):
        rb.add_episode(_episode(e, T, rng), _meta(e))
    before = _tree_hash(store)
    out = export_lerobot(store, root / "lerobot", progress=False)
    back = import_lerobot(out, root / "back.zarr", progress=False)
    return store, out, back, before


def test_low_dim_keys_bit_exact_and_meta_restored(exported):
    store, _, back, _ = exported
    src = ReplayBuffer.create_from_path(store, "r")
    assert sorted(back.keys()) == sorted(src.keys())
    assert back.episode_lengths.tolist() == LENGTHS
    for k in src.keys():
        assert back[k].shape == src[k].shape and back[k].dtype == src[k].dtype, k
        if not k.endswith("_rgb"):
            assert np.array_equal(np.asarray(back[k][:]), np.asarray(src[k][:])), k
    assert back.episodes_meta == src.episodes_meta


def test_images_within_codec_tolerance(exported):
    store, _, back, _ = exported
    src = ReplayBuffer.create_from_path(store, "r")
    for k in ("left_rgb", "eye_in_hand_rgb"):
        a = np.asarray(src[k][:], dtype=np.float64)
        b = np.asarray(back[k][:], dtype=np.float64)
        err = (a - b).reshape(len(a), -1)
        frame_mae = np.abs(err).mean(axis=1)
        psnr = 10 * np.log10(255.0 ** 2 / np.maximum((err ** 2).mean(axis=1), 1e-12))
        assert frame_mae.max() <= MAX_FRAME_MAE, (k, frame_mae.max())
        assert frame_mae.mean() <= MAX_MAE, (k, frame_mae.mean())
        assert psnr.min() >= MIN_PSNR_DB, (k, psnr.min())


def test_source_store_unchanged(exported):
    store, _, _, before = exported
    assert _tree_hash(store) == before


def test_layout_info_and_stats(exported):
    _, out, _, _ = exported
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" == L.CODEBASE_VERSION
    assert info["fps"] == FPS
    assert info["total_episodes"] == len(LENGTHS) and info["total_frames"] == sum(LENGTHS)
    ft = info["features"]
    assert ft["observation.state"]["names"] == [
        *(f"joint_{i}" for i in range(6)), "jaw_L", "jaw_R", "eef_x", "eef_y", "eef_z"]
    assert ft["action"]["names"] == ["x", "y", "z", "g_L", "g_R"]
    assert ft["source_timestamp"]["dtype"] == "float64"
    assert ft["observation.oracle_carcass_quat"]["shape"] == [4]
    for cam in ("left", "eye_in_hand"):
        v = ft[f"observation.images.{cam}"]
        assert v["dtype"] == "video" and v["shape"] == [SIZE, SIZE, 3]
        assert v["info"]["video.codec"] == "av1" and v["info"]["video.fps"] == FPS
    stats = json.loads((out / "meta/stats.json").read_text())
    assert np.asarray(stats["observation.images.left"]["mean"]).shape == (3, 1, 1)
    assert stats["observation.state"]["count"] == [sum(LENGTHS)]
    assert {"min", "max", "mean", "std", "count", "q01", "q50", "q99"} <= set(stats["action"])
    # LeRobot's own timestamp is frame_index / fps; ours survives as source_timestamp
    data = pq.read_table(out / "data/chunk-000/file-000.parquet").to_pydict()
    assert data["timestamp"][:3] == pytest.approx([0.0, 0.1, 0.2])
    assert data["index"] == list(range(sum(LENGTHS)))
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert eps["length"] == LENGTHS
    assert eps["episode_meta/exemplar"] == [_meta(e)["exemplar"] for e in range(len(LENGTHS))]
    assert eps["episode_meta/success"] == [e != 2 for e in range(len(LENGTHS))]
    assert eps["tasks"] == [[L.DEFAULT_TASK]] * len(LENGTHS)
    assert np.asarray(eps["stats/observation.images.left/mean"][0]).shape == (3, 1, 1)
    assert not list(out.parent.glob(".*partial"))


def test_each_mp4_has_episode_length_frames(exported):
    _, out, _, _ = exported
    eps = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    for cam in ("left", "eye_in_hand"):
        feat = f"observation.images.{cam}"
        for e, T in enumerate(LENGTHS):
            path = out / L.VIDEO_PATH.format(video_key=feat,
                                             chunk_index=eps[f"videos/{feat}/chunk_index"][e],
                                             file_index=eps[f"videos/{feat}/file_index"][e])
            with av.open(str(path)) as c:
                assert c.streams.video[0].frames == T
                times = [f.time for f in c.decode(video=0)]
            assert len(times) == T
            assert times == pytest.approx(np.arange(T) / FPS, abs=1e-3)
            assert eps[f"videos/{feat}/to_timestamp"][e] == pytest.approx(T / FPS)


def test_refuses_existing_out_dir(exported, tmp_path):
    store, out, _, _ = exported
    before = _tree_hash(out)
    with pytest.raises(LeRobotIOError, match="already exists") as e:
        export_lerobot(store, out, progress=False)
    assert "\n" not in str(e.value) and str(out) in str(e.value)
    assert _tree_hash(out) == before
    with pytest.raises(LeRobotIOError, match="overlaps the source"):
        export_lerobot(store, store, overwrite=True, progress=False)
    with pytest.raises(LeRobotIOError, match="already exists"):
        import_lerobot(out, store, progress=False)
    # overwrite replaces a folder as a whole (a subset of episodes keeps it quick)
    small = ReplayBuffer.create_empty_numpy()
    small.add_episode(_episode(0, 5, np.random.default_rng(0)), _meta(0))
    target = tmp_path / "ds"
    (target / "stale").mkdir(parents=True)
    export_lerobot(small, target, overwrite=True, progress=False)
    assert not (target / "stale").exists() and (target / "meta/info.json").is_file()


def test_failed_export_leaves_nothing(tmp_path, monkeypatch):
    rb = ReplayBuffer.create_empty_numpy()
    rng = np.random.default_rng(1)
    for e in range(2):
        rb.add_episode(_episode(e, 6, rng), _meta(e))
    calls = []

    def boom(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise RuntimeError("disk full")
        return real(*args, **kwargs)

    real = L._encode_video
    monkeypatch.setattr(L, "_encode_video", boom)
    with pytest.raises(RuntimeError, match="disk full"):
        export_lerobot(rb, tmp_path / "ds", progress=False)
    assert list(tmp_path.iterdir()) == []


def test_not_a_lerobot_dataset(exported, tmp_path):
    store, out, _, _ = exported
    for bad in (tmp_path, store, tmp_path / "missing"):
        with pytest.raises(LeRobotIOError, match="not a LeRobot dataset") as e:
            import_lerobot(bad, tmp_path / "x.zarr", progress=False)
        assert "\n" not in str(e.value) and str(bad) in str(e.value)
    old = tmp_path / "old"
    (old / "meta").mkdir(parents=True)
    (old / "meta/info.json").write_text(json.dumps({"codebase_version": "v2.1", "fps": 30,
                                                    "features": {}}))
    with pytest.raises(LeRobotIOError, match="v2.1 is not supported"):
        import_lerobot(old, tmp_path / "y.zarr", progress=False)
    assert not (tmp_path / "x.zarr").exists() and not (tmp_path / "y.zarr").exists()


def test_bad_stores_name_key_and_fix(tmp_path):
    rb = ReplayBuffer.create_empty_numpy()
    rb.add_episode({"jaw_state": np.zeros((4, 2), np.float32)})
    with pytest.raises(LeRobotIOError, match="no 'action' key"):
        export_lerobot(rb, tmp_path / "a", progress=False)
    rb = ReplayBuffer.create_empty_numpy()
    rb.add_episode({"action": np.zeros((4, 5), np.float32), "pose": np.zeros((4, 4, 4))})
    with pytest.raises(LeRobotIOError, match="'pose' has per-step shape"):
        export_lerobot(rb, tmp_path / "b", progress=False)
    rb = ReplayBuffer.create_empty_numpy()
    rb.add_episode({"action": np.zeros((4, 5), np.float32)})
    with pytest.raises(LeRobotIOError, match="pass fps="):
        export_lerobot(rb, tmp_path / "c", progress=False)
    with pytest.raises(LeRobotIOError, match="whole number"):
        export_lerobot(rb, tmp_path / "c", fps=7.5, progress=False)
    with pytest.raises(LeRobotIOError, match="not a zarr store|no such store"):
        export_lerobot(tmp_path / "nope.zarr", tmp_path / "d", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == []


def test_fps_from_control_hz_meta():
    rb = ReplayBuffer.create_empty_numpy()
    rb.add_episode({"action": np.zeros((3, 5), np.float32),
                    "timestamp": np.arange(3) * 0.1}, {"control_hz": 15})
    assert L._resolve_fps(rb, None, "x") == 15
    assert L._resolve_fps(rb, 30, "x") == 30
    rb2 = ReplayBuffer.create_empty_numpy()
    rb2.add_episode({"action": np.zeros((5, 5), np.float32),
                     "timestamp": 3.0 + np.arange(5) * 0.1001})
    assert L._resolve_fps(rb2, None, "x") == 10


# ------------------------------------------------------------- lerobot-dataset's own reader/writer
@pytest.fixture
def ledataset(tmp_path, monkeypatch):
    """lerobot-dataset's LeRobotDataset, offline, with its frame decoder on PyAV.

    Its "pyav" backend calls torchvision.io.VideoReader, which torchvision 0.29 no longer has,
    and its torchcodec backend needs a system FFmpeg; everything else (metadata, Parquet, episode
    index, timestamp -> frame matching with its tolerance check) is the library's own code."""
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf_cache"))
    lds = pytest.importorskip("ledataset.datasets.lerobot_dataset")
    import datasets
    import torch
    monkeypatch.setattr(datasets.config, "HF_DATASETS_CACHE", str(tmp_path / "hf_cache"))

    def decode(video_path, timestamps, tolerance_s, backend=None):
        with av.open(str(video_path)) as c:
            got = [(f.time, f.to_ndarray(format="rgb24")) for f in c.decode(video=0)]
        loaded = np.array([t for t, _ in got])
        idx = [int(np.argmin(np.abs(loaded - t))) for t in timestamps]
        assert all(abs(loaded[i] - t) < tolerance_s for i, t in zip(idx, timestamps))
        frames = np.stack([got[i][1] for i in idx]).transpose(0, 3, 1, 2)
        return torch.from_numpy(frames).float() / 255

    monkeypatch.setattr(lds, "decode_video_frames", decode)
    return lds


def test_library_reads_export(exported, ledataset):
    store, out, _, _ = exported
    ds = ledataset.LeRobotDataset("chicgrasp/sim_demos", root=out, video_backend="pyav")
    assert ds.meta.info["codebase_version"] == ledataset.CODEBASE_VERSION == "v3.0"
    assert len(ds) == sum(LENGTHS) and ds.num_episodes == len(LENGTHS) and ds.fps == FPS
    item = ds[LENGTHS[0] + 5]  # episode 1, frame 5
    shapes = {k: tuple(v.shape) for k, v in item.items() if hasattr(v, "shape")}
    assert shapes["observation.images.left"] == (3, SIZE, SIZE)
    assert shapes["observation.images.eye_in_hand"] == (3, SIZE, SIZE)
    assert shapes["observation.state"] == (11,) and shapes["action"] == (5,)
    assert shapes["observation.oracle_carcass_quat"] == (4,)
    assert int(item["episode_index"]) == 1 and int(item["frame_index"]) == 5
    assert item["task"] == L.DEFAULT_TASK
    src = ReplayBuffer.create_from_path(store, "r").get_episode(1)
    assert np.array_equal(item["action"].numpy(), src["action"][5])
    assert np.array_equal(item["observation.state"].numpy()[:6], src["robot_joint_pos"][5])
    img = (item["observation.images.left"].numpy().transpose(1, 2, 0) * 255).round()
    assert np.abs(img - src["left_rgb"][5]).mean() <= MAX_FRAME_MAE
    ds = ledataset.LeRobotDataset("chicgrasp/sim_demos", root=out, video_backend="pyav",
                                  delta_timestamps={"observation.images.left": [-0.1, 0.0],
                                                    "action": [0.0, 0.1, 0.2]})
    item = ds[0]
    assert tuple(item["observation.images.left"].shape) == (2, 3, SIZE, SIZE)
    assert item["observation.images.left_is_pad"].tolist() == [True, False]


def test_stats_match_library_algorithm(exported, ledataset):
    from ledataset.datasets.compute_stats import get_feature_stats
    store, _, _, _ = exported
    ep = ReplayBuffer.create_from_path(store, "r").get_episode(1)
    state = np.concatenate([ep["robot_joint_pos"], ep["jaw_state"], ep["robot_eef_pos"]], 1)
    for arr, keepdims in ((state, False), (ep["timestamp"], True)):
        lib, ours = get_feature_stats(arr, axis=0, keepdims=keepdims), L.vector_stats(arr)
        for k in lib:
            np.testing.assert_allclose(ours[k], lib[k], rtol=1e-6, atol=1e-6, err_msg=k)
    img = ep["left_rgb"]
    lib = get_feature_stats(img.transpose(0, 3, 1, 2), axis=(0, 2, 3), keepdims=True)
    ours = L.image_stats(img)
    for k in lib:
        if k == "std":  # lerobot-dataset 0.4.4 squares uint8 pixels (wraps); ours is the true std
            truth = img.reshape(-1, 3).std(axis=0) / 255
            np.testing.assert_allclose(ours[k].ravel(), truth, rtol=1e-9)
        elif k == "count":
            assert ours[k].tolist() == lib[k].tolist()
        else:
            np.testing.assert_allclose(ours[k], np.squeeze(lib[k] / 255.0, 0), atol=1e-9,
                                       err_msg=k)


def test_import_generic_library_dataset(ledataset, tmp_path):
    root = tmp_path / "generic"
    feats = {"observation.images.top": {"dtype": "video", "shape": (32, 32, 3),
                                        "names": ["height", "width", "channels"]},
             "observation.state": {"dtype": "float32", "shape": (3,), "names": ["a", "b", "c"]},
             "action": {"dtype": "float32", "shape": (2,), "names": ["vx", "vy"]},
             "next.reward": {"dtype": "float32", "shape": (1,), "names": None}}
    ds = ledataset.LeRobotDataset.create("someone/generic", fps=FPS, root=root, features=feats,
                                         use_videos=True)
    rng = np.random.default_rng(3)
    eps = []
    for T in (12, 9):
        ep = {"top": np.ascontiguousarray(_frames(T, 0.5)[:, 8:40, 8:40]),
              "state": rng.random((T, 3), np.float32),
              "action": rng.random((T, 2), np.float32), "reward": rng.random((T, 1), np.float32)}
        for i in range(T):
            ds.add_frame({"observation.images.top": ep["top"][i],
                          "observation.state": ep["state"][i], "action": ep["action"][i],
                          "next.reward": ep["reward"][i], "task": "stack the cubes"})
        ds.save_episode()
        eps.append(ep)
    ds.finalize()
    rb = import_lerobot(root, tmp_path / "generic.zarr", progress=False)
    assert sorted(rb.keys()) == ["action", "next_reward", "state", "timestamp", "top_rgb"]
    assert rb.episode_lengths.tolist() == [12, 9]
    for e, ep in enumerate(eps):
        got = rb.get_episode(e)
        assert np.array_equal(got["state"], ep["state"])
        assert np.array_equal(got["action"], ep["action"])
        assert np.array_equal(got["next_reward"], ep["reward"][:, 0])
        assert got["timestamp"].dtype == np.float64
        assert np.allclose(got["timestamp"], np.arange(len(ep["state"])) / FPS)
        assert got["top_rgb"].shape == ep["top"].shape
        assert np.abs(got["top_rgb"].astype(float) - ep["top"]).mean() <= MAX_MAE
        meta = rb.episode_meta(e)
        assert meta["source"] == "lerobot" and meta["task"] == "stack the cubes"
        assert meta["lerobot_episode_index"] == e
