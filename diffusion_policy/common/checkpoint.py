"""Training checkpoints that execute no pickle: one safetensors file per checkpoint.

Layout (single file ``<name>.ckpt``, a plain safetensors file):
- tensors ``model/<param>`` (the policy's state_dict, normalizer included), ``ema/<param>`` (the
  EMA copy, when training used one), and ``state/...`` (every tensor of the resumable state:
  optimizer moments, RNG states, EMA / LR-scheduler tensors);
- string metadata ``chicgrasp_format`` (version), ``config.yaml`` (the resolved training config
  as YAML) and ``state.json`` (step, epoch, top-k bookkeeping, optimizer / scheduler / EMA
  scalars; tensors appear there as ``{"__tensor__": "state/..."}`` references).

Writing goes to a temporary file in the same folder, is flushed and fsynced, then renamed over
the target and the folder fsynced: a kill at any moment leaves the previous checkpoint intact.
Reading uses ``safetensors`` and ``json``/``yaml`` only; nothing here may ever unpickle.
"""
from __future__ import annotations

import json
import os
import random
import tempfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch
import yaml
from safetensors import safe_open
from safetensors.torch import save as safetensors_save

FORMAT = "chicgrasp-ckpt-1"
MODEL_PREFIX = "model/"
EMA_PREFIX = "ema/"
STATE_PREFIX = "state/"


class CheckpointError(ValueError):
    """A checkpoint file that is missing, truncated or not one of ours."""


# ---------------------------------------------------------------------------------------------
# Nested state <-> (JSON skeleton, flat tensors). Pure functions, no pickle anywhere.

def flatten_state(obj: Any, prefix: str, tensors: dict[str, torch.Tensor]) -> Any:
    """Return a JSON-able skeleton of ``obj``; its tensors go into ``tensors`` under ``prefix``.

    Handles dicts (any int/str keys), lists, tuples, torch tensors, numpy arrays and scalars,
    None/bool/int/float/str — the content of optimizer, LR-scheduler, EMA and RNG states.
    """
    if isinstance(obj, torch.Tensor):
        name = prefix.rstrip("/")
        tensors[name] = obj.detach().to("cpu").contiguous().clone()
        return {"__tensor__": name}
    if isinstance(obj, np.ndarray):
        return {"__ndarray__": obj.tolist(), "dtype": str(obj.dtype), "shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return obj.item()
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, tuple):
        return {"__tuple__": [flatten_state(v, f"{prefix}{i}/", tensors) for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [flatten_state(v, f"{prefix}{i}/", tensors) for i, v in enumerate(obj)]
    if isinstance(obj, Mapping):
        items = []
        for k, v in obj.items():
            if not isinstance(k, (str, int)) or isinstance(k, bool):
                raise TypeError(f"checkpoint state key {k!r} under {prefix!r} is not str or int")
            items.append([k, flatten_state(v, f"{prefix}{k}/", tensors)])
        return {"__dict__": items}
    raise TypeError(f"cannot store {type(obj).__name__} at {prefix!r} in a checkpoint without "
                    f"pickle; convert it to tensors or plain Python values")


def unflatten_state(skel: Any, tensors: Mapping[str, torch.Tensor]) -> Any:
    """Inverse of :func:`flatten_state`."""
    if isinstance(skel, list):
        return [unflatten_state(v, tensors) for v in skel]
    if isinstance(skel, dict):
        if "__tensor__" in skel:
            return tensors[skel["__tensor__"]]
        if "__ndarray__" in skel:
            return np.asarray(skel["__ndarray__"], dtype=skel["dtype"]).reshape(skel["shape"])
        if "__tuple__" in skel:
            return tuple(unflatten_state(v, tensors) for v in skel["__tuple__"])
        if "__dict__" in skel:
            return {k: unflatten_state(v, tensors) for k, v in skel["__dict__"]}
        raise CheckpointError(f"unknown node in checkpoint state: keys {sorted(skel)}")
    return skel


# ---------------------------------------------------------------------------------------------
# RNG states of python, numpy and torch (CPU + every CUDA device).

def capture_rng_state() -> dict:
    state = {"python": random.getstate(), "numpy": np.random.get_state(),
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["torch_cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: Mapping) -> None:
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    np.random.set_state(tuple(state["numpy"]))
    torch.set_rng_state(state["torch"])
    if "torch_cuda" in state and torch.cuda.is_available():
        cuda_states = list(state["torch_cuda"])
        if len(cuda_states) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(cuda_states)


# ---------------------------------------------------------------------------------------------
# Atomic file writes.

def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: str | os.PathLike, payload: bytes) -> None:
    """Write ``payload`` to ``path`` so that readers see the old file or the new one, never half.

    Temp file in the same folder -> write -> flush -> fsync -> rename -> fsync the folder.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            view = memoryview(payload)
            # Chunked writes keep each syscall small (and give a kill many places to land in tests).
            for start in range(0, len(view), 1 << 22):
                f.write(view[start:start + (1 << 22)])
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    _fsync_dir(path.parent)


def _state_dict_tensors(state_dict: Mapping[str, torch.Tensor], prefix: str) -> dict:
    out = {}
    for k, v in state_dict.items():
        if not isinstance(v, torch.Tensor):
            raise TypeError(f"state_dict entry {k!r} is a {type(v).__name__}, not a tensor")
        # clone(): safetensors refuses tensors sharing storage (tied weights, views).
        out[prefix + k] = v.detach().to("cpu").contiguous().clone()
    return out


def save_checkpoint(path: str | os.PathLike, *, model_state: Mapping[str, torch.Tensor],
                    config: Mapping | None, state: Mapping | None = None,
                    ema_state: Mapping[str, torch.Tensor] | None = None) -> Path:
    """Write one checkpoint file atomically (see the module docstring for its layout).

    ``config`` is the resolved config (a plain dict); ``state`` any nested resumable state
    (tensors, numpy arrays and plain values; see :func:`flatten_state`).
    """
    tensors = _state_dict_tensors(model_state, MODEL_PREFIX)
    if ema_state is not None:
        tensors.update(_state_dict_tensors(ema_state, EMA_PREFIX))
    skeleton = flatten_state(dict(state or {}), STATE_PREFIX, tensors)
    metadata = {
        "chicgrasp_format": FORMAT,
        "config.yaml": yaml.safe_dump(config if config is not None else {}, sort_keys=False),
        "state.json": json.dumps(skeleton),
    }
    payload = safetensors_save(tensors, metadata=metadata)
    atomic_write_bytes(path, payload)
    return Path(path)


class Checkpoint:
    """A loaded checkpoint: ``config`` (dict), ``state`` (nested), ``model_state``, ``ema_state``."""

    def __init__(self, path: Path, config: dict, state: dict, model_state: dict,
                 ema_state: dict | None):
        self.path = path
        self.config = config
        self.state = state
        self.model_state = model_state
        self.ema_state = ema_state

    @property
    def inference_state(self) -> dict:
        """The weights to evaluate with: EMA when present, else the trained weights."""
        return self.ema_state if self.ema_state is not None else self.model_state


def read_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu",
                    with_state: bool = True) -> Checkpoint:
    """Read a checkpoint written by :func:`save_checkpoint` (no pickle is executed)."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path} is a folder; pass a .ckpt file (e.g. "
                              f"{path / 'checkpoints' / 'latest.ckpt'})")
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist; pass a run's "
                              f"checkpoints/latest.ckpt or a top-k .ckpt file")
    try:
        with safe_open(str(path), framework="pt", device=str(device)) as f:
            meta = f.metadata() or {}
            if meta.get("chicgrasp_format") != FORMAT:
                raise CheckpointError(f"{path} is not a ChicGrasp checkpoint (format "
                                      f"{meta.get('chicgrasp_format')!r}, expected {FORMAT!r})")
            model, ema, rest = {}, {}, {}
            for k in f.keys():
                if k.startswith(MODEL_PREFIX):
                    model[k[len(MODEL_PREFIX):]] = f.get_tensor(k)
                elif k.startswith(EMA_PREFIX):
                    ema[k[len(EMA_PREFIX):]] = f.get_tensor(k)
                elif with_state:
                    rest[k] = f.get_tensor(k)
    except CheckpointError:
        raise
    except Exception as e:  # safetensors raises its own error types for truncated headers
        raise CheckpointError(f"cannot read checkpoint {path}: {e}") from e
    config = yaml.safe_load(meta.get("config.yaml", "{}")) or {}
    state = unflatten_state(json.loads(meta.get("state.json", "{}")), rest) if with_state else {}
    return Checkpoint(path, config, state, model, ema or None)


def _target_params(target) -> set[str]:
    """Named constructor arguments of a Hydra ``_target_`` (empty when it cannot be imported)."""
    import inspect

    from hydra.utils import get_class

    if not isinstance(target, str):
        return set()
    try:
        sig = inspect.signature(get_class(target))
    except Exception:  # noqa: BLE001 - not a class Hydra can locate: only the saved keys count
        return set()
    return {p.name for p in sig.parameters.values()
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def check_policy_overrides(path, policy_cfg, overrides: Mapping[str, Any]) -> None:
    """One-line KeyError when an override is neither a key of the saved policy config (dotted ok)
    nor a constructor argument of its ``_target_`` (a setting added after the checkpoint was
    written, which then takes its default unless overridden)."""
    from omegaconf import OmegaConf

    cfg = policy_cfg if OmegaConf.is_config(policy_cfg) else OmegaConf.create(policy_cfg)
    params = _target_params(cfg.get("_target_"))
    bad = [k for k in overrides
           if OmegaConf.select(cfg, k, default="__missing__") == "__missing__" and k not in params]
    if bad:
        raise KeyError(f"policy override(s) {bad} are not keys of the saved policy config in "
                       f"{path} nor arguments of {cfg.get('_target_')}; known keys: "
                       f"{', '.join(sorted(set(cfg.keys()) | params))}")


def load_policy(path: str | os.PathLike, device: str | torch.device = "cpu",
                overrides: Mapping[str, Any] | None = None):
    """Rebuild a ready-to-run policy from a checkpoint.

    Instantiates the saved config's ``policy`` node (after applying ``overrides`` to it, e.g.
    ``{"num_inference_steps": 16}``), loads the EMA weights when the run kept them (else the
    trained ones) together with the normalizer they contain, moves it to ``device`` and puts it
    in eval mode.
    """
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    ckpt = read_checkpoint(path, device="cpu", with_state=False)
    if "policy" not in ckpt.config:
        raise CheckpointError(f"{path} has no 'policy' node in its config; it was not written "
                              f"by the training workspace")
    policy_cfg = OmegaConf.create(ckpt.config["policy"])
    check_policy_overrides(path, policy_cfg, overrides or {})
    for key, value in (overrides or {}).items():
        OmegaConf.update(policy_cfg, key, value, merge=False)
    policy = instantiate(policy_cfg)
    policy.load_state_dict(ckpt.inference_state)
    device = torch.device(device)
    if any(t.device != device for t in list(policy.parameters()) + list(policy.buffers())):
        policy.to(device)
    policy.eval()
    return policy


def describe(path: str | os.PathLike) -> str:
    """Human-readable summary of a checkpoint (for ``python -m diffusion_policy.common.checkpoint``)."""
    ckpt = read_checkpoint(path)
    st = ckpt.state
    lines = [f"checkpoint: {ckpt.path}",
             f"step: {st.get('global_step')}  epoch: {st.get('epoch')}",
             f"model tensors: {len(ckpt.model_state)}  ema: {'yes' if ckpt.ema_state else 'no'}",
             f"policy: {ckpt.config.get('policy', {}).get('_target_')}",
             f"task: {ckpt.config.get('task', {}).get('name')}"]
    if st.get("metrics"):
        lines.append("metrics: " + json.dumps(st["metrics"]))
    return "\n".join(lines)


def main(argv=None) -> None:
    import argparse

    p = argparse.ArgumentParser(description="Print what a ChicGrasp checkpoint holds; "
                                            "--config prints its resolved training config.")
    p.add_argument("path", help="a .ckpt file, e.g. data/outputs/.../checkpoints/latest.ckpt")
    p.add_argument("--config", action="store_true", help="print the saved config as YAML")
    a = p.parse_args(argv)
    try:
        if a.config:
            print(yaml.safe_dump(read_checkpoint(a.path, with_state=False).config, sort_keys=False))
        else:
            print(describe(a.path))
    except CheckpointError as e:
        raise SystemExit(f"error: {e}")


if __name__ == "__main__":
    main()
