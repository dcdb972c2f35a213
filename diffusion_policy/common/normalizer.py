"""Per-key affine normalization ``y = x * scale + offset``, saved with the policy's weights.

Fit on the training data (limits -> [-1, 1], or gaussian); images map from [0, 1] (or uint8);
jaw bits use a fixed map 0 -> -1, 1 -> +1 so the paper's ``sigmoid(g) > 0.5`` is ``g > 0`` in
normalized space. Works on numpy arrays and torch tensors; the state is plain tensors, so it
rides in safetensors checkpoints. Never fits on validation data (the dataset decides what it sees).
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import torch
from torch import nn


def _to_numpy2d(x, last_n_dims: int) -> np.ndarray:
    x = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    x = x.astype(np.float64)
    d = int(np.prod(x.shape[len(x.shape) - last_n_dims:])) if last_n_dims else 1
    return x.reshape(-1, d)


class SingleFieldLinearNormalizer(nn.Module):
    """Normalizer of one field: ``scale``/``offset`` over the last dimension(s), plus the input
    statistics of the fit (min, max, mean, std) for inspection."""

    def __init__(self, scale=None, offset=None, stats: Mapping | None = None):
        super().__init__()
        scale = torch.ones(1) if scale is None else torch.as_tensor(scale, dtype=torch.float32)
        offset = torch.zeros_like(scale) if offset is None else torch.as_tensor(
            offset, dtype=torch.float32)
        self.register_buffer("scale", scale.clone())
        self.register_buffer("offset", offset.clone())
        for name in ("input_min", "input_max", "input_mean", "input_std"):
            v = None if stats is None else stats.get(name)
            self.register_buffer(name, torch.as_tensor(v, dtype=torch.float32).clone()
                                 if v is not None else torch.zeros_like(self.scale))

    # ---------------------------------------------------------------- constructors
    @classmethod
    def fit(cls, data, mode: str = "limits", output_min: float = -1.0, output_max: float = 1.0,
            range_eps: float = 1e-4, last_n_dims: int = 1,
            fixed_ranges: Mapping[int, tuple[float, float]] | None = None
            ) -> "SingleFieldLinearNormalizer":
        """Fit on ``data`` (..., D). ``mode``: ``limits`` maps [min, max] -> [output_min,
        output_max]; ``gaussian`` maps to zero mean, unit std. A dimension whose range (or std)
        is below ``range_eps`` is not scaled, only centred (no division by ~0).
        ``fixed_ranges``: ``{dim: (lo, hi)}`` dimensions mapped from a fixed input range instead
        of the data (jaw bits: ``(0, 1)``), so a jaw that never moves still maps 0 -> -1, 1 -> 1.
        """
        if mode not in ("limits", "gaussian"):
            raise ValueError(f"normalizer mode must be 'limits' or 'gaussian', got {mode!r}")
        x = _to_numpy2d(data, last_n_dims)
        if len(x) == 0:
            raise ValueError("cannot fit a normalizer on empty data")
        if not np.all(np.isfinite(x)):
            raise ValueError("cannot fit a normalizer on data with NaN or inf values")
        lo, hi = x.min(0), x.max(0)
        mean, std = x.mean(0), x.std(0)
        if mode == "limits":
            rng = hi - lo
            const = rng < range_eps
            scale = np.where(const, 1.0, (output_max - output_min) / np.where(const, 1.0, rng))
            offset = np.where(const, (output_max + output_min) / 2 - lo,
                              output_min - scale * lo)
        else:
            const = std < range_eps
            scale = np.where(const, 1.0, 1.0 / np.where(const, 1.0, std))
            offset = -mean * scale
        for dim, (a, b) in (fixed_ranges or {}).items():
            s = (output_max - output_min) / (b - a)
            scale[dim], offset[dim] = s, output_min - s * a
        stats = dict(input_min=lo, input_max=hi, input_mean=mean, input_std=std)
        return cls(scale, offset, stats)

    @classmethod
    def create_identity(cls, dim: int = 1) -> "SingleFieldLinearNormalizer":
        return cls(torch.ones(dim), torch.zeros(dim))

    @classmethod
    def create_image(cls, input_range: tuple[float, float] = (0.0, 1.0)
                     ) -> "SingleFieldLinearNormalizer":
        """Images from ``input_range`` ((0, 1) floats, or (0, 255) for uint8) to [-1, 1]."""
        a, b = input_range
        s = 2.0 / (b - a)
        return cls(torch.tensor([s]), torch.tensor([-1.0 - s * a]),
                   dict(input_min=[a], input_max=[b], input_mean=[(a + b) / 2],
                        input_std=[(b - a) / np.sqrt(12)]))

    @classmethod
    def create_bits(cls, dim: int) -> "SingleFieldLinearNormalizer":
        """Binary fields (jaw_state): 0 -> -1, 1 -> +1 in every dimension."""
        return cls(torch.full((dim,), 2.0), torch.full((dim,), -1.0),
                   dict(input_min=np.zeros(dim), input_max=np.ones(dim),
                        input_mean=np.full(dim, 0.5), input_std=np.full(dim, 0.5)))

    # ---------------------------------------------------------------- apply
    def _affine(self, x, forward: bool):  # not `_apply`: nn.Module.to() calls _apply(fn)
        if isinstance(x, torch.Tensor):
            scale = self.scale.to(device=x.device)
            offset = self.offset.to(device=x.device)
            xf = x if x.is_floating_point() else x.float()
            scale, offset = scale.to(xf.dtype), offset.to(xf.dtype)
        else:
            xf = np.asarray(x)
            xf = xf if np.issubdtype(xf.dtype, np.floating) else xf.astype(np.float32)
            scale = self.scale.cpu().numpy().astype(xf.dtype)
            offset = self.offset.cpu().numpy().astype(xf.dtype)
        n = scale.shape[0]
        if n != 1:
            shape = xf.shape
            if int(np.prod(shape[-1:])) != n:
                # fields normalized over several trailing dims are flattened first
                xf = xf.reshape(*shape[:-1], -1) if n == shape[-1] else xf.reshape(-1, n)
            out = xf * scale + offset if forward else (xf - offset) / scale
            return out.reshape(shape)
        return xf * scale + offset if forward else (xf - offset) / scale

    def normalize(self, x):
        return self._affine(x, True)

    def unnormalize(self, x):
        return self._affine(x, False)

    def forward(self, x):
        return self.normalize(x)

    def get_input_stats(self) -> dict[str, torch.Tensor]:
        return dict(min=self.input_min, max=self.input_max, mean=self.input_mean,
                    std=self.input_std)


class LinearNormalizer(nn.Module):
    """A dict of :class:`SingleFieldLinearNormalizer`, one per key (``action``, obs keys)."""

    def __init__(self):
        super().__init__()
        self.params = nn.ModuleDict()

    def fit(self, data: Mapping[str, object], mode: str = "limits",
            fixed_ranges: Mapping[str, Mapping[int, tuple[float, float]]] | None = None,
            bit_keys: Sequence[str] = (), image_keys: Sequence[str] = (),
            mode_per_key: Mapping[str, str] | None = None, **kwargs) -> "LinearNormalizer":
        """Fit every key of ``data``. ``bit_keys`` get the fixed 0/1 -> -1/+1 map,
        ``image_keys`` the [0, 1] -> [-1, 1] map, others ``mode`` (per-key override with
        ``mode_per_key``) with optional per-dimension ``fixed_ranges[key]``."""
        for key, value in data.items():
            if key in image_keys:
                self.params[key] = SingleFieldLinearNormalizer.create_image()
            elif key in bit_keys:
                self.params[key] = SingleFieldLinearNormalizer.create_bits(np.shape(value)[-1])
            else:
                self.params[key] = SingleFieldLinearNormalizer.fit(
                    value, mode=(mode_per_key or {}).get(key, mode),
                    fixed_ranges=(fixed_ranges or {}).get(key), **kwargs)
        return self

    def __getitem__(self, key: str) -> SingleFieldLinearNormalizer:
        if key not in self.params:
            raise KeyError(f"normalizer has no key {key!r} (has {list(self.params)}); fit it on a "
                           "dataset that contains this key")
        return self.params[key]

    def __setitem__(self, key: str, value: SingleFieldLinearNormalizer) -> None:
        self.params[key] = value

    def __contains__(self, key: str) -> bool:
        return key in self.params

    def keys(self):
        return self.params.keys()

    def normalize(self, x: Mapping) -> dict:
        return {k: self[k].normalize(v) for k, v in x.items()}

    def unnormalize(self, x: Mapping) -> dict:
        return {k: self[k].unnormalize(v) for k, v in x.items()}

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing_keys,
                              unexpected_keys, error_msgs):
        # A fresh normalizer is empty: create the fields the state names (also when nested in a
        # policy, whose load_state_dict reaches us through this hook before our children).
        head = prefix + "params."
        for k in state_dict:
            if k.startswith(head) and k.endswith(".scale"):
                key = k[len(head):-len(".scale")]
                if key not in self.params:
                    n = state_dict[k].shape
                    self.params[key] = SingleFieldLinearNormalizer(torch.ones(n), torch.zeros(n))
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing_keys,
                                      unexpected_keys, error_msgs)
