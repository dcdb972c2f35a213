"""Convolutions with weights reordered once into oneDNN's blocked layout, for CPU inference.

A plain ``nn.Conv1d`` call at batch 1 hands oneDNN a dense weight that it reorders into its own
layout on every call; for a memory-bound model (the diffusion U-Net streams all its weights at each
denoising step) that reorder costs as much as the convolution. :func:`pack_convs` turns a model's
convolutions into subclasses (same parameters, same state_dict, same forward signature) that
reorder each weight once and rebuild it when the weights change. They never serve stale weights:
every call compares the module's parameters (storage pointer and in-place version counter, which
optimizer steps, EMA updates and ``load_state_dict`` all bump) with the ones it packed from, and a
state-dict load clears the copy. Writes through ``param.data`` bypass the version counter; call
:func:`clear_packed` after those. Only inference calls use the packed copy (no grad, CPU, float32
input); anything else runs the module's own forward. :func:`unpack_convs` undoes it.

The models never import this module: ``diffusion_policy.accel.prepare_inference`` applies it to a
loaded policy after checking what the CPU supports (``accel.isa``).
"""
from __future__ import annotations

import torch
import torch.nn as nn

# smaller weights stay with the module's own call: oneDNN's packed op costs ~40 us per call more,
# which only pays once the weight is too large to stay in cache between denoising steps
MIN_PACK_BYTES = 1 << 20
# float32 is exact up to summation order; the half-width ones halve the bytes streamed per call but
# round weights and activations (float16: 10-bit mantissa, bfloat16: 7-bit)
PACKED_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


def packed_dtype(name: str) -> torch.dtype:
    if name not in PACKED_DTYPES:
        raise ValueError(f"packed convolution dtype must be one of {sorted(PACKED_DTYPES)}, got {name!r}")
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


def _signature(conv: nn.Module) -> tuple:
    # inference tensors (a model built under inference_mode) have no version counter; they cannot
    # be trained, and a state-dict load into them still clears the copy (_load_from_state_dict)
    return tuple((p.data_ptr(), -1 if p.is_inference() else p._version) for p in conv.parameters(recurse=False))


class _PackedForward:
    """Mixin for a convolution module: inference calls run from a oneDNN-packed weight copy."""

    pack_dtype = torch.float32
    _packed = None  # (parameter signature, input shape, PackedConv)

    def forward(self, x, *args, **kwargs):
        if (args or kwargs or x.device.type != "cpu" or x.dtype != torch.float32
                or (torch.is_grad_enabled() and any(p.requires_grad for p in self.parameters(recurse=False)))):
            return super().forward(x, *args, **kwargs)
        sig, shape = _signature(self), tuple(x.shape)
        entry = self._packed
        if entry is None or entry[0] != sig or entry[1] != shape:
            self._packed = None  # free before repacking: a packed copy is as large as the weight
            entry = self._packed = (sig, shape, PackedConv(self, x.shape, self.pack_dtype))
        return entry[2](x)

    def _load_from_state_dict(self, *args, **kwargs):
        self._packed = None
        return super()._load_from_state_dict(*args, **kwargs)

    def train(self, mode: bool = True):
        self._packed = None
        return super().train(mode)

    def __getstate__(self):
        # oneDNN's opaque tensors have no storage: deepcopy and pickling (sim workers) leave them out
        state = dict(super().__getstate__())
        state.pop("_packed", None)
        return state


class PackedConv1d(_PackedForward, nn.Conv1d):
    """``nn.Conv1d`` whose inference calls use a oneDNN-packed weight (module doc)."""


class PackedConvTranspose1d(_PackedForward, nn.ConvTranspose1d):
    """``nn.ConvTranspose1d`` whose inference calls use a oneDNN-packed weight (module doc)."""


class PackedConv2d(_PackedForward, nn.Conv2d):
    """``nn.Conv2d`` whose inference calls use a oneDNN-packed weight (module doc)."""


_PACKED = {nn.Conv1d: PackedConv1d, nn.ConvTranspose1d: PackedConvTranspose1d, nn.Conv2d: PackedConv2d}


def _torch_base(m: nn.Module) -> type | None:
    """The torch convolution class ``m`` is (or derives from: e.g. a GEMM-gradient subclass)."""
    for base in type(m).__mro__:
        if base in _PACKED:
            return base
    return None


def _packable(m: nn.Module) -> bool:
    return (not isinstance(m, _PackedForward) and _torch_base(m) is not None
            and m.padding_mode == "zeros" and not isinstance(m.padding, str))


def pack_convs(module: nn.Module, dtype_1d: torch.dtype = torch.float32,
               min_bytes_1d: int = MIN_PACK_BYTES) -> int:
    """Turn ``module``'s convolutions into packed ones, in place; returns how many were converted.

    1-D convolutions (the temporal U-Net: memory-bound at batch 1) are packed at ``dtype_1d`` when
    their weight has at least ``min_bytes_1d`` bytes; 2-D ones (image trunks: compute-bound, packing
    pays for every layer) always, at float32. The original class is kept for :func:`unpack_convs`
    (a GEMM-gradient convolution gets its class back too)."""
    n = 0
    for m in module.modules():
        if not _packable(m):
            continue
        base = _torch_base(m)
        one_d = base is not nn.Conv2d
        if one_d and m.weight.numel() * m.weight.element_size() < min_bytes_1d:
            continue
        m._unpacked_class = type(m)
        m.__class__ = _PACKED[base]
        m.pack_dtype = dtype_1d if one_d else torch.float32
        n += 1
    return n


def unpack_convs(module: nn.Module) -> int:
    """Undo :func:`pack_convs`: every packed convolution gets its own class (and calls) back."""
    n = 0
    for m in module.modules():
        if isinstance(m, _PackedForward):
            m._packed = None
            m.__class__ = m.__dict__.pop("_unpacked_class", _torch_base(m))
            m.__dict__.pop("pack_dtype", None)
            n += 1
    return n


def clear_packed(module: nn.Module) -> None:
    """Free every packed copy in ``module`` (rebuilt on the next inference call)."""
    for m in module.modules():
        if isinstance(m, _PackedForward):
            m._packed = None


def num_packed(module: nn.Module, built: bool = False) -> int:
    """Packed convolutions in ``module`` (``built``: only those holding a packed copy now)."""
    return sum(1 for m in module.modules()
               if isinstance(m, _PackedForward) and (not built or m._packed is not None))
