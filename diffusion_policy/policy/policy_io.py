"""What every policy does at its boundary: validate a batch against shape_meta, normalize it, and
turn normalized action sequences back into world-unit actions with binarized jaws.

Kept in one place so the three policies cannot drift apart on jaw thresholding or key checks.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import torch

from diffusion_policy.action import JAWS, binarize_jaws
from diffusion_policy.common.normalizer import LinearNormalizer
from diffusion_policy.model.vision.obs_encoder import ObsSpec, ShapeMetaError, check_obs_batch


def check_action_batch(action, horizon: int, action_dim: int, where: str = "batch['action']") -> None:
    if not isinstance(action, torch.Tensor) or action.dim() != 3 or action.shape[-1] != action_dim:
        shape = tuple(action.shape) if isinstance(action, torch.Tensor) else type(action).__name__
        raise ShapeMetaError(f"{where} is {shape}; expected (B, horizon={horizon}, {action_dim}) "
                             f"as in shape_meta.action.shape")
    if action.shape[1] < horizon:
        raise ShapeMetaError(f"{where} has {action.shape[1]} steps but the policy's horizon is "
                             f"{horizon}; set the dataset's horizon to the policy's")


def normalize_obs(normalizer: LinearNormalizer, obs: Mapping[str, torch.Tensor],
                  specs: Sequence[ObsSpec], n_steps: int, where: str, last: bool = False
                  ) -> dict[str, torch.Tensor]:
    """Validate and normalize ``n_steps`` frames of every shape_meta key: the first ones of a
    training sample (its history), or with ``last`` the latest ones of a cell observation."""
    check_obs_batch(obs, specs, n_steps, where)
    out = {}
    for s in specs:
        if s.key not in normalizer:
            raise ShapeMetaError(f"the policy's normalizer has no entry for obs key {s.key!r} (has "
                                 f"{list(normalizer.keys())}); call set_normalizer with one fitted "
                                 f"on a dataset holding every shape_meta key")
        frames = obs[s.key][:, -n_steps:] if last else obs[s.key][:, :n_steps]
        out[s.key] = normalizer[s.key].normalize(frames)
    return out


def flatten_time(obs: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """``{key: (B, T, ...)}`` -> ``{key: (B*T, ...)}`` for per-frame encoders."""
    return {k: v.reshape(-1, *v.shape[2:]) for k, v in obs.items()}


def decode_action(normalizer: LinearNormalizer, naction: torch.Tensor,
                  jaw_logits: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalized ``(B, T, 5)`` -> (action with jaws binarized, raw action_pred), world units.

    Jaw dims are thresholded in normalized space (``binarize_jaws(..., "normalized")``: 0 -> -1,
    1 -> +1, so ``g > 0`` is closed), which is where the policy's output lives; the result is the
    exact bit rather than an unnormalized ~0/1 float. With a separate jaw head, ``jaw_logits``
    (B, T, 2) decides the jaws (``g > 0`` on logits) and ``action_pred`` carries their probability.
    """
    action_pred = normalizer["action"].unnormalize(naction)
    action = action_pred.clone()
    if jaw_logits is None:
        action[..., JAWS] = binarize_jaws(naction[..., JAWS], "normalized")
    else:
        action[..., JAWS] = binarize_jaws(jaw_logits, "logit")
        action_pred[..., JAWS] = torch.sigmoid(jaw_logits)
    return action, action_pred
