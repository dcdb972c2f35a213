"""Replay buffer -> training batches: ``{"obs": {key: (n_obs_steps, ...)}, "action": (horizon, 5)}``.

One dataset for every policy and both observation kinds (images and low-dim): ``shape_meta``
says which keys to read and how. Train/validation split by episode; the normalizer is fitted on
training episodes only. Images go through the same conversion as a live cell observation
(``common/obs.py``). Items are pure functions of their index (no randomness here: augmentation
happens in the policy's encoder), so resume and DataLoader workers stay reproducible.
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from diffusion_policy.action import JAWS
from diffusion_policy.common.obs import convert_obs
from diffusion_policy.common.replay_buffer import ReplayBuffer
from diffusion_policy.common.sampler import SequenceSampler, downsample_mask, get_val_mask

OBS_TYPES = ("rgb", "low_dim")
ACTION_KEY = "action"
# low-dim observation keys that hold 0/1 bits: normalized with fixed 0 -> -1, 1 -> +1
BIT_KEYS = ("jaw_state",)


class DatasetConfigError(ValueError):
    """shape_meta and the demonstration store disagree (missing key, wrong shape or type)."""


def _as_dict(x) -> dict:
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(x, DictConfig):
            return OmegaConf.to_container(x, resolve=True)
    except ImportError:  # pragma: no cover - omegaconf is a dependency
        pass
    return copy.deepcopy(dict(x))


def store_cell_version(replay_buffer, source: str = "store") -> int | None:
    """The simulated cell version a store's episodes were recorded on (episode meta
    ``cell_version``); ``None`` for stores with no simulated episodes (real demonstrations).
    Episodes from different cell versions in one store raise one line."""
    versions = {m.get("cell_version", 1) for m in replay_buffer.episodes_meta
                if str(m.get("source", "")).startswith("sim")}
    if len(versions) > 1:
        raise DatasetConfigError(f"{source}: episodes from simulated cell versions {sorted(versions)} are "
                                 f"mixed in one store; regenerate the old ones or split the store by version")
    return versions.pop() if versions else None


def store_cell_overrides(replay_buffer, source: str = "store") -> dict:
    """The sim cell overrides a store's simulated episodes were recorded with (episode meta
    ``cell_overrides``, ``generate_sim_demos --cell``); ``{}`` when none were given. Episodes
    recorded with different overrides in one store raise one line."""
    import json

    seen = {json.dumps(m.get("cell_overrides") or {}, sort_keys=True)
            for m in replay_buffer.episodes_meta if str(m.get("source", "")).startswith("sim")}
    if len(seen) > 1:
        raise DatasetConfigError(f"{source}: episodes recorded with different sim cell overrides "
                                 f"({', '.join(sorted(seen))}) are mixed in one store; split it so "
                                 "one store holds one cell")
    return json.loads(seen.pop()) if seen else {}


def validate_shape_meta(shape_meta: Mapping, store_path: str | Path) -> dict:
    """Check shape_meta against the store's arrays; return it as a plain dict.

    Raises one :class:`DatasetConfigError` naming the store, the key and the fix.
    """
    meta = _as_dict(shape_meta)
    path = Path(store_path)
    if "obs" not in meta or ACTION_KEY not in meta:
        raise DatasetConfigError(f"shape_meta needs 'obs' and 'action' entries (got "
                                 f"{sorted(meta)}); see config/task/chicken_sim_image.yaml")
    rb = ReplayBuffer.create_from_path(path, mode="r")
    if rb.n_episodes == 0:
        raise DatasetConfigError(f"{path}: the store holds no published episode; record or "
                                 f"generate demonstrations first")
    available = {k: tuple(rb[k].shape[1:]) for k in rb.keys()}

    def need(key: str, expected_step_shape: tuple, what: str, fix: str) -> None:
        if key not in available:
            raise DatasetConfigError(
                f"{path}: shape_meta {what} key {key!r} is not in the store (data/ has "
                f"{sorted(available)}); remove {key!r} from the task's shape_meta.{what} or use "
                f"a store recorded with it")
        if available[key] != expected_step_shape:
            raise DatasetConfigError(
                f"{path}: data/{key} has per-step shape {list(available[key])} but shape_meta "
                f"{what} {key!r} expects {list(expected_step_shape)}; {fix}")

    for key, attr in meta["obs"].items():
        kind = attr.get("type", "low_dim")
        shape = tuple(int(s) for s in attr["shape"])
        if kind not in OBS_TYPES:
            raise DatasetConfigError(f"shape_meta.obs.{key}.type is {kind!r}; use one of "
                                     f"{OBS_TYPES}")
        fix = f"set shape_meta.obs.{key}.shape in the task config to match the store"
        if kind == "rgb":
            if len(shape) != 3 or shape[0] != 3:
                raise DatasetConfigError(f"shape_meta.obs.{key}.shape is {list(shape)}; an rgb "
                                         f"key needs [3, H, W]")
            need(key, (shape[1], shape[2], 3), "obs", fix)
            if rb[key].dtype != np.uint8:
                raise DatasetConfigError(f"{path}: data/{key} is {rb[key].dtype}, rgb keys must "
                                         f"be stored as uint8 (T, H, W, 3)")
        else:
            need(key, shape, "obs", fix)
    act_shape = tuple(int(s) for s in meta[ACTION_KEY]["shape"])
    need(ACTION_KEY, act_shape, "action", "the action is [x, y, z, g_L, g_R]: set "
                                          "shape_meta.action.shape to [5]")
    return meta


class ReplayDataset(torch.utils.data.Dataset):
    """Sequence windows of a demonstration store, shaped for :class:`Policy.compute_loss`.

    ``horizon`` action steps per item, the first ``n_obs_steps`` observation frames.
    ``pad_before`` defaults to ``n_obs_steps - 1`` as in diffusion_policy; ``pad_after`` to
    ``max(n_action_steps - 1, horizon - n_obs_steps)``, so that every frame of an episode is the
    current observation of some window (actions past the end repeat the last one). ChicGrasp
    episodes end at the hand-over to the scripted rehang, and their last frames (the second jaw
    closing, both jaws held) are the ones the policy must get right; diffusion_policy's
    ``n_action_steps - 1`` never shows the last ``horizon - n_obs_steps - n_action_steps + 1`` of
    them (7 of a 16-step horizon), and policies trained that way reopened the second jaw.
    ``max_train_episodes`` keeps a seeded subset of the training episodes (demo-count
    ablations); validation episodes are never used for training or the normalizer.
    """

    def __init__(self, zarr_path: str, shape_meta: Mapping, horizon: int, n_obs_steps: int,
                 n_action_steps: int | None = None, pad_before: int | None = None,
                 pad_after: int | None = None, val_ratio: float = 0.0, seed: int = 42,
                 max_train_episodes: int | None = None):
        self.zarr_path = str(zarr_path)
        self.shape_meta = validate_shape_meta(shape_meta, zarr_path)
        self.horizon = int(horizon)
        self.n_obs_steps = int(n_obs_steps)
        n_action_steps = int(n_action_steps) if n_action_steps is not None else 1
        self.pad_before = self.n_obs_steps - 1 if pad_before is None else int(pad_before)
        self.pad_after = (max(n_action_steps - 1, self.horizon - self.n_obs_steps)
                          if pad_after is None else int(pad_after))
        self.obs_keys = list(self.shape_meta["obs"].keys())
        self.rgb_keys = [k for k in self.obs_keys if self.shape_meta["obs"][k].get("type") == "rgb"]
        self.lowdim_keys = [k for k in self.obs_keys if k not in self.rgb_keys]

        self.replay_buffer = ReplayBuffer.copy_from_path(zarr_path,
                                                         keys=self.obs_keys + [ACTION_KEY])
        n_episodes = self.replay_buffer.n_episodes
        self.cell_version = store_cell_version(self.replay_buffer, self.zarr_path)
        self.cell_overrides = store_cell_overrides(self.replay_buffer, self.zarr_path)
        self.val_mask = get_val_mask(n_episodes, val_ratio, seed)
        self.train_mask = downsample_mask(~self.val_mask, max_train_episodes, seed)
        self._mask = self.train_mask
        self.sampler = self._make_sampler(self.train_mask)

    def _make_sampler(self, mask: np.ndarray) -> SequenceSampler:
        return SequenceSampler(self.replay_buffer, sequence_length=self.horizon,
                               pad_before=self.pad_before, pad_after=self.pad_after,
                               keys=self.obs_keys + [ACTION_KEY],
                               key_first_k={k: self.n_obs_steps for k in self.obs_keys},
                               episode_mask=mask)

    @property
    def n_train_episodes(self) -> int:
        return int(self.train_mask.sum())

    @property
    def n_val_episodes(self) -> int:
        return int(self.val_mask.sum())

    def get_validation_dataset(self) -> "ReplayDataset":
        val = copy.copy(self)
        val._mask = self.val_mask
        val.sampler = self._make_sampler(self.val_mask)
        return val

    def _masked_steps(self, key: str) -> np.ndarray:
        """All steps of ``key`` in the episodes of this split (normalizer statistics)."""
        ends = self.replay_buffer.episode_ends
        starts = np.concatenate([[0], ends[:-1]])
        arr = self.replay_buffer[key]
        parts = [arr[s:e] for s, e, m in zip(starts, ends, self.train_mask) if m]
        return np.concatenate(parts, axis=0) if parts else np.asarray(arr[:0])

    def get_normalizer(self):
        """LinearNormalizer: limits for action xyz and low-dim obs, fixed 0/1 -> -1/+1 for the jaw
        bits (action g_L, g_R and ``jaw_state``), [0, 1] -> [-1, 1] for rgb keys."""
        from diffusion_policy.common.normalizer import LinearNormalizer

        data = {ACTION_KEY: self._masked_steps(ACTION_KEY)}
        for k in self.lowdim_keys:
            data[k] = self._masked_steps(k)
        for k in self.rgb_keys:
            data[k] = None  # fixed map, nothing to fit
        jaw_ranges = {dim: (0.0, 1.0) for dim in range(JAWS.start, JAWS.stop)}
        return LinearNormalizer().fit(data, mode="limits", fixed_ranges={ACTION_KEY: jaw_ranges},
                                      bit_keys=[k for k in self.lowdim_keys if k in BIT_KEYS],
                                      image_keys=self.rgb_keys)

    def get_all_actions(self) -> torch.Tensor:
        return torch.from_numpy(self._masked_steps(ACTION_KEY).astype(np.float32))

    def __len__(self) -> int:
        return len(self.sampler)

    def __getitem__(self, idx: int) -> dict:
        sample = self.sampler.sample_sequence(idx)
        obs = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in
               convert_obs(sample, self.shape_meta, source=self.zarr_path).items()}
        action = torch.from_numpy(np.ascontiguousarray(sample[ACTION_KEY], dtype=np.float32))
        return {"obs": obs, ACTION_KEY: action}

