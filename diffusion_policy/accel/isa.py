"""What this CPU and this torch build can run, asked once per process, and the one-line fallbacks.

Machines that run this project differ: Intel Xeons with AVX-512 and AMX run oneDNN's bfloat16 and
float16 kernels natively; an AMD EPYC with AVX2 only has neither (oneDNN's float16 weight reorder
raises ``fp16 path needs the cpu support avx_ne_convert or avx512_fp16`` there). Every ISA-specific
path asks :func:`onednn_supports` first; a path the CPU lacks falls back to float32 and says so in
one log line (:func:`fallback`). Never raises for want of an ISA extension.

``CHICGRASP_FORCE_FP32=1`` in the environment makes every half-width path report "unsupported"
(the suite can then be run as an AVX2-only machine would run it).
"""
from __future__ import annotations

import functools
import logging
import os
import platform

import torch

log = logging.getLogger("chicgrasp.accel")

FORCE_FP32_ENV = "CHICGRASP_FORCE_FP32"
_HALF = {"bfloat16": torch.bfloat16, "float16": torch.float16}


def force_fp32() -> bool:
    return os.environ.get(FORCE_FP32_ENV, "").strip().lower() in ("1", "true", "yes", "on")


@functools.lru_cache(maxsize=None)
def _cpuinfo() -> str:
    """/proc/cpuinfo, read once ("" where it is missing)."""
    try:
        with open("/proc/cpuinfo") as f:
            return f.read()
    except OSError:
        return ""


def _cpuinfo_field(key: str) -> str | None:
    for line in _cpuinfo().splitlines():
        name, sep, value = line.partition(":")
        if sep and name.strip() == key:
            return value.strip()
    return None


@functools.lru_cache(maxsize=None)
def cpu_model() -> str:
    """The CPU's model name (``lscpu``'s "Model name"), for every figure a benchmark prints."""
    return (_cpuinfo_field("model name") or platform.processor() or platform.machine()
            or "unknown CPU")


@functools.lru_cache(maxsize=None)
def cpu_flags() -> frozenset[str]:
    """ISA flags of this CPU as the kernel reports them (empty where /proc/cpuinfo is missing)."""
    return frozenset((_cpuinfo_field("flags") or "").split())


def parse_cpu_id(cpuinfo: str) -> tuple[str, int | None, int | None]:
    """(vendor, family, model) of the first processor in a /proc/cpuinfo text (None: missing)."""
    vendor, family, model = "", None, None
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        key, value = key.strip(), value.strip()
        if not key and (vendor or family is not None):
            break  # the blank line that ends the first processor's block
        if key == "vendor_id":
            vendor = value
        elif key == "cpu family" and value.isdigit():
            family = int(value)
        elif key == "model" and value.isdigit():
            model = int(value)
    return vendor, family, model


@functools.lru_cache(maxsize=None)
def cpu_id() -> tuple[str, int | None, int | None]:
    """(vendor, family, model) of this CPU. A hypervisor often shortens the model name to
    "AMD EPYC", while the family and model still tell the generations apart, and CPUs shown under
    that one name trained the image policy's CPU profile 3.0x apart (a Zen 1 against a later one:
    docs/results/bench_policy_amd_epyc_zen1_avx2)."""
    return parse_cpu_id(_cpuinfo())


def amd_generation(family: int | None, model: int | None) -> str:
    """AMD's core generation from its CPUID family and model ("" where not known)."""
    if family is None or model is None:
        return ""
    if family == 0x17:
        return "Zen 2" if model >= 0x30 else "Zen 1"
    if family == 0x19:
        return "Zen 4" if 0x10 <= model <= 0x1F or 0x60 <= model <= 0xAF else "Zen 3"
    if family == 0x1A:
        return "Zen 5"
    return ""


def cpu_generation() -> str:
    """e.g. ``family 23 model 1, Zen 1`` (Intel: family and model only; "" where unknown)."""
    vendor, family, model = cpu_id()
    if family is None or model is None:
        return ""
    gen = amd_generation(family, model) if vendor == "AuthenticAMD" else ""
    return f"family {family} model {model}" + (f", {gen}" if gen else "")


def cpu_summary() -> str:
    """e.g. ``AMD EPYC (family 23 model 1, Zen 1; AVX2; no AVX-512, no AMX; torch kernels: AVX2)``:
    the CPU line every benchmark prints and every results file records."""
    flags = cpu_flags()
    have = [name for name, flag in (("AVX2", "avx2"), ("AVX-512", "avx512f"), ("AMX", "amx_tile"),
                                    ("AVX512-FP16", "avx512_fp16"), ("AVX-NE-CONVERT", "avx_ne_convert"))
            if flag in flags]
    lacks = [name for name, flag in (("AVX-512", "avx512f"), ("AMX", "amx_tile")) if flag not in flags]
    parts = ", ".join(have) or "no AVX2"
    if lacks:
        parts += "; no " + ", no ".join(lacks)
    gen = cpu_generation()
    return (f"{cpu_model()} ({gen + '; ' if gen else ''}{parts}; "
            f"torch kernels: {torch.backends.cpu.get_cpu_capability()})")


@functools.lru_cache(maxsize=None)
def onednn_available() -> bool:
    """oneDNN prepacked convolutions exist in this torch build and run here (float32 probe)."""
    ops = getattr(torch.ops, "mkldnn", None)
    if not (torch.backends.mkldnn.is_available() and ops is not None
            and hasattr(ops, "_convolution_pointwise") and hasattr(ops, "_reorder_convolution_weight")):
        return False
    return _probe(torch.float32) is None


def _probe(dtype: torch.dtype) -> str | None:
    """Pack and run one tiny 2-D convolution at ``dtype`` with oneDNN: None, or why it failed."""
    try:
        with torch.inference_mode():
            w = torch.randn(8, 8, 1, 3).to(dtype)
            x = torch.randn(1, 8, 1, 16).to(dtype)
            ops = torch.ops.mkldnn
            packed = ops._reorder_convolution_weight(w, [0, 1], [1, 1], [1, 1], 1, list(x.shape))
            y = ops._convolution_pointwise(x, packed, None, [0, 1], [1, 1], [1, 1], 1, "none", [], "")
            if not torch.isfinite(y.float()).all():
                return "its test convolution gave non-finite values"
    except (RuntimeError, TypeError, AttributeError) as e:
        return str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
    return None


@functools.lru_cache(maxsize=None)
def onednn_supports(dtype_name: str) -> tuple[bool, str]:
    """(supported, why not) for oneDNN convolutions at ``float32`` / ``bfloat16`` / ``float16`` on
    this CPU: torch's own capability query first, then a one-time probe of the real kernels."""
    if dtype_name == "float32":
        return (True, "") if onednn_available() else (False, "this torch build has no usable oneDNN")
    if dtype_name not in _HALF:
        raise ValueError(f"unknown oneDNN dtype {dtype_name!r}; use float32, bfloat16 or float16")
    if force_fp32():
        return False, f"{FORCE_FP32_ENV}=1 is set"
    if not onednn_available():
        return False, "this torch build has no usable oneDNN"
    query = {"bfloat16": torch.ops.mkldnn._is_mkldnn_bf16_supported,
             "float16": torch.ops.mkldnn._is_mkldnn_fp16_supported}[dtype_name]
    if not query():
        need = "AVX-512 BF16 or AMX" if dtype_name == "bfloat16" else "AVX512-FP16 or AVX-NE-CONVERT"
        return False, f"this CPU ({cpu_model()}) lacks {need}, which oneDNN's {dtype_name} kernels need"
    failure = _probe(_HALF[dtype_name])
    if failure is not None:
        return False, f"oneDNN's {dtype_name} convolution failed its probe here: {failure}"
    return True, ""


@functools.lru_cache(maxsize=None)
def fallback(asked: str, runs: str, why: str) -> None:
    """Say once per process that ``asked`` was asked, ``runs`` runs instead, and why."""
    log.warning("%s was asked; running %s instead: %s", asked, runs, why)
