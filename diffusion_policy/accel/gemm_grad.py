"""Convolutions whose gradients are GEMMs, for CPU training of layers with small outputs.

oneDNN computes a convolution's weight gradient slowly when the output has few positions (the
U-Net's 1024-channel blocks at horizon 4, ResNet-18's last stage at 3x3): there it takes 2-4x the
time of the forward pass, and its input gradient of a strided convolution is as slow. Both are one
matrix product with the unfolded input (im2col) or its adjoint (col2im), which MKL runs near peak.
``GemmGradConv1d`` / ``GemmGradConv2d`` keep the native forward (bit for bit) and swap the backward
only on the CPU, only for weights of at least ``min_weight_numel`` elements and only where the
output has at most ``max_positions`` positions; the gradients
equal the native ones up to float32 summation order (closer than oneDNN's own 1- vs 2-thread
results). They are drop-in ``nn.Conv1d`` / ``nn.Conv2d`` subclasses (same parameters, same
state_dict); ``use_gemm_weight_grad(module)`` converts a model in place and
``use_native_weight_grad(module)`` converts it back. Never changes a forward result. The training
workspace applies it to CPU runs (``accel.prepare_training``); the model classes never import it.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.autograd.function import once_differentiable

# Output positions (L or H*W) up to which the GEMMs win on an AVX-512 CPU with oneDNN 3.x (CPU
# time, one thread): weight gradient 4.4x faster at 4 positions (U-Net 1024 channels), 1.8x at 8,
# 1.3x at 9 (ResNet layer4), a tie at 16 and 2x slower from 36 (ResNet layer3) on.
MAX_POSITIONS = 16
# Smaller convolutions keep oneDNN's kernels: their GEMMs are too small to pay for the extra
# autograd node and copies (a [32, 64, 128] U-Net trained 15% slower with them everywhere).
MIN_WEIGHT_NUMEL = 100_000


def _out_size(size: int, k: int, s: int, p: int, d: int) -> int:
    return (size + 2 * p - d * (k - 1) - 1) // s + 1


def _im2col(x: torch.Tensor, kernel, stride, padding, dilation) -> torch.Tensor:
    """(B, C, *spatial) -> (B * P, C * prod(kernel)) rows of input windows, P = output positions.

    Strided views of the padded input, copied once by the final reshape (``F.unfold`` plus a
    transpose copies twice and is slower)."""
    pad = []
    for p in reversed(padding):
        pad += [p, p]
    win = F.pad(x, pad)
    for axis, (k, s, d) in enumerate(zip(kernel, stride, dilation)):
        win = win.unfold(2 + axis, d * (k - 1) + 1, s)
        if d > 1:
            win = win[..., ::d]
    # 1-D: (B, C, L, k); 2-D: (B, C, H, W, kh, kw) -> (B, *out, C, *kernel)
    n_sp = len(kernel)
    order = [0, *range(2, 2 + n_sp), 1, *range(2 + n_sp, 2 + 2 * n_sp)]
    win = win.permute(order)
    return win.reshape(-1, win.shape[1 + n_sp:].numel())


def _col2im(cols: torch.Tensor, x_shape, kernel, stride, padding, dilation) -> torch.Tensor:
    """Adjoint of ``_im2col``: (B * P, C * prod(kernel)) -> (B, C, *spatial), overlaps summed."""
    b, c = x_shape[0], x_shape[1]
    if len(x_shape) == 3:
        k, s, p, d = kernel[0], stride[0], padding[0], dilation[0]
        length = x_shape[2]
        cols = cols.view(b, -1, c, k)
        positions = cols.shape[1]
        out = cols.new_zeros(b, c, length + 2 * p)
        for j in range(k):
            start = j * d
            out[:, :, start:start + s * (positions - 1) + 1:s] += cols[..., j].transpose(1, 2)
        return out[:, :, p:p + length]
    cols = cols.view(b, -1, cols.shape[1]).transpose(1, 2)
    return F.fold(cols, x_shape[2:], kernel, dilation=dilation, padding=padding, stride=stride)


class _GemmGradConv(torch.autograd.Function):
    """Native convolution forward (1-D or 2-D, groups 1); weight gradient = grad_out^T @ im2col(x);
    for strided convolutions also the input gradient = col2im(grad_out @ weight)."""

    @staticmethod
    def forward(ctx, x, weight, bias, stride, padding, dilation):
        ctx.save_for_backward(x, weight)
        ctx.conf = (stride, padding, dilation, bias is not None)
        conv = F.conv1d if x.dim() == 3 else F.conv2d
        return conv(x, weight, bias, stride, padding, dilation)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        x, weight = ctx.saved_tensors
        stride, padding, dilation, has_bias = ctx.conf
        kernel = weight.shape[2:]
        out_ch = weight.shape[0]
        spatial = tuple(range(2, grad_out.dim()))
        grad_x = grad_w = grad_b = None
        # (B, O, *out) -> (B * P, O), rows in the same (batch, position) order as _im2col's
        g_rows = grad_out.flatten(2).transpose(1, 2).reshape(-1, out_ch)
        if ctx.needs_input_grad[0]:
            if any(s > 1 for s in stride):  # oneDNN's strided backward-data is the slow one
                grad_x = _col2im(g_rows @ weight.reshape(out_ch, -1), x.shape, kernel, stride, padding,
                                 dilation)
            else:
                grad_x = torch.ops.aten.convolution_backward(
                    grad_out, x, weight, None, list(stride), list(padding), list(dilation), False,
                    [0] * len(spatial), 1, [True, False, False])[0]
        if ctx.needs_input_grad[1]:
            cols = _im2col(x, kernel, stride, padding, dilation)
            grad_w = (g_rows.t() @ cols).view(weight.shape)
        if has_bias and ctx.needs_input_grad[2]:
            grad_b = grad_out.sum(dim=(0, *spatial))
        return grad_x, grad_w, grad_b, None, None, None


def _use_gemm(conv: nn.Module, x: torch.Tensor, weight: torch.Tensor) -> bool:
    if x.device.type != "cpu" or not (torch.is_grad_enabled() and weight.requires_grad):
        return False
    if torch.is_autocast_enabled("cpu") or x.dtype != weight.dtype:  # mixed precision: native
        return False
    if weight.numel() < conv.min_weight_numel:
        return False
    positions = 1
    for i, size in enumerate(x.shape[2:]):
        positions *= _out_size(size, conv.kernel_size[i], conv.stride[i], conv.padding[i], conv.dilation[i])
    return positions <= conv.max_positions


class _GemmGrad:
    """Mixin for ``nn.Conv1d``/``nn.Conv2d``: GEMM weight gradient on the CPU where it pays."""

    max_positions = MAX_POSITIONS
    min_weight_numel = MIN_WEIGHT_NUMEL

    def _conv_forward(self, input, weight, bias):
        if _use_gemm(self, input, weight):
            return _GemmGradConv.apply(input, weight, bias, self.stride, self.padding, self.dilation)
        return super()._conv_forward(input, weight, bias)


class GemmGradConv1d(_GemmGrad, nn.Conv1d):
    """``nn.Conv1d`` whose CPU weight gradient is a GEMM where the output is short (see module doc)."""


class GemmGradConv2d(_GemmGrad, nn.Conv2d):
    """``nn.Conv2d`` whose CPU weight gradient is a GEMM where the output is small (see module doc)."""


_GEMM = {nn.Conv1d: GemmGradConv1d, nn.Conv2d: GemmGradConv2d}
_NATIVE = {v: k for k, v in _GEMM.items()}


def _eligible(m: nn.Module) -> bool:
    return (m.groups == 1 and m.padding_mode == "zeros" and not isinstance(m.padding, str))


def use_gemm_weight_grad(module: nn.Module) -> nn.Module:
    """Turn every plain groups-1, zero-padded ``nn.Conv1d``/``nn.Conv2d`` in ``module`` into its
    GEMM-weight-gradient subclass, in place (parameters, hooks and state_dict are untouched)."""
    for m in module.modules():
        cls = _GEMM.get(type(m))
        if cls is not None and _eligible(m):
            m.__class__ = cls
    return module


def use_native_weight_grad(module: nn.Module) -> nn.Module:
    """Undo ``use_gemm_weight_grad``: every converted convolution computes with PyTorch's own kernels."""
    for m in module.modules():
        cls = _NATIVE.get(type(m))
        if cls is not None:
            m.__class__ = cls
    return module
