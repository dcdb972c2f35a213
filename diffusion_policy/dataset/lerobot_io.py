"""Export replay-buffer stores to LeRobot v3.0 datasets, and import them back.

Writes and reads the documented LeRobot v3.0 folder layout directly with pyarrow (Parquet) and PyAV
(MP4), so neither the ``lerobot`` package nor the Hub is needed, and nothing is ever downloaded::

    meta/info.json                     codebase_version "v3.0", fps, features, path templates
    meta/stats.json                    dataset stats (min/max/mean/std/count/q01..q99)
    meta/tasks.parquet                 task string (pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet   one row per episode: lengths, file indices,
                                       video time ranges, per-episode stats, our episode meta
    meta/chicgrasp.json                how our store keys map onto the features (for exact import)
    data/chunk-000/file-000.parquet    one row per frame: low-dim features + LeRobot's own
                                       timestamp / frame_index / episode_index / index / task_index
    videos/<feature>/chunk-CCC/file-FFF.mp4    one MP4 per camera and episode (file = episode)

Export mapping (``export_lerobot``):

* every ``(T, H, W, 3)`` uint8 key is a camera: ``observation.images.<name>``, ``<name>`` being the
  key without its ``_rgb`` suffix (``left_rgb`` -> ``observation.images.left``); encoded with
  LeRobot's defaults (AV1 by libsvtav1, yuv420p, crf 30, a key frame every 2 frames);
* ``observation.state`` = ``robot_joint_pos`` + ``jaw_state`` [+ ``robot_eef_pos``] (the float32
  ones present), dims named ``joint_0..5``, ``jaw_L``, ``jaw_R``, ``eef_x/y/z``;
* ``action`` keeps its dtype, dims named ``x, y, z, g_L, g_R`` when it has 5;
* our ``timestamp`` key becomes ``source_timestamp`` (float64, bit-exact); LeRobot's own
  ``timestamp`` is ``frame_index / fps`` as its video sync requires;
* every other low-dim key ``k`` becomes ``observation.k`` (own feature, own dtype);
* episode meta: the full JSON dict in the episodes column ``episode_meta_json`` (exact round trip),
  plus one typed column ``episode_meta/<key>`` per top-level scalar meta key (exemplar, operator,
  success, seed, ...) for tools that filter episodes;
* stats: LeRobot's algorithm (per episode: images from up to 100 evenly spaced raw frames per
  channel scaled to [0, 1], vectors per dim, quantiles from 5000-bin histograms; then the
  count-weighted aggregate), computed in float64. (lerobot-dataset 0.4.4 squares uint8 pixels
  and so reports an image std of about 0; the other values agree with it.)

Import mapping (``import_lerobot``): a folder written here comes back key for key (low-dim data
bit-exact, images through the codec, episode meta as it was). Any other v3.0 dataset maps as:
``observation.images.X`` -> ``X_rgb`` (``X`` if it already ends in ``_rgb``; ``.`` -> ``_``),
``observation.state`` -> ``state`` (or split into ``robot_joint_pos``/``jaw_state``/
``robot_eef_pos`` when its dim names are ours), ``action`` -> ``action``,
``observation.Y`` -> ``Y``, any other feature ``a.b`` -> ``a_b``, LeRobot's ``timestamp`` ->
``timestamp`` (float64); ``frame_index``/``episode_index``/``index``/``task_index`` and string
features are dropped; per-frame shape ``(1,)`` becomes a ``(T,)`` array. Episode meta:
``source: "lerobot"``, the episode's task(s), its LeRobot episode index and its scalar custom
columns.

Both directions build the result under a hidden temp name beside the target and rename it at the
end; the source is only read.
"""
from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import uuid
from fractions import Fraction
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from diffusion_policy.common.replay_buffer import ReplayBuffer, ReplayBufferError

CODEBASE_VERSION = "v3.0"
DEFAULT_REPO_ID = "chicgrasp/sim_demos"
DEFAULT_TASK = "Pick the chicken carcass up by both legs and hang it on the shackle."
DEFAULT_ROBOT_TYPE = "ur10e"

# LeRobot v3.0 layout (lerobot/datasets/utils.py)
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILE_SIZE_IN_MB = 100
VIDEO_FILE_SIZE_IN_MB = 200
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = EPISODES_DIR + "/" + CHUNK_FILE + ".parquet"
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

# ours, beside the standard files
KEYMAP_PATH = "meta/chicgrasp.json"
KEYMAP_FORMAT = "chicgrasp-replay-buffer"
EPISODE_META_JSON = "episode_meta_json"
EPISODE_META_PREFIX = "episode_meta/"
SOURCE_TIMESTAMP = "source_timestamp"
STATE_PARTS = ("robot_joint_pos", "jaw_state", "robot_eef_pos")
ACTION_NAMES = ["x", "y", "z", "g_L", "g_R"]

# video: LeRobot's encoder defaults (lerobot/datasets/video_utils.py encode_video_frames)
DEFAULT_VCODEC = "libsvtav1"
DEFAULT_CRF = 30
DEFAULT_PIX_FMT = "yuv420p"
DEFAULT_GOP = 2

# stats: LeRobot's (lerobot/datasets/compute_stats.py)
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)
NUM_QUANTILE_BINS = 5000

_STRUCTURAL_EPISODE_COLUMNS = {"episode_index", "tasks", "length", "dataset_from_index",
                               "dataset_to_index", EPISODE_META_JSON}
_STRUCTURAL_EPISODE_PREFIXES = ("data/", "videos/", "meta/episodes/", "stats/")


class LeRobotIOError(ValueError):
    """A store or dataset folder that cannot be converted; the message names the file/key and
    the fix."""


# ---------------------------------------------------------------------------------------- deps
def _deps():
    """(av, pyarrow, pyarrow.parquet), or ImportError naming the extra to install."""
    try:
        import av
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as e:
        raise ImportError(f"LeRobot import/export needs PyAV and pyarrow ({e}); install them with "
                          "pip install -e '.[lerobot]'") from None
    return av, pa, pq


def _progress(iterable, total: int, desc: str, enabled: bool):
    if not enabled:
        return iterable
    from tqdm.auto import tqdm
    return tqdm(iterable, total=total, desc=desc, unit="episode")


# --------------------------------------------------------------------------------------- stats
def _quantile_from_hist(hist: np.ndarray, edges: np.ndarray, target: float) -> float:
    cumsum = np.cumsum(hist)
    idx = int(np.searchsorted(cumsum, target))
    if idx == 0:
        return float(edges[0])
    if idx >= len(cumsum):
        return float(edges[-1])
    before = cumsum[idx - 1]
    in_bin = cumsum[idx] - before
    if in_bin == 0:
        return float(edges[idx])
    return float(edges[idx] + (target - before) / in_bin * (edges[idx + 1] - edges[idx]))


def _rows_stats(rows: np.ndarray, count: int) -> dict[str, np.ndarray]:
    """LeRobot's RunningQuantileStats over one batch ``rows`` (N, D), in float64; min/max keep an
    integer dtype."""
    keep = rows if np.issubdtype(rows.dtype, np.integer) else rows.astype(np.float64)
    x = rows.astype(np.float64)
    stats = {"min": keep.min(axis=0), "max": keep.max(axis=0), "mean": x.mean(axis=0)}
    if len(x) < 2:
        stats["std"] = x.std(axis=0)
        stats["count"] = np.array([count])
        for k in QUANTILE_KEYS:
            stats[k] = stats["mean"].copy()
        return stats
    mn, mx = x.min(axis=0), x.max(axis=0)
    stats["std"] = np.sqrt(np.maximum(0.0, (x ** 2).mean(axis=0) - stats["mean"] ** 2))
    stats["count"] = np.array([count])
    qs = np.empty((len(QUANTILES), x.shape[1]))
    for d in range(x.shape[1]):
        edges = np.linspace(mn[d] - 1e-10, mx[d] + 1e-10, NUM_QUANTILE_BINS + 1)
        hist, _ = np.histogram(x[:, d], bins=edges)
        for j, q in enumerate(QUANTILES):
            qs[j, d] = _quantile_from_hist(hist, edges, q * len(x))
    for j, k in enumerate(QUANTILE_KEYS):
        stats[k] = qs[j]
    return stats


def _sample_indices(n: int, min_samples: int = 100, max_samples: int = 10_000,
                    power: float = 0.75) -> np.ndarray:
    num = max(min(min_samples, n), min(int(n ** power), max_samples))
    return np.round(np.linspace(0, n - 1, num)).astype(int)


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of (T, H, W, 3) uint8 frames as LeRobot computes them: evenly spaced
    samples, large frames strided to ~150 px, values in [0, 1], shape (3, 1, 1); count = frames
    sampled."""
    sample = frames[_sample_indices(len(frames))]
    h, w = sample.shape[1:3]
    if max(h, w) >= 300:
        f = int(w / 150) if w > h else int(h / 150)
        sample = sample[:, ::f, ::f]
    rows = sample.reshape(-1, sample.shape[-1])
    if rows.dtype != np.uint8 or len(rows) < 2:
        st = _rows_stats(rows.astype(np.float64), len(sample))
    else:  # same numbers from the 256-value histogram of each channel (much faster)
        values = np.arange(256, dtype=np.float64)
        n_ch = rows.shape[1]
        st = {k: np.empty(n_ch) for k in ("min", "max", "mean", "std", *QUANTILE_KEYS)}
        for c in range(n_ch):
            counts = np.bincount(rows[:, c], minlength=256).astype(np.float64)
            nz = np.flatnonzero(counts)
            mn, mx = float(nz[0]), float(nz[-1])
            mean = counts @ values / len(rows)
            st["min"][c], st["max"][c], st["mean"][c] = mn, mx, mean
            st["std"][c] = np.sqrt(max(0.0, counts @ values ** 2 / len(rows) - mean ** 2))
            edges = np.linspace(mn - 1e-10, mx + 1e-10, NUM_QUANTILE_BINS + 1)
            hist, _ = np.histogram(values[nz], bins=edges, weights=counts[nz])
            for q, k in zip(QUANTILES, QUANTILE_KEYS):
                st[k][c] = _quantile_from_hist(hist, edges, q * len(rows))
        st["count"] = np.array([len(sample)])
    return {k: v if k == "count" else (v / 255.0).reshape(-1, 1, 1) for k, v in st.items()}


def vector_stats(data: np.ndarray) -> dict[str, np.ndarray]:
    """Per-dim stats of (T,) or (T, D) data as LeRobot computes them (shape (1,) or (D,))."""
    rows = data.reshape(len(data), -1)
    return _rows_stats(rows, len(data))


def aggregate_stats(stats_list: list[Mapping[str, Mapping[str, np.ndarray]]]) -> dict:
    """LeRobot's aggregate: min of mins, max of maxes, count-weighted mean, pooled variance,
    count-weighted quantiles."""
    out = {}
    for key in dict.fromkeys(k for s in stats_list for k in s):
        fts = [s[key] for s in stats_list if key in s]
        means = np.stack([np.asarray(s["mean"], dtype=np.float64) for s in fts])
        variances = np.stack([np.asarray(s["std"], dtype=np.float64) ** 2 for s in fts])
        counts = np.stack([np.asarray(s["count"]) for s in fts])
        total = counts.sum(axis=0)
        while counts.ndim < means.ndim:
            counts = np.expand_dims(counts, -1)
        mean = (means * counts).sum(axis=0) / total
        var = ((variances + (means - mean) ** 2) * counts).sum(axis=0) / total
        agg = {"min": np.min(np.stack([s["min"] for s in fts]), axis=0),
               "max": np.max(np.stack([s["max"] for s in fts]), axis=0),
               "mean": mean, "std": np.sqrt(var), "count": total}
        for q in QUANTILE_KEYS:
            if all(q in s for s in fts):
                agg[q] = (np.stack([s[q] for s in fts]) * counts).sum(axis=0) / total
        out[key] = agg
    return out


def _jsonable_stats(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in ft.items()} for k, ft in stats.items()}


# -------------------------------------------------------------------------------------- export
def _open_store(store) -> ReplayBuffer:
    if isinstance(store, ReplayBuffer):
        return store
    try:
        return ReplayBuffer.create_from_path(store, mode="r")
    except ReplayBufferError as e:
        raise LeRobotIOError(str(e)) from None


def _arrow_dtype_name(dtype: np.dtype, where: str) -> str:
    dtype = np.dtype(dtype)
    if dtype == np.bool_ or np.issubdtype(dtype, np.integer) or np.issubdtype(dtype, np.floating):
        if dtype.byteorder == ">":
            raise LeRobotIOError(f"{where}: big-endian dtype {dtype}; convert it with "
                                 ".astype(dtype.newbyteorder('='))")
        return dtype.name
    raise LeRobotIOError(f"{where}: dtype {dtype} cannot be a LeRobot feature; store numbers or "
                         "bools (drop or convert this key)")


def _dim_names(key: str, n: int) -> list[str]:
    if key == "robot_joint_pos":
        return [f"joint_{i}" for i in range(n)]
    if key == "jaw_state" and n == 2:
        return ["jaw_L", "jaw_R"]
    if key == "robot_eef_pos" and n == 3:
        return ["eef_x", "eef_y", "eef_z"]
    if key == "action" and n == len(ACTION_NAMES):
        return list(ACTION_NAMES)
    return [f"{key}_{i}" for i in range(n)]


def _plan_features(rb: ReplayBuffer, where: str):
    """(features, keymap, cameras): LeRobot features (without the default five), our key ->
    {feature, start, stop, shape, dtype}, and camera key -> feature name."""
    if "action" not in rb.keys():
        raise LeRobotIOError(f"{where}: no 'action' key (has {rb.keys()}); a LeRobot dataset needs "
                             "the commanded actions, record them as data/action (T, 5)")
    shapes = {k: tuple(rb[k].shape[1:]) for k in rb.keys()}
    dtypes = {k: np.dtype(rb[k].dtype) for k in rb.keys()}
    cams, lowdim = [], []
    for k in rb.keys():
        s = shapes[k]
        if len(s) == 3 and s[2] == 3 and dtypes[k] == np.uint8:
            cams.append(k)
        elif len(s) <= 1:
            lowdim.append(k)
        else:
            raise LeRobotIOError(f"{where}: key {k!r} has per-step shape {s} {dtypes[k]}; only "
                                 "(H, W, 3) uint8 images and (T,) / (T, D) arrays export: convert "
                                 "it (e.g. reshape to (T, D)) or drop it")
    for k in lowdim:
        _arrow_dtype_name(dtypes[k], f"{where}: key {k!r}")

    features: dict[str, dict] = {}
    keymap: dict[str, dict] = {}
    cam_names = [k[:-4] if k.endswith("_rgb") and len(k) > 4 else k for k in cams]
    if len(set(cam_names)) < len(cam_names):
        cam_names = list(cams)
    cameras = {}
    for k, name in zip(cams, cam_names):
        feat = f"observation.images.{name}"
        h, w, c = shapes[k]
        features[feat] = {"dtype": "video", "shape": [h, w, c],
                          "names": ["height", "width", "channels"]}
        keymap[k] = {"feature": feat, "shape": list(shapes[k]), "dtype": "uint8"}
        cameras[k] = feat

    parts = [k for k in STATE_PARTS
             if k in lowdim and len(shapes[k]) == 1 and dtypes[k] == np.float32]
    if parts:
        names, start = [], 0
        for k in parts:
            n = shapes[k][0]
            keymap[k] = {"feature": "observation.state", "start": start, "stop": start + n,
                         "shape": list(shapes[k]), "dtype": "float32"}
            names += _dim_names(k, n)
            start += n
        features["observation.state"] = {"dtype": "float32", "shape": [start], "names": names}

    for k in lowdim:
        if k in keymap:
            continue
        s = shapes[k]
        if k == "action":
            feat = "action"
        elif k == "timestamp":
            feat = SOURCE_TIMESTAMP
        else:
            feat = f"observation.{k}"
        n = s[0] if s else 1
        names = _dim_names(k, n) if s else None
        features[feat] = {"dtype": dtypes[k].name, "shape": [n], "names": names}
        keymap[k] = {"feature": feat, "shape": list(s), "dtype": dtypes[k].name}
        if s:
            keymap[k].update(start=0, stop=n)
    clash = set(features) & set(DEFAULT_FEATURES)
    if clash:  # cannot happen with the names above; guards future edits
        raise LeRobotIOError(f"{where}: features {sorted(clash)} clash with LeRobot's own columns")
    return features, keymap, cameras


def _resolve_fps(rb: ReplayBuffer, fps, where: str) -> int:
    if fps is not None:
        if not (isinstance(fps, (int, float)) and fps > 0 and float(fps).is_integer()):
            raise LeRobotIOError(f"{where}: fps={fps!r}; LeRobot datasets need a positive whole "
                                 "number of frames per second")
        return int(fps)
    hz = {m.get("control_hz") for m in rb.episodes_meta if m.get("control_hz") is not None}
    if len(hz) == 1:
        (value,) = hz
        if isinstance(value, (int, float)) and value > 0:
            return max(1, int(round(value)))
    if "timestamp" in rb.keys():
        diffs = [np.diff(np.asarray(rb["timestamp"][rb.get_episode_slice(i)], dtype=np.float64))
                 for i in range(rb.n_episodes)]
        diffs = np.concatenate(diffs) if diffs else np.zeros(0)
        diffs = diffs[np.isfinite(diffs) & (diffs > 0)]
        if len(diffs):
            return max(1, int(round(1.0 / float(np.median(diffs)))))
    raise LeRobotIOError(f"{where}: cannot tell the frame rate (no usable 'timestamp' key or "
                         "'control_hz' episode meta); pass fps=")


def _check_out_dir(out_dir: Path, overwrite: bool, src: Path | None, what: str) -> None:
    if src is not None:
        s, o = src.resolve(), out_dir.resolve()
        if o == s or s in o.parents or o in s.parents:
            raise LeRobotIOError(f"{out_dir}: overlaps the source {src}; write the {what} to "
                                 "another folder (the source is never modified)")
    if out_dir.exists() and not overwrite:
        raise LeRobotIOError(f"{out_dir}: already exists; pass overwrite=True or pick a new path")


def _publish(tmp: Path, out: Path) -> None:
    """Rename the finished temp folder onto ``out`` (an old ``out`` is moved aside first)."""
    old = None
    if out.exists():
        old = out.with_name(f".{out.name}.{uuid.uuid4().hex[:8]}.old")
        os.replace(out, old)
    os.replace(tmp, out)
    if old is not None:
        if old.is_dir():
            shutil.rmtree(old, ignore_errors=True)
        else:
            old.unlink()


@contextlib.contextmanager
def _keep_scheduling():
    """SVT-AV1 switches the thread that opens an encoder to SCHED_FIFO when it may (as root): put
    the caller's policy back afterwards, or a dataset export leaves the process real-time."""
    if not hasattr(os, "sched_getscheduler"):
        yield
        return
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        if os.sched_getscheduler(0) != policy or os.sched_getparam(0) != param:
            os.sched_setscheduler(0, policy, param)


def _encode_video(frames: np.ndarray, path: Path, fps: int, vcodec: str, crf, pix_fmt: str,
                  where: str) -> None:
    with _keep_scheduling():
        _encode_video_frames(frames, path, fps, vcodec, crf, pix_fmt, where)


def _encode_video_frames(frames: np.ndarray, path: Path, fps: int, vcodec: str, crf, pix_fmt: str,
                         where: str) -> None:
    av, _, _ = _deps()
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints a banner per encoder otherwise
    opts = {"g": str(DEFAULT_GOP)}
    if crf is not None:
        opts["crf"] = str(crf)
    if vcodec == "libsvtav1":
        opts["preset"] = "12"
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with av.open(str(path), "w") as out:
            stream = out.add_stream(vcodec, rate=fps, options=opts)
            stream.pix_fmt = pix_fmt
            stream.height, stream.width = frames.shape[1:3]
            for f in frames:
                for packet in stream.encode(av.VideoFrame.from_ndarray(
                        np.ascontiguousarray(f), format="rgb24")):
                    out.mux(packet)
            for packet in stream.encode():
                out.mux(packet)
    except (av.FFmpegError, ValueError) as e:
        raise LeRobotIOError(f"{where}: encoding {path.name} with {vcodec}/{pix_fmt} failed "
                             f"({type(e).__name__}: {e}); pick another vcodec= / pix_fmt= (even "
                             "image sizes suit yuv420p)") from None


def _video_info(path: Path, fps: int) -> dict:
    av, _, _ = _deps()
    with av.open(str(path)) as c:
        st = c.streams.video[0]
        pix = st.codec_context.pix_fmt or ""
        channels = 1 if "gray" in pix else 4 if ("rgba" in pix or "yuva" in pix) else 3
        return {"video.height": st.height, "video.width": st.width,
                "video.codec": st.codec.canonical_name, "video.pix_fmt": pix,
                "video.is_depth_map": False,
                "video.fps": int(st.base_rate) if st.base_rate else fps,
                "video.channels": channels, "has_audio": len(c.streams.audio) > 0}


def _meta_columns(metas: list[dict]) -> dict[str, list]:
    """Typed columns for the top-level scalar meta keys whose type agrees across episodes."""
    cols = {}
    for key in dict.fromkeys(k for m in metas for k in m):
        vals = [m.get(key) for m in metas]
        kinds = {type(v) for v in vals if v is not None}
        if not kinds or not kinds <= {bool, int, float, str}:
            continue
        if kinds == {bool} or kinds == {str} or kinds == {int}:
            cols[EPISODE_META_PREFIX + key] = vals
        elif kinds == {int, float}:
            cols[EPISODE_META_PREFIX + key] = [None if v is None else float(v) for v in vals]
    return cols


def _arrow_column(pa, values: np.ndarray, n: int):
    """numpy (T,) or (T, n) -> Arrow scalar or fixed-size-list column (as LeRobot writes)."""
    if n == 1 and values.ndim <= 2 and values.size == len(values):
        return pa.array(values.reshape(-1))
    flat = pa.array(np.ascontiguousarray(values).reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, n)


def export_lerobot(store, out_dir, *, repo_id: str = DEFAULT_REPO_ID, task: str = DEFAULT_TASK,
                   fps: float | None = None, overwrite: bool = False, progress: bool = True,
                   vcodec: str = DEFAULT_VCODEC, crf: int | None = DEFAULT_CRF,
                   pix_fmt: str = DEFAULT_PIX_FMT) -> Path:
    """Write the replay-buffer ``store`` (a path, opened read-only, or a :class:`ReplayBuffer`)
    as a LeRobot v3.0 dataset folder ``out_dir``; returns ``out_dir``.

    ``fps``: the store's frame rate; by default the ``control_hz`` episode meta, else the median
    step of its ``timestamp`` key. ``repo_id`` is only recorded (in ``meta/chicgrasp.json``); the
    folder is what ``LeRobotDataset(repo_id, root=out_dir)`` opens. ``vcodec``/``crf``/``pix_fmt``:
    PyAV encoder settings (LeRobot's defaults; ``"libx264"`` with ``"yuv444p"`` keeps colour edges
    sharper but fewer players take it). See the module docstring for the mapping.
    """
    _, pa, pq = _deps()
    out_dir = Path(out_dir)
    src_path = None if isinstance(store, ReplayBuffer) else Path(store)
    where = str(src_path) if src_path is not None else repr(store)
    if not isinstance(task, str) or not task.strip():
        raise LeRobotIOError(f"{where}: task must be a non-empty sentence, got {task!r}")
    _check_out_dir(out_dir, overwrite, src_path if src_path is not None else store.path,
                   "LeRobot dataset")
    rb = _open_store(store)
    if rb.n_episodes == 0:
        raise LeRobotIOError(f"{where}: has no episodes; record or generate demos first")
    features, keymap, cameras = _plan_features(rb, where)
    fps = _resolve_fps(rb, fps, where)
    all_features = {**features, **DEFAULT_FEATURES}
    metas = rb.episodes_meta
    try:
        json.dumps(metas)
    except TypeError as e:
        raise LeRobotIOError(f"{where}: episode meta is not JSON ({e}); fix the store's "
                             "meta/episode_meta") from None

    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.with_name(f".{out_dir.name}.{uuid.uuid4().hex[:8]}.partial")
    tmp.mkdir()
    try:
        data_writer = None
        data_file = [0, 0]  # chunk, file
        data_bytes = 0
        episode_rows: list[dict] = []
        ep_stats_list = []
        lengths = rb.episode_lengths
        frame_bytes = sum(int(np.prod(f["shape"])) * np.dtype(f["dtype"]).itemsize
                          for f in all_features.values() if f["dtype"] != "video")
        start = 0
        for ep in _progress(range(rb.n_episodes), rb.n_episodes, "export LeRobot", progress):
            n = int(lengths[ep])
            data = rb.get_episode(ep)
            chunk_v, file_v = divmod(ep, CHUNKS_SIZE)
            row: dict[str, Any] = {"episode_index": ep, "tasks": [task], "length": n}
            # videos: one file per episode and camera
            ep_stats: dict[str, dict] = {}
            for key, feat in cameras.items():
                rel = VIDEO_PATH.format(video_key=feat, chunk_index=chunk_v, file_index=file_v)
                _encode_video(data[key], tmp / rel, fps, vcodec, crf, pix_fmt,
                              f"{where}: key {key!r}, episode {ep}")
                row[f"videos/{feat}/chunk_index"] = chunk_v
                row[f"videos/{feat}/file_index"] = file_v
                row[f"videos/{feat}/from_timestamp"] = 0.0
                row[f"videos/{feat}/to_timestamp"] = n / fps
                ep_stats[feat] = image_stats(data[key])
            # frame table
            cols: dict[str, np.ndarray] = {}
            for feat, ft in features.items():
                if ft["dtype"] == "video":
                    continue
                srcs = [k for k, m in keymap.items() if m["feature"] == feat]
                parts = [np.asarray(data[k]).reshape(n, -1) for k in srcs]
                cols[feat] = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)
            frame_index = np.arange(n, dtype=np.int64)
            cols["timestamp"] = (frame_index / fps).astype(np.float32)
            cols["frame_index"] = frame_index
            cols["episode_index"] = np.full(n, ep, dtype=np.int64)
            cols["index"] = np.arange(start, start + n, dtype=np.int64)
            cols["task_index"] = np.zeros(n, dtype=np.int64)
            for feat, values in cols.items():
                ep_stats[feat] = vector_stats(values)
            table = pa.table({feat: _arrow_column(pa, v, all_features[feat]["shape"][0])
                              for feat, v in cols.items()})
            limit = DATA_FILE_SIZE_IN_MB * 2**20
            if data_writer is not None and data_bytes + n * frame_bytes > limit:
                data_writer.close()
                data_writer = None
                data_file = list(divmod(data_file[0] * CHUNKS_SIZE + data_file[1] + 1, CHUNKS_SIZE))
                data_bytes = 0
            if data_writer is None:
                path = tmp / DATA_PATH.format(chunk_index=data_file[0], file_index=data_file[1])
                path.parent.mkdir(parents=True, exist_ok=True)
                data_writer = pq.ParquetWriter(path, table.schema, compression="snappy",
                                               use_dictionary=True)
            data_writer.write_table(table)
            data_bytes += n * frame_bytes
            row["data/chunk_index"], row["data/file_index"] = data_file
            row["dataset_from_index"], row["dataset_to_index"] = start, start + n
            row[EPISODE_META_JSON] = json.dumps(metas[ep])
            episode_rows.append(row)
            ep_stats_list.append(ep_stats)
            start += n
        data_writer.close()

        # episodes table: structure, our meta, per-episode stats, own location
        meta_cols = _meta_columns(metas)
        ep_table: dict[str, list] = {k: [r[k] for r in episode_rows] for k in episode_rows[0]}
        ep_table.update(meta_cols)
        for feat in all_features:
            for stat in ep_stats_list[0][feat]:
                ep_table[f"stats/{feat}/{stat}"] = [np.asarray(s[feat][stat]).tolist()
                                                    for s in ep_stats_list]
        ep_table["meta/episodes/chunk_index"] = [0] * rb.n_episodes
        ep_table["meta/episodes/file_index"] = [0] * rb.n_episodes
        ep_path = tmp / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pydict(ep_table), ep_path, compression="snappy")

        _write_tasks(pa, pq, [task], tmp / TASKS_PATH)
        for key, feat in cameras.items():
            features[feat]["info"] = _video_info(
                tmp / VIDEO_PATH.format(video_key=feat, chunk_index=0, file_index=0), fps)
        robot_types = {m.get("robot_type") for m in metas if isinstance(m.get("robot_type"), str)}
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": robot_types.pop() if len(robot_types) == 1 else DEFAULT_ROBOT_TYPE,
            "total_episodes": rb.n_episodes,
            "total_frames": int(start),
            "total_tasks": 1,
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_SIZE_IN_MB,
            "video_files_size_in_mb": VIDEO_FILE_SIZE_IN_MB,
            "fps": fps,
            "splits": {"train": f"0:{rb.n_episodes}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if cameras else None,
            "features": {**features, **DEFAULT_FEATURES},
        }
        _write_json(info, tmp / INFO_PATH)
        _write_json(_jsonable_stats(aggregate_stats(ep_stats_list)), tmp / STATS_PATH)
        _write_json({"format": KEYMAP_FORMAT, "version": 1, "repo_id": repo_id, "fps": fps,
                     "keys": keymap}, tmp / KEYMAP_PATH)
        _publish(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _write_json(obj, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        json.dump(obj, f, indent=4, ensure_ascii=False)


def _write_tasks(pa, pq, tasks: list[str], path: Path) -> None:
    """tasks.parquet as pandas writes ``DataFrame({"task_index": ...}, index=tasks)``."""
    pandas_meta = {
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": None},
            {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": None}],
        "attributes": {}, "creator": {"library": "pyarrow", "version": pa.__version__},
        "pandas_version": "2.2.0"}
    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "__index_level_0__": pa.array(tasks, pa.string())})
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


# -------------------------------------------------------------------------------------- import
def _flatten_to_numpy(pa, col, shape: tuple[int, ...], where: str) -> np.ndarray:
    arr = col.combine_chunks() if hasattr(col, "combine_chunks") else col
    n = len(arr)
    if arr.null_count:
        raise LeRobotIOError(f"{where}: has {arr.null_count} missing values; fill them in the "
                             "dataset before importing")
    while True:
        if isinstance(arr, pa.ExtensionArray):
            arr = arr.storage
        elif (pa.types.is_list(arr.type) or pa.types.is_large_list(arr.type)
              or pa.types.is_fixed_size_list(arr.type)):
            arr = arr.flatten()
        else:
            break
    vals = arr.to_numpy(zero_copy_only=False)
    per = int(np.prod(shape)) if shape else 1
    if vals.size != n * per:
        raise LeRobotIOError(f"{where}: holds {vals.size} values for {n} frames, "
                             f"meta/info.json says shape {list(shape)}; fix its feature shape")
    return vals.reshape((n,) + tuple(shape))


def _decode_images(col, where: str) -> np.ndarray:
    import io

    from PIL import Image
    out = []
    for v in col.to_pylist():
        b = v.get("bytes") if isinstance(v, dict) else None
        if not b:
            raise LeRobotIOError(f"{where}: a frame has no embedded image bytes; re-save the "
                                 "dataset with images embedded (LeRobot embeds them on save)")
        out.append(np.asarray(Image.open(io.BytesIO(b)).convert("RGB")))
    return np.stack(out)


def _decode_episode_video(path: Path, t0: float, t1: float, fps: int, n: int,
                          where: str) -> np.ndarray:
    av, _, _ = _deps()
    if not path.exists():
        raise LeRobotIOError(f"{path}: missing video for {where}; copy the dataset's videos/ "
                             "folder too")
    half = 0.5 / fps
    frames = []
    try:
        with av.open(str(path)) as c:
            st = c.streams.video[0]
            st.thread_type = "AUTO"
            if t0 > half and st.time_base:
                c.seek(int(Fraction(t0).limit_denominator(10**6) / st.time_base),
                       stream=st, backward=True, any_frame=False)
            for i, fr in enumerate(c.decode(st)):
                t = fr.time if fr.time is not None else i / fps
                if t < t0 - half:
                    continue
                if t >= t1 - half:
                    break
                frames.append(fr.to_ndarray(format="rgb24"))
    except av.FFmpegError as e:
        raise LeRobotIOError(f"{path}: cannot decode ({type(e).__name__}: {e}); re-encode the "
                             "video (e.g. AV1 or H.264 in MP4)") from None
    if len(frames) != n:
        raise LeRobotIOError(f"{path}: {len(frames)} frames in [{t0:.3f}, {t1:.3f}) s for "
                             f"{where}, the data has {n}; re-encode the video or fix "
                             "from/to_timestamp in meta/episodes")
    return np.stack(frames)


_OUR_STATE_NAMES = {
    "robot_joint_pos": re.compile(r"joint_\d+$"),
    "jaw_state": re.compile(r"jaw_[LR]$"),
    "robot_eef_pos": re.compile(r"eef_[xyz]$"),
}


def _split_state_by_names(names) -> dict | None:
    """Our observation.state layout recognised from its dim names, else None."""
    if not isinstance(names, list) or not names or not all(isinstance(x, str) for x in names):
        return None
    out, i = {}, 0
    for key in STATE_PARTS:
        pat = _OUR_STATE_NAMES[key]
        j = i
        while j < len(names) and pat.match(names[j]):
            j += 1
        if j > i:
            out[key] = {"feature": "observation.state", "start": i, "stop": j,
                        "shape": [j - i], "dtype": "float32"}
            i = j
    return out if i == len(names) else None


def _generic_keymap(features: Mapping[str, dict], where: str) -> dict[str, dict]:
    keymap: dict[str, dict] = {}

    def put(key, spec):
        if key in keymap:
            raise LeRobotIOError(f"{where}: features {keymap[key]['feature']!r} and "
                                 f"{spec['feature']!r} both map to key {key!r}; rename one in "
                                 "meta/info.json")
        keymap[key] = spec

    for feat, ft in features.items():
        dtype, shape = ft.get("dtype"), tuple(ft.get("shape") or ())
        if feat in ("frame_index", "episode_index", "index", "task_index") or dtype == "string":
            continue
        if dtype in ("video", "image"):
            base = feat.removeprefix("observation.images.").removeprefix("observation.")
            base = base.replace(".", "_")
            put(base if base.endswith("_rgb") else base + "_rgb",
                {"feature": feat, "shape": list(shape), "dtype": "uint8"})
            continue
        if feat == "timestamp":
            put("timestamp", {"feature": feat, "shape": [], "dtype": "float64"})
            continue
        if feat == "observation.state":
            split = _split_state_by_names(ft.get("names"))
            if split is not None and dtype == "float32":
                for k, spec in split.items():
                    put(k, spec)
                continue
            key = "state"
        elif feat.startswith("observation."):
            key = feat.removeprefix("observation.").replace(".", "_")
        else:
            key = feat.replace(".", "_")
        spec = {"feature": feat, "shape": [] if shape == (1,) else list(shape), "dtype": dtype}
        put(key, spec)
    return keymap


def _episode_table(pa, pq, root: Path):
    paths = sorted((root / EPISODES_DIR).glob("*/*.parquet"))
    if not paths:
        raise LeRobotIOError(f"{root / EPISODES_DIR}: no episode tables "
                             "(chunk-*/file-*.parquet); the dataset is incomplete, copy its "
                             "meta/episodes folder")
    tables = []
    for p in paths:
        t = pq.read_table(p)
        tables.append(t.select([c for c in t.column_names if not c.startswith("stats/")]))
    t = pa.concat_tables(tables, promote_options="permissive")
    rows = t.to_pylist()
    rows.sort(key=lambda r: r["episode_index"])
    return rows


def _generic_meta(row: dict) -> dict:
    meta = {"source": "lerobot", "lerobot_episode_index": int(row["episode_index"])}
    tasks = row.get("tasks") or []
    if len(tasks) == 1:
        meta["task"] = tasks[0]
    elif tasks:
        meta["tasks"] = list(tasks)
    for k, v in row.items():
        if k in _STRUCTURAL_EPISODE_COLUMNS or k.startswith(_STRUCTURAL_EPISODE_PREFIXES):
            continue
        if v is None or not isinstance(v, (bool, int, float, str)):
            continue
        meta[k.removeprefix(EPISODE_META_PREFIX)] = v
    return meta


def import_lerobot(root, out_store, *, overwrite: bool = False,
                   progress: bool = True) -> ReplayBuffer:
    """Read the LeRobot v3.0 dataset folder ``root`` into a new zarr replay-buffer store
    ``out_store`` (built under a temp name, then renamed); returns it opened with mode "a".

    A folder written by :func:`export_lerobot` comes back with the original keys, dtypes, shapes
    and episode meta; any other v3.0 folder maps as the module docstring describes.
    """
    _, pa, pq = _deps()
    root, out_store = Path(root), Path(out_store)
    info_path = root / INFO_PATH
    if not root.is_dir() or not info_path.is_file():
        raise LeRobotIOError(f"{root}: not a LeRobot dataset (no {INFO_PATH}); point root at the "
                             "folder that holds meta/, data/ and videos/")
    try:
        info = json.loads(info_path.read_text())
        features = info["features"]
        version = str(info["codebase_version"])
        fps = info["fps"]
    except (ValueError, KeyError, TypeError) as e:
        raise LeRobotIOError(f"{info_path}: unreadable LeRobot info ({type(e).__name__}: {e}); "
                             "restore the dataset's meta/info.json") from None
    if not version.startswith("v3."):
        raise LeRobotIOError(f"{info_path}: codebase_version {version} is not supported (v3.x "
                             "only); convert it with LeRobot's convert_dataset_v21_to_v30 first")
    if not isinstance(fps, (int, float)) or fps <= 0:
        raise LeRobotIOError(f"{info_path}: fps is {fps!r}; set it to the dataset's frame rate")
    _check_out_dir(out_store, overwrite, root, "replay buffer")

    keymap_path = root / KEYMAP_PATH
    ours = False
    if keymap_path.is_file():
        try:
            side = json.loads(keymap_path.read_text())
            ours = side.get("format") == KEYMAP_FORMAT
            keymap = side["keys"] if ours else None
        except (ValueError, KeyError, AttributeError) as e:
            raise LeRobotIOError(f"{keymap_path}: unreadable key map ({type(e).__name__}); "
                                 "delete it to import with the generic mapping") from None
    if not ours:
        keymap = _generic_keymap(features, str(root))
    for key, spec in keymap.items():
        if spec.get("feature") not in features:
            raise LeRobotIOError(f"{keymap_path}: key {key!r} maps to feature "
                                 f"{spec.get('feature')!r}, which meta/info.json lacks; delete "
                                 "the key map to import with the generic mapping")
    if not keymap:
        raise LeRobotIOError(f"{info_path}: no importable features; nothing to write")

    episodes = _episode_table(pa, pq, root)
    data_paths = sorted((root / "data").glob("*/*.parquet"))
    if not data_paths:
        raise LeRobotIOError(f"{root / 'data'}: no frame tables (chunk-*/file-*.parquet); copy "
                             "the dataset's data folder")
    wanted = sorted({s["feature"] for s in keymap.values()
                     if features[s["feature"]]["dtype"] != "video"})
    tables = []
    for p in data_paths:
        cols = pq.read_schema(p).names
        missing = [c for c in wanted + ["episode_index", "frame_index"] if c not in cols]
        if missing:
            raise LeRobotIOError(f"{p}: no column(s) {missing}; the frame table must hold every "
                                 "non-video feature of meta/info.json")
        tables.append(pq.read_table(p, columns=wanted + ["episode_index", "frame_index"]))
    table = pa.concat_tables(tables)
    ep_col = np.asarray(table.column("episode_index").to_numpy(), dtype=np.int64)
    order = np.lexsort((np.asarray(table.column("frame_index").to_numpy()), ep_col))
    ep_sorted = ep_col[order]
    columns: dict[str, np.ndarray] = {}
    for feat in wanted:
        ft = features[feat]
        col = table.column(feat)
        if ft["dtype"] == "image":
            columns[feat] = _decode_images(col.take(pa.array(order)), f"{root}: feature {feat!r}")
        else:
            arr = _flatten_to_numpy(pa, col, tuple(ft["shape"]), f"{root}: feature {feat!r}")
            columns[feat] = arr[order]

    from diffusion_policy.dataset.store_ops import new_store

    with new_store(out_store, {}, len(episodes), "import LeRobot", progress) as (rb, bar):
        for row in episodes:
            e = int(row["episode_index"])
            lo, hi = np.searchsorted(ep_sorted, [e, e + 1])
            n = int(hi - lo)
            length = row.get("length")
            if n == 0 or (length is not None and int(length) != n):
                raise LeRobotIOError(f"{root}: episode {e} has {n} frames in data/ but length "
                                     f"{length} in meta/episodes; the dataset is inconsistent, "
                                     "re-export it")
            ep_data = {}
            videos: dict[str, np.ndarray] = {}
            for key, spec in keymap.items():
                feat = spec["feature"]
                ft = features[feat]
                if ft["dtype"] == "video":
                    if feat not in videos:
                        vkey = f"videos/{feat}"
                        rel = info.get("video_path") or VIDEO_PATH
                        try:
                            path = root / rel.format(video_key=feat,
                                                     chunk_index=row[f"{vkey}/chunk_index"],
                                                     file_index=row[f"{vkey}/file_index"])
                            t0 = float(row.get(f"{vkey}/from_timestamp") or 0.0)
                            t1 = row.get(f"{vkey}/to_timestamp")
                            t1 = float(t1) if t1 is not None else t0 + n / fps
                        except KeyError as k:
                            raise LeRobotIOError(f"{root / EPISODES_DIR}: no column {k} for "
                                                 f"episode {e}; the episodes table must locate "
                                                 "each video") from None
                        videos[feat] = _decode_episode_video(
                            path, t0, t1, int(round(fps)), n, f"episode {e}, {feat}")
                    arr = videos[feat]
                else:
                    arr = columns[feat][lo:hi]
                    if "start" in spec:
                        arr = arr.reshape(n, -1)[:, spec["start"]:spec["stop"]]
                dtype = np.dtype(spec.get("dtype") or arr.dtype)
                ep_data[key] = np.ascontiguousarray(arr.reshape((n,) + tuple(spec["shape"])),
                                                    dtype=dtype)
            if ours and row.get(EPISODE_META_JSON):
                meta = json.loads(row[EPISODE_META_JSON])
            else:
                meta = _generic_meta(row)
            rb.add_episode(ep_data, meta)
            bar.update(1)
        if out_store.exists() and not overwrite:  # appeared meanwhile
            raise LeRobotIOError(f"{out_store}: already exists; pass overwrite=True or pick a "
                                 "new path")
    return ReplayBuffer.create_from_path(out_store, mode="a")
