"""Replay-buffer throughput: disk appends of image episodes, and sequence sampling speed.

Prints appends/s of a 300-step episode with three 96x96 cameras to disk, and sequences/s sampled
(horizon 16, two observation frames, three cameras) from a 50-episode buffer in memory and on
disk, single process (one core). Target: >= 2,000 sequences/s from memory.
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from diffusion_policy.common.replay_buffer import ReplayBuffer
from diffusion_policy.common.sampler import SequenceSampler

CAMERAS = ("eye_in_hand_rgb", "left_rgb", "right_rgb")


def make_episode(rng, n_steps: int, hw: int) -> dict:
    # camera-like images: smooth gradients + noise compress like real frames, unlike pure noise
    base = np.linspace(0, 200, hw * hw * 3).reshape(hw, hw, 3).astype(np.uint8)
    ep = {}
    for cam in CAMERAS:
        noise = rng.integers(0, 40, size=(n_steps, hw, hw, 3), dtype=np.uint8)
        ep[cam] = base[None] + noise
    ep["action"] = rng.normal(size=(n_steps, 5)).astype(np.float32)
    ep["robot_joint_pos"] = rng.normal(size=(n_steps, 6)).astype(np.float32)
    ep["robot_eef_pos"] = rng.normal(size=(n_steps, 3)).astype(np.float32)
    ep["jaw_state"] = (rng.random((n_steps, 2)) > 0.5).astype(np.float32)
    ep["timestamp"] = np.arange(n_steps) * 0.1
    return ep


def bench_sampling(rb: ReplayBuffer, n: int, horizon: int, n_obs: int, seed: int,
                   copy: bool = False) -> float:
    """Sequences/s; ``copy`` materializes every array (windows inside an episode are views)."""
    obs_keys = list(CAMERAS) + ["robot_joint_pos", "jaw_state"]
    sampler = SequenceSampler(rb, horizon, pad_before=n_obs - 1, pad_after=horizon - n_obs,
                              keys=obs_keys + ["action"], key_first_k={k: n_obs for k in obs_keys})
    idx = np.random.default_rng(seed).integers(0, len(sampler), size=n)
    sampler.sample_sequence(int(idx[0]))  # warm caches
    t0 = time.perf_counter()
    for i in idx:
        seq = sampler.sample_sequence(int(i))
        if copy:
            seq = {k: np.array(v) for k, v in seq.items()}
    return n / (time.perf_counter() - t0)


def main():
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=50, help="episodes in the sampled buffer")
    p.add_argument("--steps", type=int, default=300, help="steps per episode")
    p.add_argument("--image-size", type=int, default=96)
    p.add_argument("--appends", type=int, default=5, help="timed disk appends")
    p.add_argument("--samples", type=int, default=5000, help="sequences timed per backend")
    p.add_argument("--horizon", type=int, default=16)
    p.add_argument("--n-obs-steps", type=int, default=2)
    p.add_argument("--dir", type=Path, default=None, help="scratch directory (default: tmp)")
    args = p.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    tmp = Path(tempfile.mkdtemp(dir=args.dir))
    try:
        eps = [make_episode(rng, args.steps, args.image_size) for _ in range(args.episodes)]
        mb = sum(v.nbytes for v in eps[0].values()) / 2**20
        disk = ReplayBuffer.create_empty_zarr(tmp / "bench.zarr")
        times = []
        for ep in tqdm(eps, desc="append to disk"):
            t0 = time.perf_counter()
            disk.add_episode(ep, meta={"exemplar": "chi_1"})
            times.append(time.perf_counter() - t0)
        t_app = float(np.median(times[: max(args.appends, 1)]))
        size_mb = sum(f.stat().st_size for f in (tmp / "bench.zarr").rglob("*") if f.is_file())
        mem = ReplayBuffer.create_empty_numpy()
        for ep in eps:
            mem.add_episode(ep)
        disk_ro = ReplayBuffer.create_from_path(tmp / "bench.zarr", mode="r")
        t0 = time.perf_counter()
        loaded = ReplayBuffer.copy_from_path(tmp / "bench.zarr")
        t_load = time.perf_counter() - t0
        r_mem = bench_sampling(mem, args.samples, args.horizon, args.n_obs_steps, 1)
        r_copy = bench_sampling(mem, args.samples, args.horizon, args.n_obs_steps, 1, copy=True)
        r_loaded = bench_sampling(loaded, args.samples, args.horizon, args.n_obs_steps, 1)
        r_disk = bench_sampling(disk_ro, max(args.samples // 10, 100), args.horizon,
                                args.n_obs_steps, 1)
        print(f"\nreplay buffer benchmark ({args.episodes} episodes x {args.steps} steps, "
              f"3 cameras {args.image_size}x{args.image_size}, one process)")
        print(f"  episode size           {mb:8.1f} MB raw, whole store {size_mb / 2**20:.1f} MB on disk")
        print(f"  disk append            {1 / t_app:8.2f} episodes/s "
              f"({t_app * 1000:.0f} ms per {args.steps}-step episode, {mb / t_app:.0f} MB/s)")
        print(f"  load disk -> memory    {t_load:8.2f} s")
        print(f"  sample from memory     {r_mem:8.0f} sequences/s "
              f"(horizon {args.horizon}, {args.n_obs_steps} obs frames)  target >= 2000: "
              f"{'met' if r_mem >= 2000 else 'NOT met'}")
        print(f"  sample + copy, memory  {r_copy:8.0f} sequences/s (every array materialized)")
        print(f"  sample after load      {r_loaded:8.0f} sequences/s")
        print(f"  sample from disk       {r_disk:8.0f} sequences/s "
              f"(memory is {r_mem / r_disk:.1f}x faster)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
