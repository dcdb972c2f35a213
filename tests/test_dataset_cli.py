"""The dataset CLI (``python -m diffusion_policy.scripts.dataset``) on a store made by
``generate_sim_demos`` in the real simulated cell, and on small stores made here."""
from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import zarr

from diffusion_policy.common.replay_buffer import ReplayBuffer
from diffusion_policy.scripts.dataset import main


def _tree_hash(path: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(path.rglob("*")):
        h.update(p.relative_to(path).as_posix().encode())
        if p.is_file():
            h.update(p.read_bytes())
    return h.hexdigest()


@pytest.fixture(scope="module")
def sim_store(tmp_path_factory) -> Path:
    """Two scripted demos (chi_1, chi_2) from the simulated cell, low-dim only."""
    from diffusion_policy.scripts.generate_sim_demos import main as gen

    store = tmp_path_factory.mktemp("ds") / "demos.zarr"
    assert gen(["--n", "2", "--exemplars", "chi_1,chi_2", "-o", str(store), "--workers", "1",
                "--cameras", "none", "--no-progress"]) == 0
    return store


@pytest.fixture
def store(sim_store, tmp_path) -> Path:
    """A private copy the test may break; the module's store stays pristine."""
    dst = tmp_path / "demos.zarr"
    shutil.copytree(sim_store, dst)
    return dst


def _run(capsys, *argv) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_info_describes_the_store(sim_store, capsys):
    rc, out, _ = _run(capsys, "info", sim_store)
    assert rc == 0
    from diffusion_policy.env.sim_protocol import CELL_VERSION

    assert "episodes 2," in out and "10.0 Hz" in out and f"simulated cell version {CELL_VERSION}" in out
    assert "chi_1 1, chi_2 1" in out
    assert "robot_joint_pos" in out and "(6,)" in out and "blosc" in out
    rc, out, _ = _run(capsys, "info", sim_store, "--json")
    info = json.loads(out)
    assert info["n_episodes"] == 2 and info["exemplars"] == {"chi_1": 1, "chi_2": 1}
    assert info["keys"]["action"]["shape"] == [5] and info["keys"]["action"]["dtype"] == "float32"
    assert info["cell_versions"] == [CELL_VERSION] and info["disk_bytes"] > 0


def test_check_passes_a_sound_store_and_names_each_problem(store, capsys):
    rc, out, _ = _run(capsys, "check", store)
    assert rc == 0 and out.strip().endswith(": ok")
    rb = ReplayBuffer.create_from_path(store, mode="r")
    s0, s1 = rb.get_episode_slice(0), rb.get_episode_slice(1)
    data = zarr.open_group(str(store), mode="r+")["data"]
    act = data["action"][:]
    act[s0.start + 2, 3] = 0.5  # a jaw logit stored unbinarized
    act[s1.start + 4, 0] += 0.5  # a 0.5 m jump of the TCP target
    data["action"][:] = act
    js = data["robot_joint_pos"][:]
    js[s1.start + 1, 2] = np.nan
    data["robot_joint_pos"][:] = js
    ts = data["timestamp"][:]
    ts[s0.start + 5] = ts[s0.start + 4]
    data["timestamp"][:] = ts
    rc, out, err = _run(capsys, "check", store)
    assert rc == 1 and "4 problem(s)" in err
    lines = out.strip().splitlines()
    assert len(lines) == 4, out
    assert any("episode 0: action jaw bits" in l and "step 2" in l for l in lines)
    assert any("episode 1: the TCP target jumps" in l and "step 4" in l for l in lines)
    assert any("episode 1: data/robot_joint_pos is not finite at step 1" in l for l in lines)
    assert any("episode 0: data/timestamp does not increase at step 5" in l for l in lines)
    assert all(l.startswith(str(store)) for l in lines)


def test_check_reports_a_store_that_does_not_open(tmp_path, capsys):
    (tmp_path / "empty.zarr").mkdir()
    rc, out, _ = _run(capsys, "check", tmp_path / "empty.zarr")
    assert rc == 1 and len(out.strip().splitlines()) == 1 and "not a zarr store" in out
    rc, _, err = _run(capsys, "info", tmp_path / "missing.zarr")
    assert rc == 2 and err.startswith("error: ") and "no such store" in err and err.count("\n") == 1


def test_filter_split_merge_write_new_stores_and_never_touch_the_source(sim_store, tmp_path, capsys):
    before = _tree_hash(sim_store)
    one = tmp_path / "chi_2.zarr"
    rc, out, _ = _run(capsys, "filter", sim_store, "-o", one, "--exemplar", "chi_2")
    assert rc == 0 and "wrote 1 of 2 episodes" in out
    rb = ReplayBuffer.create_from_path(one, mode="r")
    assert rb.n_episodes == 1 and rb.episode_meta(0)["exemplar"] == "chi_2"
    assert rb.episode_meta(0)["origin"] == {"store": str(sim_store), "episode": 1}
    src = ReplayBuffer.create_from_path(sim_store, mode="r")
    np.testing.assert_array_equal(rb.get_episode(0)["action"], src.get_episode(1)["action"])
    # an existing output is refused, with one line, and nothing half-made is left beside it
    rc, _, err = _run(capsys, "filter", sim_store, "-o", one, "--episodes", "0")
    assert rc == 2 and "already exists" in err and "--overwrite" in err
    rc, _, err = _run(capsys, "filter", sim_store, "-o", tmp_path / "x.zarr", "--exemplar", "chi_9")
    assert rc == 2 and "chi_9" in err and "chi_1, chi_2" in err
    rc, _, err = _run(capsys, "filter", sim_store, "-o", sim_store, "--overwrite")
    assert rc == 2 and "is a source" in err

    rc, out, _ = _run(capsys, "split", sim_store, "-o", tmp_path / "by_ex", "--by", "exemplar")
    assert rc == 0
    parts = sorted(p.name for p in (tmp_path / "by_ex").iterdir())
    assert parts == ["chi_1.zarr", "chi_2.zarr"]
    rc, out, _ = _run(capsys, "split", sim_store, "-o", tmp_path / "tv", "--fraction", "0.5")
    assert rc == 0 and "train: " in out

    merged = tmp_path / "merged.zarr"
    rc, out, _ = _run(capsys, "merge", tmp_path / "by_ex" / "chi_2.zarr",
                      tmp_path / "by_ex" / "chi_1.zarr", "-o", merged)
    assert rc == 0 and "wrote 2 episodes" in out
    m = ReplayBuffer.create_from_path(merged, mode="r")
    assert [e["exemplar"] for e in m.episodes_meta] == ["chi_2", "chi_1"]
    # the origin written by split is kept through the merge: it still names the first store
    assert m.episode_meta(0)["origin"] == {"store": str(sim_store), "episode": 1}
    assert _tree_hash(sim_store) == before
    assert not [p for p in tmp_path.rglob("*.partial")]


def test_merge_refuses_stores_that_cannot_share_one(sim_store, tmp_path, capsys):
    other = ReplayBuffer.create_empty_zarr(tmp_path / "other.zarr")
    other.add_episode({"action": np.zeros((4, 5), np.float32)}, {"exemplar": "chi_1"})
    rc, _, err = _run(capsys, "merge", sim_store, tmp_path / "other.zarr", "-o", tmp_path / "m.zarr")
    assert rc == 2 and "keys differ" in err and err.count("\n") == 1
    old = tmp_path / "v1.zarr"
    rc, _, _ = _run(capsys, "filter", sim_store, "-o", old, "--episodes", "0")
    root = zarr.open_group(str(old), mode="r+")
    meta = root["meta"].attrs["episode_meta"]
    meta[0]["cell_version"] = 1
    root["meta"].attrs["episode_meta"] = meta
    rc, _, err = _run(capsys, "merge", sim_store, old, "-o", tmp_path / "m.zarr")
    from diffusion_policy.env.sim_protocol import CELL_VERSION

    assert rc == 2 and f"cell versions [1, {CELL_VERSION}]" in err
    assert not (tmp_path / "m.zarr").exists()


def test_replay_reproduces_recorded_episodes_and_catches_an_edited_one(store, tmp_path, capsys):
    report = tmp_path / "replay.json"
    rc, out, _ = _run(capsys, "replay", store, "--no-progress", "--report", report)
    assert rc == 0, out
    assert "2/2 episodes reproduced" in out
    rep = json.loads(report.read_text())
    for r in rep["episodes"]:
        assert r["reproduced"] and r["replay_success"] and r["recorded_success"]
        assert r["replay_pick_steps"] == r["recorded_steps"]
        assert r["tcp_drift_max_m"] < 1e-5  # deterministic: float32 storage noise only
    # shift the approach of episode 1 by 3 cm sideways: the replay leaves the recorded path
    rb = ReplayBuffer.create_from_path(store, mode="r")
    sl = rb.get_episode_slice(1)
    data = zarr.open_group(str(store), mode="r+")["data"]
    act = data["action"][:]
    act[sl.start:sl.stop, 1] += 0.03
    data["action"][:] = act
    rc, out, _ = _run(capsys, "replay", store, "--no-progress", "--episodes", "1")
    assert rc == 1
    assert "NOT reproduced" in out and "TCP drifts" in out and "0/1 episodes reproduced" in out


def test_replay_refuses_episodes_not_recorded_in_the_simulator(tmp_path, capsys):
    real = ReplayBuffer.create_empty_zarr(tmp_path / "real.zarr")
    real.add_episode({"action": np.zeros((4, 5), np.float32)},
                     {"exemplar": "bird_a", "operator": "ana", "source": "real_teleop"})
    rc, _, err = _run(capsys, "replay", tmp_path / "real.zarr", "--no-progress")
    assert rc == 2 and "not recorded in the simulated cell" in err and "'real_teleop'" in err


def _write_dp_store(path: Path, n_eps: int = 2) -> list[dict]:
    """A store laid out as real-stanford/diffusion_policy's real-robot demos (zarr v2)."""
    from numcodecs import Blosc

    rng = np.random.default_rng(3)
    eps = []
    for i in range(n_eps):
        T = 6 + 2 * i
        pose = np.concatenate([np.linspace([0.5, 0.0, 0.3], [0.6, 0.1, 0.2], T),
                               np.tile([3.14, 0.0, 0.0], (T, 1))], axis=1)
        grip = (np.arange(T) >= T // 2).astype(np.float64)[:, None] * 0.9
        eps.append({"camera_0": rng.integers(0, 255, (T, 24, 32, 3), dtype=np.uint8),
                    "robot_joint": rng.normal(size=(T, 6)),
                    "robot_eef_pose": pose,
                    "action": np.concatenate([pose + 0.001, grip], axis=1),
                    "timestamp": 1000.0 + 0.1 * np.arange(T) + 10 * i,
                    "stage": np.zeros(T, np.int64)})
    root = zarr.open_group(str(path), mode="w", zarr_format=2)
    data, meta = root.create_group("data"), root.create_group("meta")
    for k in eps[0]:
        arr = np.concatenate([e[k] for e in eps])
        chunks = (1,) + arr.shape[1:] if arr.ndim >= 3 else arr.shape
        data.create_array(k, shape=arr.shape, chunks=chunks, dtype=arr.dtype,
                          compressor=Blosc(cname="lz4", clevel=5))[:] = arr
    ends = np.cumsum([len(e["action"]) for e in eps]).astype(np.int64)
    meta.create_array("episode_ends", shape=ends.shape, dtype=np.int64, chunks=ends.shape,
                      compressor=None)[:] = ends
    return eps


def test_import_dp_maps_keys_by_flags(tmp_path, capsys):
    src = tmp_path / "dp.zarr"
    eps = _write_dp_store(src)
    before = _tree_hash(src)
    out = tmp_path / "ours.zarr"
    rc, text, err = _run(capsys, "import-dp", src, "-o", out, "--map", "camera_0=eye_in_hand_rgb",
                         "--jaws", "action[6:7]", "--exemplar", "real_bird", "--operator", "ana")
    assert rc == 0, err
    rb = ReplayBuffer.create_from_path(out, mode="r")
    assert rb.n_episodes == 2
    assert set(rb.keys()) == {"action", "eye_in_hand_rgb", "jaw_state", "robot_eef_pos",
                              "robot_joint_pos", "timestamp"}
    for i, e in enumerate(eps):
        got = rb.get_episode(i)
        np.testing.assert_array_equal(got["eye_in_hand_rgb"], e["camera_0"])
        np.testing.assert_allclose(got["action"][:, :3], e["action"][:, :3], rtol=1e-6)
        expect_jaws = (e["action"][:, 6] > 0.5).astype(np.float32)
        np.testing.assert_array_equal(got["action"][:, 3], expect_jaws)
        np.testing.assert_array_equal(got["action"][:, 4], expect_jaws)
        np.testing.assert_allclose(got["robot_eef_pos"], e["robot_eef_pose"][:, :3], rtol=1e-6)
        np.testing.assert_array_equal(got["timestamp"], e["timestamp"])  # float64 kept
        assert got["action"].dtype == np.float32 and got["robot_joint_pos"].dtype == np.float32
        m = rb.episode_meta(i)
        assert (m["exemplar"], m["operator"], m["cameras"]) == ("real_bird", "ana", ["eye_in_hand_rgb"])
    assert _tree_hash(src) == before
    rc, text, _ = _run(capsys, "check", out)
    assert rc == 0, text
    # a key that is not there, and a camera mapped from something that is not an image
    rc, _, err = _run(capsys, "import-dp", src, "-o", tmp_path / "b.zarr", "--map", "camera_9=left_rgb")
    assert rc == 2 and "no data/camera_9" in err and "camera_0" in err
    rc, _, err = _run(capsys, "import-dp", src, "-o", tmp_path / "b.zarr", "--map", "stage=left_rgb")
    assert rc == 2 and "needs (H, W, 3) uint8" in err
    rc, _, err = _run(capsys, "import-dp", src, "-o", tmp_path / "b.zarr", "--action", "action")
    assert rc == 2 and "three position columns" in err
    assert not (tmp_path / "b.zarr").exists() and not list(tmp_path.glob(".*.partial"))


def test_dataset_cli_help_runs_as_a_module():
    r = subprocess.run([sys.executable, "-m", "diffusion_policy.scripts.dataset", "--help"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0
    for verb in ("info", "check", "split", "merge", "filter", "replay", "import-dp",
                 "export-lerobot", "import-lerobot"):
        assert verb in r.stdout
    r = subprocess.run([sys.executable, "-m", "diffusion_policy.scripts.dataset", "replay", "--help"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "--tol-mm" in r.stdout


def test_lerobot_export_and_import_through_the_cli(sim_store, tmp_path, capsys):
    """The CLI verbs on a generate_sim_demos store (the format itself: tests/test_lerobot_io.py)."""
    before = _tree_hash(sim_store)
    out = tmp_path / "lerobot"
    rc, text, err = _run(capsys, "export-lerobot", sim_store, "-o", out, "--repo-id", "lab/birds",
                         "--no-progress")
    assert rc == 0, err
    assert "LeRobot v3 dataset lab/birds" in text
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 2 and info["fps"] == 10
    assert info["features"]["action"]["names"] == ["x", "y", "z", "g_L", "g_R"]
    back = tmp_path / "back.zarr"
    rc, text, err = _run(capsys, "import-lerobot", out, "-o", back, "--no-progress")
    assert rc == 0, err
    src, got = (ReplayBuffer.create_from_path(p, mode="r") for p in (sim_store, back))
    assert got.n_episodes == src.n_episodes and set(got.keys()) == set(src.keys())
    for i in range(src.n_episodes):
        a, b = src.get_episode(i), got.get_episode(i)
        for k in a:
            np.testing.assert_array_equal(b[k], a[k], err_msg=k)
        assert {k: v for k, v in got.episode_meta(i).items() if k != "added_at"} == \
            {k: v for k, v in src.episode_meta(i).items() if k != "added_at"}
    assert _tree_hash(sim_store) == before
    rc, _, err = _run(capsys, "export-lerobot", sim_store, "-o", out, "--no-progress")
    assert rc == 2 and "already exists" in err
    rc, _, err = _run(capsys, "import-lerobot", tmp_path, "-o", tmp_path / "x.zarr", "--no-progress")
    assert rc == 2 and "info.json" in err
