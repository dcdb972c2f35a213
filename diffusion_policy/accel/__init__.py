"""Speed-ups applied to plain models from outside: CPU training and CPU inference.

The model classes (``model/``) are plain torch modules that read as the paper's architecture; they
never import this package. Two functions apply what the device supports, each with a tested
float32 fallback and one log line when a requested path cannot run here:

- :func:`prepare_training` (the training workspace, before the optimizer and EMA are built): on a
  CPU, GEMM convolution gradients where oneDNN's are slow (``accel.gemm_grad``; same math up to
  float32 summation order); a bfloat16/float16 encoder autocast the CPU cannot run natively falls
  back to float32.
- :func:`prepare_inference` (``load_policy``, the sim workers, eval scripts, benchmarks): one
  setting, ``inference``:

  ============  =================================================================================
  ``auto``      ``float32`` on a CPU whose torch has oneDNN, else ``plain`` (the default)
  ``plain``     the modules' own calls (what runs on a GPU)
  ``float32``   every image-trunk convolution and the U-Net's large ones run from weights packed
                once for oneDNN (equal to ``plain`` up to float32 summation order)
  ``bfloat16``  as ``float32``, but the 1-D (U-Net) convolutions packed at half width: half the
  ``float16``   bytes per denoising step, rounded weights and activations (opt-in; the actions move
                by ~1 cm / ~1 mm, ``benchmarks/bench_policy.py`` prints by how much). On a CPU
                without native kernels for it (no AVX-512 BF16 / AMX, no AVX512-FP16 /
                AVX-NE-CONVERT) it runs ``float32`` and says so.
  ============  =================================================================================
"""
from __future__ import annotations

import torch
import torch.nn as nn

from diffusion_policy.accel import isa
from diffusion_policy.accel.packed_conv import num_packed, pack_convs, packed_dtype, unpack_convs

INFERENCE_MODES = ("auto", "plain", "float32", "bfloat16", "float16")


def check_inference_mode(mode) -> str:
    if mode not in INFERENCE_MODES:
        raise ValueError(f"inference={mode!r}: use one of {', '.join(INFERENCE_MODES)} "
                         f"(auto packs float32 convolutions for oneDNN on a CPU)")
    return mode


def resolve_inference_mode(mode: str, device: torch.device | str) -> tuple[str, str]:
    """(mode that runs, why it differs from the one asked, or '') on ``device``."""
    check_inference_mode(mode)
    device = torch.device(device)
    if mode == "plain":
        return "plain", ""
    if device.type != "cpu":
        return "plain", "" if mode == "auto" else f"packed oneDNN convolutions run on a CPU, the policy is on {device}"
    ok, why = isa.onednn_supports("float32")
    if not ok:
        return "plain", "" if mode == "auto" else why
    if mode in ("auto", "float32"):
        return "float32", ""
    ok, why = isa.onednn_supports(mode)
    return ("float32", why) if not ok else (mode, "")


def _encoder_autocast_fallback(policy: nn.Module, device: torch.device) -> None:
    """A CPU that has no native bfloat16/float16 kernels emulates autocast, slower than float32
    (autocast's CPU kernels are oneDNN's: the same capability as the packed convolutions)."""
    if device.type != "cpu":
        return
    for m in policy.modules():
        dtype = getattr(m, "autocast_dtype", None)
        if isinstance(dtype, torch.dtype) and dtype != torch.float32:
            name = str(dtype).removeprefix("torch.")
            ok, why = isa.onednn_supports(name)
            if not ok:
                isa.fallback(f"encoder_autocast={name}", "float32", why)
                m.autocast_dtype = None


def prepare_inference(policy: nn.Module, mode: str = "auto", device: torch.device | str | None = None) -> str:
    """Make ``policy`` run its inference the way ``mode`` asks (module doc), in place; returns the
    mode that runs (also left on ``policy.inference_runs``). Call again with another mode to
    switch; ``plain`` undoes every packing."""
    if device is None:
        device = next(policy.parameters()).device
    device = torch.device(device)
    runs, why = resolve_inference_mode(mode, device)
    if why:
        isa.fallback(f"inference={mode}", runs, why)
    unpack_convs(policy)
    if runs != "plain":
        pack_convs(policy, dtype_1d=packed_dtype(runs))
    _encoder_autocast_fallback(policy, device)
    policy.inference_runs = runs  # what runs (for logs and results files)
    return runs


def use_gemm_grad(choice, device: torch.device | str) -> bool:
    """``training.gemm_conv_grad`` -> whether to convert: ``auto`` = on a CPU (the GEMMs beat
    oneDNN's small-output weight gradients there; on CUDA cuDNN's are fine)."""
    if isinstance(choice, str) and choice.lower() == "auto":
        return torch.device(device).type == "cpu"
    if not isinstance(choice, bool):
        raise ValueError(f"training.gemm_conv_grad is {choice!r}; use auto, true or false")
    if choice and torch.device(device).type != "cpu":
        raise ValueError(f"training.gemm_conv_grad=true is a CPU speed-up, but training runs on {device}; "
                         f"set training.gemm_conv_grad=auto or false")
    return choice


def prepare_training(policy: nn.Module, device: torch.device | str, gemm_conv_grad="auto") -> dict:
    """Apply the training speed-ups ``device`` supports to ``policy`` in place (before the optimizer
    and the EMA copy are made); returns what was applied, for the run's log."""
    from diffusion_policy.accel.gemm_grad import use_gemm_weight_grad, use_native_weight_grad

    device = torch.device(device)
    applied = {}
    if use_gemm_grad(gemm_conv_grad, device):
        use_gemm_weight_grad(policy)
        applied["gemm_conv_grad"] = True
    else:
        use_native_weight_grad(policy)
    _encoder_autocast_fallback(policy, device)
    return applied


__all__ = ["INFERENCE_MODES", "check_inference_mode", "num_packed", "prepare_inference", "prepare_training",
           "resolve_inference_mode", "use_gemm_grad"]
