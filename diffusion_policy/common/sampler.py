"""Fixed-length windows over the episodes of a replay buffer, padded at the episode edges.

Index building is pure and vectorized; sampling copies only what a window needs (with
``key_first_k`` only the first k frames of observation keys, the main saving for images).
Never crosses an episode boundary and never reads past the last published episode end.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np

from diffusion_policy.common.replay_buffer import ReplayBuffer


def create_indices(episode_ends: np.ndarray, sequence_length: int, pad_before: int = 0,
                   pad_after: int = 0, episode_mask: np.ndarray | None = None) -> np.ndarray:
    """Every window of ``sequence_length`` steps, as rows of
    ``(buffer_start, buffer_end, sample_start, sample_end)``: the window reads
    ``buffer[buffer_start:buffer_end]`` into ``out[sample_start:sample_end]`` and repeats the edge
    frames outside that range. Windows may start up to ``pad_before`` steps before an episode and
    end up to ``pad_after`` steps after it.
    """
    ends = np.asarray(episode_ends, dtype=np.int64)
    if sequence_length < 1:
        raise ValueError(f"sequence_length must be >= 1, got {sequence_length}")
    pad_before = int(np.clip(pad_before, 0, sequence_length - 1))
    pad_after = int(np.clip(pad_after, 0, sequence_length - 1))
    starts = np.concatenate([[0], ends[:-1]]) if len(ends) else np.zeros(0, np.int64)
    lengths = ends - starts
    if episode_mask is None:
        episode_mask = np.ones(len(ends), dtype=bool)
    episode_mask = np.asarray(episode_mask, dtype=bool)
    if episode_mask.shape != ends.shape:
        raise ValueError(f"episode_mask has shape {episode_mask.shape}, expected {ends.shape}")
    # window offsets relative to the episode start: [-pad_before, L - T + pad_after]
    n_win = np.maximum(lengths - sequence_length + pad_after + pad_before + 1, 0)
    n_win = np.where(episode_mask, n_win, 0)
    total = int(n_win.sum())
    if total == 0:
        return np.zeros((0, 4), dtype=np.int64)
    ep = np.repeat(np.arange(len(ends)), n_win)
    first = np.cumsum(n_win) - n_win
    offset = np.arange(total) - np.repeat(first, n_win) - pad_before
    ep_start, ep_len = starts[ep], lengths[ep]
    buf_start = ep_start + np.maximum(offset, 0)
    buf_end = ep_start + np.minimum(offset + sequence_length, ep_len)
    sample_start = buf_start - (ep_start + offset)
    sample_end = sample_start + (buf_end - buf_start)
    return np.stack([buf_start, buf_end, sample_start, sample_end], axis=1).astype(np.int64)


def get_val_mask(n_episodes: int, val_ratio: float, seed: int = 0) -> np.ndarray:
    """Boolean mask of validation episodes (episodes, never steps). Keeps >= 1 training episode
    and, when ``val_ratio > 0`` and there are >= 2 episodes, >= 1 validation episode."""
    mask = np.zeros(n_episodes, dtype=bool)
    if val_ratio <= 0 or n_episodes < 2:
        return mask
    n_val = int(min(max(1, round(n_episodes * val_ratio)), n_episodes - 1))
    rng = np.random.default_rng(seed)
    mask[rng.choice(n_episodes, size=n_val, replace=False)] = True
    return mask


def downsample_mask(mask: np.ndarray, max_n: int | None, seed: int = 0,
                    first: bool = False) -> np.ndarray:
    """Keep at most ``max_n`` of the True entries of ``mask`` ("train on K demos" ablations):
    a seeded random subset, or the first ``max_n`` in recording order with ``first=True``."""
    mask = np.asarray(mask, dtype=bool).copy()
    if max_n is None or mask.sum() <= max_n:
        return mask
    idx = np.flatnonzero(mask)
    keep = idx[:max_n] if first else np.sort(
        np.random.default_rng(seed).choice(idx, size=max_n, replace=False))
    out = np.zeros_like(mask)
    out[keep] = True
    return out


class SequenceSampler:
    """Windows of ``sequence_length`` steps from a :class:`ReplayBuffer`.

    ``sample_sequence(i)`` returns ``{key: (sequence_length, ...)}``, except keys in
    ``key_first_k`` which return only their first ``k`` frames ``(k, ...)`` (observations: the
    ``n_obs_steps`` frames a policy conditions on). Out-of-episode positions repeat the edge frame.
    """

    def __init__(self, replay_buffer: ReplayBuffer, sequence_length: int, pad_before: int = 0,
                 pad_after: int = 0, keys: Sequence[str] | None = None,
                 key_first_k: Mapping[str, int] | None = None,
                 episode_mask: np.ndarray | None = None):
        self.replay_buffer = replay_buffer
        self.sequence_length = int(sequence_length)
        keys = list(replay_buffer.keys()) if keys is None else list(keys)
        missing = [k for k in keys if k not in replay_buffer]
        if missing:
            raise KeyError(f"{replay_buffer.path or '<in-memory buffer>'}: no key(s) {missing} "
                           f"(has {replay_buffer.keys()}); fix the keys in shape_meta")
        self.keys = keys
        self.key_first_k = {k: int(min(v, sequence_length)) for k, v in (key_first_k or {}).items()}
        self.indices = create_indices(replay_buffer.episode_ends, self.sequence_length,
                                      pad_before, pad_after, episode_mask)
        self._arrays = {k: replay_buffer[k] for k in keys}

    def __len__(self) -> int:
        return len(self.indices)

    def sample_sequence(self, idx: int) -> dict[str, np.ndarray]:
        b0, b1, s0, s1 = (int(v) for v in self.indices[idx])
        out = {}
        for key, arr in self._arrays.items():
            n_out = self.key_first_k.get(key, self.sequence_length)
            # part of the window this key needs, in buffer coordinates
            take_end = b0 + max(min(s1, n_out) - s0, 1)
            x = np.asarray(arr[b0:min(take_end, b1)])
            lo, hi = s0, s0 + len(x)
            if lo == 0 and hi == n_out:
                out[key] = x
                continue
            seq = np.empty((n_out,) + x.shape[1:], dtype=x.dtype)
            hi_c = min(hi, n_out)
            if lo < n_out:
                seq[lo:hi_c] = x[: hi_c - lo]
                seq[:lo] = x[0]
                seq[hi_c:] = x[hi_c - lo - 1]
            else:  # the first k frames all lie in the leading pad
                seq[:] = x[0]
            out[key] = seq
        return out
