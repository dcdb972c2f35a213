"""Cell observations -> policy tensors, the one conversion the dataset and the agents share.

Images arrive ``(T, H, W, 3)`` uint8 (cells, stores) and leave ``(B, T, 3, H, W)`` float in
[0, 1]; low-dim keys leave float32 ``(B, T, D)``. Keys come from ``shape_meta``; it never guesses.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
import torch


def obs_keys(shape_meta: Mapping, kind: str | None = None) -> list[str]:
    """Observation keys of ``shape_meta`` (``kind``: ``rgb``, ``low_dim`` or None for all)."""
    obs = shape_meta["obs"]
    return [k for k, v in obs.items() if kind is None or v.get("type", "low_dim") == kind]


def images_to_float(x: np.ndarray) -> np.ndarray:
    """``(..., H, W, 3)`` uint8 -> ``(..., 3, H, W)`` float32 in [0, 1]."""
    x = np.moveaxis(np.asarray(x), -1, -3)
    return x.astype(np.float32) / 255.0 if x.dtype == np.uint8 else x.astype(np.float32)


def convert_obs(obs: Mapping[str, np.ndarray], shape_meta: Mapping, source: str = "cell"
                ) -> dict[str, np.ndarray]:
    """Pick the shape_meta keys of ``obs`` and convert them (numpy, no batch dim added).

    Raises one line naming the key when it is missing or its shape differs from shape_meta.
    """
    out = {}
    for key, spec in shape_meta["obs"].items():
        if key not in obs:
            raise KeyError(f"{source}: observation has no key {key!r} required by shape_meta "
                           f"(has {sorted(obs)}); fix task.shape_meta or the cell's cameras")
        x = np.asarray(obs[key])
        want = tuple(spec["shape"])
        if spec.get("type", "low_dim") == "rgb":
            x = images_to_float(x)
            if tuple(x.shape[-3:]) != want:
                raise ValueError(f"{source}: image {key!r} is {tuple(x.shape[-3:])} (C,H,W) but "
                                 f"shape_meta says {want}; set the camera resolution or shape_meta")
        else:
            x = x.astype(np.float32)
            if tuple(x.shape[-len(want):]) != want:
                raise ValueError(f"{source}: {key!r} has shape {tuple(x.shape[1:])} per step but "
                                 f"shape_meta says {want}; fix task.shape_meta")
        out[key] = x
    return out


def obs_to_torch(obs: Mapping[str, np.ndarray], shape_meta: Mapping, device="cpu",
                 n_obs_steps: int | None = None) -> dict[str, torch.Tensor]:
    """One cell observation ``{key: (T, ...)}`` -> batch of one ``{key: (1, T', ...)}`` tensors,
    keeping the last ``n_obs_steps`` frames when given."""
    conv = convert_obs(obs, shape_meta)
    out = {}
    for k, v in conv.items():
        if n_obs_steps is not None:
            v = v[-n_obs_steps:]
        out[k] = torch.from_numpy(np.ascontiguousarray(v)).unsqueeze(0).to(device)
    return out
