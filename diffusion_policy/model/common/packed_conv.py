"""Convolutions with weights reordered once into oneDNN's blocked layout, for CPU inference.

A plain ``nn.Conv1d`` call at batch 1 hands oneDNN a dense weight that it reorders into its own
layout on every call; for a memory-bound model (the diffusion U-Net streams all its weights at each
denoising step) that reorder costs as much as the convolution. ``PackedConvs`` reorders each
weight once, and rebuilds when the weights change. It never serves stale weights: every call
compares each packed module's parameters (storage pointer and in-place version counter, which
optimizer steps, EMA updates and ``load_state_dict`` all bump) with the ones it packed from.
Writes through ``param.data`` bypass the version counter; call ``clear()`` after those.
Inference only: packed weights carry no autograd history.
"""
from __future__ import annotations

from typing import Callable

import torch
import torch.nn as nn

# smaller weights stay with the module's own call: oneDNN's packed op costs ~40 us per call more,
# which only pays once the weight is too large to stay in cache between denoising steps
MIN_PACK_BYTES = 1 << 20
# float32 is exact up to summation order; the half-width ones halve the bytes streamed per call but
# round weights and activations (float16: 10-bit mantissa, bfloat16: 7-bit)
PACKED_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


def onednn_available() -> bool:
    """oneDNN prepacked convolutions exist in this torch build (CPU only)."""
    return (torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_convolution_pointwise")
            and hasattr(torch.ops.mkldnn, "_reorder_convolution_weight"))


def packed_dtype(name: str) -> torch.dtype:
    if name not in PACKED_DTYPES:
        raise ValueError(f"inference_dtype must be one of {sorted(PACKED_DTYPES)}, got {name!r}")
    return PACKED_DTYPES[name]


class PackedConv:
    """One ``Conv1d`` / ``ConvTranspose1d`` / ``Conv2d`` with its weight reordered for ``input_shape``.

    1-D convolutions run as 2-D ones over a height-1 image (oneDNN packs only 2-D/3-D weights).
    A half-width ``dtype`` casts the input and the weight (bias stays float32); output is float32.
    """

    def __init__(self, conv: nn.Module, input_shape: torch.Size, dtype: torch.dtype = torch.float32):
        if not isinstance(conv, (nn.Conv1d, nn.ConvTranspose1d, nn.Conv2d)) or conv.padding_mode != "zeros":
            raise TypeError(f"PackedConv packs zero-padded Conv1d/ConvTranspose1d/Conv2d, got {conv}")
        if isinstance(conv.padding, str):
            raise TypeError(f"PackedConv needs numeric padding, got padding={conv.padding!r} in {conv}")
        self.one_d = not isinstance(conv, nn.Conv2d)
        self.transposed = isinstance(conv, nn.ConvTranspose1d)
        self.dtype = dtype

        def two_d(v):
            return [0, int(v[0])] if self.one_d else [int(s) for s in v]

        def ones(v):
            return [1, int(v[0])] if self.one_d else [int(s) for s in v]

        self.padding, self.stride, self.dilation = two_d(conv.padding), ones(conv.stride), ones(conv.dilation)
        self.groups = int(conv.groups)
        weight = conv.weight.detach().to(dtype)
        shape = list(input_shape)
        if self.one_d:
            weight = weight.unsqueeze(2)
            shape.insert(2, 1)
        self.bias = None if conv.bias is None else conv.bias.detach().float().contiguous()
        ops = torch.ops.mkldnn
        if self.transposed:
            self.output_padding = two_d(conv.output_padding)
            self.weight = ops._reorder_convolution_transpose_weight(
                weight, self.padding, self.output_padding, self.stride, self.dilation, self.groups, shape)
        else:
            self.weight = ops._reorder_convolution_weight(weight, self.padding, self.stride, self.dilation,
                                                          self.groups, shape)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if x.dtype != self.dtype:
            x = x.to(self.dtype)
        if self.one_d:
            x = x.unsqueeze(2)
        ops = torch.ops.mkldnn
        if self.transposed:
            y = ops._convolution_transpose_pointwise(x, self.weight, self.bias, self.padding, self.output_padding,
                                                     self.stride, self.dilation, self.groups, "none", [], "")
        else:
            y = ops._convolution_pointwise(x, self.weight, self.bias, self.padding, self.stride, self.dilation,
                                           self.groups, "none", [], "")
        if self.one_d:
            y = y.squeeze(2)
        return y if y.dtype == torch.float32 else y.float()


ConvRunner = Callable[[nn.Module, torch.Tensor], torch.Tensor]


def run_conv(conv: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """The plain runner: the module itself."""
    return conv(x)


def _signature(conv: nn.Module) -> tuple:
    # inference tensors (a model built under inference_mode) have no version counter; they cannot
    # be trained, and a state-dict load into them still clears the cache (PackedWeights)
    return tuple((p.data_ptr(), -1 if p.is_inference() else p._version) for p in conv.parameters(recurse=False))


class PackedConvs:
    """``runner(conv, x)``: run ``conv`` with weights packed on its first call for ``x``'s shape.

    One instance serves one model at one dtype. ``begin(key)`` starts a forward pass: it drops
    every packed weight when ``key`` (e.g. input shape) changed or any packed module's parameters
    were modified since they were packed, so the next calls repack from the current weights.
    """

    def __init__(self, dtype: torch.dtype = torch.float32, min_weight_bytes: int = MIN_PACK_BYTES):
        self.dtype = dtype
        self.min_weight_bytes = int(min_weight_bytes)
        self._key = None
        self._packed: dict[nn.Module, tuple[tuple, PackedConv]] = {}

    def __len__(self) -> int:
        """Number of convolutions currently served from packed weights."""
        return len(self._packed)

    def clear(self) -> None:
        self._packed.clear()
        self._key = None

    def begin(self, key) -> "PackedConvs":
        if key != self._key or any(_signature(m) != sig for m, (sig, _) in self._packed.items()):
            self._packed.clear()  # free before repacking: packed copies are as large as the weights
            self._key = key
        return self

    def __call__(self, conv: nn.Module, x: torch.Tensor) -> torch.Tensor:
        entry = self._packed.get(conv)
        if entry is None:
            if conv.weight.numel() * conv.weight.element_size() < self.min_weight_bytes:
                return conv(x)
            entry = self._packed[conv] = (_signature(conv), PackedConv(conv, x.shape, self.dtype))
        return entry[1](x)


def _clear_packed_after_load(module: "PackedWeights", incompatible_keys) -> None:
    module.clear_packed()


class PackedWeights:
    """Mixin for an ``nn.Module`` that runs its convolutions through a ``PackedConvs`` at inference.

    Keeps one runner (one dtype at a time: each packed copy is as large as the weights), frees it on
    ``train()`` and after any state-dict load (also one done by a parent module), and leaves it out
    of deepcopy and pickling (oneDNN's opaque tensors have no storage). Call
    ``_init_packed_weights()`` in ``__init__``.
    """

    packed_min_weight_bytes = MIN_PACK_BYTES

    def _init_packed_weights(self) -> None:
        self._packed: dict[torch.dtype, PackedConvs] = {}
        self.register_load_state_dict_post_hook(_clear_packed_after_load)

    def packed_convs(self, key, device: torch.device, dtype: torch.dtype = torch.float32) -> PackedConvs:
        """Runner with oneDNN-prepacked weights for inputs described by ``key`` (e.g. their shapes).

        Weights are packed on first use and repacked whenever a convolution's parameters change
        (optimizer step, EMA update, ``load_state_dict``, ``.to()``), so it always computes with the
        current weights."""
        if torch.device(device).type != "cpu":
            raise ValueError(f"oneDNN packed convolutions run on the CPU; the input is on {device}")
        packed = self._packed.get(dtype)
        if packed is None:
            self.clear_packed()
            packed = self._packed[dtype] = PackedConvs(dtype, self.packed_min_weight_bytes)
        return packed.begin(key)

    def num_packed_convs(self) -> int:
        """Convolutions currently served from packed weights (0 until a packed call ran)."""
        return sum(len(p) for p in self._packed.values())

    def clear_packed(self) -> None:
        """Free the packed inference weights (they are rebuilt on the next packed call)."""
        for packed in self._packed.values():
            packed.clear()
        self._packed.clear()

    def train(self, mode: bool = True):
        self.clear_packed()
        return super().train(mode)

    def __getstate__(self):
        state = dict(super().__getstate__())
        state["_packed"] = {}
        return state
